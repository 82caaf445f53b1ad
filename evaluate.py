"""`python evaluate.py --perturb camera`: vectorised LIBERO / LIBERO-Plus evaluation in MJX.

Flags are parsed here; everything else is in :mod:`mjx_envs.evaluation`. Run
``python evaluate.py --help`` for the list.
"""

import sys

from mjx_envs.cli import main

if __name__ == "__main__":
    sys.exit(main())

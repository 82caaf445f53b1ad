"""`python train.py`: ForeWAM training. Flags are parsed and the run is driven by forewam_jax.train.cli."""

import sys

from forewam_jax.train.cli import main

if __name__ == "__main__":
    sys.exit(main())

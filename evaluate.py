"""`python evaluate.py --perturb camera`: vectorised LIBERO / LIBERO-Plus evaluation in MJX.

Evaluation lands with the evaluation issue; until then this entry point says so instead of pretending.
"""

import sys


def main(argv=None) -> int:
    print("evaluate.py: LIBERO evaluation is not yet available in this version of forewam-jax.",
          file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())

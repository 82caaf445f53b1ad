"""`python train.py`: ForeWAM training (teacher, forewam and flash stages).

Training lands with the training issue; until then this entry point says so instead of pretending.
"""

import sys


def main(argv=None) -> int:
    print("train.py: training is not yet available in this version of forewam-jax "
          "(the model core is: see README.md, `from forewam_jax import make_policy_fn`).", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())

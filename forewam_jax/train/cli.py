"""Command line of `python train.py` (train.py only calls `main`).

    python train.py --data synthetic --preset tiny --steps 200 --ckpt-dir runs/tiny
    python train.py --data synthetic --preset tiny --steps 400 --ckpt-dir runs/tiny --resume

The embedded default data (scripted demonstrations recorded in the MJX LIBERO port) lands with the
data issue; until then `--data` must be given and only `synthetic` exists: deterministic batches
with learnable structure (loop.SyntheticData), a smoke test of the full objective, optimiser and
checkpointing, not a robot policy.
"""

from __future__ import annotations

import argparse
import sys

from forewam_jax.config import PRESETS, get_config
from forewam_jax.train.losses import TRAIN_PRESETS, train_preset
from forewam_jax.train.loop import SyntheticData, train


def parse(argv=None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="python train.py", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", choices=["synthetic"], help="training data (the LIBERO default is not available yet)")
    ap.add_argument("--preset", default="tiny", choices=sorted(PRESETS), help="model size")
    ap.add_argument("--ablation", default="forewam", choices=sorted(TRAIN_PRESETS),
                    help="paper Table 4 variant (routing and LA weight)")
    ap.add_argument("--steps", type=int, default=200, help="total optimizer steps (a resumed run continues to it)")
    ap.add_argument("--batch-size", type=int, default=2)
    ap.add_argument("--lr", type=float, default=1e-4)
    ap.add_argument("--warmup-steps", type=int, default=20)
    ap.add_argument("--grad-accum", type=int, default=1)
    ap.add_argument("--bf16", action="store_true", help="bf16 matmuls with fp32 master weights")
    ap.add_argument("--remat", action="store_true", help="rematerialise the three passes in the backward")
    ap.add_argument("--ckpt-dir", help="checkpoint folder (orbax); none: no checkpoints")
    ap.add_argument("--ckpt-every", type=int, default=50)
    ap.add_argument("--log-every", type=int, default=10)
    ap.add_argument("--resume", action="store_true", help="continue the run in --ckpt-dir")
    ap.add_argument("--seed", type=int, default=0)
    return ap.parse_args(argv)


def main(argv=None) -> int:
    args = parse(argv)
    if args.data is None:
        print("train.py: the default training data (scripted LIBERO demonstrations recorded in MJX) is not "
              "available yet in this version; pass `--data synthetic` for a smoke run of the objective, "
              "optimiser and checkpoints on synthetic batches.", file=sys.stderr)
        return 2
    if args.resume and not args.ckpt_dir:
        print("train.py: --resume needs --ckpt-dir", file=sys.stderr)
        return 2
    cfg = get_config(args.preset)
    tc = train_preset(args.ablation, lr=args.lr, warmup_steps=args.warmup_steps, grad_accum=args.grad_accum,
                      compute_dtype="bfloat16" if args.bf16 else None, remat=args.remat, seed=args.seed,
                      log_every=args.log_every, ckpt_every=args.ckpt_every)
    data = SyntheticData(cfg, args.batch_size * args.grad_accum, seed=args.seed)
    try:
        state, history = train(cfg, data, args.steps, args.ckpt_dir, train_config=tc, resume=args.resume)
    except ValueError as e:  # e.g. a folder that already holds another run
        print(f"train.py: {str(e).replace('resume=True', '--resume')}", file=sys.stderr)
        return 2
    if history:
        print(f"done: step {int(state.step)}, last loss {history[-1]['loss']:.4f}"
              + (f", checkpoints in {args.ckpt_dir}" if args.ckpt_dir else ""))
    return 0

"""python -m forewam_jax.data {generate, stats, cache, convert-lerobot} (see forewam_jax/data/__init__.py)."""

from __future__ import annotations

import argparse
import sys


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m forewam_jax.data")
    sub = ap.add_subparsers(dest="cmd", required=True)
    g = sub.add_parser("generate", help="scripted-expert demos -> DIR/<suite>/<task>_demo.hdf5")
    g.add_argument("--suite", required=True)
    g.add_argument("--tasks", type=int, nargs="*", help="task ids (default: all of the suite)")
    g.add_argument("--episodes-per-task", type=int, required=True)
    g.add_argument("--num-worlds", type=int, default=8)
    g.add_argument("--image-size", type=int, default=128)
    g.add_argument("--out", required=True)
    g.add_argument("--seed", type=int, default=0)
    g.add_argument("--noise", type=float, default=1.0, help="expert noise scale (0: deterministic plan)")
    g.add_argument("--max-rounds", type=int, help="rounds of num_worlds episodes per task at most")
    g.add_argument("--bundle", help="ported scenes + init states (bench/env_throughput.py export-bundle)")
    g.add_argument("--no-progress", action="store_true")
    s = sub.add_parser("stats", help="normalisation statistics -> DIR/norm_stats.json")
    s.add_argument("dir")
    c = sub.add_parser("cache", help="latent cache (+ text cache) for a preset")
    c.add_argument("--data", required=True, help="folder (or file) of LIBERO-layout HDF5 demos")
    c.add_argument("--preset", required=True)
    c.add_argument("--out", required=True, help="cache folder (latents/ and text.safetensors inside)")
    c.add_argument("--vae-params", help="Wan2.1 VAE checkpoint (.pth or diffusers safetensors) (default: the "
                                        "random VAE train.py initialises with --seed)")
    c.add_argument("--seed", type=int, default=0, help="without --vae-params: train.py's --seed")
    c.add_argument("--start-stride", type=int, default=1)
    c.add_argument("--dtype", default="float16", choices=["float16", "float32"])
    c.add_argument("--batch-size", type=int, default=8)
    c.add_argument("--text-fallback", action="store_true", help="embed instructions with the fallback encoder")
    lr = sub.add_parser("convert-lerobot", help="a LeRobot dataset folder (v2.x or v3.0) -> DIR/<task>_demo.hdf5")
    lr.add_argument("root", help="the LeRobot folder (with meta/info.json)")
    lr.add_argument("--out", required=True)
    lr.add_argument("--agentview-key", help="image feature of the agentview (default: found by name)")
    lr.add_argument("--wrist-key", help="image feature of the wrist camera (default: the one named *wrist* or image2)")
    lr.add_argument("--no-rotate180", action="store_true",
                    help="keep the images as stored (default: rotate by 180 degrees, openpi/LeRobot LIBERO -> robosuite)")
    args = ap.parse_args(argv)

    if args.cmd == "generate":
        from forewam_jax.data.record import generate

        rows = generate(args.suite, args.tasks, episodes=args.episodes_per_task, num_worlds=args.num_worlds,
                        image_size=args.image_size, out=args.out, seed=args.seed, bundle=args.bundle,
                        noise=args.noise, max_rounds=args.max_rounds, progress=not args.no_progress)
        return 0 if all(r["status"] in ("ok", "exists", "unsupported") for r in rows) else 1
    if args.cmd == "stats":
        from forewam_jax.data.clips import save_stats

        p = save_stats(args.dir)
        print(f"wrote {p}")
        return 0
    if args.cmd == "cache":
        from pathlib import Path

        import jax

        from forewam_jax.config import get_config
        from forewam_jax.data.cache import build_latent_cache, build_text_cache

        cfg = get_config(args.preset)
        if args.vae_params:
            from forewam_jax.weights import convert_vae

            vae = convert_vae(args.vae_params, cfg=cfg.vae)
        else:
            from forewam_jax.model import init_vae

            print(f"[forewam.data] no --vae-params: the random VAE of a fresh model (train.py --seed "
                  f"{args.seed}), NOT Wan2.1's", file=sys.stderr)
            vae = init_vae(cfg, jax.random.key(args.seed))
        out = Path(args.out)
        cache = build_latent_cache(args.data, out / "latents", cfg, vae, start_stride=args.start_stride,
                                   dtype=args.dtype, batch_size=args.batch_size)
        print(f"latent cache {out / 'latents'}: {cache.nbytes() / 1e6:.1f} MB")
        if args.text_fallback:
            from forewam_jax.text import TextEncoder

            p = build_text_cache(args.data, out / "text.safetensors", TextEncoder.fallback(cfg.video.text_dim))
            print(f"text cache {p}")
        return 0
    if args.cmd == "convert-lerobot":
        from forewam_jax.data.lerobot import convert_lerobot

        files = convert_lerobot(args.root, args.out, rotate180=not args.no_rotate180, agentview_key=args.agentview_key,
                                wrist_key=args.wrist_key, progress=True)
        print(f"{len(files)} task files in {args.out}")
        return 0
    return 2


if __name__ == "__main__":
    sys.exit(main())

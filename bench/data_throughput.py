"""Demonstration-data throughput: scripted-expert demos generated per minute, latent-cache build rate,
and DemoLoader training examples per second.

    python bench/data_throughput.py --worlds 2 --episodes 2 --image-size 32 --out /tmp/data_cpu.json   # CPU smoke
    python bench/data_throughput.py --bundle .gpu/scenes --worlds 64 --episodes 64 --image-size 128 \
        --preset small --out bench/results/data_throughput_h100.json                                    # GPU

generate: ``forewam_jax.data.record.generate_task`` (LIBERO protocol: 10 waits + up to the suite's max
steps, successful episodes written as LIBERO-layout HDF5) for --suite/--task into a temporary folder;
demos/min counts written demos over the whole wall time (env build and jit compilation included,
so small runs understate the steady rate). --skip-generate leaves it out.
--bundle DIR: ported scenes from ``python bench/env_throughput.py export-bundle`` (no LIBERO sources).

loader: --demos synthetic demos of --demo-length steps (random uint8 frames at the preset's view size)
-> latent cache with the preset's VAE (random weights: speed only) -> ``DemoLoader`` (prefetch thread,
cache reads + normalisation); examples/s over --batches batches after the first. Prints a table and
writes JSON (--out) with the device.
"""

from __future__ import annotations

import argparse
import platform
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from bench._report import save_json  # noqa: E402


def bench_generate(args, tmp: Path) -> dict:
    from forewam_jax.data.record import generate_task

    t0 = time.perf_counter()
    row = generate_task(args.suite, args.task, episodes=args.episodes, num_worlds=args.worlds,
                        image_size=args.image_size, out=tmp / "gen", seed=0,
                        bundle=None if args.bundle is None else Path(args.bundle), progress=False)
    wall = time.perf_counter() - t0
    n = row.get("episodes", 0)
    return {"what": "generate", "suite": args.suite, "task": args.task, "worlds": args.worlds,
            "image_size": args.image_size, "status": row.get("status"), "demos": n,
            "failures": row.get("failures"), "wall_s": round(wall, 2), "demos_per_min": round(60 * n / wall, 2),
            "env_steps_per_s": round(row.get("env_steps", 0) / wall, 1)}


def bench_loader(args, tmp: Path) -> dict:
    import jax

    from forewam_jax.config import get_config
    from forewam_jax.data import DemoLoader, build_latent_cache, save_stats, write_demos
    from forewam_jax.text import TextEncoder
    from forewam_jax.vae import init_vae_params

    cfg = get_config(args.preset)
    h, w = cfg.image_size
    rng = np.random.default_rng(0)
    root = tmp / "synthetic"
    per_file = max(1, args.demos // 2)
    for f in range((args.demos + per_file - 1) // per_file):
        demos = []
        for _ in range(min(per_file, args.demos - f * per_file)):
            T = args.demo_length
            demos.append({"actions": rng.uniform(-1, 1, (T, 7)),
                          "obs": {"agentview_rgb": rng.integers(0, 256, (T, h, w, 3), dtype=np.uint8),
                                  "eye_in_hand_rgb": rng.integers(0, 256, (T, h, w, 3), dtype=np.uint8),
                                  "proprio": rng.normal(size=(T, 8)).astype(np.float32)}})
        write_demos(root / f"task{f}_demo.hdf5", demos, language=f"synthetic task {f}")
    save_stats(root)
    vae = init_vae_params(cfg.vae, jax.random.key(0))
    t0 = time.perf_counter()
    cache = build_latent_cache(root, tmp / "cache", cfg, vae, start_stride=args.start_stride, progress=False,
                               batch_size=args.cache_batch)
    cache_s = time.perf_counter() - t0
    n_starts = sum(int(np.ceil(args.demo_length / args.start_stride)) for _ in range(args.demos))
    ctx = {f"synthetic task {f}": c for f, c in enumerate(TextEncoder.fallback(cfg.video.text_dim).encode(
        [f"synthetic task {f}" for f in range(args.demos)]))}
    ld = DemoLoader(cfg, root, args.batch_size, latent_cache=cache, text_contexts=ctx, prefetch=4)
    next(ld)
    t0 = time.perf_counter()
    for _ in range(args.batches):
        b = next(ld)
    dt = time.perf_counter() - t0
    ld.close()
    return {"what": "loader", "preset": cfg.name, "demos": args.demos, "demo_length": args.demo_length,
            "start_stride": args.start_stride, "examples": ld.num_examples, "batch_size": args.batch_size,
            "cache_build_s": round(cache_s, 2), "cache_starts_per_s": round(n_starts / cache_s, 1),
            "cache_mb": round(cache.nbytes() / 1e6, 2), "examples_per_s": round(args.batches * args.batch_size / dt, 1),
            "batch_mb": round(sum(v.nbytes for v in b.values()) / 1e6, 3)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--suite", default="libero_object")
    ap.add_argument("--task", type=int, default=0)
    ap.add_argument("--worlds", type=int, default=2)
    ap.add_argument("--episodes", type=int, default=2)
    ap.add_argument("--image-size", type=int, default=32)
    ap.add_argument("--bundle")
    ap.add_argument("--skip-generate", action="store_true")
    ap.add_argument("--preset", default="tiny")
    ap.add_argument("--demos", type=int, default=4)
    ap.add_argument("--demo-length", type=int, default=40)
    ap.add_argument("--start-stride", type=int, default=1)
    ap.add_argument("--cache-batch", type=int, default=8)
    ap.add_argument("--batch-size", type=int, default=16)
    ap.add_argument("--batches", type=int, default=20)
    ap.add_argument("--out")
    args = ap.parse_args(argv)

    import jax

    dev = jax.devices()[0]
    rows = []

    def report(r):
        rows.append(r)
        if r["what"] == "generate":
            print(f"generate  {r['suite']}/{r['task']} worlds {r['worlds']} {r['image_size']}px: {r['demos']} demos "
                  f"({r['failures']} failed) in {r['wall_s']} s -> {r['demos_per_min']} demos/min, "
                  f"{r['env_steps_per_s']} env steps/s [{r['status']}]", flush=True)
        else:
            print(f"cache     {r['preset']}: {r['examples']} starts in {r['cache_build_s']} s -> "
                  f"{r['cache_starts_per_s']} starts/s, {r['cache_mb']} MB")
            print(f"loader    {r['preset']} batch {r['batch_size']}: {r['examples_per_s']} examples/s "
                  f"({r['batch_mb']} MB/batch)", flush=True)
        if args.out:  # after every stage: a run cut short keeps what it measured
            save_json(args.out, {"device": str(dev.device_kind), "platform": dev.platform, "host": platform.node(),
                                 "args": vars(args), "rows": rows}, indent=1)

    print(f"device: {dev.device_kind} ({dev.platform}), host {platform.node()}", flush=True)
    with tempfile.TemporaryDirectory() as td:
        tmp = Path(td)
        if not args.skip_generate:
            report(bench_generate(args, tmp))
        report(bench_loader(args, tmp))
    if args.out:
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

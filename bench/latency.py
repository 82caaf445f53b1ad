"""Policy latency by stage: VAE encode, prefill, one denoise step, whole policy call (10 and 2 steps).

    python bench/latency.py --preset tiny --batch 1 2                   # CPU smoke run
    python bench/latency.py --preset wan2.1-1.3b --batch 1 32 --dtype bfloat16 float32 --out bench/latency.json

Random weights (latency does not depend on their values). Median of --repeats timed calls after
--warmup calls, each ended with block_until_ready. Prints a table and writes JSON with the device.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from forewam_jax import build_context, cast_params, denoise_step, get_config, init_params, make_policy_fn, prefill  # noqa: E402
from bench._report import save_json  # noqa: E402
from forewam_jax.policy import encode_current  # noqa: E402


def timed(fn, *args, warmup: int, repeats: int) -> tuple[float, float]:
    """(median ms, first-call ms including compilation)."""
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    first = (time.perf_counter() - t0) * 1e3
    for _ in range(max(warmup - 1, 0)):
        jax.block_until_ready(fn(*args))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times), first


def make_obs(cfg, b: int, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    h, w = cfg.image_size
    return {
        "images": jnp.asarray(rng.integers(0, 256, (b, cfg.num_views, h, w, 3), dtype=np.uint8)),
        "proprio": jnp.asarray(rng.normal(size=(b, cfg.proprio_dim)), jnp.float32),
        # A 20-token instruction embedding; build_context zero-pads it to 512 rows.
        "text_context": jnp.asarray(rng.normal(size=(b, min(20, cfg.video.text_len), cfg.video.text_dim)),
                                    jnp.float32),
    }


def bench_one(preset: str, dtype: str, b: int, params32, warmup: int, repeats: int, attention: str = "auto",
              unroll: int = 1, reference: dict | None = None) -> dict:
    """One row. reference: {(dtype, batch): actions} of the first variant, for the parity column
    (max |actions - reference| with the same weights, observation and noise)."""
    cfg = get_config(preset, dtype=dtype, param_dtype=dtype, attention=attention, layer_unroll=unroll)
    params = params32 if dtype == "float32" else jax.jit(lambda p: cast_params(p, jnp.dtype(dtype)))(params32)
    obs = make_obs(cfg, b)
    rng = jax.random.key(0)
    from forewam_jax.layers import resolve_attention

    row = {"preset": preset, "dtype": dtype, "batch": b, "attention": resolve_attention(attention, dtype),
           "unroll": unroll}

    enc = jax.jit(lambda p, im: encode_current(p, im, cfg))
    row["vae_encode_ms"], row["vae_encode_first_ms"] = timed(enc, params, obs["images"], warmup=warmup, repeats=repeats)

    z_cur = enc(params, obs["images"])
    lh, lw = cfg.latent_hw
    z_sub = jnp.concatenate([z_cur.astype(jnp.float32),
                             jax.random.normal(rng, (b, cfg.num_future_frames, lh, lw, 16))], 1)
    ctx = jax.jit(lambda p, t, q: build_context(p, t, q, cfg))(params, obs["text_context"], obs["proprio"])
    pre = jax.jit(lambda p, z, c: prefill(p, z, c, config=cfg))
    row["prefill_ms"], row["prefill_first_ms"] = timed(pre, params, z_sub, ctx, warmup=warmup, repeats=repeats)

    kv, _ = pre(params, z_sub, ctx)
    a = jax.random.normal(rng, (b, cfg.horizon, cfg.action_dim))
    step = jax.jit(lambda p, kv, a: denoise_step(p, kv, a, 0.5, config=cfg))
    row["denoise_step_ms"], row["denoise_step_first_ms"] = timed(step, params, kv, a, warmup=warmup, repeats=repeats)
    del kv

    for n in (10, 2):
        fn = make_policy_fn(cfg, num_steps=n)
        row[f"policy_{n}step_ms"], row[f"policy_{n}step_first_ms"] = timed(fn, params, obs, rng, warmup=warmup,
                                                                           repeats=repeats)
        if n == 10 and reference is not None:
            acts = np.asarray(fn(params, obs, rng), np.float32)
            ref = reference.setdefault((dtype, b), acts)
            row["max_abs_diff_vs_first"] = float(np.max(np.abs(acts - ref)))
    row["policy_10step_chunks_per_s"] = b / row["policy_10step_ms"] * 1e3
    return row


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="tiny")
    ap.add_argument("--batch", type=int, nargs="+", default=[1])
    ap.add_argument("--dtype", nargs="+", default=["bfloat16", "float32"], choices=["bfloat16", "float32"])
    ap.add_argument("--attention", nargs="+", default=["auto"], choices=["auto", "xla", "cudnn"],
                    help="attention kernels to compare (ForeWAMConfig.attention)")
    ap.add_argument("--unroll", type=int, nargs="+", default=[1], help="DiT layers per scan iteration")
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--out", default="bench/latency.json")
    args = ap.parse_args(argv)

    dev = jax.devices()[0]
    device = f"{dev.platform}:{getattr(dev, 'device_kind', '')}"
    print(f"device {device}  jax {jax.__version__}  preset {args.preset}  XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}",
          flush=True)
    params32 = init_params(get_config(args.preset), jax.random.key(0))
    rows = []
    cols = ["dtype", "batch", "attention", "unroll", "vae_encode_ms", "prefill_ms", "denoise_step_ms", "policy_10step_ms",
            "policy_2step_ms", "policy_10step_chunks_per_s", "policy_10step_first_ms", "max_abs_diff_vs_first"]
    print(" | ".join(f"{c:>14}" for c in cols), flush=True)
    reference = {}
    for dtype in args.dtype:
        for b in args.batch:
            for attn in args.attention:
                for unroll in args.unroll:
                    row = bench_one(args.preset, dtype, b, params32, args.warmup, args.repeats, attn, unroll,
                                    reference)
                    rows.append(row)
                    print(" | ".join(f"{row[c]:>14.4g}" if isinstance(row[c], float) else f"{row[c]:>14}"
                                     for c in cols), flush=True)
                    # Written after every row: a run cut by a time limit keeps the rows it finished.
                    write(args, device, rows)
    print(f"wrote {args.out}")


def write(args, device: str, rows: list) -> None:
    out = {"device": device, "host": platform.node(), "jax": jax.__version__, "preset": args.preset,
           "warmup": args.warmup, "repeats": args.repeats, "xla_flags": os.environ.get("XLA_FLAGS", ""),
           "rows": rows}
    save_json(args.out, out)


if __name__ == "__main__":
    main()

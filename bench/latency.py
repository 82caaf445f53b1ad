"""Policy latency by stage: VAE encode, prefill, one denoise step, whole policy call (10 and 2 steps).

    python bench/latency.py --preset tiny --batch 1 2                   # CPU smoke run
    python bench/latency.py --preset wan2.1-1.3b --batch 1 32 --dtype bfloat16 float32 --out bench/latency.json
    python bench/latency.py --preset small --batch 8 --dtype float32 --context compact padded   # A/B
    python bench/latency.py --preset wan2.1-1.3b --batch 1 64 --context compact padded --flops-only

--trace N puts N calls of the 10-step policy under jax.profiler after its timing and summarizes the
trace in the row (per stream: busy time and span per call, the gap between them being time the
stream waited; the heaviest ops by name), so that launch gaps and kernel time can be told apart.
A row is written after each stage: a run cut by a time limit keeps the stages it finished.

--flops-only traces the stages on abstract shapes (no weights, no timing; any preset on a CPU) and
reports the prefill's and one step's matmul FLOPs and the KVCache's bytes.
--context padded runs the instruction zero-padded to text_len rows (513 context rows, the layout of
the reference and of this code before 2026-12-25); compact (the default) passes it at its length and
`build_context` keeps one padding row with `context_bias` (22 rows for the 20-token instruction).
--action-kv concat slots compares how a denoising step joins its keys and values to the cache's
(ForeWAMConfig.action_kv_layout): copied beside the video part each layer and step, or written in
place into per-layer buffers carried through the step loop.

Random weights (latency does not depend on their values). Median of --repeats timed calls after
--warmup calls, each ended with block_until_ready. Prints a table and writes JSON with the device.
"""

from __future__ import annotations

import argparse
import math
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
from bench._flops import count_flops  # noqa: E402
from bench._report import save_json  # noqa: E402
from bench._trace import print_summary, profile_calls  # noqa: E402
from forewam_jax.policy import encode_current  # noqa: E402
from forewam_jax.config import ACTION_KV_LAYOUTS  # noqa: E402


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


CONTEXTS = ("compact", "padded")


def make_obs(cfg, b: int, seed: int = 0, context: str = "compact") -> dict:
    rng = np.random.default_rng(seed)
    h, w = cfg.image_size
    # A 20-token instruction embedding, at most half of text_len (tiny: 4 of 8), so that compact and
    # padded differ on every preset ("padded": zero rows up to text_len, as the reference feeds it).
    text = rng.normal(size=(b, min(20, cfg.video.text_len // 2), cfg.video.text_dim))
    if context == "padded":
        text = np.pad(text, ((0, 0), (0, cfg.video.text_len - text.shape[1]), (0, 0)))
    return {
        "images": jnp.asarray(rng.integers(0, 256, (b, cfg.num_views, h, w, 3), dtype=np.uint8)),
        "proprio": jnp.asarray(rng.normal(size=(b, cfg.proprio_dim)), jnp.float32),
        "text_context": jnp.asarray(text, jnp.float32),
    }


def flops_row(preset: str, dtype: str, b: int, context: str) -> dict:
    """FLOPs of the prefill and of one denoise step, and the KVCache's size, traced on abstract shapes."""
    cfg = get_config(preset, dtype=dtype, param_dtype=dtype)
    params = jax.eval_shape(lambda: init_params(cfg, jax.random.key(0)))
    obs = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), make_obs(cfg, b, context=context))
    lh, lw = cfg.latent_hw
    z_sub = jax.ShapeDtypeStruct((b, cfg.num_latent_frames, lh, lw, 16), jnp.float32)
    ctx = jax.eval_shape(lambda p, t, q: build_context(p, t, q, cfg), params, obs["text_context"], obs["proprio"])
    pre = lambda p, z, c: prefill(p, z, c, config=cfg)  # noqa: E731
    kv = jax.eval_shape(lambda p, z, c: pre(p, z, c)[0], params, z_sub, ctx)
    a = jax.ShapeDtypeStruct((b, cfg.horizon, cfg.action_dim), jnp.float32)
    return {"preset": preset, "dtype": dtype, "batch": b, "context": context, "context_rows": int(ctx.shape[1]),
            "prefill_gflop": count_flops(pre, params, z_sub, ctx) / 1e9,
            "denoise_step_gflop": count_flops(lambda p, kv, a: denoise_step(p, kv, a, 0.5, config=cfg),
                                              params, kv, a) / 1e9,
            "kv_cache_gb": sum(math.prod(x.shape) * x.dtype.itemsize for x in jax.tree.leaves(kv)) / 1e9}


def trace_calls(fn, args: tuple, calls: int, trace_dir: Path, top: int = 40) -> dict:
    """``calls`` calls of the jitted ``fn(*args)`` (compiled already) under jax.profiler, summarized
    per call (bench/_trace.py); the raw trace stays in ``trace_dir``."""
    try:
        t = profile_calls(lambda: fn(*args), calls, trace_dir, top)
    except Exception as e:  # noqa: BLE001 - a profiler that cannot run here: keep the timings, say why
        return {"calls": calls, "error": f"{type(e).__name__}: {e}"}
    return {"calls": calls, "wall_ms_per_call": t.pop("wall_s") * 1e3, **t}


def bench_one(preset: str, dtype: str, b: int, params32, warmup: int, repeats: int, attention: str = "auto",
              unroll: int = 1, reference: dict | None = None, context: str = "compact", save=None,
              trace: int = 0, trace_dir: Path = Path("/tmp/latency_trace"), action_kv: str = "concat") -> dict:
    """One row. reference: {(dtype, batch): actions} of the first variant, for the parity column
    (max |actions - reference| with the same weights, observation and noise). save(row): called
    after each stage with the row so far. trace: calls of the 10-step policy traced (trace_calls).
    action_kv: ForeWAMConfig.action_kv_layout. "slots" carries buffers through the step loop, so its
    one step is not timed alone (None); `denoise_step_ms_from_policy` ((10 steps - 2 steps) / 8) is
    the per-step cost of every row."""
    save = save or (lambda row: None)
    cfg = get_config(preset, dtype=dtype, param_dtype=dtype, attention=attention, layer_unroll=unroll,
                     action_kv_layout=action_kv)
    params = params32 if dtype == "float32" else jax.jit(lambda p: cast_params(p, jnp.dtype(dtype)))(params32)
    obs = make_obs(cfg, b, context=context)
    rng = jax.random.key(0)
    from forewam_jax.layers import resolve_attention

    row = {"preset": preset, "dtype": dtype, "batch": b, "attention": resolve_attention(attention, dtype),
           "unroll": unroll, "context": context, "action_kv_layout": action_kv}

    enc = jax.jit(lambda p, im: encode_current(p, im, cfg))
    row["vae_encode_ms"], row["vae_encode_first_ms"] = timed(enc, params, obs["images"], warmup=warmup, repeats=repeats)
    save(row)

    z_cur = enc(params, obs["images"])
    lh, lw = cfg.latent_hw
    z_sub = jnp.concatenate([z_cur.astype(jnp.float32),
                             jax.random.normal(rng, (b, cfg.num_future_frames, lh, lw, 16))], 1)
    ctx = jax.jit(lambda p, t, q: build_context(p, t, q, cfg))(params, obs["text_context"], obs["proprio"])
    row["context_rows"] = int(ctx.shape[1])
    pre = jax.jit(lambda p, z, c: prefill(p, z, c, config=cfg))
    row["prefill_gflop"] = count_flops(pre, params, z_sub, ctx) / 1e9  # matmuls on the jaxpr, any device
    row["prefill_ms"], row["prefill_first_ms"] = timed(pre, params, z_sub, ctx, warmup=warmup, repeats=repeats)
    save(row)

    kv, _ = pre(params, z_sub, ctx)
    a = jax.random.normal(rng, (b, cfg.horizon, cfg.action_dim))
    step = jax.jit(lambda p, kv, a: denoise_step(p, kv, a, 0.5, config=cfg))
    row["denoise_step_gflop"] = count_flops(step, params, kv, a) / 1e9
    if action_kv == "concat":
        row["denoise_step_ms"], row["denoise_step_first_ms"] = timed(step, params, kv, a, warmup=warmup,
                                                                     repeats=repeats)
    else:
        row["denoise_step_ms"] = row["denoise_step_first_ms"] = None
    save(row)
    del kv

    for n in (10, 2):
        fn = make_policy_fn(cfg, num_steps=n)
        row[f"policy_{n}step_ms"], row[f"policy_{n}step_first_ms"] = timed(fn, params, obs, rng, warmup=warmup,
                                                                           repeats=repeats)
        if n == 10 and reference is not None:
            acts = np.asarray(fn(params, obs, rng), np.float32)
            ref = reference.setdefault((dtype, b), acts)
            row["max_abs_diff_vs_first"] = float(np.max(np.abs(acts - ref)))
        if n == 10 and trace:
            row["trace_policy_10step"] = trace_calls(
                fn, (params, obs, rng), trace, trace_dir / f"{dtype}_b{b}_{row['attention']}_u{unroll}_{context}_{action_kv}")
        save(row)
    row["policy_10step_chunks_per_s"] = b / row["policy_10step_ms"] * 1e3
    row["denoise_step_ms_from_policy"] = (row["policy_10step_ms"] - row["policy_2step_ms"]) / 8
    return row


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="tiny")
    ap.add_argument("--batch", type=int, nargs="+", default=[1])
    ap.add_argument("--dtype", nargs="+", default=["bfloat16", "float32"], choices=["bfloat16", "float32"])
    ap.add_argument("--attention", nargs="+", default=["auto"], choices=["auto", "xla", "cudnn"],
                    help="attention kernels to compare (ForeWAMConfig.attention)")
    ap.add_argument("--unroll", type=int, nargs="+", default=[1], help="DiT layers per scan iteration")
    ap.add_argument("--action-kv", nargs="+", default=["concat"], choices=list(ACTION_KV_LAYOUTS),
                    help="how a denoising step joins its keys to the cache's (ForeWAMConfig.action_kv_layout)")
    ap.add_argument("--context", nargs="+", default=["compact"], choices=CONTEXTS,
                    help="instruction at its length (compact) or zero-padded to text_len (padded)")
    ap.add_argument("--flops-only", action="store_true",
                    help="count FLOPs and KVCache bytes on abstract shapes; time nothing")
    ap.add_argument("--trace", type=int, default=0, metavar="N",
                    help="also N calls of the 10-step policy under jax.profiler, summarized in the row")
    ap.add_argument("--trace-dir", type=Path, default=Path("/tmp/latency_trace"))
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--out", default="bench/latency.json")
    args = ap.parse_args(argv)

    dev = jax.devices()[0]
    device = f"{dev.platform}:{getattr(dev, 'device_kind', '')}"
    print(f"device {device}  jax {jax.__version__}  preset {args.preset}  XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}",
          flush=True)
    rows = []
    if args.flops_only:
        cols = ["dtype", "batch", "context", "context_rows", "prefill_gflop", "denoise_step_gflop", "kv_cache_gb"]
        print(" | ".join(f"{c:>18}" for c in cols), flush=True)
        for dtype in args.dtype:
            for b in args.batch:
                for context in args.context:
                    rows.append(flops_row(args.preset, dtype, b, context))
                    print(" | ".join(f"{rows[-1][c]:>18.6g}" if isinstance(rows[-1][c], float) else
                                     f"{rows[-1][c]:>18}" for c in cols), flush=True)
        write(args, device, rows)
        print(f"wrote {args.out}")
        return
    params32 = init_params(get_config(args.preset), jax.random.key(0))
    cols = ["dtype", "batch", "attention", "unroll", "action_kv_layout", "context_rows", "prefill_gflop",
            "denoise_step_gflop", "vae_encode_ms", "prefill_ms", "denoise_step_ms", "denoise_step_ms_from_policy",
            "policy_10step_ms",
            "policy_2step_ms", "policy_10step_chunks_per_s", "policy_10step_first_ms", "max_abs_diff_vs_first"]
    print(" | ".join(f"{c:>14}" for c in cols), flush=True)
    reference = {}
    for dtype in args.dtype:
        for b in args.batch:
            for attn in args.attention:
                for unroll in args.unroll:
                    for context, layout in [(c, k) for c in args.context for k in args.action_kv]:
                        row = bench_one(args.preset, dtype, b, params32, args.warmup, args.repeats, attn, unroll,
                                        reference, context, trace=args.trace, trace_dir=args.trace_dir,
                                        save=lambda r: write(args, device, rows + [dict(r, partial=True)]),
                                        action_kv=layout)
                        rows.append(row)
                        print(" | ".join(f"{row[c]:>14.4g}" if isinstance(row[c], float) else f"{str(row[c]):>14}"
                                         for c in cols), flush=True)
                        print_trace(row.get("trace_policy_10step"))
                        # Written after every row: a run cut by a time limit keeps the rows it finished.
                        write(args, device, rows)
    print(f"wrote {args.out}")


def print_trace(t: dict | None, top: int = 15) -> None:
    """The traced policy calls: per stream busy time against span (the difference: waiting), top ops."""
    if not t:
        return
    print(f"  trace: {t.get('wall_ms_per_call', float('nan')):.2f} ms a call under the profiler; "
          + t.get("error", t.get("trace", "")))
    print_summary(t, top, per="call")


def write(args, device: str, rows: list) -> None:
    out = {"device": device, "host": platform.node(), "jax": jax.__version__, "preset": args.preset,
           "warmup": args.warmup, "repeats": args.repeats, "xla_flags": os.environ.get("XLA_FLAGS", ""),
           "rows": rows}
    save_json(args.out, out)


if __name__ == "__main__":
    main()

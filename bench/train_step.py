"""Training-step speed, memory and MFU of the full ForeWAM objective (noised video pass + sigma=1 prefill
+ action denoiser + LA head, backward, AdamW update) on one device.

    python bench/train_step.py --preset tiny --batch 2                                   # CPU smoke run
    python bench/train_step.py --preset wan2.1-1.3b --batch 4 8 --bf16 --remat none passes blocks

Random weights and synthetic batches (speed does not depend on their values). For each (remat, batch):
median of --repeats timed steps after --warmup steps, each ended with block_until_ready.

FLOPs are counted on the step's jaxpr (bench/_flops.py: matmuls and convolutions, scan bodies times
their length; XLA's cost analysis counts a while-loop body once). `model_tflop` is the step without
remat (the work the objective needs); `hw_tflop` is what the variant's program contains (remat
recomputes forwards). MFU = model FLOPs / step time / the device's peak dense bf16 (or fp32) rate, the usual
definition (PaLM appendix B), so remat lowers MFU while raising hardware utilisation. Peak rates are
the vendors' dense figures for the chip named by `jax.devices()[0].device_kind`; for other devices MFU
is left empty. Prints a table and writes JSON with the device.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from _flops import count_flops  # noqa: E402
from forewam_jax import get_config, init_params  # noqa: E402
from forewam_jax.train.loop import SyntheticData  # noqa: E402
from forewam_jax.train.losses import train_preset  # noqa: E402
from forewam_jax.train.optim import init_state, make_train_step  # noqa: E402

# Dense (no sparsity) peak TFLOP/s by device kind substring: (bf16, fp32-via-TF32 matmul is not used here,
# so fp32 is the plain FP32 rate).
PEAK_TFLOPS = {
    "H100": {"bfloat16": 989.0, "float32": 67.0},  # SXM
    "H200": {"bfloat16": 989.0, "float32": 67.0},
    "A100": {"bfloat16": 312.0, "float32": 19.5},
}


def peak_tflops(device_kind: str, dtype: str) -> float | None:
    for name, rates in PEAK_TFLOPS.items():
        if name in device_kind:
            return rates[dtype]
    return None


def bench_one(cfg, params, batch_np, remat: str, bf16: bool, warmup: int, repeats: int, model_flops: dict) -> dict:
    train = train_preset("forewam", compute_dtype="bfloat16" if bf16 else None, remat=remat, warmup_steps=10)
    steps = warmup + repeats + 1
    step_fn, optimizer = make_train_step(cfg, train, steps)
    state = init_state(params, optimizer, seed=0)
    batch = jax.tree.map(jnp.asarray, batch_np)
    b = batch["z"].shape[0]

    hw = count_flops(step_fn, state, batch)
    if remat == "none":
        model_flops[b] = hw
    elif b not in model_flops:  # the objective's own FLOPs: the same step without remat
        no_remat, _ = make_train_step(cfg, train.replace(remat="none"), steps)
        model_flops[b] = count_flops(no_remat, state, batch)
    t0 = time.perf_counter()
    compiled = step_fn.lower(state, batch).compile()
    compile_s = time.perf_counter() - t0

    for _ in range(warmup):
        state, m = compiled(state, batch)
    jax.block_until_ready(state)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        state, m = compiled(state, batch)
        jax.block_until_ready(state)
        times.append(time.perf_counter() - t0)
    step_s = statistics.median(times)
    dev = jax.devices()[0]
    peak = peak_tflops(dev.device_kind, "bfloat16" if bf16 else "float32")
    stats = dev.memory_stats() or {}
    row = {"preset": cfg.name, "batch": b, "bf16": bf16, "remat": remat, "compile_s": compile_s,
           "step_ms": step_s * 1e3, "clips_per_s": b / step_s, "loss": float(m["loss"]),
           "model_tflop": model_flops[b] / 1e12, "hw_tflop": hw / 1e12,
           "model_tflops_per_s": model_flops[b] / step_s / 1e12,
           "mfu": (model_flops[b] / step_s / 1e12 / peak) if peak else None,
           "hfu": (hw / step_s / 1e12 / peak) if peak else None,
           "peak_gib": stats.get("peak_bytes_in_use", 0) / 2**30 or None}
    return row


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="tiny")
    ap.add_argument("--batch", type=int, nargs="+", default=[2])
    ap.add_argument("--bf16", action="store_true", help="bf16 compute, fp32 master weights (train.py --bf16)")
    ap.add_argument("--remat", nargs="+", default=["none"], choices=["none", "passes", "blocks"])
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--out", default="bench/train_step.json")
    args = ap.parse_args(argv)

    cfg = get_config(args.preset)
    params = init_params(cfg, jax.random.key(0))
    dev = jax.devices()[0]
    rows, model_flops = [], {}
    for remat in args.remat:
        for b in args.batch:
            batch = SyntheticData(cfg, b, seed=0).batch(0)
            try:
                rows.append(bench_one(cfg, params, batch, remat, args.bf16, args.warmup, args.repeats, model_flops))
            except Exception as e:  # an out-of-memory variant is a result too: record it and go on
                rows.append({"preset": cfg.name, "batch": b, "bf16": args.bf16, "remat": remat,
                             "error": f"{type(e).__name__}: {str(e).splitlines()[0][:200]}"})
            print(json.dumps(rows[-1]), flush=True)

    print(f"\ndevice: {dev.device_kind} ({dev.platform}), jax {jax.__version__}")
    hdr = f"{'remat':<7} {'batch':>5} {'step ms':>9} {'clips/s':>8} {'model TF':>9} {'hw TF':>7} {'TF/s':>7} " \
          f"{'MFU':>6} {'peak GiB':>8}"
    print(hdr)
    for r in rows:
        if "error" in r:
            print(f"{r['remat']:<7} {r['batch']:>5}  {r['error'][:80]}")
            continue
        mfu = f"{100 * r['mfu']:.1f}%" if r["mfu"] is not None else "-"
        gib = f"{r['peak_gib']:.1f}" if r["peak_gib"] else "-"
        print(f"{r['remat']:<7} {r['batch']:>5} {r['step_ms']:>9.1f} {r['clips_per_s']:>8.2f} "
              f"{r['model_tflop']:>9.2f} {r['hw_tflop']:>7.2f} {r['model_tflops_per_s']:>7.1f} {mfu:>6} {gib:>8}")
    out = {"device": dev.device_kind, "platform": dev.platform, "jax": jax.__version__, "host": platform.node(),
           "rows": rows}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=1))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()

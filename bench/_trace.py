"""Profiler traces summarized on the spot (bench/step_profile.py, bench/latency.py --trace): per stream
the time busy and the span, per op name the time and count, per traced call or step."""

from __future__ import annotations

import collections
import glob
import gzip
import json
import os
import re
import time
from pathlib import Path


def busy_ms(intervals) -> float:
    """Total length of the union of ``intervals`` [(start, end), ...] (any unit): the time a stream
    was busy, overlapping ops counted once."""
    total, end = 0.0, None
    for a, b in sorted(intervals):
        if end is None or a > end:
            total += b - a
            end = b
        elif b > end:
            total += b - end
            end = b
    return total


def summarize_trace(events: list[dict], steps: int, top: int = 30) -> dict:
    """Chrome/perfetto trace events (``ph`` "X" with ``pid``, ``tid``, ``ts``, ``dur`` in us; "M"
    metadata naming processes and threads) over ``steps`` control steps -> per stream (process /
    thread) the ms busy per step and op count per step, and the ``top`` heaviest op names overall
    (ms per step, count per step, the stream they ran on). On the device streams alone (``/device:``)
    as well: ``device_ops``, the ``top`` heaviest kernels with their time a launch and the ``args``
    of one launch (XLA records sizes there), and ``device_families``, kernels grouped by name without
    its numeric suffix (``loop_add_fusion_3`` and ``_7`` are one family), which shows how much of a
    step is many small kernels of a kind."""
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    pname, tname = {}, {}
    for e in events:
        if e.get("ph") == "M" and e.get("name") in ("process_name", "thread_name"):
            key = e["pid"] if e["name"] == "process_name" else (e["pid"], e.get("tid"))
            (pname if e["name"] == "process_name" else tname)[key] = e.get("args", {}).get("name", "")
    per_stream = collections.defaultdict(list)
    per_op = collections.defaultdict(lambda: [0.0, 0, ""])
    dev_op = collections.defaultdict(lambda: [0.0, 0, None])  # name -> [us, launches, args of one]
    for e in events:
        if e.get("ph") != "X" or "dur" not in e:
            continue
        stream = f"{pname.get(e['pid'], e['pid'])} / {tname.get((e['pid'], e.get('tid')), e.get('tid'))}"
        ts, dur = float(e["ts"]), float(e["dur"])
        per_stream[stream].append((ts, ts + dur))
        op = per_op[e.get("name", "?")]
        op[0] += dur
        op[1] += 1
        op[2] = stream
        if stream.startswith("/device:"):
            d = dev_op[e.get("name", "?")]
            d[0] += dur
            d[1] += 1
            if d[2] is None:
                d[2] = {k: str(v)[:200] for k, v in (e.get("args") or {}).items()}
    streams = sorted(({"stream": k, "busy_ms_per_step": busy_ms(v) / 1e3 / steps, "ops_per_step": len(v) / steps,
                       "span_ms_per_step": (max(b for _, b in v) - min(a for a, _ in v)) / 1e3 / steps}
                      for k, v in per_stream.items()), key=lambda r: -r["busy_ms_per_step"])
    ops = sorted(({"op": k, "ms_per_step": v[0] / 1e3 / steps, "count_per_step": v[1] / steps, "stream": v[2]}
                  for k, v in per_op.items()), key=lambda r: -r["ms_per_step"])
    # Warp graph captures on the host (MJX-warp's WARP mode captures anew when a call's buffer
    # addresses are new): each one runs its kernels eagerly from Python, the step's host cost
    captures = sum(1 for e in events if e.get("ph") == "X" and "capture_begin" in e.get("name", ""))
    device_ops = sorted(({"op": k, "ms_per_step": v[0] / 1e3 / steps, "count_per_step": v[1] / steps,
                          "us_per_launch": v[0] / v[1], "args": v[2]} for k, v in dev_op.items()),
                        key=lambda r: -r["ms_per_step"])
    fam = collections.defaultdict(lambda: [0.0, 0, 0])  # family -> [us, launches, names]
    for k, v in dev_op.items():
        f = fam[re.sub(r"[._]?\d+$", "", k) or k]
        f[0] += v[0]
        f[1] += v[1]
        f[2] += 1
    families = sorted(({"family": k, "ms_per_step": v[0] / 1e3 / steps, "count_per_step": v[1] / steps,
                        "us_per_launch": v[0] / v[1], "names": v[2]} for k, v in fam.items()),
                      key=lambda r: -r["ms_per_step"])
    return {"streams": streams, "ops": ops[:top], "device_ops": device_ops[:top], "device_families": families[:top],
            "device_launches_per_step": sum(v[1] for v in dev_op.values()) / steps, "captures_per_step": captures / steps}


def read_trace(trace_dir: Path, calls: int, top: int = 30) -> dict:
    """The newest perfetto trace under ``trace_dir`` (``jax.profiler.trace(..., create_perfetto_trace=True)``)
    summarized over ``calls`` traced calls; {"error": ...} where the profiler wrote none."""
    files = sorted(glob.glob(str(Path(trace_dir) / "**" / "*.trace.json.gz"), recursive=True), key=os.path.getmtime)
    if not files:
        return {"error": f"no perfetto trace under {trace_dir}"}
    with gzip.open(files[-1], "rt") as f:
        doc = json.load(f)
    events = doc["traceEvents"] if isinstance(doc, dict) else doc
    return {"trace": files[-1], **summarize_trace(events, calls, top)}


def profile_calls(run, calls: int, trace_dir: Path, top: int = 30) -> dict:
    """``calls`` calls of ``run()`` (compiled already; it returns what to wait for) under jax.profiler
    with a perfetto trace, summarized by :func:`read_trace` per call; ``wall_s`` is the wall time a
    call, taken before the profiler stops and writes. The raw trace stays in ``trace_dir``."""
    import jax

    trace_dir = Path(trace_dir)
    trace_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    with jax.profiler.trace(str(trace_dir), create_perfetto_trace=True):
        for _ in range(calls):
            out = run()
        jax.block_until_ready(out)
        wall = (time.perf_counter() - t0) / calls
    return {"wall_s": wall, **read_trace(trace_dir, calls, top)}


def print_summary(t: dict, top: int, per: str = "step") -> None:
    """The streams (busy time against span: the difference is time the stream waited) and the
    ``top`` heaviest ops of a :func:`summarize_trace` result, per ``per`` (a step, a call)."""
    for r in t.get("streams", [])[:12]:
        print(f"  {r['stream'][:70]:<70} busy {r['busy_ms_per_step']:8.2f} ms  span {r['span_ms_per_step']:8.2f} ms"
              f"  {r['ops_per_step']:7.0f} ops a {per}")
    for r in t.get("ops", [])[:top]:
        print(f"  {r['op'][:60]:<60} {r['ms_per_step']:8.3f} ms {r['count_per_step']:6.0f}x  {r['stream'][:30]}")
    if t.get("device_families"):
        print(f"  device: {t['device_launches_per_step']:.0f} launches a {per}; by kernel family:")
        for r in t["device_families"][:top]:
            print(f"  {r['family'][:60]:<60} {r['ms_per_step']:8.3f} ms {r['count_per_step']:6.0f}x "
                  f"{r['us_per_launch']:7.1f} us a launch  ({r['names']} names)")

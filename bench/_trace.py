"""Profiler traces summarized on the spot (bench/step_profile.py, bench/latency.py --trace): per stream
the time busy and the span, per op name the time and count, per traced call or step."""

from __future__ import annotations

import collections
import glob
import gzip
import json
import os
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
    (ms per step, count per step, the stream they ran on)."""
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    pname, tname = {}, {}
    for e in events:
        if e.get("ph") == "M" and e.get("name") in ("process_name", "thread_name"):
            key = e["pid"] if e["name"] == "process_name" else (e["pid"], e.get("tid"))
            (pname if e["name"] == "process_name" else tname)[key] = e.get("args", {}).get("name", "")
    per_stream = collections.defaultdict(list)
    per_op = collections.defaultdict(lambda: [0.0, 0, ""])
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
    streams = sorted(({"stream": k, "busy_ms_per_step": busy_ms(v) / 1e3 / steps, "ops_per_step": len(v) / steps,
                       "span_ms_per_step": (max(b for _, b in v) - min(a for a, _ in v)) / 1e3 / steps}
                      for k, v in per_stream.items()), key=lambda r: -r["busy_ms_per_step"])
    ops = sorted(({"op": k, "ms_per_step": v[0] / 1e3 / steps, "count_per_step": v[1] / steps, "stream": v[2]}
                  for k, v in per_op.items()), key=lambda r: -r["ms_per_step"])
    # Warp graph captures on the host (MJX-warp's WARP mode captures anew when a call's buffer
    # addresses are new): each one runs its kernels eagerly from Python, the step's host cost
    captures = sum(1 for e in events if e.get("ph") == "X" and "capture_begin" in e.get("name", ""))
    return {"streams": streams, "ops": ops[:top], "captures_per_step": captures / steps}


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

"""Shared converter machinery: check a whole checkpoint against an expected tree, then stream it in.

A converter supplies `assign(key) -> (path, layer, transform) | None` for every source key (None =
no counterpart) and the expected leaf shapes (with the layer axis first for stacked leaves). Nothing
is read until every key, shape and count has been checked; then tensors are read one at a time into
preallocated arrays, so peak memory is the output plus one source tensor.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from forewam_jax.weights.io import Checkpoint, CheckpointError

Path = tuple[str, ...]
Assign = Callable[[str], "tuple[Path, int | None, Callable[[np.ndarray], np.ndarray]] | None"]


def fmt_list(items: list[str], n: int = 25) -> str:
    return ", ".join(items[:n]) + (f", ... ({len(items) - n} more)" if len(items) > n else "")


def mismatch_lines(missing: list[str], unexpected: list[str], mismatched: list[str],
                   missing_names: str = "", shape_layout: str = "") -> list[str]:
    """The body of a 'checkpoint does not match' error: one line per non-empty kind."""
    lines = []
    if missing:
        lines.append(f"  missing keys ({len(missing)}{', ' + missing_names if missing_names else ''}): "
                     f"{fmt_list(missing)}")
    if unexpected:
        lines.append(f"  unexpected keys ({len(unexpected)}): {fmt_list(unexpected)}")
    if mismatched:
        lines.append(f"  shape mismatches ({len(mismatched)}{', ' + shape_layout if shape_layout else ''}): "
                     f"{fmt_list(mismatched, 10)}")
    return lines


def load_tree(ckpt: Checkpoint, assign: Assign, expected: dict[Path, tuple[int, ...]], stacked: set[Path],
              num_layers: int, label: str, dtype=None, shape_of: Callable | None = None) -> dict:
    """-> nested dict of np.ndarray with exactly the `expected` leaves.

    stacked: paths whose first axis is the layer index (one source tensor per layer).
    shape_of(src_shape, path) -> the shape after the transform (defaults to identity).
    Raises CheckpointError naming the file and listing missing / unexpected / mismatched keys.
    """
    plan: dict[Path, dict] = {p: {} for p in expected}
    unexpected, mismatched, dts = [], [], {}
    for src in ckpt:
        a = assign(src)
        if a is None or a[0] not in expected:
            unexpected.append(src)
            continue
        path, layer, fn = a
        is_stacked = path in stacked
        if is_stacked != (layer is not None) or (layer is not None and not 0 <= layer < num_layers):
            unexpected.append(src)
            continue
        want = expected[path][1:] if is_stacked else expected[path]
        got = tuple(shape_of(ckpt[src].shape, path) if shape_of else ckpt[src].shape)
        if got != tuple(want):
            mismatched.append(f"{src}: {list(ckpt[src].shape)}, expected {list(want)} (after layout change)")
            continue
        plan[path][layer] = (src, fn)
        dts.setdefault(path, []).append(np.dtype(ckpt[src].dtype))
    missing = [f"{'.'.join(p)}" + (f"[layer {i}]" if p in stacked else "")
               for p in expected for i in (range(num_layers) if p in stacked else [None]) if i not in plan[p]]
    if missing or unexpected or mismatched:
        lines = [f"{ckpt.path}: {label} checkpoint does not match the model"]
        raise CheckpointError("\n".join(lines + mismatch_lines(missing, unexpected, mismatched)))
    out = {p: np.empty(s, np.dtype(dtype) if dtype is not None else np.result_type(*dts[p]))
           for p, s in expected.items()}
    where = {src: (p, layer, fn) for p, d in plan.items() for layer, (src, fn) in d.items()}
    for src in ckpt:  # file order -> sequential reads
        if src in where:
            p, layer, fn = where[src]
            arr = fn(ckpt[src].load())
            if layer is None:
                out[p][...] = arr
            else:
                out[p][layer] = arr
    tree: dict = {}
    for p, arr in out.items():
        d = tree
        for k in p[:-1]:
            d = d.setdefault(k, {})
        d[p[-1]] = arr
    return tree

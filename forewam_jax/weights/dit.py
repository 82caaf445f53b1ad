"""Wan2.1 DiT checkpoint -> our JAX parameter tree (WAN_SPEC.md §2), and the action-DiT init.

    params, info = convert_dit("diffusion_pytorch_model.safetensors")          # infer the size
    params, info = convert_dit(path, get_config("wan2.1-1.3b").video, dtype=jnp.bfloat16)

Layouts handled (detected from the key names, `info["layout"]`):
* `wan`       original Wan keys (`text_embedding.0.weight`, `blocks.{i}.self_attn.q.weight`, ...)
* `diffusers` WanTransformer3DModel keys (`condition_embedder.*`, `blocks.{i}.attn1.to_q.*`, ...)
* either one with the ComfyUI prefix `model.diffusion_model.` (`info["prefix"]`)
from `.safetensors`, sharded `*.safetensors.index.json` or torch `.pth` files (weights/io.py).

The result is a nested dict of numpy arrays whose structure, shapes and (unless `dtype=`) dtype per
leaf equal `jax.eval_shape(lambda: init_video_dit(cfg, key))` with the checkpoint's dtype: Linear
weights (out, in) become kernels (in, out); the Conv3d patch embedding (O, I, kT, kH, kW) becomes
(kT, kH, kW, I, O); `blocks.{i}.*` are stacked on a leading [num_layers] axis; the (1, 6, d) / (1, 2, d)
modulation tables are squeezed; RMSNorm / LayerNorm `weight` becomes `scale`.

Everything is checked before any data is read: one CheckpointError lists the missing keys,
unexpected keys and shape mismatches by name. Data is then streamed one tensor at a time into
preallocated output arrays (peak RAM about the output size plus the largest tensor).
"""

from __future__ import annotations

import math
import re
from typing import Any

import numpy as np

from forewam_jax.weights.common import mismatch_lines
from forewam_jax.weights.io import Checkpoint, CheckpointError, open_checkpoint

COMFY_PREFIXES = ("model.diffusion_model.",)

# diffusers name -> original Wan name (WAN_SPEC §2.1). Top-level keys first.
_DIFFUSERS_TOP = {
    "condition_embedder.text_embedder.linear_1": "text_embedding.0",
    "condition_embedder.text_embedder.linear_2": "text_embedding.2",
    "condition_embedder.time_embedder.linear_1": "time_embedding.0",
    "condition_embedder.time_embedder.linear_2": "time_embedding.2",
    "condition_embedder.time_proj": "time_projection.1",
    "proj_out": "head.head",
    "patch_embedding": "patch_embedding",
}
# Within a block (after `blocks.{i}.`). The norm2 (diffusers, cross-attn LN) = norm3 (Wan) swap.
_DIFFUSERS_BLOCK = {
    "attn1.to_q": "self_attn.q", "attn1.to_k": "self_attn.k", "attn1.to_v": "self_attn.v",
    "attn1.to_out.0": "self_attn.o", "attn1.norm_q": "self_attn.norm_q", "attn1.norm_k": "self_attn.norm_k",
    "attn2.to_q": "cross_attn.q", "attn2.to_k": "cross_attn.k", "attn2.to_v": "cross_attn.v",
    "attn2.to_out.0": "cross_attn.o", "attn2.norm_q": "cross_attn.norm_q", "attn2.norm_k": "cross_attn.norm_k",
    "norm2": "norm3", "ffn.net.0.proj": "ffn.0", "ffn.net.2": "ffn.2",
}
_BLOCK_RE = re.compile(r"^blocks\.(\d+)\.(.+)$")


def detect_layout(keys) -> tuple[str, str]:
    """-> (layout in {"wan", "diffusers"}, key prefix to strip, "" if none)."""
    keys = list(keys)
    prefix = ""
    for p in COMFY_PREFIXES:
        if keys and sum(k.startswith(p) for k in keys) >= len(keys) // 2 + 1:
            prefix = p
            break
    ks = [k[len(prefix):] if k.startswith(prefix) else k for k in keys]
    diff = any(k.startswith("condition_embedder.") or ".attn1." in k or k.startswith("proj_out.") for k in ks)
    wan = any(k.startswith(("text_embedding.", "time_embedding.", "head.")) or ".self_attn." in k for k in ks)
    if diff and not wan:
        return "diffusers", prefix
    if wan and not diff:
        return "wan", prefix
    raise ValueError("mixed Wan/diffusers key names" if diff else
                     "no Wan or diffusers DiT key names (expected e.g. 'text_embedding.0.weight' or "
                     "'condition_embedder.text_embedder.linear_1.weight')")


def diffusers_to_wan(key: str) -> str | None:
    """One diffusers key -> original Wan key, or None if it has no Wan counterpart."""
    if key == "scale_shift_table":  # top-level table = head.modulation (match before the block one)
        return "head.modulation"
    m = _BLOCK_RE.match(key)
    if m:
        i, rest = m.groups()
        if rest == "scale_shift_table":
            return f"blocks.{i}.modulation"
        mod, _, leaf = rest.rpartition(".")
        return f"blocks.{i}.{_DIFFUSERS_BLOCK[mod]}.{leaf}" if mod in _DIFFUSERS_BLOCK else None
    mod, _, leaf = key.rpartition(".")
    return f"{_DIFFUSERS_TOP[mod]}.{leaf}" if mod in _DIFFUSERS_TOP else None


# ---------------------------------------------------------------------------------------------
# Wan key <-> tree path, and torch -> JAX layout


def _expected_leaves(cfg) -> dict[tuple[str, ...], tuple[int, ...]]:
    """Tree path -> shape of our video-DiT tree (from the init spec; no arrays are built)."""
    import jax

    from forewam_jax.layers import _is_spec
    from forewam_jax.video_dit import video_dit_spec

    flat, _ = jax.tree_util.tree_flatten_with_path(video_dit_spec(cfg), is_leaf=_is_spec)
    return {tuple(k.key for k in path): tuple(s[1]) for path, s in flat}


def wan_key_to_path(key: str) -> tuple[tuple[str, ...], int | None] | None:
    """Original Wan key -> (tree path, block index or None); None if the key is not ours."""
    layer = None
    m = _BLOCK_RE.match(key)
    if m:
        layer, key = int(m.group(1)), m.group(2)
    parts = key.split(".")
    leaf = parts[-1]
    if layer is not None and key == "modulation":
        path = ("modulation",)
    elif layer is None and key == "head.modulation":
        path = ("head", "modulation")
    elif leaf == "weight":
        norm = len(parts) >= 2 and parts[-2] in ("norm_q", "norm_k", "norm3")
        path = tuple(parts[:-1]) + ("scale" if norm else "kernel",)
    elif leaf == "bias":
        path = tuple(parts)
    else:
        return None
    return (("blocks",) + path if layer is not None else path), layer


def _to_jax(arr: np.ndarray, path: tuple[str, ...]) -> np.ndarray:
    """torch layout -> our layout (views only; the copy happens on assignment)."""
    if path[-1] == "kernel":
        if arr.ndim == 5:  # Conv3d (O, I, kT, kH, kW) -> (kT, kH, kW, I, O)
            return arr.transpose(2, 3, 4, 1, 0)
        if arr.ndim == 2:
            return arr.T
    if path[-1] == "modulation" and arr.ndim == 3 and arr.shape[0] == 1:
        return arr[0]
    return arr


def _jax_shape(shape: tuple[int, ...], path: tuple[str, ...]) -> tuple[int, ...]:
    if path[-1] == "kernel":
        if len(shape) == 5:
            return tuple(shape[i] for i in (2, 3, 4, 1, 0))
        if len(shape) == 2:
            return shape[::-1]
    if path[-1] == "modulation" and len(shape) == 3 and shape[0] == 1:
        return shape[1:]
    return tuple(shape)


def infer_video_config(ckpt: Checkpoint, layout: str | None = None, prefix: str | None = None,
                       head_dim: int = 128, num_heads: int | None = None):
    """Read the model size off a checkpoint's shapes -> VideoDiTConfig.

    num_heads is not stored in the weights: `num_heads` if given, else dim // head_dim (head_dim is 128
    for every Wan2.1 size).
    """
    from forewam_jax.config import VideoDiTConfig

    if layout is None:
        layout, prefix = _detect(ckpt)
    shapes = {w: ckpt[k].shape for k, w in _rename(ckpt, layout, prefix).items() if w is not None}
    name = getattr(ckpt, "path", "?")
    try:
        pe = shapes["patch_embedding.weight"]
        dim, in_dim, patch = pe[0], pe[1], tuple(pe[2:])
        layers = 1 + max(int(m.group(1)) for w in shapes if (m := _BLOCK_RE.match(w)))
        ffn = shapes["blocks.0.ffn.0.weight"][0]
        text_dim = shapes["text_embedding.0.weight"][1]
        freq_dim = shapes["time_embedding.0.weight"][1]
        out_dim = shapes["head.head.weight"][0] // math.prod(patch)
    except (KeyError, ValueError, IndexError) as e:
        raise CheckpointError(f"{name}: cannot infer the DiT size (missing {e})") from None
    if num_heads is None and dim % head_dim:
        raise CheckpointError(f"{name}: dim {dim} is not a multiple of head_dim {head_dim}; pass a config")
    return VideoDiTConfig(dim=dim, ffn_dim=ffn, num_heads=num_heads or dim // head_dim, num_layers=layers,
                          in_dim=in_dim, out_dim=out_dim, patch_size=patch, text_dim=text_dim, freq_dim=freq_dim)


def _detect(ckpt: Checkpoint) -> tuple[str, str]:
    try:
        return detect_layout(ckpt.keys())
    except ValueError as e:
        raise CheckpointError(f"{getattr(ckpt, 'path', '?')}: unrecognised DiT checkpoint layout: {e}; "
                              f"first keys {list(ckpt.keys())[:5]}") from None


def _rename(ckpt: Checkpoint, layout: str, prefix: str) -> dict[str, str | None]:
    """source key -> original Wan key (None = no counterpart)."""
    out = {}
    for k in ckpt:
        kk = k[len(prefix):] if prefix and k.startswith(prefix) else k
        out[k] = diffusers_to_wan(kk) if layout == "diffusers" else kk
    return out


def convert_dit(path_or_ckpt, cfg=None, *, dtype=None) -> tuple[dict, dict]:
    """Wan2.1 DiT checkpoint -> (params, info).

    path_or_ckpt: a file/dir for `open_checkpoint`, or an opened Checkpoint.
    cfg: VideoDiTConfig to check against; None infers it from the shapes (`infer_video_config`).
    dtype: cast every tensor (e.g. jnp.bfloat16 / np.float32); None keeps the checkpoint dtype.
    params: nested dict of np.ndarray, tree equal to `init_video_dit(cfg, key)`'s
            (e.g. blocks.self_attn.q.kernel [L, d, d], blocks.modulation [L, 6, d], head.modulation [2, d]).
    info: {"source", "files", "format", "layout", "prefix", "config", "dtype", "num_params"}.
    """
    ckpt = path_or_ckpt if isinstance(path_or_ckpt, Checkpoint) else open_checkpoint(path_or_ckpt)
    name = ckpt.path
    layout, prefix = _detect(ckpt)
    try:
        inferred = infer_video_config(ckpt, layout, prefix, num_heads=cfg.num_heads if cfg else None)
    except CheckpointError:
        if cfg is None:
            raise
        inferred = None  # reported below as missing keys
    cfg = inferred if cfg is None else cfg
    expected = _expected_leaves(cfg)
    L = cfg.num_layers

    # ---- plan and check everything before reading data
    renamed = _rename(ckpt, layout, prefix)
    plan: dict[tuple[str, ...], dict[int | None, str]] = {p: {} for p in expected}
    unexpected, mismatched, dtypes = [], [], {}
    for src, wan in renamed.items():
        tp = wan_key_to_path(wan) if wan is not None else None
        if tp is None or tp[0] not in expected or (tp[1] is not None and not 0 <= tp[1] < L):
            unexpected.append(src + ("" if wan in (None, src) else f" (= {wan})"))
            continue
        path, layer = tp
        exp = expected[path][1:] if layer is not None else expected[path]
        got = _jax_shape(ckpt[src].shape, path)
        if layer is None and path[0] == "blocks":
            unexpected.append(src)
            continue
        if got != exp:
            mismatched.append(f"{src}: checkpoint {list(ckpt[src].shape)} -> {list(got)}, expected {list(exp)}")
            continue
        plan[path][layer] = src
        dtypes.setdefault(path, []).append(np.dtype(ckpt[src].dtype))
    missing = []
    for path in expected:
        want = range(L) if path[0] == "blocks" else [None]
        for layer in want:
            if layer not in plan[path]:
                missing.append(_wan_name(path, layer))
    if missing or unexpected or mismatched:
        size = (f"checkpoint looks like dim={inferred.dim}, ffn={inferred.ffn_dim}, layers={inferred.num_layers}, "
                f"text_dim={inferred.text_dim}; config has dim={cfg.dim}, ffn={cfg.ffn_dim}, "
                f"layers={cfg.num_layers}, text_dim={cfg.text_dim}") if inferred is not None and inferred != cfg else ""
        lines = [f"{name}: DiT checkpoint ({layout} layout{', prefix ' + prefix if prefix else ''}) does not "
                 f"match the model. {size}"]
        lines += mismatch_lines(missing, unexpected, mismatched, missing_names="Wan names")
        raise CheckpointError("\n".join(lines))

    # ---- stream: preallocate stacked leaves, fill tensor by tensor in file order
    out: dict[tuple[str, ...], np.ndarray] = {}
    for path, shape in expected.items():
        dt = np.dtype(dtype) if dtype is not None else np.result_type(*dtypes[path])
        out[path] = np.empty(shape, dt)
    where = {src: (path, layer) for path, d in plan.items() for layer, src in d.items()}
    for src in ckpt:  # Checkpoint iterates in file order -> sequential reads
        if src not in where:
            continue
        path, layer = where[src]
        arr = _to_jax(ckpt[src].load(), path)
        if layer is None:
            out[path][...] = arr
        else:
            out[path][layer] = arr
        del arr
    params: dict[str, Any] = {}
    for path, arr in out.items():
        d = params
        for k in path[:-1]:
            d = d.setdefault(k, {})
        d[path[-1]] = arr
    dts = sorted({str(a.dtype) for a in out.values()})
    info = {"source": name, "files": list(ckpt.files), "format": ckpt.format, "layout": layout,
            "prefix": prefix, "config": cfg, "dtype": dts[0] if len(dts) == 1 else dts,
            "num_params": int(sum(a.size for a in out.values()))}
    return params, info


def _wan_name(path: tuple[str, ...], layer: int | None) -> str:
    p = list(path)
    if p[0] == "blocks":
        p = ["blocks", str(layer)] + p[1:]
    if p == ["head", "modulation"] or p[-1] == "modulation":
        return ".".join(p)
    p[-1] = {"kernel": "weight", "scale": "weight"}.get(p[-1], p[-1])
    return ".".join(p)


# ---------------------------------------------------------------------------------------------
# Action DiT init: "linearly interpolated Wan2.1" (DESIGN.md §6)


def resize_linear(x: np.ndarray, axis: int, size: int, align_corners: bool = False) -> np.ndarray:
    """Linear interpolation of x along `axis` to `size` samples, in fp32, cast back to x.dtype.

    align_corners=False (torch `F.interpolate(mode="linear")` default): sample i of the output sits at
    (i + 0.5) * n / size - 0.5 of the input (clamped); True: at i * (n - 1) / (size - 1).
    A constant or linear profile along the axis is preserved (for n >= size exactly, also at the ends).
    """
    n = x.shape[axis]
    if n == size:
        return x
    if align_corners:
        pos = np.arange(size) * ((n - 1) / max(size - 1, 1))
    else:
        pos = np.clip((np.arange(size) + 0.5) * (n / size) - 0.5, 0, n - 1)
    lo = np.floor(pos).astype(np.int64)
    hi = np.minimum(lo + 1, n - 1)
    w = (pos - lo).astype(np.float32)
    shape = [1] * x.ndim
    shape[axis] = size
    w = w.reshape(shape)
    xf = x.astype(np.float32, copy=False)
    y = np.take(xf, lo, axis=axis) * (1.0 - w) + np.take(xf, hi, axis=axis) * w
    return y.astype(x.dtype)


def _axis_roles(path: tuple[str, ...]) -> tuple[str, ...] | None:
    """Per axis of an action-DiT leaf: 'd' hidden width, 'f' FFN width, '6d' six stacked d-chunks,
    'k' kept (must be equal), None = no Wan counterpart (random init). Block leaves lead with 'k' (layer)."""
    p = "/".join(path)
    table = {
        "text_embedding/0/kernel": ("k", "d"), "text_embedding/0/bias": ("d",),
        "text_embedding/2/kernel": ("d", "d"), "text_embedding/2/bias": ("d",),
        "time_embedding/0/kernel": ("k", "d"), "time_embedding/0/bias": ("d",),
        "time_embedding/2/kernel": ("d", "d"), "time_embedding/2/bias": ("d",),
        "time_projection/1/kernel": ("d", "6d"), "time_projection/1/bias": ("6d",),
        "head/modulation": ("k", "d"),
        "blocks/modulation": ("k", "k", "d"),
        "blocks/norm3/scale": ("k", "d"), "blocks/norm3/bias": ("k", "d"),
        "blocks/ffn/0/kernel": ("k", "d", "f"), "blocks/ffn/0/bias": ("k", "f"),
        "blocks/ffn/2/kernel": ("k", "f", "d"), "blocks/ffn/2/bias": ("k", "d"),
    }
    for a in ("self_attn", "cross_attn"):
        for m in ("q", "k", "v"):  # d -> inner (inner kept)
            table[f"blocks/{a}/{m}/kernel"] = ("k", "d", "k")
            table[f"blocks/{a}/{m}/bias"] = ("k", "k")
        table[f"blocks/{a}/o/kernel"] = ("k", "k", "d")
        table[f"blocks/{a}/o/bias"] = ("k", "d")
        table[f"blocks/{a}/norm_q/scale"] = ("k", "k")
        table[f"blocks/{a}/norm_k/scale"] = ("k", "k")
    return table.get(p)


def interpolate_action_dit(video_params: dict, cfg, rng=None, *, align_corners: bool = False) -> dict:
    """Action-DiT parameters initialised from the video DiT by linear interpolation (DESIGN.md §6).

    video_params: our video-DiT tree (e.g. from `convert_dit`), numpy or jax arrays.
    cfg: ForeWAMConfig. Output: nested dict of np.ndarray with the structure/shapes of
    `action_dit_spec(cfg)`, dtype of the video params.

    Every matrix is resized along its hidden axes d_v -> d_a (1536 -> 1024) and FFN axes
    ffn_v -> ffn_a (8960 -> 6144) with `resize_linear`; attention inner axes (1536 = heads x head_dim)
    and the text / frequency input axes stay. `time_projection.1` (d, 6d) is resized per chunk of d so
    the six modulation vectors stay separate. Values are not rescaled.
    Randomly initialised (spec init from `action_dit_spec`, drawn with `rng`, default PRNGKey(0)):
    `action_in` (no Wan counterpart), `head.head` (7-D action output), and `time_embedding.0` only if
    the action freq_dim differs from the video one.
    """
    import jax

    from forewam_jax.action_dit import action_dit_spec
    from forewam_jax.layers import _is_spec, materialize

    spec = action_dit_spec(cfg)
    flat, treedef = jax.tree_util.tree_flatten_with_path(spec, is_leaf=_is_spec)
    vflat = {tuple(k.key for k in p): v for p, v in jax.tree_util.tree_flatten_with_path(video_params)[0]}
    random_idx, leaves = [], []
    vdt = None
    for i, (p, s) in enumerate(flat):
        path = tuple(k.key for k in p)
        roles, src = _axis_roles(path), vflat.get(path)
        if roles is None or src is None or (path == ("time_embedding", "0", "kernel")
                                            and src.shape[0] != s[1][0]):
            random_idx.append(i)
            leaves.append(None)
            continue
        x = np.asarray(src)
        vdt = x.dtype
        target = tuple(s[1])
        for ax, r in enumerate(roles):
            if r == "k" and x.shape[ax] != target[ax]:
                raise ValueError(f"action DiT {'.'.join(path)}: axis {ax} must keep size {x.shape[ax]}, "
                                 f"spec wants {target[ax]}")
        if path[0] == "blocks":  # per layer, to keep fp32 temporaries small
            y = np.stack([_resize_roles(x[l], roles[1:], target[1:], align_corners) for l in range(x.shape[0])])
        else:
            y = _resize_roles(x, roles, target, align_corners)
        assert y.shape == target, (path, y.shape, target)
        leaves.append(y)
    if random_idx:
        odd = [".".join(k.key for k in flat[i][0]) for i in random_idx
               if tuple(k.key for k in flat[i][0])[:2] not in (("action_in", "kernel"), ("action_in", "bias"),
                                                                ("head", "head"))]
        if odd:
            import warnings

            warnings.warn(f"interpolate_action_dit: no video-DiT counterpart for {odd}; randomly initialised")
        rng = jax.random.PRNGKey(0) if rng is None else rng
        rand = materialize([flat[i][1] for i in random_idx], rng)
        for i, r in zip(random_idx, rand):
            leaves[i] = np.asarray(r).astype(vdt or np.float32)
    return jax.tree_util.tree_unflatten(treedef, leaves)


def _resize_roles(x: np.ndarray, roles, target, align_corners: bool) -> np.ndarray:
    for ax, r in enumerate(roles):
        if r in ("d", "f"):
            x = resize_linear(x, ax, target[ax], align_corners)
        elif r == "6d":
            shp = x.shape
            x = x.reshape(shp[:ax] + (6, shp[ax] // 6) + shp[ax + 1:])
            x = resize_linear(x, ax + 1, target[ax] // 6, align_corners)
            x = x.reshape(shp[:ax] + (target[ax],) + shp[ax + 1:])
    return x

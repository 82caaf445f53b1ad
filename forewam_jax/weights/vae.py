"""Wan2.1 VAE checkpoint -> our JAX parameter tree (forewam_jax/vae.py; WAN_SPEC.md §3, §3.7).

    params = convert_vae("Wan2.1_VAE.pth")                                  # infer the config
    params = convert_vae("vae/diffusion_pytorch_model.safetensors", cfg=VAEConfig(), dtype=np.float32)
    params, info = convert_vae(path, return_info=True)                      # info["config"], ...

Layouts handled (detected from the key names, `info["layout"]`):
* `wan`       original `Wan2.1_VAE.pth` keys (`encoder.downsamples.{i}.residual.2.weight`, `conv1.*`, ...)
* `diffusers` AutoencoderKLWan keys (`encoder.down_blocks.{i}.conv1.weight`, `quant_conv.*`, ...)
either one optionally under a common prefix (e.g. `vae.`, `first_stage_model.`; `info["prefix"]`),
from `.safetensors`, sharded `*.safetensors.index.json` or torch `.pth` files (weights/io.py), or an
in-memory Mapping name -> array (numpy-convertible) / LazyTensor.

diffusers -> original renames (WAN_SPEC §3.7), with R = num_res_blocks:
  residual blocks      norm1.gamma / conv1.* / norm2.gamma / conv2.* / conv_shortcut.*
                       -> residual.0.gamma / residual.2.* / residual.3.gamma / residual.6.* / shortcut.*
  {encoder,decoder}.conv_in -> .conv1; .norm_out.gamma -> .head.0.gamma; .conv_out -> .head.2
  mid_block.resnets.0 / attentions.0 / resnets.1 -> middle.0 / middle.1 / middle.2
  encoder.down_blocks.{i} -> encoder.downsamples.{i}                 (same flat index)
  decoder.up_blocks.{b}.resnets.{p} -> decoder.upsamples.{b*(R+2)+p}
  decoder.up_blocks.{b}.upsamplers.0 -> decoder.upsamples.{b*(R+2)+R+1}   (R = 2: j // 4, j % 4)
  quant_conv -> conv1; post_quant_conv -> conv2

The result is a nested dict of numpy arrays with exactly the structure and shapes of
`init_vae_params(cfg, key)` (conv weights (O, I, k...) -> channels-last kernels, gammas squeezed to
(C,)); dtype per leaf = the checkpoint's unless `dtype=` (bf16 stays bf16). Everything is checked from
the headers before any data is read: one CheckpointError names the file and lists the missing keys,
unexpected keys and shape mismatches. Data is then streamed one tensor at a time (file order).
"""

from __future__ import annotations

import dataclasses
import os
import re
from typing import Any, Mapping

import numpy as np

from forewam_jax.config import VAEConfig
from forewam_jax.weights.common import mismatch_lines
from forewam_jax.weights.io import Checkpoint, CheckpointError, open_checkpoint

LAYOUTS = ("wan", "diffusers")
_ANCHORS = {"wan": "encoder.conv1.weight", "diffusers": "encoder.conv_in.weight"}
_KNOWN_PREFIXES = ("", "vae.", "first_stage_model.", "model.", "state_dict.", "module.")

# Inside a residual block (diffusers name -> original name).
_RES = {"norm1": "residual.0", "conv1": "residual.2", "norm2": "residual.3", "conv2": "residual.6",
        "conv_shortcut": "shortcut"}
_MID = {"resnets.0": "0", "attentions.0": "1", "resnets.1": "2"}


# ------------------------------------------------------------------------------------------------
# Key renaming and layout detection
# ------------------------------------------------------------------------------------------------

def _res_inner(rest: str) -> str:
    head, _, tail = rest.partition(".")
    return f"{_RES[head]}.{tail}" if head in _RES and tail else rest


_TOP = {"quant_conv": "conv1", "post_quant_conv": "conv2"}
_COMMON = {"conv_in": "conv1", "norm_out": "head.0", "conv_out": "head.2"}
_DOWN_RE = re.compile(r"^encoder\.down_blocks\.(\d+)\.(.+)$")
_UP_RE = re.compile(r"^decoder\.up_blocks\.(\d+)\.(resnets|upsamplers)\.(\d+)\.(.+)$")
_MID_RE = re.compile(r"^(encoder|decoder)\.mid_block\.((?:resnets|attentions)\.\d+)\.(.+)$")


def diffusers_to_wan_vae(key: str, num_res_blocks: int) -> str | None:
    """diffusers AutoencoderKLWan key -> original Wan2.1_VAE key (None: no counterpart)."""
    head, _, tail = key.partition(".")
    if head in _TOP:
        return f"{_TOP[head]}.{tail}" if tail else None
    if head not in ("encoder", "decoder") or not tail:
        return None
    sub, _, rest = tail.partition(".")
    if sub in _COMMON and rest:
        return f"{head}.{_COMMON[sub]}.{rest}"
    if m := _MID_RE.match(key):
        enc, blk, rest = m.groups()
        if blk not in _MID:
            return None
        return f"{enc}.middle.{_MID[blk]}.{_res_inner(rest) if blk.startswith('resnets') else rest}"
    if m := _DOWN_RE.match(key):
        i, rest = m.groups()
        return f"encoder.downsamples.{i}.{_res_inner(rest)}"
    if m := _UP_RE.match(key):
        b, kind, p, rest = m.groups()
        b, p, per = int(b), int(p), num_res_blocks + 2
        if kind == "resnets":
            return f"decoder.upsamples.{b * per + p}.{_res_inner(rest)}" if p <= num_res_blocks else None
        return f"decoder.upsamples.{b * per + num_res_blocks + 1}.{rest}" if p == 0 else None
    return None


def detect_vae_layout(keys) -> tuple[str, str]:
    """-> (layout in {"wan", "diffusers"}, key prefix to strip ("" if none)). ValueError if neither."""
    keys = set(keys)
    found = []
    for layout, anchor in _ANCHORS.items():
        for k in keys:
            if k.endswith(anchor):
                prefix = k[: -len(anchor)]
                if prefix == "" or prefix.endswith("."):
                    found.append((layout, prefix))
    if not found:
        raise ValueError(f"no key ends with {' or '.join(_ANCHORS.values())}")
    # Prefer known/shorter prefixes when several match (e.g. a full-pipeline file).
    found.sort(key=lambda lp: (lp[1] not in _KNOWN_PREFIXES, len(lp[1])))
    return found[0]


# ------------------------------------------------------------------------------------------------
# Expected shapes and config inference
# ------------------------------------------------------------------------------------------------

def expected_vae_shapes(cfg: VAEConfig) -> dict[str, tuple[int, ...]]:
    """Original Wan key -> torch shape, for a config (derived from vae.py's parameter tree)."""
    from forewam_jax import vae as V  # lazy: keeps `import forewam_jax.weights` light

    specs = V._param_specs(cfg)
    out: dict[str, tuple[int, ...]] = {}

    def walk(node, path):
        if isinstance(node, Mapping):
            for k, v in node.items():
                walk(v, path + (k,))
            return
        shape = tuple(node[1])
        if path[-1] == "kernel":
            shape = (shape[-1], shape[-2], *shape[:-2])
        elif path[-1] == "gamma":
            shape = shape + ((1, 1) if path[-2] == "norm" else (1, 1, 1))
        out[V.vae_path_to_key(path)] = shape

    walk(specs, ())
    return out


def _to_jax(arr: np.ndarray, key: str) -> np.ndarray:
    name = key.rsplit(".", 1)[-1]
    if name == "weight":
        return arr.transpose((2, 3, 4, 1, 0) if arr.ndim == 5 else (2, 3, 1, 0))
    if name == "gamma":
        return arr.reshape(-1)
    return arr


def infer_vae_config(shapes: Mapping[str, tuple[int, ...]]) -> VAEConfig:
    """Architecture from original-layout key -> torch shape. Raises ValueError naming what is absent."""
    def shape(k):
        if k not in shapes:
            raise ValueError(f"cannot infer the VAE config: no {k!r}")
        return tuple(shapes[k])

    dim = shape("encoder.conv1.weight")[0]
    in_ch = shape("encoder.conv1.weight")[1]
    z_dim = shape("conv2.weight")[0]
    if in_ch != 3:
        raise ValueError(f"encoder.conv1 takes {in_ch} input channels, not 3 (RGB): a patchified VAE "
                         f"(Wan2.2 has z_dim 48, patch_size 2) is not supported")
    idx: dict[int, set[str]] = {}
    for k in shapes:
        if m := re.match(r"^encoder\.downsamples\.(\d+)\.([^.]+)", k):
            idx.setdefault(int(m.group(1)), set()).add(m.group(2))
    if not idx or sorted(idx) != list(range(len(idx))):
        raise ValueError(f"cannot infer the VAE config: encoder.downsamples indices {sorted(idx)} are not 0..n-1")
    stages: list[list[int]] = [[]]
    temporal: list[bool] = []
    for i in range(len(idx)):
        if "residual" in idx[i]:
            stages[-1].append(i)
        elif "resample" in idx[i]:
            temporal.append("time_conv" in idx[i])
            stages.append([])
        else:
            raise ValueError(f"cannot infer the VAE config: encoder.downsamples.{i} is neither a residual "
                             f"block nor a resampler ({sorted(idx[i])})")
    if not stages[0]:
        raise ValueError("cannot infer the VAE config: no residual block in the first encoder stage")
    mult = []
    for s in stages:
        last = s[-1] if s else None
        width = shape(f"encoder.downsamples.{last}.residual.6.weight")[0] if last is not None else None
        if width is None or width % dim:
            raise ValueError(f"cannot infer the VAE config: stage widths must be multiples of dim={dim}")
        mult.append(width // dim)
    return VAEConfig(dim=dim, z_dim=z_dim, dim_mult=tuple(mult), num_res_blocks=len(stages[0]),
                     temporal_downsample=tuple(temporal), normalize_latents=z_dim == 16)


def _arch(cfg: VAEConfig) -> VAEConfig:
    """Architecture fields only (normalize_latents is a runtime choice, not in the weights)."""
    return dataclasses.replace(cfg, dim_mult=tuple(cfg.dim_mult),
                               temporal_downsample=tuple(bool(t) for t in cfg.temporal_downsample),
                               normalize_latents=True)


# ------------------------------------------------------------------------------------------------
# Sources
# ------------------------------------------------------------------------------------------------

class _ArrayTensor:
    """LazyTensor-like view of an in-memory array (numpy, or anything np.asarray accepts)."""

    def __init__(self, a):
        self._a = a
        self.shape = tuple(a.shape)
        dt = getattr(a, "dtype", None)
        try:
            self.dtype = np.dtype(dt)
        except TypeError:  # e.g. torch dtypes: resolved on load
            self.dtype = None

    def load(self) -> np.ndarray:
        return np.asarray(self._a)


def _as_source(src) -> tuple[Mapping[str, Any], str, list[str], str]:
    """-> (name -> LazyTensor-like, display name, files, format)."""
    if isinstance(src, Checkpoint):
        return src, src.path, list(src.files), src.format
    if isinstance(src, (str, os.PathLike)):
        ck = open_checkpoint(src)
        return ck, ck.path, list(ck.files), ck.format
    if isinstance(src, Mapping):
        items = {k: (v if hasattr(v, "load") and hasattr(v, "shape") else _ArrayTensor(v)) for k, v in src.items()}
        name = getattr(src, "path", "<in-memory state dict>")
        return items, name, list(getattr(src, "files", [])), "mapping"
    raise TypeError(f"convert_vae: expected a path, a Checkpoint or a Mapping, got {type(src).__name__}")


def _cfg_str(c: VAEConfig) -> str:
    return (f"dim={c.dim}, z_dim={c.z_dim}, dim_mult={tuple(c.dim_mult)}, num_res_blocks={c.num_res_blocks}, "
            f"temporal_downsample={tuple(c.temporal_downsample)}")


# ------------------------------------------------------------------------------------------------
# Plan (headers only) and convert (streaming)
# ------------------------------------------------------------------------------------------------

def plan_vae(src, cfg: VAEConfig | None = None) -> dict:
    """Check a VAE checkpoint against a config from shapes alone (reads no tensor data).

    Returns {"source", "files", "format", "layout", "prefix", "config", "plan": {wan key: source key},
    "tensors"}; raises CheckpointError (naming the file) listing missing / unexpected keys and shape
    mismatches, or when the layout or config cannot be determined."""
    tensors, name, files, fmt = _as_source(src)
    try:
        layout, prefix = detect_vae_layout(tensors.keys())
    except ValueError as e:
        raise CheckpointError(f"{name}: not a Wan2.1 VAE checkpoint (neither original nor diffusers layout: "
                              f"{e}); first keys {list(tensors)[:5]}") from None

    def strip(k):
        return k[len(prefix):] if k.startswith(prefix) else None

    # The diffusers decoder's flat index needs num_res_blocks: cfg, else count up_blocks.0.resnets.
    nrb = cfg.num_res_blocks if cfg is not None else None
    if layout == "diffusers" and nrb is None:
        ps = [int(m.group(1)) for k in tensors if (kk := strip(k)) is not None
              and (m := re.match(r"^decoder\.up_blocks\.0\.resnets\.(\d+)\.", kk))]
        nrb = max(ps) if ps else 0  # num_res_blocks + 1 resnets per up block

    renamed: dict[str, str | None] = {}
    for k in tensors:
        kk = strip(k)
        renamed[k] = None if kk is None else (diffusers_to_wan_vae(kk, nrb) if layout == "diffusers" else kk)
    wan_shapes = {w: tuple(tensors[k].shape) for k, w in renamed.items() if w is not None}

    inferred, why = None, ""
    try:
        inferred = infer_vae_config(wan_shapes)
    except ValueError as e:
        why = str(e)
    if cfg is None:
        if inferred is None:
            raise CheckpointError(f"{name}: Wan VAE checkpoint ({layout} layout"
                                  f"{', prefix ' + repr(prefix) if prefix else ''}): {why}")
        if layout == "diffusers" and inferred.num_res_blocks != nrb:
            # encoder and decoder disagree; rename with the encoder's count and let the check report it
            nrb = inferred.num_res_blocks
            renamed = {k: None if (kk := strip(k)) is None else diffusers_to_wan_vae(kk, nrb) for k in tensors}
        use = inferred
    else:
        use = cfg
    expected = expected_vae_shapes(use)

    plan: dict[str, str] = {}
    unexpected, mismatched, bad_shape = [], [], set()
    for src_key, wan in renamed.items():
        if wan is None or wan not in expected:
            unexpected.append(src_key + ("" if wan in (None, src_key) else f" (= {wan})"))
            continue
        got, want = tuple(tensors[src_key].shape), expected[wan]
        ok = got == want or (wan.endswith(".gamma") and len(got) >= 1 and got[0] == want[0]
                             and all(s == 1 for s in got[1:]))
        if not ok:
            label = src_key if src_key == wan else f"{src_key} (= {wan})"
            mismatched.append(f"{label}: checkpoint {list(got)}, expected {list(want)}")
            bad_shape.add(wan)
            continue
        if wan in plan:
            unexpected.append(f"{src_key} (duplicate of {plan[wan]})")
            continue
        plan[wan] = src_key
    missing = [k for k in expected if k not in plan and k not in bad_shape]
    if missing or unexpected or mismatched:
        lines = [f"{name}: Wan VAE checkpoint ({layout} layout{', prefix ' + repr(prefix) if prefix else ''}) "
                 f"does not match the model config ({_cfg_str(use)})."]
        if cfg is not None and inferred is not None and _arch(inferred) != _arch(cfg):
            lines.append(f"  the checkpoint looks like {_cfg_str(inferred)}")
        elif cfg is not None and inferred is None:
            lines.append(f"  ({why})")
        lines += mismatch_lines(missing, unexpected, mismatched, missing_names="original Wan names",
                                shape_layout="torch layout")
        raise CheckpointError("\n".join(lines))
    return {"source": name, "files": files, "format": fmt, "layout": layout, "prefix": prefix,
            "config": use, "plan": plan, "tensors": tensors}


def convert_vae(path_or_mapping, *, dtype=None, cfg: VAEConfig | None = None, return_info: bool = False):
    """Wan2.1 VAE checkpoint (original .pth or diffusers safetensors, auto-detected) -> params.

    path_or_mapping: a file/dir for `open_checkpoint`, an opened Checkpoint, or a Mapping name -> array.
    dtype: cast every tensor (np.float32, jnp.bfloat16, ...); None keeps the checkpoint's dtype.
    cfg: VAEConfig to check against; None infers it from the shapes (`infer_vae_config`).
    Returns the nested numpy param dict (tree and shapes of `init_vae_params(cfg, key)`), or with
    return_info=True `(params, info)`, info = {"source", "files", "format", "layout", "prefix",
    "config", "dtype", "num_params"}. Raises CheckpointError naming the file (and key) on any problem.
    """
    p = plan_vae(path_or_mapping, cfg)
    tensors, plan, name = p["tensors"], p["plan"], p["source"]
    where = {src: wan for wan, src in plan.items()}
    want_dt = np.dtype(dtype) if dtype is not None else None
    flat: dict[str, np.ndarray] = {}
    for src in tensors:  # file order -> sequential reads, one source tensor in memory at a time
        if src not in where:
            continue
        wan = where[src]
        try:
            arr = np.asarray(tensors[src].load())
        except CheckpointError as e:
            msg = str(e)
            raise CheckpointError(msg if src in msg else f"{msg} (while reading {src!r})") from None
        except Exception as e:  # noqa: BLE001 - any reader failure becomes one clear error
            raise CheckpointError(f"{name}: cannot read tensor {src!r}: {type(e).__name__}: {e}") from None
        if want_dt is not None and arr.dtype != want_dt:
            arr = arr.astype(want_dt)
        if arr.dtype.kind not in "fV":  # V: ml_dtypes bfloat16 / float8
            raise CheckpointError(f"{name}: tensor {src!r} has non-float dtype {arr.dtype}")
        flat[wan] = np.ascontiguousarray(_to_jax(arr, wan))
        del arr
    params: dict[str, Any] = {}
    from forewam_jax.vae import vae_key_to_path

    for wan in expected_vae_shapes(p["config"]):  # canonical (init) order
        path = vae_key_to_path(wan)
        d = params
        for k in path[:-1]:
            d = d.setdefault(k, {})
        d[path[-1]] = flat.pop(wan)
    if not return_info:
        return params
    dts = sorted({str(a.dtype) for a in _leaves(params)})
    info = {k: p[k] for k in ("source", "files", "format", "layout", "prefix", "config")}
    info["dtype"] = dts[0] if len(dts) == 1 else dts
    info["num_params"] = int(sum(a.size for a in _leaves(params)))
    return params, info


def _leaves(tree):
    if isinstance(tree, Mapping):
        for v in tree.values():
            yield from _leaves(v)
    else:
        yield tree

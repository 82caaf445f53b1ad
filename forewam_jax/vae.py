"""Wan2.1 causal video VAE (WAN_SPEC.md §3) as pure JAX functions over a parameter pytree.

Layout is channels-last throughout: video `[B, T, H, W, 3]` in [-1, 1], latents `[B, F, h, w, z_dim]`
with F = 1 + (T-1)/temporal_ratio and h, w = H/spatial_ratio, W/spatial_ratio.

The forward pass is the whole-clip causal formulation of §3.6 (vectorised over time, no cache):
every CausalConv3d pads 2*pt zero frames in front and none behind; `downsample3d` is
`concat(x[:, 0:1], conv_t_valid_stride2(x))`; `upsample3d` is `concat(x[:, 0:1],
interleave2(causal_conv_t(x[:, 1:])))`. It equals Wan's chunked feature-cache encoder/decoder
(tests/test_vae.py checks this against a streaming reference).

Parameter tree = original Wan key hierarchy (`Wan2.1_VAE.pth`), split at dots:

    torch key                                  -> params path                                  JAX shape
    encoder.conv1.weight    (O,I,kT,kH,kW)     -> ("encoder","conv1","kernel")                 (kT,kH,kW,I,O)
    encoder.downsamples.3.residual.0.gamma (C,1,1,1) -> (...,"residual","0","gamma")           (C,)
    encoder.downsamples.5.resample.1.weight (O,I,kH,kW) -> (...,"resample","1","kernel")       (kH,kW,I,O)
    encoder.middle.1.to_qkv.weight (3C,C,1,1)  -> ("encoder","middle","1","to_qkv","kernel")   (1,1,C,3C)
    conv1.* / conv2.* (top-level quant / post-quant 1x1x1 convs) -> ("conv1",...) / ("conv2",...)

i.e. the last component `weight` becomes `kernel` (Conv3d: W.transpose(2,3,4,1,0); Conv2d:
W.transpose(2,3,1,0)), `bias` stays `bias`, `gamma` is squeezed to (C,). Every other component
(including numeric Sequential indices as strings) is kept verbatim. `vae_key_to_path`,
`vae_path_to_key`, `params_from_torch_state_dict` and `flatten_vae_params` implement this mapping.
"""

from __future__ import annotations

import math
from typing import Any, Mapping

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from forewam_jax.config import VAEConfig

Params = dict[str, Any]

# §3.5: per-channel latent statistics of Wan2.1_VAE (z_dim = 16).
LATENT_MEAN = (-0.7571, -0.7089, -0.9113, 0.1075, -0.1745, 0.9653, -0.1517, 1.5508,
               0.4134, -0.0715, 0.5517, -0.3632, -0.1922, -0.9497, 0.2503, -0.2921)
LATENT_STD = (2.8184, 1.4541, 2.3275, 2.6558, 1.2196, 1.7708, 2.6052, 2.0743,
              3.2687, 2.1526, 2.8652, 1.5579, 1.6382, 1.1253, 2.8251, 1.9160)

RMS_EPS = 1e-12


# ------------------------------------------------------------------------------------------------
# Key mapping
# ------------------------------------------------------------------------------------------------

def vae_key_to_path(torch_key: str) -> tuple[str, ...]:
    """'encoder.downsamples.5.time_conv.weight' -> ('encoder','downsamples','5','time_conv','kernel')."""
    parts = tuple(torch_key.split("."))
    return parts[:-1] + ("kernel",) if parts[-1] == "weight" else parts


def vae_path_to_key(path: tuple[str, ...]) -> str:
    """Inverse of `vae_key_to_path`."""
    parts = tuple(path)
    if parts[-1] == "kernel":
        parts = parts[:-1] + ("weight",)
    return ".".join(parts)


def _torch_to_jax(name: str, a: np.ndarray) -> np.ndarray:
    if name == "weight":
        if a.ndim == 5:
            return a.transpose(2, 3, 4, 1, 0)
        if a.ndim == 4:
            return a.transpose(2, 3, 1, 0)
        raise ValueError(f"unexpected weight rank {a.ndim}")
    if name == "gamma":
        return a.reshape(-1)
    return a


def params_from_torch_state_dict(state_dict: Mapping[str, Any]) -> Params:
    """Original-layout Wan VAE state dict (numpy-convertible arrays) -> nested params (numpy)."""
    params: Params = {}
    for key, value in state_dict.items():
        path = vae_key_to_path(key)
        node = params
        for p in path[:-1]:
            node = node.setdefault(p, {})
        node[path[-1]] = _torch_to_jax(key.rsplit(".", 1)[-1], np.asarray(value))
    return params


def flatten_vae_params(params: Params, *, torch_layout: bool = True) -> dict[str, Any]:
    """Nested params -> {original torch key: array}; with torch_layout, arrays get torch shapes."""
    out: dict[str, Any] = {}

    def walk(node, path):
        if isinstance(node, Mapping):
            for k, v in node.items():
                walk(v, path + (k,))
            return
        key = vae_path_to_key(path)
        a = node
        if torch_layout:
            if path[-1] == "kernel":
                a = a.transpose(4, 3, 0, 1, 2) if a.ndim == 5 else a.transpose(3, 2, 0, 1)
            elif path[-1] == "gamma":
                # 3-D gamma inside the per-frame attention norm, 4-D elsewhere (§3.2).
                a = a.reshape((-1, 1, 1) if path[-2] == "norm" else (-1, 1, 1, 1))
        out[key] = a

    walk(params, ())
    return out


# ------------------------------------------------------------------------------------------------
# Architecture layout (shared by init and forward)
# ------------------------------------------------------------------------------------------------

def _check_cfg(cfg: VAEConfig) -> None:
    if len(cfg.temporal_downsample) != len(cfg.dim_mult) - 1:
        raise ValueError(f"VAEConfig.temporal_downsample has {len(cfg.temporal_downsample)} entries: "
                         f"expected len(dim_mult) - 1 = {len(cfg.dim_mult) - 1}")


def _encoder_layout(cfg: VAEConfig) -> tuple[list[tuple], int]:
    """Modules of `encoder.downsamples` in index order, and the final width.

    Entries: ("res", cin, cout) | ("down2d", c) | ("down3d", c).
    """
    _check_cfg(cfg)
    dims = [cfg.dim * m for m in (1, *cfg.dim_mult)]
    mods: list[tuple] = []
    n = len(cfg.dim_mult)
    for i in range(n):
        cin, cout = dims[i], dims[i + 1]
        for _ in range(cfg.num_res_blocks):
            mods.append(("res", cin, cout))
            cin = cout
        if i != n - 1:
            mods.append(("down3d" if cfg.temporal_downsample[i] else "down2d", cout))
    return mods, dims[-1]


def _decoder_layout(cfg: VAEConfig) -> tuple[list[tuple], int, int]:
    """Modules of `decoder.upsamples` in index order, the input width and the final width.

    Entries: ("res", cin, cout) | ("up2d", c) | ("up3d", c); resamplers map c -> c // 2 channels.
    """
    _check_cfg(cfg)
    dims = [cfg.dim * m for m in (cfg.dim_mult[-1], *cfg.dim_mult[::-1])]
    temporal_up = tuple(cfg.temporal_downsample[::-1])
    mods: list[tuple] = []
    n = len(cfg.dim_mult)
    for i in range(n):
        cin = dims[i] if i == 0 else dims[i] // 2  # previous resampler halved the channels
        cout = dims[i + 1]
        for _ in range(cfg.num_res_blocks + 1):
            mods.append(("res", cin, cout))
            cin = cout
        if i != n - 1:
            mods.append(("up3d" if temporal_up[i] else "up2d", cout))
    return mods, dims[0], dims[-1]


# ------------------------------------------------------------------------------------------------
# Initialisation
# ------------------------------------------------------------------------------------------------

# Leaves are built as specs first: ("normal", shape, fan_in) | ("zeros", shape) | ("ones", shape);
# all kernels then come from one normal draw (one RNG op instead of one compile per shape).

def _init_conv(kshape: tuple[int, ...], cin: int, cout: int) -> Params:
    return {"kernel": ("normal", (*kshape, cin, cout), cin * math.prod(kshape)),
            "bias": ("zeros", (cout,))}


def _init_gamma(c: int) -> Params:
    return {"gamma": ("ones", (c,))}


def _init_res(cin: int, cout: int) -> Params:
    p: Params = {"residual": {
        "0": _init_gamma(cin),
        "2": _init_conv((3, 3, 3), cin, cout),
        "3": _init_gamma(cout),
        "6": _init_conv((3, 3, 3), cout, cout),
    }}
    if cin != cout:
        p["shortcut"] = _init_conv((1, 1, 1), cin, cout)
    return p


def _init_attn(c: int) -> Params:
    return {"norm": _init_gamma(c), "to_qkv": _init_conv((1, 1), c, 3 * c),
            "proj": _init_conv((1, 1), c, c)}


def _init_module(mod: tuple) -> Params:
    kind = mod[0]
    if kind == "res":
        return _init_res(mod[1], mod[2])
    c = mod[1]
    if kind in ("down2d", "down3d"):
        p = {"resample": {"1": _init_conv((3, 3), c, c)}}
        if kind == "down3d":
            p["time_conv"] = _init_conv((3, 1, 1), c, c)
        return p
    p = {"resample": {"1": _init_conv((3, 3), c, c // 2)}}
    if kind == "up3d":
        p["time_conv"] = _init_conv((3, 1, 1), c, 2 * c)
    return p


def _init_middle(c: int) -> Params:
    return {"0": _init_res(c, c), "1": _init_attn(c), "2": _init_res(c, c)}


def _param_specs(cfg: VAEConfig) -> Params:
    z = cfg.z_dim
    enc_mods, enc_out = _encoder_layout(cfg)
    encoder = {
        "conv1": _init_conv((3, 3, 3), 3, cfg.dim),
        "downsamples": {str(i): _init_module(m) for i, m in enumerate(enc_mods)},
        "middle": _init_middle(enc_out),
        "head": {"0": _init_gamma(enc_out), "2": _init_conv((3, 3, 3), enc_out, 2 * z)},
    }
    dec_mods, dec_in, dec_out = _decoder_layout(cfg)
    decoder = {
        "conv1": _init_conv((3, 3, 3), z, dec_in),
        "middle": _init_middle(dec_in),
        "upsamples": {str(i): _init_module(m) for i, m in enumerate(dec_mods)},
        "head": {"0": _init_gamma(dec_out), "2": _init_conv((3, 3, 3), dec_out, 3)},
    }
    return {
        "encoder": encoder,
        "conv1": _init_conv((1, 1, 1), 2 * z, 2 * z),
        "conv2": _init_conv((1, 1, 1), z, z),
        "decoder": decoder,
    }


def init_vae_params(cfg: VAEConfig, rng) -> Params:
    """Random fp32 parameters with the original Wan key hierarchy (see module docstring).

    Kernels: fan-in scaled normal N(0, 1/fan_in); biases: zeros; gammas: ones. Real weights come
    from `params_from_torch_state_dict`. Works under `jax.eval_shape` and `jax.jit`.
    """
    return _init_jit(cfg, rng)


@jax.jit(static_argnums=0)
def _init_jit(cfg: VAEConfig, rng) -> Params:
    specs = _param_specs(cfg)
    is_spec = lambda s: isinstance(s, tuple) and isinstance(s[0], str)
    leaves, treedef = jax.tree_util.tree_flatten(specs, is_leaf=is_spec)
    total = sum(math.prod(s[1]) for s in leaves if s[0] == "normal")
    noise = jax.random.normal(rng, (total,), jnp.float32)
    out, off = [], 0
    for s in leaves:
        if s[0] == "normal":
            n = math.prod(s[1])
            out.append(noise[off:off + n].reshape(s[1]) / math.sqrt(s[2]))
            off += n
        else:
            out.append((jnp.zeros if s[0] == "zeros" else jnp.ones)(s[1], jnp.float32))
    return jax.tree_util.tree_unflatten(treedef, out)


# ------------------------------------------------------------------------------------------------
# Primitives (single layers). Convs/matmuls run in `dtype`; norms in fp32.
# ------------------------------------------------------------------------------------------------

def conv3d(x, p: Params, *, stride=(1, 1, 1), padding="VALID", dtype=jnp.float32):
    """Plain Conv3d + bias. x `[B, T, H, W, I]`, kernel `[kT, kH, kW, I, O]` -> `[B, T', H', W', O]`."""
    y = lax.conv_general_dilated(x.astype(dtype), p["kernel"].astype(dtype), tuple(stride), padding,
                                 dimension_numbers=("NDHWC", "DHWIO", "NDHWC"))
    return y + p["bias"].astype(dtype)


def conv2d(x, p: Params, *, stride=(1, 1), padding="VALID", dtype=jnp.float32):
    """Plain Conv2d + bias. x `[N, H, W, I]`, kernel `[kH, kW, I, O]` -> `[N, H', W', O]`."""
    y = lax.conv_general_dilated(x.astype(dtype), p["kernel"].astype(dtype), tuple(stride), padding,
                                 dimension_numbers=("NHWC", "HWIO", "NHWC"))
    return y + p["bias"].astype(dtype)


def causal_conv3d(x, p: Params, *, dtype=jnp.float32):
    """Wan CausalConv3d with padding ((kT-1)/2, (kH-1)/2, (kW-1)/2): kT-1 zero frames in front,
    none behind, symmetric spatial zero padding. `[B, T, H, W, I]` -> `[B, T, H, W, O]`."""
    kt, kh, kw = p["kernel"].shape[:3]
    sp = ((kh - 1) // 2, (kh - 1) // 2), ((kw - 1) // 2, (kw - 1) // 2)
    if x.shape[1] == 1:
        # Single frame: the kT-1 front taps only see zero padding, so use the last tap as a
        # Conv2d (same result, 1/kT of the FLOPs; the policy encodes single frames).
        p2 = {"kernel": p["kernel"][kt - 1], "bias": p["bias"]}
        return _frames(lambda f: conv2d(f, p2, padding=sp, dtype=dtype), x)
    return conv3d(x, p, padding=((kt - 1, 0), *sp), dtype=dtype)


def rms_norm(x, gamma, *, dtype=jnp.float32):
    """Wan RMS_norm over channels (last axis): x / max(||x||_2, 1e-12) * sqrt(C) * gamma, in fp32."""
    xf = x.astype(jnp.float32)
    n = jnp.sqrt(jnp.sum(jnp.square(xf), axis=-1, keepdims=True))
    y = xf / jnp.maximum(n, RMS_EPS) * math.sqrt(x.shape[-1]) * gamma.astype(jnp.float32)
    return y.astype(dtype)


def _norm_silu(x, gamma, dtype):
    return jax.nn.silu(rms_norm(x, gamma, dtype=jnp.float32)).astype(dtype)


def _frames(fn, x):
    """Apply a per-frame op `[N, H, W, C] -> [N, H', W', C']` to `[B, T, H, W, C]`."""
    b, t = x.shape[:2]
    y = fn(x.reshape(b * t, *x.shape[2:]))
    return y.reshape(b, t, *y.shape[1:])


def residual_block(x, p: Params, *, dtype=jnp.float32):
    """`[B, T, H, W, Cin]` -> `[B, T, H, W, Cout]`."""
    r = p["residual"]
    h = causal_conv3d(_norm_silu(x, r["0"]["gamma"], dtype), r["2"], dtype=dtype)
    h = causal_conv3d(_norm_silu(h, r["3"]["gamma"], dtype), r["6"], dtype=dtype)  # dropout = 0
    sc = causal_conv3d(x, p["shortcut"], dtype=dtype) if "shortcut" in p else x.astype(dtype)
    return h + sc


def attention_block(x, p: Params, *, dtype=jnp.float32):
    """Per-frame single-head self-attention over H*W tokens, residual. `[B, T, H, W, C]`."""
    b, t, hh, ww, c = x.shape
    h = rms_norm(x, p["norm"]["gamma"], dtype=dtype).reshape(b * t, hh * ww, c)
    wqkv = p["to_qkv"]["kernel"].reshape(c, 3 * c).astype(dtype)
    qkv = h @ wqkv + p["to_qkv"]["bias"].astype(dtype)
    q, k, v = (a[:, :, None, :] for a in jnp.split(qkv, 3, axis=-1))  # [N, L, 1, C]
    o = jax.nn.dot_product_attention(q, k, v, scale=1.0 / math.sqrt(c))[:, :, 0]
    o = o @ p["proj"]["kernel"].reshape(c, c).astype(dtype) + p["proj"]["bias"].astype(dtype)
    return x.astype(dtype) + o.reshape(b, t, hh, ww, c)


def downsample(x, p: Params, *, temporal: bool, dtype=jnp.float32):
    """Resample down2d/down3d. `[B, T, H, W, C]` -> `[B, T', H/2, W/2, C]`, T' = 1 + (T-1)/2 if temporal.

    Spatial: zero-pad right/bottom by 1, Conv2d 3x3 stride 2. Temporal (whole-clip form of the
    first-frame rule): concat(x[:, 0:1], valid stride-2 time conv over all frames).
    """
    def spatial(f):
        f = jnp.pad(f, ((0, 0), (0, 1), (0, 1), (0, 0)))
        return conv2d(f, p["resample"]["1"], stride=(2, 2), dtype=dtype)

    x = _frames(spatial, x)
    if temporal and x.shape[1] > 1:
        y = conv3d(x, p["time_conv"], stride=(2, 1, 1), dtype=dtype)
        x = jnp.concatenate([x[:, :1], y], axis=1)
    return x


def upsample(x, p: Params, *, temporal: bool, dtype=jnp.float32):
    """Resample up2d/up3d. `[B, T, H, W, C]` -> `[B, T', 2H, 2W, C/2]`, T' = 1 + 2(T-1) if temporal.

    Temporal: concat(x[:, 0:1], interleave2(causal time conv over x[:, 1:])), output channels
    [0:C] -> earlier frame, [C:2C] -> later frame. Spatial: nearest x2, Conv2d 3x3 pad 1.
    """
    x = x.astype(dtype)
    if temporal and x.shape[1] > 1:
        b, t, hh, ww, c = x.shape
        y = causal_conv3d(x[:, 1:], p["time_conv"], dtype=dtype)  # [B, T-1, H, W, 2C]
        y = y.reshape(b, t - 1, hh, ww, 2, c).transpose(0, 1, 4, 2, 3, 5)
        x = jnp.concatenate([x[:, :1], y.reshape(b, 2 * (t - 1), hh, ww, c)], axis=1)

    def spatial(f):
        f = jnp.repeat(jnp.repeat(f, 2, axis=1), 2, axis=2)
        return conv2d(f, p["resample"]["1"], padding=((1, 1), (1, 1)), dtype=dtype)

    return _frames(spatial, x)


def _apply_module(x, mod: tuple, p: Params, dtype):
    kind = mod[0]
    if kind == "res":
        return residual_block(x, p, dtype=dtype)
    if kind in ("down2d", "down3d"):
        return downsample(x, p, temporal=kind == "down3d", dtype=dtype)
    return upsample(x, p, temporal=kind == "up3d", dtype=dtype)


def _middle(x, p: Params, dtype):
    x = residual_block(x, p["0"], dtype=dtype)
    x = attention_block(x, p["1"], dtype=dtype)
    return residual_block(x, p["2"], dtype=dtype)


def _latent_stats(cfg: VAEConfig):
    if cfg.normalize_latents and cfg.z_dim == len(LATENT_MEAN):
        return jnp.asarray(LATENT_MEAN, jnp.float32), jnp.asarray(LATENT_STD, jnp.float32)
    return None


# ------------------------------------------------------------------------------------------------
# Encoder / decoder
# ------------------------------------------------------------------------------------------------

def latent_shape(cfg: VAEConfig, video_shape: tuple[int, ...]) -> tuple[int, ...]:
    """`[B, T, H, W, 3]` -> `[B, 1 + (T-1)/tr, H/sr, W/sr, z_dim]` (validates the input shape)."""
    _check_video_shape(cfg, video_shape)
    b, t, h, w, _ = video_shape
    tr, sr = cfg.temporal_ratio, cfg.spatial_ratio
    return (b, 1 + (t - 1) // tr, h // sr, w // sr, cfg.z_dim)


def _check_video_shape(cfg: VAEConfig, shape) -> None:
    tr, sr = cfg.temporal_ratio, cfg.spatial_ratio
    if len(shape) != 5 or shape[-1] != 3:
        raise ValueError(f"video has shape {tuple(shape)}: expected [B, T, H, W, 3] (channels-last RGB)")
    _, t, h, w, _ = shape
    if t < 1 or (t - 1) % tr:
        raise ValueError(f"video has T={t} frames: expected T = 1 + {tr}*k (k >= 0)")
    if h % sr or w % sr or h == 0 or w == 0:
        raise ValueError(f"video has H, W = {h}, {w}: expected positive multiples of {sr}")


def encode(params: Params, cfg: VAEConfig, video, *, dtype=jnp.float32):
    """Video `[B, T, H, W, 3]` in [-1, 1] (T = 1 + 4k, H, W multiples of 8 for the release config)
    -> posterior mean `[B, 1 + (T-1)/4, H/8, W/8, z_dim]` (fp32), normalised with Wan's latent
    mean/std when `cfg.normalize_latents and cfg.z_dim == 16`. Latent frame k depends only on
    frames <= 4k."""
    _check_video_shape(cfg, video.shape)
    mods, _ = _encoder_layout(cfg)
    e = params["encoder"]
    x = causal_conv3d(video, e["conv1"], dtype=dtype)
    for i, mod in enumerate(mods):
        x = _apply_module(x, mod, e["downsamples"][str(i)], dtype)
    x = _middle(x, e["middle"], dtype)
    x = causal_conv3d(_norm_silu(x, e["head"]["0"]["gamma"], dtype), e["head"]["2"], dtype=dtype)
    x = causal_conv3d(x, params["conv1"], dtype=dtype)
    mu = x[..., :cfg.z_dim].astype(jnp.float32)  # logvar = x[..., z_dim:] is unused
    stats = _latent_stats(cfg)
    if stats is not None:
        mu = (mu - stats[0]) / stats[1]
    return mu


def decode(params: Params, cfg: VAEConfig, z, *, dtype=jnp.float32):
    """Latents `[B, F, h, w, z_dim]` (normalised as `encode` returns them) -> video
    `[B, 1 + 4(F-1), 8h, 8w, 3]` (fp32) clamped to [-1, 1]. Output frames <= 4k depend only on
    latent frames <= k."""
    if z.ndim != 5 or z.shape[-1] != cfg.z_dim or min(z.shape[1:4]) < 1:
        raise ValueError(f"z has shape {tuple(z.shape)}: expected [B, F, h, w, z_dim={cfg.z_dim}] "
                         f"with F, h, w >= 1")
    mods, _, _ = _decoder_layout(cfg)
    d = params["decoder"]
    x = z.astype(jnp.float32)
    stats = _latent_stats(cfg)
    if stats is not None:
        x = x * stats[1] + stats[0]
    x = causal_conv3d(x, params["conv2"], dtype=dtype)
    x = causal_conv3d(x, d["conv1"], dtype=dtype)
    x = _middle(x, d["middle"], dtype)
    for i, mod in enumerate(mods):
        x = _apply_module(x, mod, d["upsamples"][str(i)], dtype)
    x = causal_conv3d(_norm_silu(x, d["head"]["0"]["gamma"], dtype), d["head"]["2"], dtype=dtype)
    return jnp.clip(x.astype(jnp.float32), -1.0, 1.0)


def count_params(params: Params) -> int:
    return sum(int(np.prod(a.shape)) for a in jax.tree_util.tree_leaves(params))

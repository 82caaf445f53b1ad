"""Primitive layers as pure functions over Flax-style parameter dicts ({"kernel", "bias", "scale"}).

Matmuls run in the caller's compute dtype; normalisation statistics, modulation and softmax in fp32
(WAN_SPEC.md §1.3 precision notes).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from forewam_jax.config import ATTENTION_IMPLS

# ---------------------------------------------------------------------------------------------
# Initialisation. Init functions build *specs* (leaf = ("normal", shape, std) | ("zeros", shape) |
# ("ones", shape)); `materialize` draws every normal leaf from ONE random array. One RNG op instead of
# hundreds keeps XLA compile time of init small (tens of seconds -> about one on a CPU).


def dense_spec(d_in: int, d_out: int, bias: bool = True, layers: int | None = None) -> dict:
    """Xavier-normal kernel [in, out] (optionally stacked [layers, in, out]) and zero bias."""
    lead = () if layers is None else (layers,)
    p = {"kernel": ("normal", lead + (d_in, d_out), math.sqrt(2.0 / (d_in + d_out)))}
    if bias:
        p["bias"] = ("zeros", lead + (d_out,))
    return p


def _is_spec(x) -> bool:
    return isinstance(x, tuple) and len(x) >= 2 and isinstance(x[0], str)


def materialize(specs, rng, dtype=jnp.float32):
    """Turn a spec tree into arrays (works under jit and eval_shape)."""
    leaves, treedef = jax.tree_util.tree_flatten(specs, is_leaf=_is_spec)
    total = sum(math.prod(s[1]) for s in leaves if s[0] == "normal")
    noise = jax.random.normal(rng, (max(total, 1),), jnp.float32)
    out, off = [], 0
    for s in leaves:
        kind, shape = s[0], tuple(s[1])
        if kind == "normal":
            n = math.prod(shape)
            out.append((noise[off:off + n].reshape(shape) * s[2]).astype(dtype))
            off += n
        elif kind == "zeros":
            out.append(jnp.zeros(shape, dtype))
        elif kind == "ones":
            out.append(jnp.ones(shape, dtype))
        else:
            raise ValueError(f"unknown init spec {s!r}")
    return jax.tree_util.tree_unflatten(treedef, out)


# ---------------------------------------------------------------------------------------------
# Layers


def dense(p: dict, x: jax.Array, dtype) -> jax.Array:
    """x [..., in] @ kernel [in, out] (+ bias) in `dtype`."""
    y = jnp.dot(x.astype(dtype), p["kernel"].astype(dtype))
    if "bias" in p:
        y = y + p["bias"].astype(dtype)
    return y


def layer_norm(x: jax.Array, eps: float, p: dict | None = None) -> jax.Array:
    """LayerNorm over the last axis in fp32; affine only if `p` holds scale/bias."""
    x = x.astype(jnp.float32)
    mean = jnp.mean(x, axis=-1, keepdims=True)
    var = jnp.mean(jnp.square(x - mean), axis=-1, keepdims=True)
    y = (x - mean) * jax.lax.rsqrt(var + eps)
    if p is not None:
        y = y * p["scale"].astype(jnp.float32) + p["bias"].astype(jnp.float32)
    return y


def rms_norm(x: jax.Array, scale: jax.Array, eps: float) -> jax.Array:
    """RMSNorm over the full last axis (Wan's q/k norm), statistics in fp32, result in x.dtype."""
    xf = x.astype(jnp.float32)
    y = xf * jax.lax.rsqrt(jnp.mean(jnp.square(xf), axis=-1, keepdims=True) + eps)
    return (y * scale.astype(jnp.float32)).astype(x.dtype)


def gelu_tanh(x: jax.Array) -> jax.Array:
    return jax.nn.gelu(x, approximate=True)


def timestep_embedding(t: jax.Array, dim: int) -> jax.Array:
    """Wan's sinusoid: t [...] -> [..., dim] = concat(cos(t w_k), sin(t w_k)), w_k = 10000^(-k/half).

    Cos comes first (WAN_SPEC.md pitfall 2). Computed in fp32.
    """
    half = dim // 2
    freqs = jnp.power(10000.0, -jnp.arange(half, dtype=jnp.float32) / half)
    args = t.astype(jnp.float32)[..., None] * freqs
    return jnp.concatenate([jnp.cos(args), jnp.sin(args)], axis=-1)


# ---------------------------------------------------------------------------------------------
# 3D RoPE (WAN_SPEC.md §1.3): interleaved pairs (2m, 2m+1); channel split t/h/w = 44/42/42 at 128.


def rope_split(head_dim: int) -> tuple[int, int, int]:
    """Channels carrying (frame, row, col): t = D - 4*(D//6), h = w = 2*(D//6)."""
    hw = 2 * (head_dim // 6)
    return head_dim - 2 * hw, hw, hw


def rope_angles(positions: jax.Array, head_dim: int, theta: float = 10000.0) -> jax.Array:
    """positions [..., 3] (frame, row, col; may be fractional) -> angles [..., head_dim // 2].

    Each axis has its own frequency table over its own channel count (44, 42, 42 for D=128).
    """
    angles = []
    for axis, n in enumerate(rope_split(head_dim)):
        inv_freq = 1.0 / theta ** (np.arange(0, n, 2, dtype=np.float64) / n)
        angles.append(positions[..., axis:axis + 1].astype(jnp.float32) * inv_freq.astype(np.float32))
    return jnp.concatenate(angles, axis=-1)


def apply_rope(x: jax.Array, angles: jax.Array) -> jax.Array:
    """Rotate adjacent channel pairs. x [B, S, H, D], angles [S, D//2] or [B, S, D//2]."""
    if angles.ndim == 2:
        angles = angles[None]
    cos = jnp.cos(angles)[:, :, None, :]
    sin = jnp.sin(angles)[:, :, None, :]
    xf = x.astype(jnp.float32).reshape(*x.shape[:-1], -1, 2)
    x0, x1 = xf[..., 0], xf[..., 1]
    out = jnp.stack([x0 * cos - x1 * sin, x0 * sin + x1 * cos], axis=-1)
    return out.reshape(x.shape).astype(x.dtype)


# ---------------------------------------------------------------------------------------------
# Attention


def resolve_attention(impl: str, dtype) -> str:
    """"auto": cuDNN's fused (flash) attention on a GPU for bf16/fp16 inputs, else our XLA einsum form
    (fp32 on any backend, and every CPU run, stay on the exact path the parity tests check)."""
    if impl not in ATTENTION_IMPLS:
        raise ValueError(f"attention={impl!r}: expected one of {', '.join(ATTENTION_IMPLS)}")
    if impl == "auto":
        fused_ok = jnp.dtype(dtype) in (jnp.dtype(jnp.bfloat16), jnp.dtype(jnp.float16))
        return "cudnn" if fused_ok and jax.default_backend() == "gpu" else "xla"
    return impl


def attention(q: jax.Array, k: jax.Array, v: jax.Array, mask: jax.Array | None = None,
              scale: float | None = None, impl: str = "xla", key_bias: jax.Array | None = None) -> jax.Array:
    """Scaled dot-product attention.

    q [B, T, H, D], k/v [B, S, H, D], mask bool [T, S] (True = may attend) or None.
    key_bias [B, S] fp32 or None: added to every query's logit of key s (the log-multiplicity of a
    key that stands for several identical ones, `model.context_bias`); it always takes the XLA form
    (short contexts only, where the fused kernel buys nothing).
    impl: "xla" (logits and softmax in fp32, written out), "cudnn" (cuDNN's fused kernel via
    `jax.nn.dot_product_attention`; bf16/fp16 on a GPU) or "auto" (`resolve_attention`).
    Returns [B, T, H, D] in q.dtype.
    """
    scale = 1.0 / math.sqrt(q.shape[-1]) if scale is None else scale
    if resolve_attention(impl, q.dtype) == "cudnn" and key_bias is None:
        m = None if mask is None else jnp.broadcast_to(jnp.asarray(mask, bool), (1, 1) + tuple(mask.shape))
        try:
            return jax.nn.dot_product_attention(q, k.astype(q.dtype), v.astype(q.dtype), mask=m, scale=scale,
                                                implementation="cudnn")
        except NotImplementedError:  # cuDNN refuses these shapes (checked while tracing)
            if impl != "auto":
                raise
    logits = jnp.einsum("bthd,bshd->bhts", q, k, preferred_element_type=jnp.float32) * scale
    if key_bias is not None:
        logits = logits + key_bias.astype(jnp.float32)[:, None, None, :]
    if mask is not None:
        logits = jnp.where(mask[None, None], logits, jnp.finfo(jnp.float32).min)
    probs = jax.nn.softmax(logits, axis=-1)
    return jnp.einsum("bhts,bshd->bthd", probs.astype(v.dtype), v)

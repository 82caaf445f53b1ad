"""umT5 encoder (WAN_SPEC.md §4) as pure functions over a parameter tree.

Tree mirrors Wan's `models_t5_umt5-xxl-enc-bf16.pth` keys with the 24 layers stacked:
`token_embedding.embedding` [V, d]; `blocks.norm1.scale` [L, d]; `blocks.attn.{q,k,v,o}.kernel`
[L, d, inner] / [L, inner, d] (no biases); `blocks.pos_embedding.embedding` [L, 32, H] (a separate
relative-position table in every layer: umT5, not T5); `blocks.norm2.scale`;
`blocks.ffn.{gate,fc1}.kernel` [L, d, ff], `blocks.ffn.fc2.kernel` [L, ff, d]; `norm.scale` [d].

Computation: no embedding scale, no absolute positions; per layer pre-RMSNorm self-attention with
logits q.k (no 1/sqrt(d)) + bias[bucket(j - i)] + key-padding mask, softmax in fp32, then a gated-GELU
(tanh) FFN; a final RMSNorm.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from forewam_jax.layers import materialize


@dataclasses.dataclass(frozen=True)
class UMT5Config:
    vocab_size: int = 256_384
    d_model: int = 4096
    num_heads: int = 64
    d_kv: int = 64
    d_ff: int = 10_240
    num_layers: int = 24
    num_buckets: int = 32
    max_distance: int = 128
    eps: float = 1e-6
    max_length: int = 512  # tokens per prompt (Wan pads/truncates to 512)

    @property
    def inner(self) -> int:
        return self.num_heads * self.d_kv


UMT5_XXL = UMT5Config()


def umt5_spec(cfg: UMT5Config) -> dict:
    d, inner, ff, n = cfg.d_model, cfg.inner, cfg.d_ff, cfg.num_layers

    def mat(a, b):
        return {"kernel": ("normal", (n, a, b), 1.0 / math.sqrt(a))}

    return {
        "token_embedding": {"embedding": ("normal", (cfg.vocab_size, d), 1.0)},
        "blocks": {
            "norm1": {"scale": ("ones", (n, d))},
            "attn": {"q": mat(d, inner), "k": mat(d, inner), "v": mat(d, inner), "o": mat(inner, d)},
            "pos_embedding": {"embedding": ("normal", (n, cfg.num_buckets, cfg.num_heads), 0.1)},
            "norm2": {"scale": ("ones", (n, d))},
            "ffn": {"gate": mat(d, ff), "fc1": mat(d, ff), "fc2": mat(ff, d)},
        },
        "norm": {"scale": ("ones", (d,))},
    }


def init_umt5(cfg: UMT5Config, rng) -> dict:
    return jax.jit(lambda k: materialize(umt5_spec(cfg), k))(rng)


def relative_bucket(rel: np.ndarray, num_buckets: int = 32, max_distance: int = 128) -> np.ndarray:
    """Bidirectional T5 buckets of rel = key_pos - query_pos (WAN_SPEC §4.2)."""
    half = num_buckets // 2
    exact = half // 2
    out = np.where(rel > 0, half, 0)
    a = np.abs(rel)
    with np.errstate(divide="ignore"):
        large = exact + np.floor(np.log(np.maximum(a, 1) / exact) / math.log(max_distance / exact)
                                 * (half - exact)).astype(np.int64)
    large = np.minimum(large, half - 1)
    return out + np.where(a < exact, a, large)


def _rms(x, scale, eps):
    xf = x.astype(jnp.float32)
    y = xf * jax.lax.rsqrt(jnp.mean(jnp.square(xf), -1, keepdims=True) + eps)
    return y.astype(x.dtype) * scale.astype(x.dtype)


def umt5_encode(params: dict, ids: jax.Array, mask: jax.Array, cfg: UMT5Config, dtype=jnp.float32) -> jax.Array:
    """ids, mask [B, L] (mask 1 = real token) -> hidden states [B, L, d_model] (float32).

    Rows at padded positions are computed like the reference does; callers cut them (Wan context rule).
    """
    b, l = ids.shape
    x = jnp.take(params["token_embedding"]["embedding"], ids, axis=0).astype(dtype)
    pos = np.arange(l)
    buckets = jnp.asarray(relative_bucket(pos[None, :] - pos[:, None], cfg.num_buckets, cfg.max_distance))
    neg = jnp.where(mask[:, None, None, :] > 0, 0.0, jnp.finfo(jnp.float32).min)  # [B, 1, 1, L]

    def layer(x, p):
        y = _rms(x, p["norm1"]["scale"], cfg.eps)
        a = p["attn"]
        q = (y @ a["q"]["kernel"].astype(dtype)).reshape(b, l, cfg.num_heads, cfg.d_kv)
        k = (y @ a["k"]["kernel"].astype(dtype)).reshape(b, l, cfg.num_heads, cfg.d_kv)
        v = (y @ a["v"]["kernel"].astype(dtype)).reshape(b, l, cfg.num_heads, cfg.d_kv)
        bias = jnp.take(p["pos_embedding"]["embedding"].astype(jnp.float32), buckets, axis=0)  # [L, L, H]
        logits = jnp.einsum("bqhd,bkhd->bhqk", q, k, preferred_element_type=jnp.float32)
        logits = logits + bias.transpose(2, 0, 1)[None] + neg
        probs = jax.nn.softmax(logits, axis=-1).astype(dtype)
        o = jnp.einsum("bhqk,bkhd->bqhd", probs, v).reshape(b, l, cfg.inner)
        x = x + o @ a["o"]["kernel"].astype(dtype)
        y = _rms(x, p["norm2"]["scale"], cfg.eps)
        f = p["ffn"]
        h = (y @ f["fc1"]["kernel"].astype(dtype)) * jax.nn.gelu(y @ f["gate"]["kernel"].astype(dtype),
                                                                 approximate=True)
        return x + h @ f["fc2"]["kernel"].astype(dtype), None

    x, _ = jax.lax.scan(layer, x, params["blocks"])
    return _rms(x, params["norm"]["scale"], cfg.eps).astype(jnp.float32)

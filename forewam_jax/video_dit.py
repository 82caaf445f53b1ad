"""Wan2.1 video DiT (WAN_SPEC.md §1) as pure functions over a parameter tree.

The tree mirrors the original Wan keys (`patch_embedding`, `text_embedding.0/2`, `time_embedding.0/2`,
`time_projection.1`, `blocks.*`, `head.*`) with the 30 blocks stacked on a leading layer axis, so a
checkpoint converter is a rename plus a transpose, and `lax.scan` runs over the layers.

A block is split into `self_qkv` (pre-attention) and `block_post` (everything after the attention
core) so that the same weights serve the video-only pass, the Future-KV prefill, and the joint
[video, action] reference pass.

Modulation is per token *segment*: a sequence is a list of contiguous ranges (C, D, F), each with its
own timestep, which is how ForeWAM's per-token timesteps are realised without materialising a
[B, S, 6, d] tensor.
"""

from __future__ import annotations

from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from forewam_jax.config import VideoDiTConfig
from forewam_jax.layers import (apply_rope, attention, dense, dense_spec, gelu_tanh, layer_norm, materialize,
                                rms_norm, timestep_embedding)

Segments = Sequence[tuple[int, int]]  # contiguous token ranges [start, end), one timestep each


# ---------------------------------------------------------------------------------------------
# Initialisation (specs, see layers.materialize)


def attention_spec(d_q: int, d_kv: int, inner: int, d_out: int, layers: int | None = None) -> dict:
    """q: d_q->inner, k/v: d_kv->inner, o: inner->d_out, RMSNorm scales over the full inner width."""
    lead = () if layers is None else (layers,)
    return {
        "q": dense_spec(d_q, inner, layers=layers), "k": dense_spec(d_kv, inner, layers=layers),
        "v": dense_spec(d_kv, inner, layers=layers), "o": dense_spec(inner, d_out, layers=layers),
        "norm_q": {"scale": ("ones", lead + (inner,))},
        "norm_k": {"scale": ("ones", lead + (inner,))},
    }


def block_spec(d: int, inner: int, ffn: int, layers: int) -> dict:
    """One Wan block of width d (attention inner width `inner`), stacked over `layers`."""
    return {
        "modulation": ("normal", (layers, 6, d), 1.0 / np.sqrt(d)),
        "self_attn": attention_spec(d, d, inner, d, layers),
        "norm3": {"scale": ("ones", (layers, d)), "bias": ("zeros", (layers, d))},
        "cross_attn": attention_spec(d, d, inner, d, layers),
        "ffn": {"0": dense_spec(d, ffn, layers=layers), "2": dense_spec(ffn, d, layers=layers)},
    }


def video_dit_spec(cfg: VideoDiTConfig) -> dict:
    d, (pt, ph, pw) = cfg.dim, cfg.patch_size
    fan_in = cfg.in_dim * pt * ph * pw
    return {
        # Channels-last Conv3d kernel (kT, kH, kW, I, O) = torch weight.transpose(2, 3, 4, 1, 0).
        "patch_embedding": {"kernel": ("normal", (pt, ph, pw, cfg.in_dim, d), np.sqrt(2.0 / (fan_in + d))),
                            "bias": ("zeros", (d,))},
        "text_embedding": {"0": dense_spec(cfg.text_dim, d), "2": dense_spec(d, d)},
        "time_embedding": {"0": dense_spec(cfg.freq_dim, d), "2": dense_spec(d, d)},
        "time_projection": {"1": dense_spec(d, 6 * d)},
        "blocks": block_spec(d, d, cfg.ffn_dim, cfg.num_layers),
        "head": {"modulation": ("normal", (2, d), 1.0 / np.sqrt(d)),
                 "head": dense_spec(d, cfg.out_dim * pt * ph * pw)},
    }


def init_video_dit(cfg: VideoDiTConfig, rng) -> dict:
    """Parameters of the plain Wan2.1 DiT (1,418,996,800 for the 1.3B config)."""
    return materialize(video_dit_spec(cfg), rng)


# ---------------------------------------------------------------------------------------------
# Embeddings


def patchify(p: dict, z: jax.Array, cfg: VideoDiTConfig, dtype) -> jax.Array:
    """Latents z [B, F, H, W, C] -> tokens [B, F*Hp*Wp, d], token n = f*Hp*Wp + i*Wp + j."""
    b, f, h, w, c = z.shape
    pt, ph, pw = cfg.patch_size
    x = z.reshape(b, f // pt, pt, h // ph, ph, w // pw, pw, c)
    # Patch vector ordered (pt, ph, pw, c) to match the (kT, kH, kW, I, O) kernel flattened.
    x = x.transpose(0, 1, 3, 5, 2, 4, 6, 7).reshape(b, -1, pt * ph * pw * c)
    kernel = p["kernel"].reshape(-1, p["kernel"].shape[-1])
    return dense({"kernel": kernel, "bias": p["bias"]}, x, dtype)


def unpatchify(y: jax.Array, grid: tuple[int, int, int], cfg: VideoDiTConfig) -> jax.Array:
    """Head output [B, F*Hp*Wp, pt*ph*pw*C] (c fastest) -> latents [B, F*pt, Hp*ph, Wp*pw, C]."""
    b = y.shape[0]
    f, hp, wp = grid
    pt, ph, pw = cfg.patch_size
    y = y.reshape(b, f, hp, wp, pt, ph, pw, cfg.out_dim)
    return y.transpose(0, 1, 4, 2, 5, 3, 6, 7).reshape(b, f * pt, hp * ph, wp * pw, cfg.out_dim)


def time_embed(p: dict, t: jax.Array, freq_dim: int) -> tuple[jax.Array, jax.Array]:
    """t [...] (= 1000 * sigma) -> temb [..., d], e0 [..., 6, d], fp32."""
    s = timestep_embedding(t, freq_dim)
    temb = dense(p["time_embedding"]["2"],
                 jax.nn.silu(dense(p["time_embedding"]["0"], s, jnp.float32)), jnp.float32)
    e0 = dense(p["time_projection"]["1"], jax.nn.silu(temb), jnp.float32)
    return temb, e0.reshape(*e0.shape[:-1], 6, -1)


def text_embed(p: dict, context: jax.Array, dtype) -> jax.Array:
    """Context rows [B, L, text_dim] -> [B, L, d] (GELU-tanh MLP; padding rows are NOT masked)."""
    return dense(p["2"], gelu_tanh(dense(p["0"], context, dtype)), dtype)


# ---------------------------------------------------------------------------------------------
# Block pieces (shared by the video DiT and the action DiT)


def seg_modulate(x: jax.Array, segments: Segments, shift: jax.Array, scale: jax.Array) -> jax.Array:
    """x [B, S, d] fp32; shift/scale [B, G, d] for G segments -> x*(1+scale)+shift per segment."""
    return jnp.concatenate(
        [x[:, s:e] * (1.0 + scale[:, g, None]) + shift[:, g, None] for g, (s, e) in enumerate(segments)],
        axis=1)


def seg_gate(y: jax.Array, segments: Segments, gate: jax.Array) -> jax.Array:
    return jnp.concatenate([y[:, s:e] * gate[:, g, None] for g, (s, e) in enumerate(segments)], axis=1)


def block_modulation(bp: dict, e0: jax.Array) -> jax.Array:
    """Block table [6, d] + e0 [B, G, 6, d] -> [B, G, 6, d] fp32 (shift_sa, scale_sa, gate_sa, shift_ff, ...)."""
    return bp["modulation"].astype(jnp.float32) + e0


def self_qkv(bp: dict, x: jax.Array, mod: jax.Array, segments: Segments, angles: jax.Array,
             num_heads: int, eps: float, dtype):
    """Pre-attention half of a block. x [B, S, d] residual stream -> q, k, v [B, S, H, Dh].

    q and k are RMS-normalised over the full inner width, then rotated (WAN_SPEC pitfall 4).
    """
    a = seg_modulate(layer_norm(x, eps), segments, mod[:, :, 0], mod[:, :, 1])
    ap = bp["self_attn"]
    b, s, _ = x.shape
    q = rms_norm(dense(ap["q"], a, dtype), ap["norm_q"]["scale"], eps).reshape(b, s, num_heads, -1)
    k = rms_norm(dense(ap["k"], a, dtype), ap["norm_k"]["scale"], eps).reshape(b, s, num_heads, -1)
    v = dense(ap["v"], a, dtype).reshape(b, s, num_heads, -1)
    return apply_rope(q, angles), apply_rope(k, angles), v


def cross_kv(cp: dict, ctx: jax.Array, num_heads: int, eps: float, dtype):
    """Cross-attention keys/values of an embedded context [B, L, d_ctx] -> [B, L, H, Dh] each."""
    b, l, _ = ctx.shape
    k = rms_norm(dense(cp["k"], ctx, dtype), cp["norm_k"]["scale"], eps).reshape(b, l, num_heads, -1)
    v = dense(cp["v"], ctx, dtype).reshape(b, l, num_heads, -1)
    return k, v


def block_post(bp: dict, x: jax.Array, attn_out: jax.Array, mod: jax.Array, segments: Segments,
               ctx_k: jax.Array, ctx_v: jax.Array, num_heads: int, eps: float, dtype,
               attn_impl: str = "xla", ctx_bias: jax.Array | None = None) -> jax.Array:
    """Everything after the self-attention core: output proj + gate, cross-attn, FFN.

    x [B, S, d] fp32, attn_out [B, S, H, Dh], ctx_k/v [B, L, H, Dh], ctx_bias [B, L] (log-multiplicity
    of each context row, `model.context_bias`) or None -> new x [B, S, d] fp32.
    """
    b, s, _ = x.shape
    ap, cp = bp["self_attn"], bp["cross_attn"]
    y = dense(ap["o"], attn_out.reshape(b, s, -1), dtype).astype(jnp.float32)
    x = x + seg_gate(y, segments, mod[:, :, 2])
    # Cross-attention: affine LN, no modulation, no gate (WAN_SPEC pitfall 6).
    xc = layer_norm(x, eps, bp["norm3"])
    q = rms_norm(dense(cp["q"], xc, dtype), cp["norm_q"]["scale"], eps).reshape(b, s, num_heads, -1)
    c = attention(q, ctx_k.astype(dtype), ctx_v.astype(dtype), impl=attn_impl, key_bias=ctx_bias)
    x = x + dense(cp["o"], c.reshape(b, s, -1), dtype).astype(jnp.float32)
    f = seg_modulate(layer_norm(x, eps), segments, mod[:, :, 3], mod[:, :, 4])
    f = dense(bp["ffn"]["2"], gelu_tanh(dense(bp["ffn"]["0"], f, dtype)), dtype).astype(jnp.float32)
    return x + seg_gate(f, segments, mod[:, :, 5])


def head(p: dict, x: jax.Array, temb: jax.Array, segments: Segments, eps: float, dtype) -> jax.Array:
    """Output head, modulated by temb itself (not SiLU(temb), WAN_SPEC pitfall 3).

    x [B, S, d], temb [B, G, d] per segment -> [B, S, d_out].
    """
    mod = p["modulation"].astype(jnp.float32)[None, None] + temb[:, :, None]  # [B, G, 2, d]
    y = seg_modulate(layer_norm(x, eps), segments, mod[:, :, 0], mod[:, :, 1])
    return dense(p["head"], y, dtype).astype(jnp.float32)


def run_blocks(blocks: dict, x: jax.Array, e0: jax.Array, segments: Segments, angles: jax.Array,
               mask: np.ndarray | None, ctx_emb: jax.Array, cfg: VideoDiTConfig, dtype, remat: bool = False,
               attn_impl: str = "xla", unroll: int = 1, ctx_bias: jax.Array | None = None):
    """The plain video stack: scan over layers. Returns (x [B, S, d], (k, v) each [L, B, S, H, Dh]).
    remat: `jax.checkpoint` the layer body, so the backward keeps only each block's input.
    attn_impl: `layers.attention`'s impl; unroll: layers per scan iteration (`lax.scan`'s unroll);
    ctx_bias [B, L]: the context rows' log-multiplicities (`model.context_bias`) or None."""

    def layer(x, bp):
        mod = block_modulation(bp, e0)
        q, k, v = self_qkv(bp, x, mod, segments, angles, cfg.num_heads, cfg.eps, dtype)
        out = attention(q, k, v, None if mask is None else jnp.asarray(mask), impl=attn_impl)
        ck, cv = cross_kv(bp["cross_attn"], ctx_emb, cfg.num_heads, cfg.eps, dtype)
        x = block_post(bp, x, out, mod, segments, ck, cv, cfg.num_heads, cfg.eps, dtype, attn_impl, ctx_bias)
        return x, (k, v)

    if remat:
        layer = jax.checkpoint(layer, prevent_cse=False)  # inside scan CSE cannot undo the remat
    return jax.lax.scan(layer, x, blocks, unroll=unroll)


def grid_positions(f: int, hp: int, wp: int, f0: int = 0) -> np.ndarray:
    """RoPE positions (frame, row, col) of a latent token grid, row-major -> [f*hp*wp, 3]."""
    ff, ii, jj = np.meshgrid(np.arange(f0, f0 + f), np.arange(hp), np.arange(wp), indexing="ij")
    return np.stack([ff, ii, jj], -1).reshape(-1, 3).astype(np.float32)


def wan_forward(p: dict, z: jax.Array, t: jax.Array, context: jax.Array, cfg: VideoDiTConfig,
                dtype=jnp.float32) -> jax.Array:
    """The unmodified Wan2.1 DiT: latents z [B, F, H, W, C], t [B] (= 1000 sigma), context [B, 512,
    text_dim] (zero-padded) -> velocity [B, F, H, W, C]. Used for parity with the reference."""
    from forewam_jax.layers import rope_angles

    b, f, h, w, _ = z.shape
    pt, ph, pw = cfg.patch_size
    grid = (f // pt, h // ph, w // pw)
    x = patchify(p["patch_embedding"], z, cfg, dtype).astype(jnp.float32)
    temb, e0 = time_embed(p, t[:, None], cfg.freq_dim)  # one segment: [B, 1, d], [B, 1, 6, d]
    segments = [(0, x.shape[1])]
    angles = rope_angles(jnp.asarray(grid_positions(*grid)), cfg.head_dim, cfg.rope_theta)
    ctx = text_embed(p["text_embedding"], context, dtype)
    x, _ = run_blocks(p["blocks"], x, e0, segments, angles, None, ctx, cfg, dtype)
    return unpatchify(head(p["head"], x, temb, segments, cfg.eps, dtype), grid, cfg)

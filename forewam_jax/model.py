"""ForeWAM: the video DiT with dynamics registers and future slots, the action DiT, and Future-KV.

Token groups (DESIGN.md §2-§4), in sequence order: C (current-frame latents, t=0), D (dynamics
registers, t=0), F (future slots, t=t_v), then A (action tokens, t=t_a) in the action DiT.
Attention follows the routing table of `config.routing`; no video token reads A, so the video pass is
independent of the actions and its per-layer K/V can be computed once (`prefill`) and read by every
action-denoising step (`denoise_step`, `denoise_actions`).

`joint_forward` is the reference: one pass over [C, D, F, A] with the full structured mask, each layer
mixing both streams in a single attention. `prefill` + `denoise_step` must equal it (tests).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from forewam_jax import flow
from forewam_jax.action_dit import action_dit_spec
from forewam_jax.config import ROUTINGS, ForeWAMConfig
from forewam_jax.layers import attention, dense, dense_spec, materialize, rope_angles
from forewam_jax.video_dit import (block_modulation, block_post, cross_kv, grid_positions, head,
                                   patchify, run_blocks, self_qkv, text_embed, time_embed, unpatchify,
                                   video_dit_spec)


@flax.struct.dataclass
class KVCache:
    """Future-KV: what the action DiT reads from one video prefill.

    k, v:         [L, B, S_video, H, Dh] video self-attention keys (after RMSNorm and RoPE) and values.
    ctx_k, ctx_v: [L, B, L_ctx, H, Dh] the action branch's cross-attention keys/values of the
                  text + proprio context (fixed for the whole denoising loop, so computed once).
    ctx_bias:     [B, L_ctx] fp32 log-multiplicity of each context row (`context_bias`); None reads
                  every row once.
    """

    k: jax.Array
    v: jax.Array
    ctx_k: jax.Array
    ctx_v: jax.Array
    ctx_bias: jax.Array | None = None


class JointOutput(NamedTuple):
    action_velocity: jax.Array  # [B, H, A]
    video_velocity: jax.Array  # [B, F_fut, H_lat, W_lat, C]
    video_hidden: jax.Array  # [B, S_video, d] last-layer hidden states of C, D, F
    action_hidden: jax.Array  # [B, H, d_a]


class VideoOutput(NamedTuple):
    k: jax.Array  # [L, B, S, H, Dh]
    v: jax.Array  # [L, B, S, H, Dh]
    registers: jax.Array  # [B, R, d] last-layer hidden states of the D tokens
    velocity: jax.Array | None  # [B, F_fut, H_lat, W_lat, C] prediction for the future slots


# ---------------------------------------------------------------------------------------------
# Static token layout


class Layout(NamedTuple):
    groups: np.ndarray  # [S_video + H] group letter per token
    video_segments: tuple  # ((0, C), (C, C+R), (C+R, S)) -> timesteps (t_C, t_D, t_F)
    video_positions: np.ndarray  # [S, 3]
    action_positions: np.ndarray  # [H, 3]
    video_mask: np.ndarray  # [S, S] bool
    joint_mask: np.ndarray  # [S+H, S+H] bool
    action_video_keys: np.ndarray  # indices of the video tokens the action queries may read


def routing_mask(q_groups: np.ndarray, k_groups: np.ndarray, routing: str) -> np.ndarray:
    """mask[i, j] = query token i (of group q_groups[i]) may attend key token j."""
    table = ROUTINGS[routing]
    return np.array([[kg in table[qg] for kg in k_groups] for qg in q_groups], dtype=bool)


@functools.lru_cache(maxsize=64)
def token_layout(cfg: ForeWAMConfig) -> Layout:
    g = cfg.group_sizes
    c, r, f, h = g["C"], g["D"], g["F"], g["A"]
    groups = np.array(["C"] * c + ["D"] * r + ["F"] * f + ["A"] * h)
    hp, wp = cfg.patch_grid
    ff = cfg.num_future_frames
    pos_c = grid_positions(1, hp, wp, 0)
    pos_d = np.zeros((r, 3), np.float32)  # registers at (0, 0, 0) (choice, DESIGN.md §4)
    pos_f = grid_positions(ff, hp, wp, 1)
    # Action k at fractional frame (k+1) * (F_lat - 1) / H, spatial centre: "when" relative to F.
    k = np.arange(h, dtype=np.float32)
    pos_a = np.stack([(k + 1) * ff / h, np.full(h, (hp - 1) / 2), np.full(h, (wp - 1) / 2)], -1)
    joint = routing_mask(groups, groups, cfg.routing)
    s = c + r + f
    return Layout(
        groups=groups,
        video_segments=((0, c), (c, c + r), (c + r, s)),
        video_positions=np.concatenate([pos_c, pos_d, pos_f]).astype(np.float32),
        action_positions=pos_a.astype(np.float32),
        video_mask=joint[:s, :s],
        joint_mask=joint,
        action_video_keys=np.nonzero(joint[s, :s])[0],
    )


def _dtype(cfg: ForeWAMConfig):
    return jnp.dtype(cfg.dtype)


# ---------------------------------------------------------------------------------------------
# Parameters


def init_params(config: ForeWAMConfig, rng) -> dict:
    """All ForeWAM parameters. `params["video_dit"]` is exactly the Wan2.1 DiT tree; our additions
    (registers, proprio projection, action DiT, latent-action head) live beside it.

    Jitted in two programs (VAE, the rest): one compilation each instead of hundreds of eager random
    ops, and `init_vae(config, rng)` alone gives bit-identical VAE weights (a latent cache built with
    it matches the checkpoint's VAE)."""
    params = {"vae": init_vae(config, rng), **_init_rest_jit(config, rng)}
    pd = jnp.dtype(config.param_dtype)
    return cast_params(params, pd) if pd != jnp.float32 else params


def init_vae(config: ForeWAMConfig, rng) -> dict:
    """`init_params(config, rng)["vae"]` without initialising the DiTs."""
    return _init_vae_jit(config, rng)


def param_spec(config: ForeWAMConfig) -> dict:
    """Spec tree of everything but the VAE (see layers.materialize)."""
    d = config.video.dim
    return {
        "video_dit": video_dit_spec(config.video),
        "registers": ("normal", (config.num_registers, d), 0.02),
        # Proprio enters as one more context row in the text-encoder space (DESIGN.md §4).
        "proprio_proj": dense_spec(config.proprio_dim, config.video.text_dim),
        "action_dit": action_dit_spec(config),
        # g_psi: mean-pooled registers -> latent-action code (DESIGN.md §6).
        "la_head": {"0": dense_spec(d, d), "2": dense_spec(d, config.la_dim)},
    }


@functools.partial(jax.jit, static_argnums=0)
def _init_vae_jit(config: ForeWAMConfig, rng) -> dict:
    from forewam_jax.vae import init_vae_params

    return init_vae_params(config.vae, jax.random.split(rng)[0])


@functools.partial(jax.jit, static_argnums=0)
def _init_rest_jit(config: ForeWAMConfig, rng) -> dict:
    return materialize(param_spec(config), jax.random.split(rng)[1])


def cast_params(params, dtype):
    """Cast every floating leaf (e.g. to bf16 for inference)."""
    return jax.tree.map(lambda x: x.astype(dtype) if jnp.issubdtype(x.dtype, jnp.floating) else x, params)


def count_params(tree) -> int:
    return int(sum(np.prod(x.shape) for x in jax.tree.leaves(tree)))


# ---------------------------------------------------------------------------------------------
# Inputs


def build_context(params: dict, text_context: jax.Array, proprio: jax.Array,
                  config: ForeWAMConfig) -> jax.Array:
    """Text rows [B, L<=512, text_dim] (umT5 output, cut to its real length or zero-padded) and proprio
    [B, 8] -> context [B, T, text_dim]: the text rows, ONE zero row (if L < 512), then the projected
    proprio row; T = min(L + 1, 512) + 1.

    The reference zero-pads the text to 512 rows and attends to every padding row (WAN_SPEC pitfall
    1). Those rows are identical, so their keys and values are too: one zero row whose logit carries
    the log of their count (`context_bias`, added inside every cross-attention) gives the same
    softmax exactly, and a 20-token instruction costs 22 context rows instead of 513."""
    b, l, _ = text_context.shape
    n = config.video.text_len
    if l > n:
        raise ValueError(f"text_context has {l} rows, more than text_len={n}")
    text = jnp.pad(text_context.astype(jnp.float32), ((0, 0), (0, min(l + 1, n) - l), (0, 0)))
    prop = dense(params["proprio_proj"], proprio.astype(jnp.float32), jnp.float32)
    return jnp.concatenate([text, prop[:, None]], axis=1)


def context_bias(context: jax.Array, config: ForeWAMConfig) -> jax.Array | None:
    """Logit bias [B, T] fp32 that makes attention over `context` [B, T, text_dim] (text rows, then the
    proprio row last) equal attention over the reference's 512 zero-padded text rows + proprio.

    The reference has z + (513 - T) all-zero text rows where `context` has z (padding inside the
    batch plus `build_context`'s one zero row); each of the z carries multiplicity (z + 513 - T) / z,
    i.e. bias log of it; every other row 0. A full 513-row context IS the reference: None (no bias,
    so its cross-attention may take the fused kernel)."""
    b, t, _ = context.shape
    implicit = config.video.text_len + 1 - t  # zero text rows the reference has beyond these
    if implicit < 0:
        raise ValueError(f"context has {t} rows, more than text_len + 1 = {config.video.text_len + 1}")
    if implicit == 0:
        return None
    zero = jnp.all(context[:, :-1] == 0, axis=-1)  # [B, T-1] padding rows of the text part
    z = jnp.sum(zero, axis=1, keepdims=True).astype(jnp.float32)
    log_mult = jnp.log((z + implicit) / jnp.maximum(z, 1.0))
    bias = jnp.where(zero, log_mult, 0.0)
    return jnp.concatenate([bias, jnp.zeros((b, 1), jnp.float32)], axis=1)


def _broadcast_sigma(sigma, b: int) -> jax.Array:
    return jnp.broadcast_to(jnp.asarray(sigma, jnp.float32), (b,))


# ---------------------------------------------------------------------------------------------
# Video stream


def _embed_video(params, z, context, sigma_future, config):
    cfg, dtype = config.video, _dtype(config)
    vp = params["video_dit"]
    b = z.shape[0]
    c = config.tokens_per_frame
    x = patchify(vp["patch_embedding"], z, cfg, dtype).astype(jnp.float32)
    regs = jnp.broadcast_to(params["registers"].astype(jnp.float32), (b,) + params["registers"].shape)
    x = jnp.concatenate([x[:, :c], regs, x[:, c:]], axis=1)
    sig_f = _broadcast_sigma(sigma_future, b)
    t_groups = flow.dit_timestep(jnp.stack([jnp.zeros_like(sig_f), jnp.zeros_like(sig_f), sig_f], 1),
                                 config.num_train_timesteps)  # C, D clean; F at t_v
    temb, e0 = time_embed(vp, t_groups, cfg.freq_dim)  # [B, 3, d], [B, 3, 6, d]
    ctx = text_embed(vp["text_embedding"], context, dtype)
    return x, temb, e0, ctx


def _video_head(params, x, temb, config):
    """Velocity of the future slots: head on F tokens -> [B, F_fut, H_lat, W_lat, C]."""
    s0 = config.tokens_per_frame + config.num_registers
    y = head(params["video_dit"]["head"], x[:, s0:], temb[:, 2:3], [(0, x.shape[1] - s0)],
             config.video.eps, _dtype(config))
    hp, wp = config.patch_grid
    pt = config.video.patch_size[0]
    return unpatchify(y, (config.num_future_frames // pt, hp, wp), config.video)


def _check_substrate(z, config):
    lh, lw = config.latent_hw
    want = (config.num_latent_frames, lh, lw, config.video.in_dim)
    if z.ndim != 5 or tuple(z.shape[1:]) != want:
        raise ValueError(f"z_substrate has shape {tuple(z.shape)}, expected [B, {', '.join(map(str, want))}]"
                         " (current latent frame followed by the future slots)")


def video_forward(params: dict, z_substrate: jax.Array, context: jax.Array, sigma_future, *,
                  config: ForeWAMConfig, with_head: bool = True, remat: bool = False) -> VideoOutput:
    """One video-DiT pass over [C, D, F].

    z_substrate [B, F_lat, H_lat, W_lat, C]: frame 0 is the clean current latent, frames 1.. the future
    slots at noise level sigma_future (scalar or [B]); context [B, T<=513, text_dim] from `build_context`.
    remat: `jax.checkpoint` each block (training: the backward recomputes one block at a time).
    """
    _check_substrate(z_substrate, config)
    cfg, dtype = config.video, _dtype(config)
    lay = token_layout(config)
    x, temb, e0, ctx = _embed_video(params, z_substrate, context, sigma_future, config)
    angles = rope_angles(jnp.asarray(lay.video_positions), cfg.head_dim, cfg.rope_theta)
    x, (k, v) = run_blocks(params["video_dit"]["blocks"], x, e0, lay.video_segments, angles, lay.video_mask,
                           ctx, cfg, dtype, remat=remat, attn_impl=config.attention,
                           unroll=config.layer_unroll, ctx_bias=context_bias(context, config))
    c, r = config.tokens_per_frame, config.num_registers
    vel = _video_head(params, x, temb, config) if with_head else None
    return VideoOutput(k=k, v=v, registers=x[:, c:c + r], velocity=vel)


# ---------------------------------------------------------------------------------------------
# Action stream


def _embed_actions(params, a_t, sigma, context, config):
    ap, dtype = params["action_dit"], _dtype(config)
    y = dense(ap["action_in"], a_t, dtype).astype(jnp.float32)
    t = flow.dit_timestep(_broadcast_sigma(sigma, a_t.shape[0]), config.num_train_timesteps)
    temb, e0 = time_embed(ap, t[:, None], config.action.freq_dim)  # [B, 1, da], [B, 1, 6, da]
    ctx = None if context is None else text_embed(ap["text_embedding"], context, dtype)
    return y, temb, e0, ctx


def action_context_kv(params: dict, context: jax.Array, *, config: ForeWAMConfig):
    """The action branch's cross-attention K/V of the context for every layer: [L, B, L_ctx, H, Dh]."""
    dtype = _dtype(config)
    ctx = text_embed(params["action_dit"]["text_embedding"], context, dtype)
    heads, eps = config.video.num_heads, config.action.eps
    return jax.vmap(lambda bp: cross_kv(bp["cross_attn"], ctx, heads, eps, dtype))(
        params["action_dit"]["blocks"])


def prefill(params: dict, z_substrate: jax.Array, context: jax.Array, *, config: ForeWAMConfig,
            sigma_future=1.0, remat: bool = False) -> tuple[KVCache, jax.Array]:
    """The one video pass of inference: clean current latent + noise future slots at sigma=1.

    Returns the Future-KV cache and the registers' last-layer hidden states [B, R, d].
    """
    out = video_forward(params, z_substrate, context, sigma_future, config=config, with_head=False, remat=remat)
    ctx_k, ctx_v = action_context_kv(params, context, config=config)
    return KVCache(k=out.k, v=out.v, ctx_k=ctx_k, ctx_v=ctx_v, ctx_bias=context_bias(context, config)), out.registers


def _action_block(bp, y, e0, keys_values, ck, cv, ctx_bias, angles, seg, config):
    """One action DiT block. y [B, A, da]; keys_values(k, v) -> (keys, values, extra) gives the
    self-attention's keys/values [B, S_keys + A, H, Dh] from the block's own k, v [B, A, H, Dh]
    (the video part of the cache first); extra is returned beside the block's output."""
    dtype, heads, eps = _dtype(config), config.video.num_heads, config.action.eps
    mod = block_modulation(bp, e0)
    q, k, v = self_qkv(bp, y, mod, seg, angles, heads, eps, dtype)
    keys, values, extra = keys_values(k, v)
    out = attention(q, keys, values, impl=config.attention)
    return block_post(bp, y, out, mod, seg, ck, cv, heads, eps, dtype, config.attention, ctx_bias), extra


def _action_video_keys(config: ForeWAMConfig, s_video: int) -> np.ndarray | None:
    """Indices of the S_video cached tokens the action queries read, or None for all of them
    (e.g. `base` routing reads C only)."""
    keys_idx = token_layout(config).action_video_keys
    return None if len(keys_idx) == s_video else keys_idx


def _action_inputs(params, a_t, sigma, config):
    lay = token_layout(config)
    y, temb, e0, _ = _embed_actions(params, a_t, sigma, None, config)
    angles = rope_angles(jnp.asarray(lay.action_positions), config.video.head_dim, config.video.rope_theta)
    return y, temb, e0, angles, ((0, a_t.shape[1]),)


def denoise_step(params: dict, kv: KVCache, a_t: jax.Array, sigma, *, config: ForeWAMConfig,
                 remat: bool = False) -> jax.Array:
    """Action velocity v(a_t, sigma) [B, H, action_dim], reading the cache layer by layer.

    a_t [B, H, action_dim]; sigma scalar or [B]. The context enters through kv.ctx_k/ctx_v.
    remat: `jax.checkpoint` each block (training).
    """
    dtype = _dtype(config)
    y, temb, e0, angles, seg = _action_inputs(params, a_t, sigma, config)
    keys_idx = _action_video_keys(config, kv.k.shape[2])

    def layer(y, xs):
        bp, vk, vv, ck, cv = xs
        if keys_idx is not None:
            vk, vv = vk[:, keys_idx], vv[:, keys_idx]
        concat = lambda k, v: (jnp.concatenate([vk.astype(dtype), k], 1), jnp.concatenate([vv.astype(dtype), v], 1),
                               None)
        return _action_block(bp, y, e0, concat, ck, cv, kv.ctx_bias, angles, seg, config)

    if remat:
        layer = jax.checkpoint(layer, prevent_cse=False)  # inside scan CSE cannot undo the remat
    y, _ = jax.lax.scan(layer, y, (params["action_dit"]["blocks"], kv.k, kv.v, kv.ctx_k, kv.ctx_v),
                        unroll=config.layer_unroll)
    return head(params["action_dit"]["head"], y, temb, seg, config.action.eps, dtype)


def action_kv_slots(kv: KVCache, horizon: int, *, config: ForeWAMConfig) -> tuple[tuple, tuple]:
    """Per-layer key and value buffers for `denoise_step_slots`: L arrays [B, S_keys + horizon, H, Dh]
    each, the video keys the actions read (all of S_video, or C under `base` routing) in the compute
    dtype, then `horizon` rows that every step overwrites with its own action keys and values."""
    dtype = _dtype(config)
    keys_idx = _action_video_keys(config, kv.k.shape[2])

    def slots(x):  # x [L, B, S_video, H, Dh]
        x = x if keys_idx is None else x[:, :, keys_idx]
        pad = jnp.zeros(x.shape[1:2] + (horizon,) + x.shape[3:], dtype)
        return tuple(jnp.concatenate([x[l].astype(dtype), pad], 1) for l in range(x.shape[0]))

    return slots(kv.k), slots(kv.v)


def denoise_step_slots(params: dict, kv: KVCache, k_slots: tuple, v_slots: tuple, a_t: jax.Array, sigma, *,
                       config: ForeWAMConfig) -> tuple[jax.Array, tuple, tuple]:
    """`denoise_step` reading per-layer buffers that already hold the video keys (`action_kv_slots`):
    each layer writes its action keys/values into the buffer's last rows instead of concatenating them
    to a copy of the video part. Carried through a loop, the buffers are updated in place, so a step
    moves only its own A rows. The layers run as a Python loop (unrolled; `layer_unroll` does not apply).

    Returns (velocity [B, H, action_dim], k_slots, v_slots)."""
    dtype = _dtype(config)
    y, temb, e0, angles, seg = _action_inputs(params, a_t, sigma, config)
    blocks = params["action_dit"]["blocks"]
    at = k_slots[0].shape[1] - a_t.shape[1]  # first action row
    new_k, new_v = [], []
    for l in range(len(k_slots)):
        def place(k, v, l=l):
            kb = jax.lax.dynamic_update_slice_in_dim(k_slots[l], k.astype(dtype), at, axis=1)
            vb = jax.lax.dynamic_update_slice_in_dim(v_slots[l], v.astype(dtype), at, axis=1)
            return kb, vb, (kb, vb)

        bp = jax.tree.map(lambda x, l=l: x[l], blocks)
        y, (kb, vb) = _action_block(bp, y, e0, place, kv.ctx_k[l], kv.ctx_v[l], kv.ctx_bias, angles, seg, config)
        new_k.append(kb)
        new_v.append(vb)
    return head(params["action_dit"]["head"], y, temb, seg, config.action.eps, dtype), tuple(new_k), tuple(new_v)


def denoise_actions(params: dict, kv: KVCache, noise: jax.Array, *, config: ForeWAMConfig,
                    num_steps: int | None = None) -> jax.Array:
    """Euler flow-matching integration from sigma=1 (noise [B, H, A]) to 0 in a `lax.scan`; the cache
    is an explicit input of every step and never recomputed. Returns actions [B, H, A].

    `config.action_kv_layout == "slots"`: the steps carry `action_kv_slots` buffers (`denoise_step_slots`)."""
    n = config.num_denoise_steps if num_steps is None else num_steps
    sig = jnp.asarray(flow.inference_sigmas(n, config.shift))

    if config.action_kv_layout == "slots":
        def step(carry, s):
            a, ks, vs = carry
            v, ks, vs = denoise_step_slots(params, kv, ks, vs, a, s[0], config=config)
            return (a + (s[1] - s[0]) * v.astype(a.dtype), ks, vs), None

        carry0 = (noise.astype(jnp.float32),) + action_kv_slots(kv, noise.shape[1], config=config)
        (a0, _, _), _ = jax.lax.scan(step, carry0, (sig[:-1], sig[1:]))
        return a0

    def step(a, s):
        s_now, s_next = s
        v = denoise_step(params, kv, a, s_now, config=config)
        return a + (s_next - s_now) * v.astype(a.dtype), None

    a0, _ = jax.lax.scan(step, noise.astype(jnp.float32), (sig[:-1], sig[1:]))
    return a0


def la_prediction(params: dict, registers: jax.Array, config: ForeWAMConfig) -> jax.Array:
    """g_psi(mean_pool(D)) -> [B, la_dim] (trained against the latent-action teacher's code)."""
    h = jnp.mean(registers.astype(jnp.float32), axis=1)
    p = params["la_head"]
    return dense(p["2"], jax.nn.silu(dense(p["0"], h, jnp.float32)), jnp.float32)


# ---------------------------------------------------------------------------------------------
# Reference: one joint pass over [C, D, F, A]


def joint_forward(params: dict, z_substrate: jax.Array, context: jax.Array, a_t: jax.Array, sigma_action,
                  *, config: ForeWAMConfig, sigma_future=1.0) -> JointOutput:
    """Video and action streams in one masked attention per layer (mixture-of-transformers form)."""
    _check_substrate(z_substrate, config)
    vc, dtype, heads = config.video, _dtype(config), config.video.num_heads
    lay = token_layout(config)
    x, temb_v, e0_v, ctx_v = _embed_video(params, z_substrate, context, sigma_future, config)
    y, temb_a, e0_a, ctx_a = _embed_actions(params, a_t, sigma_action, context, config)
    ang_v = rope_angles(jnp.asarray(lay.video_positions), vc.head_dim, vc.rope_theta)
    ang_a = rope_angles(jnp.asarray(lay.action_positions), vc.head_dim, vc.rope_theta)
    mask = jnp.asarray(lay.joint_mask)
    s, seg_a = x.shape[1], ((0, a_t.shape[1]),)
    bias = context_bias(context, config)

    def layer(carry, bps):
        x, y = carry
        vb, ab = bps
        mv, ma = block_modulation(vb, e0_v), block_modulation(ab, e0_a)
        qv, kv_, vv = self_qkv(vb, x, mv, lay.video_segments, ang_v, heads, vc.eps, dtype)
        qa, ka, va = self_qkv(ab, y, ma, seg_a, ang_a, heads, config.action.eps, dtype)
        out = attention(jnp.concatenate([qv, qa], 1), jnp.concatenate([kv_, ka], 1),
                        jnp.concatenate([vv, va], 1), mask, impl=config.attention)
        ck, cv = cross_kv(vb["cross_attn"], ctx_v, heads, vc.eps, dtype)
        x = block_post(vb, x, out[:, :s], mv, lay.video_segments, ck, cv, heads, vc.eps, dtype, config.attention,
                       bias)
        ck, cv = cross_kv(ab["cross_attn"], ctx_a, heads, config.action.eps, dtype)
        y = block_post(ab, y, out[:, s:], ma, seg_a, ck, cv, heads, config.action.eps, dtype, config.attention,
                       bias)
        return (x, y), None

    (x, y), _ = jax.lax.scan(layer, (x, y), (params["video_dit"]["blocks"], params["action_dit"]["blocks"]))
    act = head(params["action_dit"]["head"], y, temb_a, seg_a, config.action.eps, dtype)
    return JointOutput(act, _video_head(params, x, temb_v, config), x, y)

"""The public policy: `policy_fn(params, obs, rng) -> actions [B, H, 7]`, pure and jitted once.

obs (a dict):
  images        uint8 [B, 2, H, W, 3]   agentview and eye-in-hand views, concatenated side by side
  proprio       float [B, 8]            eef pos (3), axis-angle (3), gripper qpos (2)
  text_context  float [B, L, text_dim]  umT5 output of the instruction, L <= 512 (zero-padded here)

VAE-encode the current two-view frame -> one latent frame, append pure-noise future slots, prefill
once at sigma=1, then integrate the action flow with `denoise_actions` (10 Euler steps, 2 for Flash).
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp

from forewam_jax.config import ForeWAMConfig
from forewam_jax.model import build_context, denoise_actions, prefill

OBS_KEYS = ("images", "proprio", "text_context")


def validate_obs(obs, config: ForeWAMConfig) -> None:
    """Raise ValueError naming the key and the expected shape/dtype. Works on arrays or tracers."""
    if not isinstance(obs, dict):
        raise ValueError(f"obs must be a dict with keys {OBS_KEYS}, got {type(obs).__name__}")
    missing = [k for k in OBS_KEYS if k not in obs]
    if missing:
        raise ValueError(f"obs is missing key(s) {missing}; expected keys {OBS_KEYS}")
    h, w = config.image_size
    img = obs["images"]
    if img.ndim != 5 or tuple(img.shape[1:]) != (config.num_views, h, w, 3):
        raise ValueError(f"obs['images'] has shape {tuple(img.shape)}, expected [B, {config.num_views}, "
                         f"{h}, {w}, 3] for preset {config.name!r}")
    if img.dtype != jnp.uint8:
        raise ValueError(f"obs['images'] has dtype {img.dtype}, expected uint8 [B, {config.num_views}, {h}, {w}, 3]")
    b = img.shape[0]
    prop = obs["proprio"]
    if tuple(prop.shape) != (b, config.proprio_dim) or not jnp.issubdtype(prop.dtype, jnp.floating):
        raise ValueError(f"obs['proprio'] has shape {tuple(prop.shape)} and dtype {prop.dtype}, expected float "
                         f"[{b}, {config.proprio_dim}]")
    txt = obs["text_context"]
    if (txt.ndim != 3 or txt.shape[0] != b or txt.shape[2] != config.video.text_dim
            or txt.shape[1] > config.video.text_len or not jnp.issubdtype(txt.dtype, jnp.floating)):
        raise ValueError(f"obs['text_context'] has shape {tuple(txt.shape)} and dtype {txt.dtype}, expected float "
                         f"[{b}, L<={config.video.text_len}, {config.video.text_dim}]")


def images_to_frame(images: jax.Array) -> jax.Array:
    """uint8 [B, V, H, W, 3] -> one side-by-side frame in [-1, 1]: [B, 1, H, V*W, 3] float32."""
    b, v, h, w, c = images.shape
    x = images.astype(jnp.float32) / 127.5 - 1.0
    return x.transpose(0, 2, 1, 3, 4).reshape(b, 1, h, v * w, c)


def encode_current(params: dict, images: jax.Array, config: ForeWAMConfig) -> jax.Array:
    """Current two-view frame -> normalised latent [B, 1, H_lat, W_lat, 16]."""
    from forewam_jax.vae import encode

    return encode(params["vae"], config.vae, images_to_frame(images), dtype=jnp.dtype(config.dtype))


def policy_apply(params: dict, obs: dict, rng, *, config: ForeWAMConfig, num_steps: int) -> jax.Array:
    validate_obs(obs, config)
    z_cur = encode_current(params, obs["images"], config)
    b, _, lh, lw, c = z_cur.shape
    k_future, k_action = jax.random.split(rng)
    eps_f = jax.random.normal(k_future, (b, config.num_future_frames, lh, lw, c), jnp.float32)
    z_sub = jnp.concatenate([z_cur.astype(jnp.float32), eps_f], axis=1)
    ctx = build_context(params, obs["text_context"], obs["proprio"], config)
    kv, _ = prefill(params, z_sub, ctx, config=config, sigma_future=1.0)
    noise = jax.random.normal(k_action, (b, config.horizon, config.action_dim), jnp.float32)
    return denoise_actions(params, kv, noise, config=config, num_steps=num_steps)


def make_policy_fn(config: ForeWAMConfig, num_steps: int = 10, *, jit: bool = True) -> Callable:
    """Returns `policy_fn(params, obs, rng) -> actions [B, horizon, action_dim]` (float32).

    Jitted once per input shape: new observations of the same shape reuse the compiled program.
    """
    if num_steps < 1:
        raise ValueError(f"num_steps must be >= 1, got {num_steps}")

    def policy_fn(params, obs, rng):
        return policy_apply(params, obs, rng, config=config, num_steps=num_steps)

    return jax.jit(policy_fn) if jit else policy_fn

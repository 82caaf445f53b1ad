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
import numpy as np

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


def prefill_current(params: dict, z_cur: jax.Array, text_context: jax.Array, proprio: jax.Array, rng, *,
                    config: ForeWAMConfig):
    """The policy's one video prefill: the clean current latent z_cur [B, 1, h, w, c] and future slots
    drawn N(0, I) with ``rng`` at sigma=1. Returns (KVCache, context [B, L + 1, text_dim])."""
    b, _, lh, lw, c = z_cur.shape
    eps_f = jax.random.normal(rng, (b, config.num_future_frames, lh, lw, c), jnp.float32)
    z_sub = jnp.concatenate([z_cur.astype(jnp.float32), eps_f], axis=1)
    ctx = build_context(params, text_context, proprio, config)
    kv, _ = prefill(params, z_sub, ctx, config=config, sigma_future=1.0)
    return kv, ctx


def policy_apply(params: dict, obs: dict, rng, *, config: ForeWAMConfig, num_steps: int,
                 stochastic: bool = True) -> jax.Array:
    validate_obs(obs, config)
    z_cur = encode_current(params, obs["images"], config)
    b = z_cur.shape[0]
    k_future, k_action = jax.random.split(rng)
    kv, _ = prefill_current(params, z_cur, obs["text_context"], obs["proprio"], k_future, config=config)
    noise = jax.random.normal(k_action, (b, config.horizon, config.action_dim), jnp.float32)
    if not stochastic:  # a OneDP-D (deterministic) Flash generator maps zero noise (train/flash_stage.py)
        noise = jnp.zeros_like(noise)
    return denoise_actions(params, kv, noise, config=config, num_steps=num_steps)


def make_policy_fn(config: ForeWAMConfig, num_steps: int = 10, *, jit: bool = True,
                   stochastic: bool = True) -> Callable:
    """Returns `policy_fn(params, obs, rng) -> actions [B, horizon, action_dim]` (float32).

    The Flash policy is ``make_policy_fn(config, num_steps=2)`` with distilled params
    (``stochastic=False`` for a OneDP-D generator, which maps zero action noise).

    Jitted once per input shape: new observations of the same shape reuse the compiled program.
    """
    if num_steps < 1:
        raise ValueError(f"num_steps must be >= 1, got {num_steps}")

    def policy_fn(params, obs, rng):
        return policy_apply(params, obs, rng, config=config, num_steps=num_steps, stochastic=stochastic)

    return jax.jit(policy_fn) if jit else policy_fn


def batch_contexts(texts, known: dict, text_len: int, multiple: int = 16) -> np.ndarray:
    """The instructions' context rows as one zero-padded batch [B, L, text_dim], float32.

    L is the longest instruction in ``known`` (every embedding the policy holds, not only this
    batch's), rounded up to ``multiple`` rows and at most ``text_len``: batches of other instructions
    keep one shape, so the jitted policy compiles once (with a text cache, once per run). The extra
    zero rows change nothing: the model weighs padding rows as the reference's (`model.context_bias`).
    """
    from forewam_jax.text import pad_contexts

    rows = pad_contexts([known[t] for t in texts], text_len)
    longest = min(max(len(c) for c in known.values()), text_len)
    target = min(text_len, -(-longest // multiple) * multiple)
    return np.pad(rows, ((0, 0), (0, target - rows.shape[1]), (0, 0)))


class CheckpointPolicy:
    """A trained ForeWAM checkpoint as an evaluation policy (``evaluate.py --policy forewam:CKPT``).

    Called as ``policy(obs, ctx) -> actions [N, horizon, 7]`` with the env's observation dict
    (``agentview_image``, ``robot0_eye_in_hand_image`` uint8 [N, H, W, 3] in robosuite's orientation,
    as LIBERO datasets store them; ``proprio`` [N, 8]) and ``ctx.instructions`` / ``ctx.rng``. All
    worlds go through one jitted call. Instructions are embedded once each: from ``text_cache`` (a
    ``python -m forewam_jax.text embed`` file) when given, else with the labelled fallback encoder
    (NOT a language model; a warning says so) with its default seed, the one ``train.py``'s loader
    embeds with, so that a checkpoint sees the contexts it was trained on. The checkpoint's meta
    ``norm_stats`` (the loader's normalisation of actions and proprio) normalise the env's proprio
    and un-normalise the predicted actions, so the model sees inputs as in training.
    ``num_steps=None``: the checkpoint's meta ``flash.num_steps`` for a Flash (distilled) checkpoint
    (``python train.py --stage flash``), else ``config.num_denoise_steps`` (10).

    ``dtype``, ``attention``, ``layer_unroll``, ``action_kv_layout`` (None: the checkpoint's) run the
    same weights another way: ``dtype`` is the compute dtype of matmuls and attention ("bfloat16" for
    speed on a GPU; the actions then differ by bf16 rounding), the others are execution-only
    (config.EXECUTION_FIELDS; bench/NOTES.md has their speed). A set override shows in ``name``.
    """

    multi_task = True  # reads observations and per-world instructions only: worlds may mix tasks

    def __init__(self, ckpt_dir: str, num_steps: int | None = None, text_cache: str | None = None, *,
                 dtype: str | None = None, attention: str | None = None, layer_unroll: int | None = None,
                 action_kv_layout: str | None = None):
        import os
        import sys

        from forewam_jax.train.checkpoint import model_config_from_dict, restore_latest

        if not os.path.isdir(ckpt_dir):
            raise ValueError(f"checkpoint folder {ckpt_dir!r} does not exist")
        restored = restore_latest(ckpt_dir)
        if restored is None:
            raise ValueError(f"{ckpt_dir!r} holds no finished checkpoint")
        state, meta = restored
        overrides = {k: v for k, v in (("dtype", dtype), ("attention", attention), ("layer_unroll", layer_unroll),
                                       ("action_kv_layout", action_kv_layout)) if v is not None}
        if dtype is not None and dtype not in ("bfloat16", "float32"):
            raise ValueError(f"policy dtype must be bfloat16 or float32, got {dtype!r}")
        self.config = model_config_from_dict(meta["model_config"]).replace(**overrides)
        h, w = self.config.image_size
        if h != w:
            raise ValueError(f"checkpoint {ckpt_dir} expects {h}x{w} views; the env renders square images")
        self.image_size = h
        self.params = state.params
        flash = meta.get("flash") or {}
        if num_steps is None:
            num_steps = flash.get("num_steps", self.config.num_denoise_steps)
        self.num_steps = int(num_steps)
        self.fn = make_policy_fn(self.config, self.num_steps, stochastic=bool(flash.get("stochastic", True)))
        self.name = (f"forewam:{os.path.basename(os.path.normpath(ckpt_dir))}@{meta['step']}:{self.num_steps}steps"
                     + "".join(f":{k}={v}" for k, v in overrides.items()))
        self.norm_stats = meta.get("norm_stats")
        self._contexts: dict[str, np.ndarray] = {}
        self._encoder = None
        if text_cache:
            from forewam_jax.text import load_context_cache

            self._contexts, _ = load_context_cache(text_cache)
        else:
            print("[forewam] no --text-cache: instructions are embedded with the labelled fallback encoder "
                  "(random, NOT umT5)", file=sys.stderr)

    def _context(self, texts) -> "np.ndarray":
        from forewam_jax.text import TextEncoder

        missing = sorted({t for t in texts if t not in self._contexts})
        if missing:
            if self._encoder is None:
                self._encoder = TextEncoder.fallback(self.config.video.text_dim)
            for t, c in zip(missing, self._encoder.encode(missing)):
                self._contexts[t] = c
        return batch_contexts(texts, self._contexts, self.config.video.text_len)

    def __call__(self, obs, ctx):
        from forewam_jax.data.clips import normalize, unnormalize

        images = jnp.stack([jnp.asarray(obs["agentview_image"]), jnp.asarray(obs["robot0_eye_in_hand_image"])], 1)
        proprio = np.asarray(obs["proprio"], np.float32)
        ns = self.norm_stats
        if ns and "proprio" in ns:
            proprio = normalize(proprio, ns, "proprio", ns["mode"])
        batch = {"images": images, "proprio": jnp.asarray(proprio),
                 "text_context": jnp.asarray(self._context(ctx.instructions))}
        a = np.asarray(self.fn(self.params, batch, ctx.rng))
        if ns and "actions" in ns:
            a = unnormalize(a, ns, "actions", ns["mode"])
        return a


def load_checkpoint_policy(ckpt_dir: str, num_steps: int | None = None,
                           text_cache: str | None = None, **execution) -> CheckpointPolicy:
    """``forewam:CKPT`` of evaluate.py (see :class:`CheckpointPolicy`; ``execution``: its dtype,
    attention, layer_unroll and action_kv_layout overrides)."""
    return CheckpointPolicy(ckpt_dir, num_steps=num_steps, text_cache=text_cache, **execution)

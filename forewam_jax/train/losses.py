"""The ForeWAM objective (DESIGN.md §6) and `TrainConfig` with the paper's ablation presets.

    L = w_video * L_video + w_action * L_action + lambda_LA * L_LA

L_video : flow matching on the future slots only. z_sub = [z_cur (clean), (1-t_v) z_fut + t_v eps_v],
          one `video_forward` at sigma_future = t_v; target eps_v - z_fut; MSE over the future slots.
L_action: flow matching on the action chunk at t_a. The action DiT (`denoise_step`) reads K/V from
          action_kv="prefill": a second video pass with pure-noise future slots at sigma=1, exactly as at
                               inference, gradients flowing into the video DiT (end-to-end), or
          action_kv="shared":  the K/V of the noised L_video pass (one video pass fewer).
          `action_kv_grad=False` puts a stop-gradient on that K/V (the action loss then trains only the
          action DiT and the context projection it owns).
L_LA    : MSE(g_psi(mean-pool(last-layer registers)), teacher code) with the registers of the pass the
          action DiT reads (the sigma=1 prefill, or the noised pass under "shared"). The code is a
          stop-gradient target.

When neither the K/V the action tokens read nor the registers depend on the future slots (routing
"base": A reads C only, and C, D never read F) the sigma=1 prefill equals the noised pass on everything
used, so it is skipped (exact, not an approximation).
"""

from __future__ import annotations

import dataclasses
import json

import jax
import jax.numpy as jnp

from forewam_jax import flow
from forewam_jax.config import ROUTINGS, ForeWAMConfig
from forewam_jax.model import (KVCache, action_context_kv, build_context, context_bias, denoise_step,
                               la_prediction, prefill, video_forward)


REMAT_MODES = ("none", "passes", "blocks")


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Everything about training that is not the architecture. Presets: `train_preset(name)`."""

    name: str = "forewam"
    # Objective.
    routing: str | None = "seed"  # overrides ForeWAMConfig.routing (None: keep the model's)
    action_kv: str = "prefill"  # "prefill" | "shared"
    action_kv_grad: bool = True  # False: stop-gradient on the K/V the action DiT reads
    lambda_la: float = 1.0
    video_weight: float = 1.0
    action_weight: float = 1.0
    time_dist: str = "uniform"  # "uniform" (1000-step grid) | "logit_normal"; then shifted
    video_shift: float = 5.0
    action_shift: float = 5.0
    # Optimisation (optim.py).
    lr: float = 1e-4
    weight_decay: float = 0.01
    warmup_steps: int = 1000
    min_lr_ratio: float = 0.0  # cosine ends at lr * min_lr_ratio
    b1: float = 0.9
    b2: float = 0.999
    clip_norm: float = 1.0
    grad_accum: int = 1  # micro-batches per optimizer step (the batch is split along B)
    compute_dtype: str | None = None  # "bfloat16": bf16 matmuls, fp32 master weights; None: model's dtype
    remat: str = "none"  # "none" | "passes" (each of the three passes) | "blocks" (each DiT block); optim.py
    # Loop / checkpoints (loop.py).
    seed: int = 0
    log_every: int = 10
    ckpt_every: int = 1000
    max_to_keep: int = 3

    def __post_init__(self):
        if self.routing is not None and self.routing not in ROUTINGS:
            raise ValueError(f"routing={self.routing!r}: expected one of {sorted(ROUTINGS)} or None")
        if self.action_kv not in ("prefill", "shared"):
            raise ValueError(f"action_kv={self.action_kv!r}: expected 'prefill' or 'shared'")
        if self.time_dist not in ("uniform", "logit_normal"):
            raise ValueError(f"time_dist={self.time_dist!r}: expected 'uniform' or 'logit_normal'")
        if self.grad_accum < 1:
            raise ValueError(f"grad_accum must be >= 1, got {self.grad_accum}")
        if self.compute_dtype not in (None, "float32", "bfloat16"):
            raise ValueError(f"compute_dtype={self.compute_dtype!r}: expected None, 'float32' or 'bfloat16'")
        if self.lambda_la < 0:
            raise ValueError("lambda_la must be >= 0")
        if isinstance(self.remat, bool):  # checkpoints written before per-block remat stored a bool
            object.__setattr__(self, "remat", "passes" if self.remat else "none")
        if self.remat not in REMAT_MODES:
            raise ValueError(f"remat={self.remat!r}: expected one of {', '.join(REMAT_MODES)}")

    def replace(self, **kw) -> "TrainConfig":
        return dataclasses.replace(self, **kw)

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict) -> "TrainConfig":
        return cls(**d)

    def model_config(self, cfg: ForeWAMConfig) -> ForeWAMConfig:
        """The model config the objective runs with (routing and compute dtype applied; `for_training`)."""
        cfg = cfg.for_training()
        kw = {}
        if self.routing is not None and self.routing != cfg.routing:
            kw["routing"] = self.routing
        if self.compute_dtype is not None and self.compute_dtype != cfg.dtype:
            kw["dtype"] = self.compute_dtype
        return cfg.replace(**kw) if kw else cfg


# Paper Table 4. `base`: no Future-KV (actions read C only), no LA. `fkv_only`: Future-KV, no LA.
# `la_only`: LA on the registers, no Future-KV (routing "base": registers shape the shared video weights
# but the action tokens do not read D or F). `forewam`: both.
TRAIN_PRESETS = {
    "base": dict(routing="base", lambda_la=0.0),
    "fkv_only": dict(routing="seed", lambda_la=0.0),
    "la_only": dict(routing="base", lambda_la=1.0),
    "forewam": dict(routing="seed", lambda_la=1.0),
}


def train_preset(name: str, **overrides) -> TrainConfig:
    if name not in TRAIN_PRESETS:
        raise ValueError(f"unknown training preset {name!r}: expected one of {sorted(TRAIN_PRESETS)}")
    return TrainConfig(name=name, **{**TRAIN_PRESETS[name], **overrides})


# ---------------------------------------------------------------------------------------------


def _depends_on_future(routing: str) -> set[str]:
    """Groups whose last-layer hidden states (hence K/V from layer 2 on) depend on the future slots."""
    table, dep = ROUTINGS[routing], {"F"}
    changed = True
    while changed:
        changed = False
        for g in ("C", "D"):
            if g not in dep and any(k in dep for k in table[g]):
                dep.add(g)
                changed = True
    return dep


def prefill_needed(routing: str) -> bool:
    """False when the sigma=1 pass would equal the noised pass on the A-read K/V and the registers."""
    dep = _depends_on_future(routing)
    reads = set(ROUTINGS[routing]["A"]) - {"A"}
    return bool(reads & dep) or "D" in dep


def compute_params(params: dict, dtype) -> dict:
    """Matmul kernels cast to the compute dtype (bf16); norms, modulation, biases stay fp32. The master
    copy (the argument) is untouched, so gradients arrive in fp32."""
    if jnp.dtype(dtype) == jnp.float32:
        return params

    def cast(path, x):
        last = path[-1]
        name = getattr(last, "key", getattr(last, "name", None))
        return x.astype(dtype) if name == "kernel" and jnp.issubdtype(x.dtype, jnp.floating) else x

    return jax.tree_util.tree_map_with_path(cast, params)


def _maybe_remat(fn, remat: str):
    return jax.checkpoint(fn) if remat == "passes" else fn


def forewam_loss(params: dict, batch: dict, rng, *, config: ForeWAMConfig, train: TrainConfig):
    """The objective for one batch. Returns (loss, metrics).

    batch:
      z            [B, F_lat, Hl, Wl, 16]  clean latents of the 9-frame clip (current + future frames)
      text_context [B, L, text_dim]       umT5 rows (L <= text_len)
      proprio      [B, proprio_dim]
      actions      [B, H, action_dim]     normalised chunk
      la_code      [B, la_dim]            teacher code (needed when lambda_la > 0)
    """
    cfg = train.model_config(config)
    params = compute_params(params, jnp.dtype(cfg.dtype))
    z = batch["z"].astype(jnp.float32)
    actions = batch["actions"].astype(jnp.float32)
    b = z.shape[0]
    k_tv, k_ta, k_ev, k_ea, k_ef = jax.random.split(rng, 5)

    ctx = build_context(params, batch["text_context"], batch["proprio"], cfg)

    # Video: future slots at t_v, current frame clean.
    t_v = flow.sample_train_sigma(k_tv, (b,), train.video_shift, cfg.num_train_timesteps, train.time_dist)
    z_cur, z_fut = z[:, :1], z[:, 1:]
    eps_v = jax.random.normal(k_ev, z_fut.shape, jnp.float32)
    z_sub = jnp.concatenate([z_cur, flow.add_noise(z_fut, eps_v, t_v)], axis=1)
    blocks = train.remat == "blocks"
    vid = _maybe_remat(lambda p, zs, c, t: video_forward(p, zs, c, t, config=cfg, remat=blocks), train.remat)(
        params, z_sub, ctx, t_v)
    l_video = jnp.mean(jnp.square(vid.velocity.astype(jnp.float32) - flow.velocity_target(z_fut, eps_v)))

    # The K/V the action DiT reads.
    if train.action_kv == "prefill" and prefill_needed(cfg.routing):
        eps_f = jax.random.normal(k_ef, z_fut.shape, jnp.float32)
        z_pre = jnp.concatenate([z_cur, eps_f], axis=1)
        kv, regs = _maybe_remat(lambda p, zs, c: prefill(p, zs, c, config=cfg, sigma_future=1.0, remat=blocks),
                                train.remat)(params, z_pre, ctx)
    else:
        ck, cv = action_context_kv(params, ctx, config=cfg)
        kv, regs = KVCache(k=vid.k, v=vid.v, ctx_k=ck, ctx_v=cv, ctx_bias=context_bias(ctx, cfg)), vid.registers
    if not train.action_kv_grad:
        kv = kv.replace(k=jax.lax.stop_gradient(kv.k), v=jax.lax.stop_gradient(kv.v))

    # Action flow matching.
    t_a = flow.sample_train_sigma(k_ta, (b,), train.action_shift, cfg.num_train_timesteps, train.time_dist)
    eps_a = jax.random.normal(k_ea, actions.shape, jnp.float32)
    a_t = flow.add_noise(actions, eps_a, t_a)
    v_a = _maybe_remat(lambda p, kv, a, t: denoise_step(p, kv, a, t, config=cfg, remat=blocks), train.remat)(
        params, kv, a_t, t_a)
    l_action = jnp.mean(jnp.square(v_a.astype(jnp.float32) - flow.velocity_target(actions, eps_a)))

    loss = train.video_weight * l_video + train.action_weight * l_action
    metrics = {"loss_video": l_video, "loss_action": l_action, "t_v": jnp.mean(t_v), "t_a": jnp.mean(t_a)}
    if train.lambda_la > 0:
        if "la_code" not in batch:
            raise ValueError("lambda_la > 0 but the batch has no 'la_code' (teacher code [B, la_dim])")
        target = jax.lax.stop_gradient(batch["la_code"].astype(jnp.float32))
        l_la = jnp.mean(jnp.square(la_prediction(params, regs, cfg) - target))
        loss = loss + train.lambda_la * l_la
        metrics["loss_la"] = l_la
    metrics["loss"] = loss
    return loss, metrics

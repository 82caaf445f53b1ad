"""Optimisation: AdamW + warm-up/cosine schedule + global-norm clipping, frozen subtrees, and the jitted
train step with gradient accumulation.

- Schedule: linear warm-up 0 -> lr over `warmup_steps`, cosine to lr * min_lr_ratio at `total_steps`
  (optax.warmup_cosine_decay_schedule); counted in optimizer updates, not micro-batches.
- Clipping at global norm `clip_norm` (1.0) over the trainable leaves, before AdamW.
- Weight decay 0.01 on leaves with ndim >= 2 (matrices, conv kernels, modulation tables, registers);
  biases and norm scales are not decayed **(choice)**.
- Frozen: params["vae"] (the ForeWAM stage never trains the VAE) gets no update and no optimizer state.
- Gradient accumulation: the step's batch [B, ...] is split into `grad_accum` micro-batches of
  B / grad_accum, gradients are averaged in a `lax.scan` (one compiled program, one optimizer update per
  step, so the data-iterator position and the schedule count the same thing).
- bf16: params stay fp32 (master weights, optimizer state fp32); with compute_dtype="bfloat16" the loss
  casts the matmul kernels to bf16 (losses.compute_params) and the model runs matmuls/attention in bf16,
  norms/modulation/softmax statistics in fp32. Gradients arrive in fp32.
- Remat (TrainConfig.remat): "passes" puts `jax.checkpoint` around each of the three passes of the
  objective (noised video pass, sigma=1 prefill, action denoiser): the forward keeps only each pass's
  inputs/outputs and the backward recomputes one pass at a time, so peak activation memory is about
  that of the largest pass. "blocks" checkpoints the body of every DiT layer inside the model's
  `lax.scan` (video_dit.run_blocks, model.denoise_step): only each block's input is kept, the least
  activation memory, at the cost of one extra forward. Gradients are the same in every mode.
- Devices: `make_train_step(..., mesh=None)` is the single-device step; with a ("data", "fsdp") mesh
  (sharding.py) the same step is jitted with FSDP state shardings and a batch split over all devices.
"""

from __future__ import annotations

import functools

import flax.struct
import jax
import jax.numpy as jnp
import optax

from forewam_jax.config import ForeWAMConfig
from forewam_jax.train.losses import TrainConfig, forewam_loss

FROZEN = ("vae",)


@flax.struct.dataclass
class TrainState:
    step: jax.Array  # int32 scalar: optimizer updates done
    params: dict
    opt_state: optax.OptState
    rng: jax.Array  # raw uint32 key data [2]; the step's key is fold_in(rng, step)


def lr_schedule(train: TrainConfig, total_steps: int):
    warm = max(0, min(train.warmup_steps, total_steps - 1))
    return optax.warmup_cosine_decay_schedule(
        init_value=0.0, peak_value=train.lr, warmup_steps=warm, decay_steps=max(total_steps, warm + 1),
        end_value=train.lr * train.min_lr_ratio)


def _labels(params):
    return {k: jax.tree.map(lambda _: "frozen" if k in FROZEN else "train", v) for k, v in params.items()}


def _decay_mask(params):
    return jax.tree.map(lambda x: x.ndim >= 2, params)


def make_optimizer(train: TrainConfig, total_steps: int) -> optax.GradientTransformation:
    inner = optax.chain(
        optax.clip_by_global_norm(train.clip_norm),
        optax.adamw(lr_schedule(train, total_steps), b1=train.b1, b2=train.b2,
                    weight_decay=train.weight_decay, mask=_decay_mask),
    )
    return optax.multi_transform({"train": inner, "frozen": optax.set_to_zero()}, _labels)


def init_state(params: dict, optimizer, seed: int) -> TrainState:
    rng = jax.random.key_data(jax.random.key(seed))
    return TrainState(step=jnp.zeros((), jnp.int32), params=params, opt_state=optimizer.init(params), rng=rng)


def _split_micro(batch: dict, n: int) -> dict:
    def split(x):
        if x.shape[0] % n:
            raise ValueError(f"batch size {x.shape[0]} is not divisible by grad_accum={n}")
        return x.reshape(n, x.shape[0] // n, *x.shape[1:])

    return jax.tree.map(split, batch)


def _trainable_norm(tree) -> jax.Array:
    return optax.tree.norm({k: v for k, v in tree.items() if k not in FROZEN})


@functools.lru_cache(maxsize=16)
def make_train_step(config: ForeWAMConfig, train: TrainConfig, total_steps: int, mesh=None):
    """Jitted (state, batch) -> (state, metrics). Cached per (config, train, total_steps, mesh) so that
    repeated `train()` calls in one process (resume) reuse the compiled program.

    mesh: None = one device (arguments as placed by the caller). A `jax.sharding.Mesh` from
    `sharding.make_mesh`: the state's in and out shardings are `sharding.state_shardings` of the
    config's abstract state (so a stepped or restored state keeps one layout: one compilation), the
    batch is split along axis 0 over all devices, metrics come back replicated, and the micro-batches
    of gradient accumulation keep their batch axis split (`sharding.constrain_micro_batch`)."""
    optimizer = make_optimizer(train, total_steps)
    shardings = None
    if mesh is not None:
        from forewam_jax.train import sharding as shd
        from forewam_jax.train.checkpoint import abstract_state

        shardings = shd.state_shardings(abstract_state(config, train, total_steps), mesh)
    sched = lr_schedule(train, total_steps)
    grad_fn = jax.value_and_grad(functools.partial(forewam_loss, config=config, train=train), has_aux=True)

    def step(state: TrainState, batch: dict):
        rng = jax.random.fold_in(jax.random.wrap_key_data(state.rng), state.step)
        n = train.grad_accum
        if n == 1:
            (_, metrics), grads = grad_fn(state.params, batch, rng)
        else:
            micro = _split_micro(batch, n)
            if mesh is not None:
                micro = shd.constrain_micro_batch(micro, mesh)

            def body(acc, xs):
                i, mb = xs
                (_, m), g = grad_fn(state.params, mb, jax.random.fold_in(rng, i))
                if shardings is not None:  # accumulate in the parameters' (FSDP) layout
                    g = shd.constrain(g, shardings.params)
                return jax.tree.map(jnp.add, acc, (g, m)), None

            (_, m_shape), g_shape = jax.eval_shape(grad_fn, state.params, jax.tree.map(lambda x: x[0], micro), rng)
            zeros = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), (g_shape, m_shape))
            if shardings is not None:
                zeros = (shd.constrain(zeros[0], shardings.params), zeros[1])
            (grads, metrics), _ = jax.lax.scan(body, zeros, (jnp.arange(n), micro))
            grads = jax.tree.map(lambda g: g / n, grads)
            metrics = jax.tree.map(lambda m: m / n, metrics)
        gnorm = _trainable_norm(grads)
        updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        metrics = {**metrics, "grad_norm": gnorm, "lr": sched(state.step)}
        return TrainState(step=state.step + 1, params=params, opt_state=opt_state, rng=state.rng), metrics

    if mesh is None:
        return jax.jit(step), optimizer
    return jax.jit(step, in_shardings=(shardings, shd.batch_sharding(mesh)),
                   out_shardings=(shardings, shd.replicated(mesh))), optimizer

"""ForeWAM-Flash core: OneDP distillation of a flow-matching denoiser (DESIGN.md §7, docs/ONEDP.md).

Convention (flow.py): x_t = (1 - t) x0 + t eps, eps ~ N(0, I), velocity v = eps - x0, t in [0, 1]
(t = 1 is pure noise). Everything here is generic over a velocity function ``v_fn(x_t, t) -> v``
with ``t`` of shape ``(batch,)``; nothing depends on the action DiT, so the same code distils any
network (the tests use tiny MLPs and an analytic teacher).

Identities (derived in docs/ONEDP.md):
    E[eps | x_t] = x_t + (1 - t) v(x_t),    E[x0 | x_t] = x_t - t v(x_t),
    s(x_t) = grad log p_t(x_t) = -E[eps | x_t] / t = -(x_t + (1 - t) v) / t,
    s_fake - s_real = -(1 - t) / t * (v_fake - v_real).
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from forewam_jax import flow

VelocityFn = Callable[[jax.Array, jax.Array], jax.Array]

WEIGHTS = ("dmd", "x0", "kl")


def _bcast(t: jax.Array, x: jax.Array) -> jax.Array:
    """Broadcast per-sample ``t`` (shape ``(B,)`` or scalar) over the trailing axes of ``x``."""
    t = jnp.asarray(t, x.dtype)
    return t.reshape(t.shape + (1,) * (x.ndim - t.ndim))


# ------------------------------------------------------------------------------------------------
# 1. score <-> velocity
# ------------------------------------------------------------------------------------------------

def score_from_velocity(x_t: jax.Array, v: jax.Array, t) -> jax.Array:
    """Score of the marginal p_t from the (exact or learned) velocity: s = -(x_t + (1-t) v) / t."""
    tb = _bcast(t, x_t)
    return -(x_t + (1.0 - tb) * v) / tb


def velocity_from_score(x_t: jax.Array, s: jax.Array, t) -> jax.Array:
    """Inverse of :func:`score_from_velocity`: v = -(x_t + t s) / (1 - t) (undefined at t = 1)."""
    tb = _bcast(t, x_t)
    return -(x_t + tb * s) / (1.0 - tb)


def x0_from_velocity(x_t: jax.Array, v: jax.Array, t) -> jax.Array:
    """Posterior mean E[x0 | x_t] = x_t - t v."""
    return x_t - _bcast(t, x_t) * v


def eps_from_velocity(x_t: jax.Array, v: jax.Array, t) -> jax.Array:
    """Posterior mean E[eps | x_t] = x_t + (1 - t) v."""
    return x_t + (1.0 - _bcast(t, x_t)) * v


# ------------------------------------------------------------------------------------------------
# 2. generator (distribution-matching / KL) loss
# ------------------------------------------------------------------------------------------------

def sample_distill_t(rng, shape, t_min: float = 0.02, t_max: float = 0.98) -> jax.Array:
    """Noise levels for the KL gradient, uniform on [t_min, t_max] (the ends are ill-conditioned:
    the score blows up as t -> 0 and the score difference vanishes as t -> 1)."""
    return jax.random.uniform(rng, shape, jnp.float32, t_min, t_max)


def dmd_direction(x0_gen: jax.Array, t: jax.Array, eps: jax.Array, v_real_fn: VelocityFn,
                  v_fake_fn: VelocityFn, weight: str = "dmd", dmd_eps: float = 1e-6):
    """The (weighted) KL gradient with respect to the generator sample, as an array shaped like x0_gen.

    Noises x_t = (1-t) x0_gen + t eps and evaluates both velocity fields there (no gradient flows
    through them). Returns ``(grad_dir, aux)``; descending along ``grad_dir`` moves x0_gen toward the
    teacher's distribution. Weightings (see docs/ONEDP.md):

    * ``"kl"``  : w(t) = 1, the raw d KL/d x0 = (1-t)(s_fake - s_real) = -(1-t)^2/t (v_fake - v_real).
    * ``"x0"``  : w(t) = t^2/(1-t)^2, i.e. grad = x0_fake - x0_real = -t (v_fake - v_real).
    * ``"dmd"`` : the ``"x0"`` direction divided per sample by mean|x0_gen - x0_real| (stop-grad),
      as in DMD / OneDP; scale-free and the default.
    """
    if weight not in WEIGHTS:
        raise ValueError(f"unknown weight {weight!r} (one of {WEIGHTS})")
    x0 = jax.lax.stop_gradient(x0_gen)
    x_t = flow.add_noise(x0, eps, t)
    v_real = jax.lax.stop_gradient(v_real_fn(x_t, t))
    v_fake = jax.lax.stop_gradient(v_fake_fn(x_t, t))
    tb = _bcast(t, x0)
    dv = v_fake - v_real
    if weight == "kl":
        grad = -((1.0 - tb) ** 2 / tb) * dv
    else:
        grad = -tb * dv                                    # = x0_pred_fake - x0_pred_real
        if weight == "dmd":
            x0_real = x0_from_velocity(x_t, v_real, t)
            axes = tuple(range(1, x0.ndim))
            norm = jnp.mean(jnp.abs(x0 - x0_real), axis=axes, keepdims=True)
            grad = grad / (norm + dmd_eps)
    return grad, {"x_t": x_t, "v_real": v_real, "v_fake": v_fake}


def dmd_generator_loss(x0_gen: jax.Array, t: jax.Array, eps: jax.Array, v_real_fn: VelocityFn,
                       v_fake_fn: VelocityFn, weight: str = "dmd") -> jax.Array:
    """Surrogate 0.5 * ||x0_gen - sg(x0_gen - grad_dir)||^2 / B: its gradient wrt x0_gen is exactly
    grad_dir / B (the weighted KL gradient, averaged over the batch), so d/dtheta chains through the
    generator. The value itself is 0.5 mean_b ||grad_dir_b||^2 (a diagnostic, not a KL)."""
    grad, _ = dmd_direction(x0_gen, t, eps, v_real_fn, v_fake_fn, weight)
    target = jax.lax.stop_gradient(x0_gen - grad)
    return 0.5 * jnp.sum((x0_gen - target) ** 2) / x0_gen.shape[0]


# ------------------------------------------------------------------------------------------------
# 3. fake (auxiliary) velocity network
# ------------------------------------------------------------------------------------------------

def fake_velocity_loss(params_fake, x0_gen_sg: jax.Array, t: jax.Array, eps: jax.Array,
                       v_fn: Callable) -> jax.Array:
    """Flow matching of the fake network ``v_fn(params, x_t, t)`` on stop-gradient generator samples:
    mean || v_fn(params, x_t, t) - (eps - x0) ||^2 with x_t = (1-t) x0 + t eps."""
    x0 = jax.lax.stop_gradient(x0_gen_sg)
    x_t = flow.add_noise(x0, eps, t)
    pred = v_fn(params_fake, x_t, t)
    return jnp.mean((pred - flow.velocity_target(x0, eps)) ** 2)


# ------------------------------------------------------------------------------------------------
# 4. few-step generator
# ------------------------------------------------------------------------------------------------

def generate(v_gen_fn: VelocityFn, noise: jax.Array, num_steps: int = 2, shift: float = 1.0) -> jax.Array:
    """Euler integration of ``v_gen_fn`` from t = 1 (``noise``) to t = 0 on the shifted grid of
    flow.inference_sigmas; differentiable (G's parameters get the KL gradient through every step).

    OneDP-S: ``noise`` ~ N(0, I) (stochastic generator). OneDP-D: a fixed ``noise`` (e.g. zeros) so
    G is a deterministic map of its conditioning; the same losses apply (docs/ONEDP.md)."""
    sig = flow.inference_sigmas(num_steps, shift)           # static numpy grid, unrolled
    x = noise
    b = noise.shape[0]
    for i in range(num_steps):
        t = jnp.full((b,), sig[i], noise.dtype)
        x = x + (float(sig[i + 1]) - float(sig[i])) * v_gen_fn(x, t)
    return x


def generator_noise(rng, shape, stochastic: bool = True, dtype=jnp.float32) -> jax.Array:
    """Generator input: N(0, I) for OneDP-S, zeros for OneDP-D."""
    if stochastic:
        return jax.random.normal(rng, shape, dtype)
    return jnp.zeros(shape, dtype)


# ------------------------------------------------------------------------------------------------
# small helpers (tests / toys)
# ------------------------------------------------------------------------------------------------

def _time_features(t: jax.Array, n: int = 8) -> jax.Array:
    freqs = jnp.asarray(np.pi * np.arange(1, n + 1), jnp.float32)
    a = t[:, None] * freqs[None]
    return jnp.concatenate([t[:, None], jnp.sin(a), jnp.cos(a)], axis=-1)


def mlp_init(rng, dim: int, hidden: int = 64, depth: int = 2, n_freq: int = 8, zero_out: bool = True):
    """Params of :func:`mlp_velocity` for flat ``(B, dim)`` inputs. ``zero_out`` zeroes the last layer,
    so v = 0 at init (then ``generate`` is the identity noise -> sample)."""
    sizes = [dim + 1 + 2 * n_freq] + [hidden] * depth + [dim]
    keys = jax.random.split(rng, len(sizes) - 1)
    layers = []
    for i, (k, a, b) in enumerate(zip(keys, sizes[:-1], sizes[1:])):
        w = jax.random.normal(k, (a, b), jnp.float32) * np.sqrt(1.0 / a)
        if zero_out and i == len(sizes) - 2:
            w = jnp.zeros_like(w)
        layers.append({"w": w, "b": jnp.zeros((b,), jnp.float32)})
    return layers


def mlp_velocity(params, x_t: jax.Array, t: jax.Array) -> jax.Array:
    """Tiny time-conditioned MLP velocity field v(x_t, t) on ``(B, dim)`` inputs."""
    n_freq = (params[0]["w"].shape[0] - x_t.shape[-1] - 1) // 2
    h = jnp.concatenate([x_t, _time_features(t, n_freq)], axis=-1)
    for layer in params[:-1]:
        h = jax.nn.silu(h @ layer["w"] + layer["b"])
    return h @ params[-1]["w"] + params[-1]["b"]

"""Flow-matching schedule (WAN_SPEC.md §5).

x_sigma = (1 - sigma) x0 + sigma eps, velocity target v = eps - x0, the DiT is fed t = 1000 sigma,
sigmas are shifted with sigma' = s sigma / (1 + (s - 1) sigma) (shift 5.0), Euler steps from 1 to 0.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def shift_sigma(sigma, shift: float):
    return shift * sigma / (1.0 + (shift - 1.0) * sigma)


def inference_sigmas(num_steps: int, shift: float) -> np.ndarray:
    """num_steps + 1 shifted sigmas from 1.0 down to 0.0 (float32), for Euler integration."""
    if num_steps < 1:
        raise ValueError(f"num_steps must be >= 1, got {num_steps}")
    base = np.linspace(1.0, 0.0, num_steps + 1)
    return shift_sigma(base, shift).astype(np.float32)


def sample_train_sigma(rng, shape, shift: float, num_train_timesteps: int = 1000,
                       distribution: str = "uniform") -> jax.Array:
    """Training noise levels: u ~ uniform (or logit-normal) on the 1000-step grid, then shifted."""
    if distribution == "uniform":
        u = jax.random.randint(rng, shape, 1, num_train_timesteps + 1) / num_train_timesteps
    elif distribution == "logit_normal":
        u = jax.nn.sigmoid(jax.random.normal(rng, shape))
    else:
        raise ValueError(f"unknown timestep distribution {distribution!r} (uniform, logit_normal)")
    return shift_sigma(u.astype(jnp.float32), shift)


def add_noise(x0: jax.Array, eps: jax.Array, sigma: jax.Array) -> jax.Array:
    """x_sigma = (1 - sigma) x0 + sigma eps; sigma broadcast over trailing axes of x0."""
    s = sigma.reshape(sigma.shape + (1,) * (x0.ndim - sigma.ndim))
    return (1.0 - s) * x0 + s * eps


def velocity_target(x0: jax.Array, eps: jax.Array) -> jax.Array:
    return eps - x0


def dit_timestep(sigma, num_train_timesteps: int = 1000):
    """The DiT's time input for noise level sigma (kept fractional, not truncated)."""
    return sigma * num_train_timesteps

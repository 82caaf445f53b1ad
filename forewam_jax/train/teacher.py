"""Latent-action teacher (DESIGN.md §6): our stand-in for the paper's frozen LaWM encoder.

Inverse dynamics: (z_t, z_t32) -> 32-d code, quantised by FSQ (finite scalar quantisation, Mentzer
et al. 2023) with a straight-through gradient. Forward model: (z_t, code) -> prediction of z_t32.
Loss = MSE(forward prediction, z_t32). After training the encoder is frozen and `teacher_code`
gives the stop-gradient target of ForeWAM's LA loss.

Inputs are single VAE latent frames [B, Hl, Wl, 16] (a leading singleton frame axis
[B, 1, Hl, Wl, 16] is accepted). z_t is the encoding of frame t alone, which for the causal Wan VAE
is exactly latent frame 0 of the training clip; z_t32 is the encoding of frame t+32 alone.

FSQ **(choice)**: every code dimension has L = `levels` (default 5, odd) values
{-1, -1/2, 0, 1/2, 1}: h -> tanh(h) * (L-1)/2 * (1 - 1e-3), rounded to the nearest integer (straight-
through), divided by (L-1)/2. 32 dims x 5 levels = 5^32 codes (~74 bits), no codebook, no collapse
losses. Odd L keeps 0 on the grid and the grid symmetric.

Networks (pure JAX over a spec tree, see layers.materialize):
  encoder:  concat(z_t, z_t32 - z_t) [.., 32ch] -> n_down x (3x3 conv stride 2, SiLU) -> mean pool
            -> MLP -> code_dim -> FSQ
  forward:  concat(z_t, Linear(code) broadcast over the grid) -> 3x3 conv
            -> n_res x residual(FiLM(code), conv, SiLU, conv) -> 3x3 conv (zero-initialised) -> delta;
            prediction = z_t + delta (residual: the "copy" baseline is the starting point).
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from forewam_jax.layers import dense, dense_spec, materialize


@dataclasses.dataclass(frozen=True)
class TeacherConfig:
    latent_channels: int = 16
    code_dim: int = 32
    levels: int = 5  # FSQ levels per dimension (odd)
    width: int = 64  # conv channels
    n_down: int = 2  # stride-2 convs of the encoder
    n_res: int = 2  # FiLM residual blocks of the forward model
    lr: float = 3e-4

    def __post_init__(self):
        if self.levels < 2 or self.levels % 2 == 0:
            raise ValueError(f"FSQ levels must be odd and >= 3, got {self.levels}")

    def replace(self, **kw) -> "TeacherConfig":
        return dataclasses.replace(self, **kw)


def _conv_spec(k: int, cin: int, cout: int) -> dict:
    return {"kernel": ("normal", (k, k, cin, cout), math.sqrt(2.0 / (k * k * cin))), "bias": ("zeros", (cout,))}


def teacher_spec(cfg: TeacherConfig) -> dict:
    c, w = cfg.latent_channels, cfg.width
    enc = {"conv_in": _conv_spec(3, 2 * c, w)}
    for i in range(cfg.n_down):
        enc[f"down{i}"] = _conv_spec(3, w, w)
    enc["mlp0"] = dense_spec(w, 2 * w)
    enc["mlp1"] = dense_spec(2 * w, cfg.code_dim)
    fwd = {"code_in": dense_spec(cfg.code_dim, w), "conv_in": _conv_spec(3, c + w, w), "conv_out": _conv_spec(3, w, c)}
    for i in range(cfg.n_res):
        fwd[f"res{i}"] = {"film": dense_spec(cfg.code_dim, 2 * w), "conv0": _conv_spec(3, w, w),
                          "conv1": _conv_spec(3, w, w)}
    return {"encoder": enc, "forward": fwd}


@functools.partial(jax.jit, static_argnums=0)
def init_teacher(cfg: TeacherConfig, rng) -> dict:
    p = materialize(teacher_spec(cfg), rng)
    # Zero the last conv: the forward model starts as the copy baseline z_t32 ~ z_t.
    p["forward"]["conv_out"]["kernel"] = jnp.zeros_like(p["forward"]["conv_out"]["kernel"])
    return p


def _conv(p: dict, x: jax.Array, stride: int = 1) -> jax.Array:
    """NHWC 'SAME' conv: x [B, H, W, Cin] -> [B, H', W', Cout]."""
    y = jax.lax.conv_general_dilated(x, p["kernel"], (stride, stride), "SAME",
                                     dimension_numbers=("NHWC", "HWIO", "NHWC"))
    return y + p["bias"]


def _frame(z: jax.Array) -> jax.Array:
    if z.ndim == 5:
        if z.shape[1] != 1:
            raise ValueError(f"teacher latent has {z.shape[1]} frames; expected one frame [B, (1,) Hl, Wl, C]")
        z = z[:, 0]
    if z.ndim != 4:
        raise ValueError(f"teacher latent has shape {tuple(z.shape)}; expected [B, Hl, Wl, C]")
    return z.astype(jnp.float32)


# ---------------------------------------------------------------------------------------------
# FSQ


def fsq(h: jax.Array, levels: int) -> jax.Array:
    """Finite scalar quantisation with straight-through gradient.

    h [..., D] unbounded -> codes [..., D] on the grid {-1, ..., 1} with `levels` values per dimension.
    Forward value: the grid point; gradient: that of the bounded tanh(h) (identity through rounding).
    """
    half = (levels - 1) / 2
    bounded = jnp.tanh(h) * half * (1.0 - 1e-3)
    rounded = bounded + jax.lax.stop_gradient(jnp.round(bounded) - bounded)
    return rounded / half


def fsq_indices(codes: jax.Array, levels: int) -> jax.Array:
    """Grid codes [..., D] in [-1, 1] -> integer levels [..., D] in 0..levels-1."""
    half = (levels - 1) / 2
    return jnp.round(codes * half + half).astype(jnp.int32)


# ---------------------------------------------------------------------------------------------
# Networks


def encode_action(params: dict, z_t: jax.Array, z_t32: jax.Array, cfg: TeacherConfig) -> jax.Array:
    """Inverse dynamics: z_t, z_t32 [B, Hl, Wl, C] -> quantised code [B, code_dim] (straight-through)."""
    z_t, z_t32 = _frame(z_t), _frame(z_t32)
    p = params["encoder"]
    x = jax.nn.silu(_conv(p["conv_in"], jnp.concatenate([z_t, z_t32 - z_t], -1)))
    for i in range(cfg.n_down):
        x = jax.nn.silu(_conv(p[f"down{i}"], x, stride=2))
    h = jnp.mean(x, axis=(1, 2))
    h = dense(p["mlp1"], jax.nn.silu(dense(p["mlp0"], h, jnp.float32)), jnp.float32)
    return fsq(h, cfg.levels)


def forward_model(params: dict, z_t: jax.Array, code: jax.Array, cfg: TeacherConfig) -> jax.Array:
    """Predict z_t32 [B, Hl, Wl, C] from z_t [B, Hl, Wl, C] and code [B, code_dim]."""
    z_t = _frame(z_t)
    p = params["forward"]
    b, h, w, _ = z_t.shape
    c = jnp.broadcast_to(dense(p["code_in"], code, jnp.float32)[:, None, None], (b, h, w, p["code_in"]["bias"].shape[0]))
    x = _conv(p["conv_in"], jnp.concatenate([z_t, c], -1))
    for i in range(cfg.n_res):
        rp = p[f"res{i}"]
        scale, shift = jnp.split(dense(rp["film"], code, jnp.float32), 2, axis=-1)
        h = x * (1.0 + scale[:, None, None]) + shift[:, None, None]
        h = _conv(rp["conv1"], jax.nn.silu(_conv(rp["conv0"], jax.nn.silu(h))))
        x = x + h
    return z_t + _conv(p["conv_out"], jax.nn.silu(x))


def teacher_loss(params: dict, z_t: jax.Array, z_t32: jax.Array, cfg: TeacherConfig):
    """MSE of the forward prediction of z_t32. Returns (loss, metrics); metrics['copy_mse'] is the
    baseline of predicting no change."""
    code = encode_action(params, z_t, z_t32, cfg)
    pred = forward_model(params, z_t, code, cfg)
    tgt = _frame(z_t32)
    loss = jnp.mean(jnp.square(pred - tgt))
    copy = jnp.mean(jnp.square(_frame(z_t) - tgt))
    return loss, {"teacher_mse": loss, "copy_mse": copy, "code_abs": jnp.mean(jnp.abs(code))}


def teacher_code(params: dict, z_t: jax.Array, z_t32: jax.Array, cfg: TeacherConfig | None = None) -> jax.Array:
    """The frozen LA target: [B, code_dim] on the FSQ grid, no gradient into anything."""
    cfg = TeacherConfig() if cfg is None else cfg
    params = jax.lax.stop_gradient(params)
    return jax.lax.stop_gradient(encode_action(params, z_t, z_t32, cfg))


# ---------------------------------------------------------------------------------------------
# Training (stage "teacher")


def make_teacher_step(cfg: TeacherConfig, optimizer):
    """Jitted (params, opt_state, z_t, z_t32) -> (params, opt_state, metrics)."""

    @jax.jit
    def step(params, opt_state, z_t, z_t32):
        (_, metrics), grads = jax.value_and_grad(teacher_loss, has_aux=True)(params, z_t, z_t32, cfg)
        updates, opt_state = optimizer.update(grads, opt_state, params)
        params = jax.tree.map(lambda p, u: p + u, params, updates)
        return params, opt_state, metrics

    return step


def fit_teacher(cfg: TeacherConfig, batches, steps: int, *, seed: int = 0, params: dict | None = None,
                log_every: int = 0, print_fn=print):
    """Train the teacher for `steps` on an iterator of (z_t, z_t32) pairs. Returns (params, history)."""
    import optax

    params = init_teacher(cfg, jax.random.key(seed)) if params is None else params
    opt = optax.chain(optax.clip_by_global_norm(1.0), optax.adamw(cfg.lr, weight_decay=0.0))
    opt_state = opt.init(params)
    step = make_teacher_step(cfg, opt)
    history = []
    for i in range(steps):
        z_t, z_t32 = next(batches)
        params, opt_state, m = step(params, opt_state, z_t, z_t32)
        m = {k: float(v) for k, v in m.items()}
        history.append(m)
        if log_every and (i + 1) % log_every == 0:
            print_fn(f"teacher step {i + 1}/{steps} mse {m['teacher_mse']:.4f} (copy {m['copy_mse']:.4f})")
    return params, history


def code_grid_ok(codes, levels: int) -> bool:
    """True if every code value lies on the FSQ grid (test helper)."""
    c = np.asarray(codes) * (levels - 1) / 2
    return bool(np.all(np.abs(c - np.round(c)) < 1e-5) and np.all(np.abs(c) <= (levels - 1) / 2 + 1e-6))

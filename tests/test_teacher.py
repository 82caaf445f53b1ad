"""Latent-action teacher: FSQ grid and straight-through gradients, teacher training, frozen code."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from forewam_jax.train.teacher import (TeacherConfig, code_grid_ok, fit_teacher, fsq, fsq_indices,
                                       init_teacher, teacher_code, teacher_loss)

TCFG = TeacherConfig(width=32, n_down=2, n_res=1, lr=3e-3)
HL, WL = 4, 8  # tiny preset latent grid


def test_fsq_grid_and_straight_through():
    h = jax.random.normal(jax.random.key(0), (64, 32)) * 3
    for levels in (3, 5, 7):
        q = fsq(h, levels)
        assert code_grid_ok(q, levels)
        idx = fsq_indices(q, levels)
        assert int(idx.min()) >= 0 and int(idx.max()) <= levels - 1
        assert len(np.unique(np.asarray(idx))) == levels  # every level is reachable
    g = jax.grad(lambda x: jnp.sum(fsq(x, 5) * jnp.arange(32.0)))(h)
    assert np.isfinite(np.asarray(g)).all() and float(jnp.max(jnp.abs(g))) > 0
    # Straight-through: the gradient is that of the bounded (tanh) pre-quantisation value.
    want = jax.grad(lambda x: jnp.sum(jnp.tanh(x) * 2 * (1 - 1e-3) / 2 * jnp.arange(32.0)))(h)
    np.testing.assert_allclose(g, want, rtol=1e-6, atol=1e-7)
    with pytest.raises(ValueError, match="odd"):
        TeacherConfig(levels=4)


def _pairs(seed=0, b=8):
    """z_t32 = 0.5 z_t + a per-example channel offset: the offset is unpredictable from z_t alone,
    predictable given a code."""
    r = np.random.default_rng(seed)
    while True:
        zt = r.normal(size=(b, HL, WL, 16)).astype(np.float32)
        off = r.uniform(-1, 1, size=(b, 1, 1, 16)).astype(np.float32)
        yield jnp.asarray(zt), jnp.asarray(0.5 * zt + off)


def test_teacher_training_reduces_loss():
    params, hist = fit_teacher(TCFG, _pairs(), 150, seed=0)
    first, last = hist[0]["teacher_mse"], np.mean([h["teacher_mse"] for h in hist[-10:]])
    copy = np.mean([h["copy_mse"] for h in hist[-10:]])
    assert last < 0.75 * first and last < 0.8 * copy, (first, last, copy)  # beats the no-change baseline
    zt, z32 = next(_pairs(seed=9))
    code = teacher_code(params, zt, z32, TCFG)
    assert code.shape == (8, 32) and code_grid_ok(code, TCFG.levels)
    # Frozen target: no gradient into the teacher or its inputs.
    g = jax.grad(lambda p, a: jnp.sum(teacher_code(p, a, z32, TCFG)), argnums=(0, 1))(params, zt)
    assert max(float(jnp.max(jnp.abs(x))) for x in jax.tree.leaves(g)) == 0.0


def test_teacher_loss_shapes_and_5d_input():
    params = init_teacher(TCFG, jax.random.key(0))
    zt, z32 = next(_pairs(b=2))
    l4, m = teacher_loss(params, zt, z32, TCFG)
    l5, _ = teacher_loss(params, zt[:, None], z32[:, None], TCFG)
    np.testing.assert_allclose(l4, l5)
    np.testing.assert_allclose(l4, m["copy_mse"], rtol=1e-6)  # zero-initialised output conv: copy baseline

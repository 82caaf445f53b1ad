"""ForeWAM-Flash (OneDP) core on CPU toys: score/velocity identities against analytic Gaussian scores,
and a distillation run that moves a 2-step generator onto an analytic 2-D mixture teacher."""

import time

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from forewam_jax import flash, flow


# ---- analytic isotropic Gaussian mixture: x0 ~ sum_k pi_k N(mu_k, s_k^2 I) --------------------------

def _mixture_terms(x_t, t, mus, stds, logits):
    """Per-component posterior weights and marginal variances of p_t (x_t: (B, D), t: (B,))."""
    tb = t[:, None, None]
    mean = (1.0 - tb) * mus[None]                                    # (B, K, D)
    var = (1.0 - tb) ** 2 * stds[None, :, None] ** 2 + tb ** 2       # (B, K, 1)
    d = x_t.shape[-1]
    logp = (jax.nn.log_softmax(logits)[None]
            - 0.5 * jnp.sum((x_t[:, None] - mean) ** 2 / var, -1) - 0.5 * d * jnp.log(2 * jnp.pi * var[..., 0]))
    return mean, var, logp


def mixture_logpdf(x_t, t, mus, stds, logits):
    _, _, logp = _mixture_terms(x_t, t, mus, stds, logits)
    return jax.scipy.special.logsumexp(logp, axis=-1)


def mixture_velocity(x_t, t, mus, stds, logits):
    """Exact v(x_t) = E[eps - x0 | x_t] via Gaussian conditioning within each component + posterior weights."""
    mean, var, logp = _mixture_terms(x_t, t, mus, stds, logits)
    r = jax.nn.softmax(logp, axis=-1)[..., None]                      # (B, K, 1)
    tb = t[:, None, None]
    resid = x_t[:, None] - mean
    e_eps = tb / var * resid                                          # Cov(eps, x_t) = t I
    e_x0 = mus[None] + (1.0 - tb) * stds[None, :, None] ** 2 / var * resid
    return jnp.sum(r * (e_eps - e_x0), axis=1)


def analytic_score(x_t, t, mus, stds, logits):
    """grad_x log p_t by autodiff of the closed-form density (independent of the velocity formula)."""
    return jax.vmap(jax.grad(lambda x, tt: mixture_logpdf(x[None], tt[None], mus, stds, logits)[0]))(x_t, t)


def sample_mixture(rng, n, mus, stds, logits):
    k1, k2 = jax.random.split(rng)
    k = jax.random.categorical(k1, logits, shape=(n,))
    return mus[k] + stds[k][:, None] * jax.random.normal(k2, (n, mus.shape[1]))


def energy_distance(x, y):
    def md(a, b):
        return jnp.mean(jnp.sqrt(jnp.sum((a[:, None] - b[None]) ** 2, -1) + 1e-12))
    return 2 * md(x, y) - md(x, x) - md(y, y)


# ---- (a) score <-> velocity --------------------------------------------------------------------

@pytest.mark.parametrize("dim", [1, 2])
def test_score_from_exact_gaussian_velocity(dim):
    rng = np.random.default_rng(0)
    mus = jnp.asarray(rng.normal(size=(1, dim)) * 2, jnp.float32)
    stds = jnp.asarray([0.7], jnp.float32)
    logits = jnp.zeros((1,), jnp.float32)
    x_t = jnp.asarray(rng.normal(size=(64, dim)) * 2, jnp.float32)
    t = jnp.asarray(rng.uniform(0.05, 0.95, size=(64,)), jnp.float32)
    v = mixture_velocity(x_t, t, mus, stds, logits)
    # single Gaussian, also in closed form: p_t = N((1-t) mu, ((1-t)^2 s^2 + t^2) I)
    var = ((1 - t) ** 2 * stds[0] ** 2 + t ** 2)[:, None]
    closed = -(x_t - (1 - t)[:, None] * mus[0]) / var
    s = flash.score_from_velocity(x_t, v, t)
    np.testing.assert_allclose(s, closed, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(s, analytic_score(x_t, t, mus, stds, logits), rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(flash.velocity_from_score(x_t, s, t), v, rtol=1e-4, atol=1e-4)


def test_score_from_exact_mixture_velocity_and_posterior_means():
    mus = jnp.asarray([[-2.0, 0.0], [2.0, 1.0], [0.0, -2.0]], jnp.float32)
    stds = jnp.asarray([0.3, 0.5, 0.4], jnp.float32)
    logits = jnp.log(jnp.asarray([0.2, 0.5, 0.3], jnp.float32))
    rng = jax.random.PRNGKey(1)
    k1, k2, k3 = jax.random.split(rng, 3)
    x0 = sample_mixture(k1, 128, mus, stds, logits)
    eps = jax.random.normal(k2, x0.shape)
    t = jax.random.uniform(k3, (128,), minval=0.05, maxval=0.95)
    x_t = flow.add_noise(x0, eps, t)
    v = mixture_velocity(x_t, t, mus, stds, logits)
    s = flash.score_from_velocity(x_t, v, t)
    np.testing.assert_allclose(s, analytic_score(x_t, t, mus, stds, logits), rtol=2e-4, atol=2e-4)
    # x_t = (1-t) E[x0|x_t] + t E[eps|x_t] and v = E[eps] - E[x0]
    e0, ee = flash.x0_from_velocity(x_t, v, t), flash.eps_from_velocity(x_t, v, t)
    np.testing.assert_allclose((1 - t)[:, None] * e0 + t[:, None] * ee, x_t, atol=1e-5)
    np.testing.assert_allclose(ee - e0, v, atol=1e-5)
    # score difference identity
    v2 = v + 0.3
    np.testing.assert_allclose(flash.score_from_velocity(x_t, v2, t) - s,
                               -((1 - t) / t)[:, None] * 0.3 * jnp.ones_like(v), rtol=1e-4, atol=1e-4)


# ---- loss plumbing ---------------------------------------------------------------------------

@pytest.mark.parametrize("weight", flash.WEIGHTS)
def test_generator_loss_gradient_is_kl_direction(weight):
    x0 = jax.random.normal(jax.random.PRNGKey(0), (8, 2))
    eps = jax.random.normal(jax.random.PRNGKey(1), (8, 2))
    t = jnp.linspace(0.1, 0.9, 8)
    v_real = lambda x, tt: -x
    v_fake = lambda x, tt: 0.5 * x + 1.0
    g = jax.grad(flash.dmd_generator_loss)(x0, t, eps, v_real, v_fake, weight)
    x_t = flow.add_noise(x0, eps, t)
    ds = flash.score_from_velocity(x_t, v_fake(x_t, t), t) - flash.score_from_velocity(x_t, v_real(x_t, t), t)
    kl = (1 - t)[:, None] * ds                                # dKL/dx0 with w(t) = 1
    if weight == "kl":
        expect = kl
    else:
        expect = (t ** 2 / (1 - t) ** 2)[:, None] * kl
        if weight == "dmd":
            x0r = flash.x0_from_velocity(x_t, v_real(x_t, t), t)
            expect = expect / (jnp.mean(jnp.abs(x0 - x0r), -1, keepdims=True) + 1e-6)
    np.testing.assert_allclose(g * 8, expect, rtol=1e-4, atol=1e-5)


def test_generate_matches_euler_and_is_identity_at_zero_velocity():
    noise = jax.random.normal(jax.random.PRNGKey(0), (4, 3))
    np.testing.assert_allclose(flash.generate(lambda x, t: jnp.zeros_like(x), noise, 2, 5.0), noise)
    # v = eps - x0 with x0 = c: exact straight line, any grid lands on c
    c = jnp.asarray([1.0, -2.0, 0.5])
    v = lambda x, t: (x - c) / t[:, None]
    np.testing.assert_allclose(flash.generate(v, noise, 2, 5.0), jnp.broadcast_to(c, noise.shape), atol=1e-5)
    np.testing.assert_allclose(flash.generate(v, noise, 1, 1.0), jnp.broadcast_to(c, noise.shape), atol=1e-5)
    assert float(jnp.abs(flash.generator_noise(None, (2, 3), stochastic=False)).max()) == 0.0


def test_fake_velocity_loss_zero_for_exact_field():
    x0 = jnp.full((16, 2), 1.5)
    eps = jax.random.normal(jax.random.PRNGKey(0), (16, 2))
    t = jnp.linspace(0.1, 0.9, 16)
    exact = lambda p, x, tt: (x - 1.5) / tt[:, None]          # point mass at 1.5: v = (x_t - x0)/t
    assert float(flash.fake_velocity_loss(None, x0, t, eps, exact)) < 1e-8
    params = flash.mlp_init(jax.random.PRNGKey(0), 2, zero_out=False)
    g = jax.grad(flash.fake_velocity_loss)(params, x0, t, eps, flash.mlp_velocity)
    assert all(bool(jnp.all(jnp.isfinite(l["w"]))) for l in g)


# ---- (b) distillation on a 2-D mixture ---------------------------------------------------------

def test_onedp_distillation_moves_generator_to_mixture():
    t0 = time.time()
    mus = jnp.asarray([[-1.5, -1.5], [-1.5, 1.5], [1.5, -1.5], [1.5, 1.5]], jnp.float32)
    stds = jnp.full((4,), 0.3, jnp.float32)
    logits = jnp.zeros((4,), jnp.float32)
    teacher = lambda x, t: mixture_velocity(x, t, mus, stds, logits)
    dim, batch, shift = 2, 256, 1.0

    gen = flash.mlp_init(jax.random.PRNGKey(10), dim, hidden=64)          # v = 0: G(noise) = noise
    fake = flash.mlp_init(jax.random.PRNGKey(11), dim, hidden=64, zero_out=False)
    opt_g, opt_f = optax.adam(3e-4), optax.adam(2e-3)                  # OneDP: generator lr << fake lr
    sg, sf = opt_g.init(gen), opt_f.init(fake)

    def sample(gp, noise):
        return flash.generate(lambda x, t: flash.mlp_velocity(gp, x, t), noise, 2, shift)

    def fake_step(carry, key):
        gp, fp, sf = carry
        k1, k2, k3 = jax.random.split(key, 3)
        x0 = jax.lax.stop_gradient(sample(gp, jax.random.normal(k1, (batch, dim))))
        t = jax.random.uniform(k2, (batch,))
        loss, g = jax.value_and_grad(flash.fake_velocity_loss)(fp, x0, t, jax.random.normal(k3, x0.shape),
                                                               flash.mlp_velocity)
        up, sf = opt_f.update(g, sf, fp)
        return (gp, optax.apply_updates(fp, up), sf), loss

    def gen_loss(gp, fp, key):
        k1, k2, k3 = jax.random.split(key, 3)
        x0 = sample(gp, jax.random.normal(k1, (batch, dim)))
        t = flash.sample_distill_t(k2, (batch,))
        return flash.dmd_generator_loss(x0, t, jax.random.normal(k3, x0.shape), teacher,
                                        lambda x, tt: flash.mlp_velocity(fp, x, tt), "dmd")

    n_fake = 5

    @jax.jit
    def round_(state, key):
        gp, fp, sg, sf = state
        kf, kg = jax.random.split(key)
        (gp, fp, sf), _ = jax.lax.scan(fake_step, (gp, fp, sf), jax.random.split(kf, n_fake))
        g = jax.grad(gen_loss)(gp, fp, kg)
        up, sg = opt_g.update(g, sg, gp)
        return (optax.apply_updates(gp, up), fp, sg, sf), None

    @jax.jit
    def run(state, keys):
        return jax.lax.scan(round_, state, keys)[0]

    @jax.jit
    def warm(fp, sf, key):        # fit the fake field to G's initial distribution first
        (_, fp, sf), _ = jax.lax.scan(fake_step, (gen, fp, sf), jax.random.split(key, 300))
        return fp, sf

    eval_noise = jax.random.normal(jax.random.PRNGKey(100), (1024, dim))
    ref = sample_mixture(jax.random.PRNGKey(101), 1024, mus, stds, logits)
    ed = jax.jit(lambda gp: energy_distance(sample(gp, eval_noise), ref))
    ed0 = float(ed(gen))

    fake, sf = warm(fake, sf, jax.random.PRNGKey(12))
    state = run((gen, fake, sg, sf), jax.random.split(jax.random.PRNGKey(13), 400))
    ed1 = float(ed(state[0]))
    elapsed = time.time() - t0
    print(f"energy distance {ed0:.4f} -> {ed1:.4f} ({100 * (1 - ed1 / ed0):.1f}% lower), {elapsed:.1f}s")
    assert np.isfinite(ed1)
    assert ed1 < 0.7 * ed0, (ed0, ed1)
    assert elapsed < 60

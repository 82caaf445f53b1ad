"""Model core: parameter counts, Future-KV cache equivalence, attention routing, RoPE, flow schedule."""

import jax
import jax.extend
import jax.numpy as jnp
import numpy as np
import pytest

from forewam_jax import (ROUTINGS, count_params, denoise_step, get_config, init_params,
                         joint_forward, prefill, token_layout, video_forward)
from forewam_jax import flow
from forewam_jax.layers import apply_rope, rope_angles, rope_split
from forewam_jax.model import build_context, context_bias
from forewam_jax.video_dit import init_video_dit


def _inputs(cfg, seed=0, b=2):
    ks = jax.random.split(jax.random.key(seed), 5)
    lh, lw = cfg.latent_hw
    z = jax.random.normal(ks[0], (b, cfg.num_latent_frames, lh, lw, 16))
    text = jax.random.normal(ks[1], (b, 5, cfg.video.text_dim))
    proprio = jax.random.normal(ks[2], (b, cfg.proprio_dim))
    a_t = jax.random.normal(ks[3], (b, cfg.horizon, cfg.action_dim))
    sigma = jax.random.uniform(ks[4], (b,))
    return z, text, proprio, a_t, sigma


@pytest.fixture(scope="module")
def tiny():
    cfg = get_config("tiny")
    return cfg, init_params(cfg, jax.random.key(1))


def test_wan_param_count_exact():
    cfg = get_config("wan2.1-1.3b")
    shapes = jax.eval_shape(lambda: init_video_dit(cfg.video, jax.random.key(0)))
    assert count_params(shapes) == 1_418_996_800
    blocks = shapes["blocks"]
    assert count_params(blocks) == 30 * 46_440_704
    assert count_params(blocks["ffn"]) == 30 * 27_535_616


def test_paper_shapes():
    cfg = get_config("wan2.1-1.3b")
    assert cfg.latent_hw == (28, 56) and cfg.patch_grid == (14, 28)
    assert cfg.group_sizes == {"C": 392, "D": 16, "F": 784, "A": 32}
    assert cfg.num_video_tokens == 1192 and cfg.num_latent_frames == 3
    full = jax.eval_shape(lambda: init_params(cfg, jax.random.key(0)))
    n_action = count_params(full["action_dit"])
    assert 0.7e9 < n_action < 0.8e9  # "about 0.76B" (DESIGN.md §2)


@pytest.mark.parametrize("routing", sorted(ROUTINGS))
def test_cache_equivalence(tiny, routing):
    """prefill + denoise_step == one joint pass over [C, D, F, A] with the structured mask."""
    cfg, params = tiny
    cfg = cfg.replace(routing=routing)
    z, text, proprio, a_t, sigma = _inputs(cfg)
    ctx = build_context(params, text, proprio, cfg)
    ref = jax.jit(lambda p, z, c, a, s: joint_forward(p, z, c, a, s, config=cfg))(params, z, ctx, a_t, sigma)
    kv, regs = jax.jit(lambda p, z, c: prefill(p, z, c, config=cfg))(params, z, ctx)
    got = jax.jit(lambda p, kv, a, s: denoise_step(p, kv, a, s, config=cfg))(params, kv, a_t, sigma)
    rel = jnp.max(jnp.abs(got - ref.action_velocity)) / jnp.max(jnp.abs(ref.action_velocity))
    assert rel < 1e-5, rel
    # The cache's registers and the video velocity are those of the joint pass too.
    c, r = cfg.tokens_per_frame, cfg.num_registers
    np.testing.assert_allclose(regs, ref.video_hidden[:, c:c + r], rtol=1e-5, atol=1e-5)
    vid = video_forward(params, z, ctx, 1.0, config=cfg)
    np.testing.assert_allclose(vid.velocity, ref.video_velocity, rtol=1e-5, atol=1e-5)
    assert kv.k.shape == (cfg.video.num_layers, 2, cfg.num_video_tokens, cfg.video.num_heads, cfg.video.head_dim)


def test_key_bias_is_key_multiplicity():
    """attention over keys with one key repeated m times == the key once with logit bias log m."""
    from forewam_jax.layers import attention

    ks = jax.random.split(jax.random.key(4), 3)
    q = jax.random.normal(ks[0], (2, 3, 2, 8))
    k = jax.random.normal(ks[1], (2, 4, 2, 8))
    v = jax.random.normal(ks[2], (2, 4, 2, 8))
    rep = lambda x: jnp.concatenate([x, jnp.repeat(x[:, -1:], 5, axis=1)], axis=1)  # noqa: E731  last key 6x
    ref = attention(q, rep(k), rep(v))
    got = attention(q, k, v, key_bias=jnp.array([[0.0, 0.0, 0.0, np.log(6.0)]] * 2))
    np.testing.assert_allclose(got, ref, rtol=1e-5, atol=1e-6)
    assert float(jnp.max(jnp.abs(attention(q, k, v) - ref))) > 1e-3  # the bias matters


def test_compact_context_equals_the_padded_reference(tiny):
    """build_context keeps one zero padding row and context_bias gives it the weight of all the
    reference's padding rows: prefill, the action and video velocities and the joint pass equal those
    over the text zero-padded to text_len, also when the batch pads a shorter instruction."""
    cfg, params = tiny
    z, text, proprio, a_t, sigma = _inputs(cfg)
    n = cfg.video.text_len
    text = text[:, :3].at[1, 2].set(0.0)  # world 1's instruction is 2 rows, padded to the batch's 3
    ctx = build_context(params, text, proprio, cfg)
    full = build_context(params, jnp.pad(text, ((0, 0), (0, n - 3), (0, 0))), proprio, cfg)
    assert ctx.shape[1] == 3 + 1 + 1 and full.shape[1] == n + 1 == cfg.context_len
    assert context_bias(full, cfg) is None  # the reference layout itself: plain attention
    np.testing.assert_allclose(context_bias(ctx, cfg), [[0, 0, 0, np.log(n - 3), 0],
                                                        [0, 0, np.log((n - 2) / 2), np.log((n - 2) / 2), 0]],
                               rtol=1e-6)
    # A text of text_len rows needs no padding row.
    long = jax.random.normal(jax.random.key(9), (2, n, cfg.video.text_dim))
    assert build_context(params, long, proprio, cfg).shape[1] == n + 1

    def run(c):
        kv, regs = prefill(params, z, c, config=cfg)
        vel = denoise_step(params, kv, a_t, sigma, config=cfg)
        vid = video_forward(params, z, c, 0.7, config=cfg).velocity
        joint = joint_forward(params, z, c, a_t, sigma, config=cfg)
        return kv, regs, vel, vid, joint.action_velocity, joint.video_velocity

    got, ref = jax.jit(run)(ctx), jax.jit(run)(full)
    np.testing.assert_allclose(got[0].k, ref[0].k, rtol=1e-5, atol=1e-6)
    for g, r in zip(got[1:], ref[1:]):
        np.testing.assert_allclose(g, r, rtol=1e-5, atol=1e-5)
    # Without the bias the short context is a different model: the bias is what makes them equal.
    plain = jax.jit(lambda p, kv: denoise_step(p, kv, a_t, sigma, config=cfg))(
        params, got[0].replace(ctx_bias=None))
    assert float(jnp.max(jnp.abs(plain - ref[2]))) > 1e-4


def _group_outputs(params, cfg, z, ctx, a_t, sigma):
    out = joint_forward(params, z, ctx, a_t, sigma, config=cfg)
    g = cfg.group_sizes
    c, r = g["C"], g["D"]
    h = out.video_hidden
    return {"C": h[:, :c], "D": h[:, c:c + r], "F": h[:, c + r:], "A": out.action_hidden}


@pytest.mark.parametrize("routing", sorted(ROUTINGS))
def test_routing_every_cell(tiny, routing):
    """Perturbing a key-side group changes a query group's output exactly where the mask allows."""
    cfg, params = tiny
    cfg = cfg.replace(routing=routing)
    z, text, proprio, a_t, sigma = _inputs(cfg, seed=3)
    ctx = build_context(params, text, proprio, cfg)
    fn = jax.jit(lambda p, z, a: _group_outputs(p, cfg, z, ctx, a, sigma))
    base = fn(params, z, a_t)
    key = jax.random.key(7)
    perturbed = {
        "C": (params, z.at[:, 0].add(jax.random.normal(key, z[:, 0].shape)), a_t),
        "D": ({**params, "registers": params["registers"] + jax.random.normal(key, params["registers"].shape)}, z, a_t),
        "F": (params, z.at[:, 1:].add(jax.random.normal(key, z[:, 1:].shape)), a_t),
        "A": (params, z, a_t + jax.random.normal(key, a_t.shape)),
    }
    table = ROUTINGS[routing]
    for k_group, args in perturbed.items():
        out = fn(*args)
        for q_group in "CDFA":
            changed = float(jnp.max(jnp.abs(out[q_group] - base[q_group])))
            allowed = k_group == q_group or k_group in table[q_group]
            if allowed:
                assert changed > 1e-4, (routing, q_group, k_group, changed)
            else:
                assert changed == 0.0, (routing, q_group, k_group, changed)


def test_actions_never_change_cache(tiny):
    cfg, params = tiny
    z, text, proprio, a_t, sigma = _inputs(cfg)
    ctx = build_context(params, text, proprio, cfg)
    kv1, _ = prefill(params, z, ctx, config=cfg)
    # The cache has no action input at all; check that the action velocity does depend on the cache
    # (i.e. the cache is really read) and that a changed context changes it through ctx K/V.
    v1 = denoise_step(params, kv1, a_t, sigma, config=cfg)
    kv2, _ = prefill(params, z.at[:, 1:].set(0.0), ctx, config=cfg)
    v2 = denoise_step(params, kv2, a_t, sigma, config=cfg)
    assert float(jnp.max(jnp.abs(v1 - v2))) > 1e-4
    ctx3 = build_context(params, text, proprio + 1.0, cfg)
    kv3, _ = prefill(params, z, ctx3, config=cfg)
    assert float(jnp.max(jnp.abs(kv3.ctx_k - kv1.ctx_k))) > 1e-4


def test_base_routing_ignores_future(tiny):
    cfg, params = tiny
    cfg = cfg.replace(routing="base")
    z, text, proprio, a_t, sigma = _inputs(cfg)
    ctx = build_context(params, text, proprio, cfg)
    assert len(token_layout(cfg).action_video_keys) == cfg.tokens_per_frame
    kv1, _ = prefill(params, z, ctx, config=cfg)
    kv2, _ = prefill(params, z.at[:, 1:].add(1.0), ctx, config=cfg)
    v1 = denoise_step(params, kv1, a_t, sigma, config=cfg)
    v2 = denoise_step(params, kv2, a_t, sigma, config=cfg)
    np.testing.assert_array_equal(v1, v2)


def test_rope_split_and_relative_property():
    assert rope_split(128) == (44, 42, 42)
    d = 128
    rng = np.random.default_rng(0)
    q = jnp.asarray(rng.normal(size=(1, 1, 1, d)), jnp.float32)
    k = jnp.asarray(rng.normal(size=(1, 1, 1, d)), jnp.float32)
    p1, p2, shift = np.array([[2.0, 3.0, 5.0]]), np.array([[0.0, 7.0, 1.0]]), np.array([[4.0, -2.0, 9.0]])

    def dot(pq, pk):
        qq = apply_rope(q, rope_angles(jnp.asarray(pq), d))
        kk = apply_rope(k, rope_angles(jnp.asarray(pk), d))
        return float(jnp.sum(qq * kk))

    assert abs(dot(p1, p2) - dot(p1 + shift, p2 + shift)) < 1e-3
    assert abs(dot(p1, p2) - dot(p1, p1)) > 1e-3  # positions do matter
    # Each axis only rotates its own channels: frame -> 0..43, row -> 44..85, col -> 86..127.
    base = apply_rope(q, rope_angles(jnp.zeros((1, 3)), d))
    for axis, (lo, hi) in enumerate([(0, 44), (44, 86), (86, 128)]):
        pos = np.zeros((1, 3))
        pos[0, axis] = 3.0
        moved = np.abs(np.asarray(apply_rope(q, rope_angles(jnp.asarray(pos), d)) - base))[0, 0, 0]
        assert moved[lo:hi].max() > 1e-3
        assert np.delete(moved, np.arange(lo, hi)).max() == 0.0
    # Interleaved pairs: channel pair (0, 1) rotates by frame position * 1.0 (first inv freq).
    rot = np.asarray(apply_rope(q, rope_angles(jnp.asarray([[1.0, 0.0, 0.0]]), d)))[0, 0, 0]
    x0, x1 = np.asarray(q)[0, 0, 0, :2]
    np.testing.assert_allclose(rot[:2], [x0 * np.cos(1) - x1 * np.sin(1), x0 * np.sin(1) + x1 * np.cos(1)],
                               rtol=1e-5)


def test_flow_schedule():
    s = flow.inference_sigmas(10, 5.0)
    assert s.shape == (11,) and s[0] == 1.0 and s[-1] == 0.0 and np.all(np.diff(s) < 0)
    np.testing.assert_allclose(s[5], 5 * 0.5 / (1 + 4 * 0.5))
    x0, eps = jnp.ones((2, 3)), jnp.zeros((2, 3))
    np.testing.assert_allclose(flow.add_noise(x0, eps, jnp.array([0.25, 1.0])), [[0.75] * 3, [0.0] * 3])
    with pytest.raises(ValueError, match="num_steps"):
        flow.inference_sigmas(0, 5.0)


def test_euler_recovers_point_mass(tiny, monkeypatch):
    """With the exact velocity of a point mass, the scan lands on it for any step count."""
    import forewam_jax.model as M

    cfg, params = tiny
    target = jnp.full((2, cfg.horizon, cfg.action_dim), 0.3)
    monkeypatch.setattr(M, "denoise_step", lambda p, kv, a, s, config: (a - target) / s)
    noise = jax.random.normal(jax.random.key(0), target.shape)
    for n in (1, 2, 10):
        np.testing.assert_allclose(M.denoise_actions(params, None, noise, config=cfg, num_steps=n), target,
                                   atol=1e-5)


def test_bad_substrate_shape(tiny):
    cfg, params = tiny
    z, text, proprio, _, _ = _inputs(cfg)
    ctx = build_context(params, text, proprio, cfg)
    with pytest.raises(ValueError, match="z_substrate"):
        prefill(params, z[:, :2], ctx, config=cfg)
    with pytest.raises(ValueError, match="text_len"):
        build_context(params, jnp.zeros((2, cfg.video.text_len + 1, cfg.video.text_dim)), proprio, cfg)


def test_config_errors():
    with pytest.raises(ValueError, match="unknown preset"):
        get_config("nope")
    with pytest.raises(ValueError, match="routing"):
        get_config("tiny", routing="diagonal")
    with pytest.raises(ValueError, match="image_size"):
        get_config("tiny", image_size=(30, 32))


def test_init_vae_equals_the_models_vae():
    """`python -m forewam_jax.data cache` without --vae-params builds latents with init_vae(cfg, key(seed)):
    they must be the very weights train.py's model (init_params, same seed) encodes with at evaluation."""
    from forewam_jax.model import init_vae

    cfg = get_config("tiny")
    full = init_params(cfg, jax.random.key(5))["vae"]
    alone = init_vae(cfg, jax.random.key(5))
    assert jax.tree.structure(full) == jax.tree.structure(alone)
    assert all(np.array_equal(a, b) for a, b in zip(jax.tree.leaves(full), jax.tree.leaves(alone)))
    other = init_vae(cfg, jax.random.key(6))
    assert not all(np.array_equal(a, b) for a, b in zip(jax.tree.leaves(full), jax.tree.leaves(other)))


def test_execution_options_do_not_change_results(tiny):
    """layer_unroll and the attention kernel are execution choices: prefill and the action velocity
    are the same with the layers unrolled; "auto" resolves to the exact XLA form on the CPU and in
    fp32; bad values are refused by name."""
    from forewam_jax.layers import resolve_attention

    cfg, params = tiny
    z, text, proprio, a_t, sigma = _inputs(cfg)
    ctx = build_context(params, text, proprio, cfg)

    def run(c):
        kv, regs = jax.jit(lambda p, z, x: prefill(p, z, x, config=c))(params, z, ctx)
        return kv, regs, jax.jit(lambda p, kv, a, s: denoise_step(p, kv, a, s, config=c))(params, kv, a_t, sigma)

    kv0, r0, v0 = run(cfg)
    kv1, r1, v1 = run(cfg.replace(layer_unroll=cfg.video.num_layers, attention="xla"))
    np.testing.assert_allclose(kv1.k, kv0.k, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(r1, r0, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(v1, v0, rtol=1e-5, atol=1e-6)
    assert resolve_attention("auto", jnp.float32) == "xla"
    if jax.default_backend() == "cpu":
        assert resolve_attention("auto", jnp.bfloat16) == "xla"
    # Gradient steps run "auto" as the XLA form (cuDNN's backward refuses the 513-row context).
    assert cfg.for_training().attention == "xla"
    assert cfg.replace(attention="cudnn").for_training().attention == "cudnn"
    from forewam_jax.train import train_preset

    assert train_preset("forewam").model_config(cfg).attention == "xla"
    with pytest.raises(ValueError, match="attention"):
        cfg.replace(attention="flash")
    with pytest.raises(ValueError, match="layer_unroll"):
        cfg.replace(layer_unroll=0)


@pytest.mark.parametrize("routing", ["seed", "base"])
def test_action_kv_slots_equal_concat(tiny, routing):
    """action_kv_layout="slots" integrates the same actions as "concat" (the cache's video keys in
    per-layer buffers with the action rows written in place; under `base` routing only C is kept),
    its step loop concatenates nothing, and a bad layout is refused by name."""
    from forewam_jax.model import action_kv_slots, denoise_actions

    cfg, params = tiny
    cfg = cfg.replace(routing=routing)
    z, text, proprio, a_t, _ = _inputs(cfg)
    ctx = build_context(params, text, proprio, cfg)
    kv, _ = jax.jit(lambda p, z, x: prefill(p, z, x, config=cfg))(params, z, ctx)

    def run(c, steps=3):
        return jax.jit(lambda p, kv, n: denoise_actions(p, kv, n, config=c, num_steps=steps))(params, kv, a_t)

    slots = cfg.replace(action_kv_layout="slots")
    np.testing.assert_allclose(run(slots), run(cfg), rtol=1e-5, atol=1e-5)
    ks, vs = action_kv_slots(kv, cfg.horizon, config=cfg)
    n_keys = len(token_layout(cfg).action_video_keys)
    assert len(ks) == cfg.action.num_layers and n_keys == (kv.k.shape[2] if routing == "seed" else cfg.group_sizes["C"])
    assert ks[0].shape == (a_t.shape[0], n_keys + cfg.horizon) + kv.k.shape[3:]
    np.testing.assert_array_equal(vs[-1][:, :n_keys], kv.v[-1][:, token_layout(cfg).action_video_keys])

    def concats(jaxpr, inside=False):  # concatenations of the video keys inside the denoising loop
        n = 0
        for e in jaxpr.eqns:
            n += inside and e.primitive.name == "concatenate" and e.invars[0].aval.shape[1:2] == (n_keys,)
            n += sum(concats(sub, True) for sub in jax.extend.core.jaxprs_in_params(e.params))
        return n

    def loop_concats(c):
        j = jax.make_jaxpr(lambda p, kv, n: denoise_actions(p, kv, n, config=c, num_steps=2))(params, kv, a_t)
        return concats(j.jaxpr)

    assert loop_concats(slots) == 0 < loop_concats(cfg)
    with pytest.raises(ValueError, match="action_kv_layout"):
        cfg.replace(action_kv_layout="ring")

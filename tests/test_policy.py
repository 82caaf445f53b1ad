"""The public policy function: jit once, determinism, shapes, input validation."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import forewam_jax
from forewam_jax import get_config, init_params, make_policy_fn
from forewam_jax.policy import images_to_frame, policy_apply


@pytest.fixture(scope="module")
def setup():
    cfg = get_config("tiny")
    return cfg, init_params(cfg, jax.random.key(0))


def _obs(cfg, seed=0, b=2):
    rng = np.random.default_rng(seed)
    h, w = cfg.image_size
    return {
        "images": jnp.asarray(rng.integers(0, 256, (b, 2, h, w, 3), dtype=np.uint8)),
        "proprio": jnp.asarray(rng.normal(size=(b, cfg.proprio_dim)), jnp.float32),
        "text_context": jnp.asarray(rng.normal(size=(b, 6, cfg.video.text_dim)), jnp.float32),
    }


def test_public_imports():
    for name in ("make_policy_fn", "ForeWAMConfig", "init_params", "KVCache", "prefill", "denoise_actions"):
        assert hasattr(forewam_jax, name)


def test_policy_jits_once_and_is_deterministic(setup, monkeypatch):
    cfg, params = setup
    import forewam_jax.policy as P

    traces = []
    orig = P.policy_apply
    monkeypatch.setattr(P, "policy_apply", lambda *a, **k: traces.append(1) or orig(*a, **k))
    fn = make_policy_fn(cfg, num_steps=3)
    rng = jax.random.key(3)
    a1 = fn(params, _obs(cfg, 0), rng)
    a2 = fn(params, _obs(cfg, 1), rng)  # new data, same shapes: no retrace
    a3 = fn(params, _obs(cfg, 0), rng)
    a4 = fn(params, _obs(cfg, 0), jax.random.key(4))
    assert len(traces) == 1
    assert a1.shape == (2, cfg.horizon, cfg.action_dim) and a1.dtype == jnp.float32
    assert bool(jnp.all(jnp.isfinite(a1)))
    np.testing.assert_array_equal(a1, a3)
    assert float(jnp.max(jnp.abs(a1 - a4))) > 1e-3
    assert float(jnp.max(jnp.abs(a1 - a2))) > 1e-6  # the observation matters


def test_policy_uses_both_views(setup):
    cfg, params = setup
    obs = _obs(cfg)
    frame = images_to_frame(obs["images"])
    w = cfg.image_size[1]
    np.testing.assert_allclose(frame[:, 0, :, :w], obs["images"][:, 0] / 127.5 - 1.0, atol=1e-6)
    np.testing.assert_allclose(frame[:, 0, :, w:], obs["images"][:, 1] / 127.5 - 1.0, atol=1e-6)
    fn = make_policy_fn(cfg, num_steps=2)
    rng = jax.random.key(0)
    base = fn(params, obs, rng)
    wrist = dict(obs, images=obs["images"].at[:, 1].set(0))
    assert float(jnp.max(jnp.abs(fn(params, wrist, rng) - base))) > 1e-6


@pytest.mark.parametrize(
    "mutate, match",
    [
        (lambda o, c: {k: v for k, v in o.items() if k != "proprio"}, r"missing key\(s\) \['proprio'\]"),
        (lambda o, c: dict(o, images=o["images"][:, :, :-8]), r"obs\['images'\].*expected \[B, 2, 32, 32, 3\]"),
        (lambda o, c: dict(o, images=o["images"].astype(jnp.float32)), r"obs\['images'\] has dtype float32"),
        (lambda o, c: dict(o, proprio=o["proprio"][:, :7]), r"obs\['proprio'\].*\[2, 8\]"),
        (lambda o, c: dict(o, text_context=o["text_context"][..., :5]), r"obs\['text_context'\]"),
    ],
)
def test_bad_input_names_key(setup, mutate, match):
    cfg, params = setup
    fn = make_policy_fn(cfg, num_steps=1)
    with pytest.raises(ValueError, match=match):
        fn(params, mutate(_obs(cfg), cfg), jax.random.key(0))


def test_num_steps_changes_result_and_validates(setup):
    cfg, params = setup
    obs, rng = _obs(cfg), jax.random.key(0)
    a10 = policy_apply(params, obs, rng, config=cfg, num_steps=10)
    a2 = policy_apply(params, obs, rng, config=cfg, num_steps=2)
    assert float(jnp.max(jnp.abs(a10 - a2))) > 1e-4
    with pytest.raises(ValueError, match="num_steps"):
        make_policy_fn(cfg, num_steps=0)


def test_checkpoint_policy_normalises_like_the_loader(tmp_path):
    """CheckpointPolicy feeds the model proprio normalised with the checkpoint's training statistics
    and un-normalises its actions (a raw proprio would be far outside what the model was trained on)."""
    from types import SimpleNamespace

    from forewam_jax.data.clips import normalize, stats_for_checkpoint
    from forewam_jax.policy import CheckpointPolicy
    from forewam_jax.train.loop import SyntheticData, train

    cfg = get_config("tiny")
    rng = np.random.default_rng(3)
    stats = {k: {"mean": rng.normal(size=n).tolist(), "std": rng.uniform(0.1, 2, size=n).tolist()}
             for k, n in (("actions", 7), ("proprio", 8))}
    ck = str(tmp_path / "ck")
    train(cfg, SyntheticData(cfg, 2), 1, ck, log_every=0, extra_meta={"norm_stats": stats_for_checkpoint(stats)})
    pol = CheckpointPolicy(ck, num_steps=2)
    seen = {}

    def fake_fn(params, batch, key):
        seen["proprio"] = np.asarray(batch["proprio"])
        return jnp.ones((batch["proprio"].shape[0], cfg.horizon, 7))

    pol.fn = fake_fn
    h = cfg.image_size[0]
    raw = rng.normal(size=(2, 8)).astype(np.float32)
    obs = {"agentview_image": np.zeros((2, h, h, 3), np.uint8), "robot0_eye_in_hand_image": np.zeros((2, h, h, 3), np.uint8),
           "proprio": raw}
    a = pol(obs, SimpleNamespace(instructions=["pick", "pick"], rng=jax.random.key(0)))
    np.testing.assert_allclose(seen["proprio"], normalize(raw, stats, "proprio"), rtol=1e-6)
    np.testing.assert_allclose(a[0, 0], np.asarray(stats["actions"]["std"]) + stats["actions"]["mean"], rtol=1e-6)


def test_checkpoint_policy_execution_overrides(tmp_path):
    """evaluate.py's --layer-unroll / --attention / --policy-dtype run the same weights another way:
    unrolled layers give the same actions, bf16 compute gives bf16-close ones, and the run's policy
    name records the override."""
    from types import SimpleNamespace

    from forewam_jax.policy import CheckpointPolicy
    from forewam_jax.train.loop import SyntheticData, train

    cfg = get_config("tiny")
    ck = str(tmp_path / "ck")
    train(cfg, SyntheticData(cfg, 2), 1, ck, log_every=0)
    h = cfg.image_size[0]
    rng = np.random.default_rng(0)
    obs = {"agentview_image": rng.integers(0, 255, (2, h, h, 3), np.uint8),
           "robot0_eye_in_hand_image": rng.integers(0, 255, (2, h, h, 3), np.uint8),
           "proprio": rng.normal(size=(2, 8)).astype(np.float32)}
    ctx = SimpleNamespace(instructions=["pick", "place"], rng=jax.random.key(1))
    base = CheckpointPolicy(ck, num_steps=2)
    unrolled = CheckpointPolicy(ck, num_steps=2, layer_unroll=2, attention="xla")
    bf16 = CheckpointPolicy(ck, num_steps=2, dtype="bfloat16")
    assert base.config.layer_unroll == 1 and unrolled.config.layer_unroll == 2
    assert bf16.config.dtype == "bfloat16" and bf16.config.param_dtype == base.config.param_dtype
    assert unrolled.name == base.name + ":attention=xla:layer_unroll=2" and bf16.name.endswith(":dtype=bfloat16")
    a, a_unrolled, a_bf16 = base(obs, ctx), unrolled(obs, ctx), bf16(obs, ctx)
    np.testing.assert_allclose(a_unrolled, a, atol=1e-5)
    assert not np.array_equal(a_bf16, a)
    np.testing.assert_allclose(a_bf16, a, atol=0.05 * float(np.abs(a).max()) + 1e-3)
    with pytest.raises(ValueError, match="bfloat16 or float32"):
        CheckpointPolicy(ck, dtype="float16")
    slots = CheckpointPolicy(ck, num_steps=2, action_kv_layout="slots")
    assert slots.name == base.name + ":action_kv_layout=slots"
    np.testing.assert_allclose(slots(obs, ctx), a, atol=1e-5)
    with pytest.raises(ValueError, match="layer_unroll"):
        CheckpointPolicy(ck, layer_unroll=0)
    with pytest.raises(ValueError, match="action_kv_layout"):
        CheckpointPolicy(ck, action_kv_layout="ring")


def test_batch_contexts_keep_one_shape_and_the_actions(setup):
    """Batches of instructions of other lengths share one context shape (one compile), and the policy's
    actions do not depend on how far a context is zero-padded."""
    from forewam_jax.policy import batch_contexts

    cfg, params = setup
    d = cfg.video.text_dim
    rng = np.random.default_rng(3)
    known = {k: rng.normal(size=(n, d)).astype(np.float32) for k, n in (("short", 2), ("long", 5), ("huge", 40))}
    sub = {k: known[k] for k in ("short", "long")}
    a, b = batch_contexts(["short"], sub, 32, multiple=4), batch_contexts(["long", "short"], sub, 32, multiple=4)
    assert a.shape == (1, 8, d) and b.shape == (2, 8, d) and a.dtype == np.float32  # 5 rows -> 8
    np.testing.assert_array_equal(b[1], a[0])
    np.testing.assert_array_equal(b[0, :5], known["long"])
    np.testing.assert_array_equal(b[0, 5:], 0.0)
    assert batch_contexts(["short"], known, 32, multiple=4).shape == (1, 32, d)  # cut at text_len
    # The tiny preset (text_len 8): 6 instruction rows as given, or zero-padded to 8, act alike.
    obs = _obs(cfg)
    fn = make_policy_fn(cfg, num_steps=2)
    padded = {**obs, "text_context": jnp.pad(obs["text_context"], ((0, 0), (0, 2), (0, 0)))}
    np.testing.assert_allclose(fn(params, padded, jax.random.key(1)), fn(params, obs, jax.random.key(1)),
                               rtol=1e-5, atol=1e-6)

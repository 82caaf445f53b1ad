"""Training core on the CPU (tiny preset): objective per ablation preset, gradient routing, optimisation,
checkpoint/resume exactness. Compiles dominate; the train-step tests share one compiled step."""

import functools
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from forewam_jax import get_config, init_params
from forewam_jax.train import (TRAIN_PRESETS, SyntheticData, forewam_loss, restore_latest, train,
                               train_preset)
from forewam_jax.train.checkpoint import abstract_state
from forewam_jax.train.losses import prefill_needed

CFG = get_config("tiny")
# One training config shared by the loop tests (one compiled step for all of them).
LOOP_TC = train_preset("forewam", lr=1e-3, warmup_steps=1, log_every=0)
LOOP_STEPS = 6


@pytest.fixture(scope="module")
def params():
    return init_params(CFG, jax.random.key(0))


@pytest.fixture(scope="module")
def batch():
    b = SyntheticData(CFG, 2, seed=0).batch(0)
    return {k: jnp.asarray(v) for k, v in b.items() if k != "z_t32"}


def _loss_fn(tc):
    return jax.jit(lambda p, b, r: forewam_loss(p, b, r, config=CFG, train=tc))


@pytest.mark.parametrize("name", sorted(TRAIN_PRESETS))
def test_objective_per_preset(params, batch, name):
    tc = train_preset(name)
    loss, m = _loss_fn(tc)(params, batch, jax.random.key(1))
    assert np.isfinite(float(loss))
    for k in ("loss_video", "loss_action"):
        assert np.isfinite(float(m[k])) and float(m[k]) > 0
    if name in ("base", "fkv_only"):
        assert tc.lambda_la == 0.0 and "loss_la" not in m
        np.testing.assert_allclose(loss, m["loss_video"] + m["loss_action"], rtol=1e-6)
    else:
        assert tc.lambda_la > 0 and np.isfinite(float(m["loss_la"]))
        np.testing.assert_allclose(loss, m["loss_video"] + m["loss_action"] + tc.lambda_la * m["loss_la"],
                                   rtol=1e-6)
    assert tc.routing == ("base" if name in ("base", "la_only") else "seed")


def test_presets_and_config_errors():
    assert train_preset("base").lambda_la == 0.0 and train_preset("base").routing == "base"
    assert train_preset("forewam").action_kv == "prefill"
    assert prefill_needed("seed") and prefill_needed("page") and not prefill_needed("base")
    with pytest.raises(ValueError, match="unknown training preset"):
        train_preset("nope")
    with pytest.raises(ValueError, match="action_kv"):
        train_preset("forewam", action_kv="both")
    with pytest.raises(ValueError, match="time_dist"):
        train_preset("forewam", time_dist="beta")


def _component_grads(params, batch, tc):
    return _component_grads_fn(tc)(params, batch)


@functools.lru_cache(maxsize=None)
def _component_grads_fn(tc):
    """Gradients of each loss term separately w.r.t. (params, batch), from one vjp (one compile)."""

    def f(p, b):
        return forewam_loss(p, b, jax.random.key(2), config=CFG, train=tc)[1]

    @jax.jit
    def g(p, b):
        m, vjp = jax.vjp(f, p, b)
        out = {}
        for key in ("loss_action", "loss_la"):
            if key in m:
                out[key] = vjp({k: jnp.asarray(float(k == key), v.dtype) for k, v in m.items()})
        return out

    return g


def _maxabs(tree) -> float:
    return max(float(jnp.max(jnp.abs(x))) for x in jax.tree.leaves(tree))


def test_action_gradients_reach_video_dit_through_future_kv(params, batch):
    """forewam / prefill: L_action trains the video DiT blocks and the registers (A reads D, F);
    the LA target never has a gradient."""
    g = _component_grads(params, batch, train_preset("forewam"))
    ga, gb = g["loss_action"]
    assert _maxabs(ga["video_dit"]["blocks"]) > 0
    assert _maxabs(ga["registers"]) > 0
    assert _maxabs(ga["video_dit"]["head"]) == 0.0  # the head is not on the K/V path
    assert all(np.isfinite(x).all() for x in jax.tree.leaves(ga))
    gp_la, gb_la = g["loss_la"]
    assert _maxabs(gp_la["la_head"]) > 0 and _maxabs(gp_la["video_dit"]["blocks"]) > 0
    assert _maxabs(gb_la["la_code"]) == 0.0  # stop-gradient target
    assert _maxabs(gb_la["actions"]) == 0.0


def test_action_gradients_base_and_stop_gradient(params, batch):
    """base: the video DiT still gets L_action gradient through C's K/V, but nothing of the Future-KV
    path does (the registers' gradient is exactly zero). Stop-gradient mode: no L_action gradient
    reaches the video DiT at all."""
    ga_base, _ = _component_grads(params, batch, train_preset("base"))["loss_action"]
    assert _maxabs(ga_base["video_dit"]["blocks"]) > 0
    assert _maxabs(ga_base["registers"]) == 0.0

    ga_sg, _ = _component_grads(params, batch, train_preset("fkv_only", action_kv_grad=False))["loss_action"]
    assert _maxabs(ga_sg["video_dit"]) == 0.0 and _maxabs(ga_sg["registers"]) == 0.0
    assert _maxabs(ga_sg["action_dit"]) > 0


def test_shared_kv_mode(params, batch):
    """action_kv="shared": the action DiT reads the noised pass, so L_action depends on the clean future
    latents (it does not under "prefill", where the future slots are pure noise)."""
    (_, gb_shared) = _component_grads(params, batch, train_preset("fkv_only", action_kv="shared"))["loss_action"]
    assert float(jnp.max(jnp.abs(gb_shared["z"][:, 1:]))) > 0
    (_, gb_pre) = _component_grads(params, batch, train_preset("forewam"))["loss_action"]  # cached compile
    assert float(jnp.max(jnp.abs(gb_pre["z"][:, 1:]))) == 0.0
    assert float(jnp.max(jnp.abs(gb_pre["z"][:, 0]))) > 0


def test_steps_reduce_loss_on_fixed_batch(params):
    data = SyntheticData(CFG, 2, seed=3, num_batches=1)
    b = {k: jnp.asarray(v) for k, v in data.batch(0).items() if k != "z_t32"}
    evaluate = _loss_fn(LOOP_TC)
    rngs = [jax.random.key(100 + i) for i in range(4)]  # fixed noise for the before/after comparison

    def mean_loss(p):
        return float(np.mean([float(evaluate(p, b, r)[0]) for r in rngs]))

    before = mean_loss(params)
    state, hist = train(CFG, data, LOOP_STEPS, None, train_config=LOOP_TC, params=params)
    after = mean_loss(state.params)
    assert int(state.step) == LOOP_STEPS and len(hist) == LOOP_STEPS
    assert after < 0.9 * before, (before, after)
    # The VAE is frozen.
    for x, y in zip(jax.tree.leaves(params["vae"]), jax.tree.leaves(state.params["vae"])):
        np.testing.assert_array_equal(x, y)


class _Kill(Exception):
    pass


def test_resume_is_exact(tmp_path):
    """N steps uninterrupted == k steps, checkpoint, killed at k+1, resumed to N: identical losses."""
    n, k = LOOP_STEPS, 3
    _, ref = train(CFG, SyntheticData(CFG, 2, seed=5), n, None, train_config=LOOP_TC)

    def kill(step, _m):
        if step == k + 1:  # one step beyond the checkpoint is lost
            raise _Kill

    ckpt = str(tmp_path / "run")
    with pytest.raises(_Kill):
        train(CFG, SyntheticData(CFG, 2, seed=5), n, ckpt, train_config=LOOP_TC, ckpt_every=k, callback=kill)
    state, resumed = train(CFG, SyntheticData(CFG, 2, seed=5), n, ckpt, train_config=LOOP_TC, ckpt_every=k,
                           resume=True)
    assert [m["step"] for m in resumed] == list(range(k + 1, n + 1))
    # metrics.jsonl holds every step once: the killed run's step past its checkpoint is not doubled.
    logged = [json.loads(ln) for ln in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert [m["step"] for m in logged] == list(range(1, n + 1))
    assert [m["loss"] for m in logged] == [m["loss"] for m in ref]
    for a, b in zip(ref[k:], resumed):
        for key in ("loss", "loss_video", "loss_action", "loss_la", "grad_norm"):
            assert a[key] == b[key], (a["step"], key, a[key], b[key])  # bit-exact on the CPU

    # restore_latest without a template rebuilds the structure from the stored configs.
    got = restore_latest(ckpt)
    assert got is not None
    st, meta = got
    assert int(st.step) == n and meta["data"]["index"] == n
    for x, y in zip(jax.tree.leaves(st.params), jax.tree.leaves(state.params)):
        np.testing.assert_array_equal(x, y)
    assert restore_latest(str(tmp_path / "empty")) is None

    # A checkpoint of another config is refused with a clear error.
    with pytest.raises(ValueError, match="another model config"):
        train(get_config("tiny", num_registers=2), SyntheticData(CFG, 2), n, ckpt, train_config=LOOP_TC,
              resume=True)
    with pytest.raises(ValueError, match="total_steps"):
        train(CFG, SyntheticData(CFG, 2), n + 1, ckpt, train_config=LOOP_TC, resume=True)


def test_metrics_file_drops_steps_a_resume_runs_again(tmp_path):
    from forewam_jax.train.metrics import _drop_steps_after

    f = tmp_path / "metrics.jsonl"
    f.write_text('{"step": 1, "loss": 2.0}\n{"step": 2, "loss": 1.5}\n{"step": 3, "loss": 1.2}\n{"step": 4, "lo')
    _drop_steps_after(str(f), 2)  # resumed from the step-2 checkpoint; the torn line goes too
    assert f.read_text() == '{"step": 1, "loss": 2.0}\n{"step": 2, "loss": 1.5}\n'
    _drop_steps_after(str(f), 2)  # nothing to drop: unchanged
    assert f.read_text().count("\n") == 2
    _drop_steps_after(str(tmp_path / "none.jsonl"), 0)  # no file yet: nothing happens
    assert not (tmp_path / "none.jsonl").exists()


def test_max_seconds_stops_with_a_checkpoint_and_resumes(tmp_path):
    """A time-limited job stops after the step that crosses max_seconds, checkpointed; a resume ends
    the run with the uninterrupted run's losses."""
    n = LOOP_STEPS
    _, ref = train(CFG, SyntheticData(CFG, 2, seed=5), n, None, train_config=LOOP_TC)
    ckpt = str(tmp_path / "run")
    lines = []
    _, first = train(CFG, SyntheticData(CFG, 2, seed=5), n, ckpt, train_config=LOOP_TC, max_seconds=0.0,
                     print_fn=lines.append)
    assert [m["step"] for m in first] == [1] and any("max-seconds" in ln for ln in lines)
    assert restore_latest(ckpt)[1]["step"] == 1
    _, rest = train(CFG, SyntheticData(CFG, 2, seed=5), n, ckpt, train_config=LOOP_TC, resume=True)
    assert [m["loss"] for m in first + rest] == [m["loss"] for m in ref]
    # Every step's metrics also went to TensorBoard event files (one file per run segment).
    from forewam_jax.train.metrics import read_scalars

    tb = read_scalars(tmp_path / "run" / "tb")
    assert [st for st, _ in sorted(tb["loss"])] == list(range(1, n + 1))
    np.testing.assert_allclose([v for _, v in sorted(tb["loss"])], [m["loss"] for m in ref], rtol=1e-6)
    assert {"loss_action", "grad_norm", "lr"} <= set(tb)


def test_abstract_state_matches(params):
    st = abstract_state(CFG, LOOP_TC, LOOP_STEPS)
    assert jax.tree.structure(st.params) == jax.tree.structure(params)


@pytest.mark.slow
def test_grad_accum_and_bf16_run(params):
    tc = LOOP_TC.replace(grad_accum=2, compute_dtype="bfloat16")
    state, hist = train(CFG, SyntheticData(CFG, 4, seed=1), 2, None, train_config=tc, params=params)
    assert all(np.isfinite(m["loss"]) for m in hist)
    assert state.params["video_dit"]["blocks"]["ffn"]["0"]["kernel"].dtype == jnp.float32


class _NoCode:
    """Wraps a data iterator and drops 'la_code' (the teacher supplies it)."""

    def __init__(self, it):
        self.it = it

    def __next__(self):
        return {k: v for k, v in next(self.it).items() if k != "la_code"}

    def state(self):
        return self.it.state()

    def restore(self, s):
        self.it.restore(s)


def test_teacher_supplies_la_code(tmp_path, params):
    from forewam_jax.train import TeacherConfig, init_teacher

    tcfg = TeacherConfig(width=8, n_res=1)
    teacher = (init_teacher(tcfg, jax.random.key(0)), tcfg)
    lines = []
    state, hist = train(CFG, _NoCode(SyntheticData(CFG, 2, seed=7)), LOOP_STEPS, str(tmp_path / "t"),
                        train_config=LOOP_TC, params=params, teacher=teacher, log_every=2, print_fn=lines.append)
    assert all(np.isfinite(m["loss_la"]) for m in hist)
    assert any("steps/s" in ln for ln in lines) and "compile" in lines[0]
    assert (tmp_path / "t" / "metrics.jsonl").read_text().count("\n") == LOOP_STEPS
    with pytest.raises(ValueError, match="already holds checkpoints"):
        train(CFG, SyntheticData(CFG, 2), LOOP_STEPS, str(tmp_path / "t"), train_config=LOOP_TC)


def test_checkpoint_records_the_trained_routing(tmp_path):
    """The `base` ablation trains with routing "base": its checkpoint's model config (what the policy
    runs) says so, and a resume with the same flags is accepted."""
    from forewam_jax.train import train_preset
    from forewam_jax.train.checkpoint import read_meta

    tc = train_preset("base", log_every=0)
    ckpt = str(tmp_path / "base")
    train(CFG, SyntheticData(CFG, 2), 1, ckpt, train_config=tc)
    assert read_meta(ckpt)["model_config"]["routing"] == "base" != CFG.routing
    train(CFG, SyntheticData(CFG, 2), 1, ckpt, train_config=tc, resume=True)


def test_remat_modes_give_the_same_loss_and_gradients(params, batch):
    """--remat passes / blocks only change what the backward recomputes, not the result."""
    def grads(mode):
        tc = train_preset("forewam", remat=mode)
        return jax.jit(jax.value_and_grad(lambda p: forewam_loss(p, batch, jax.random.key(3), config=CFG,
                                                                 train=tc)[0]))(params)

    (l0, g0), (l1, g1), (l2, g2) = grads("none"), grads("passes"), grads("blocks")
    np.testing.assert_allclose(l1, l0, rtol=1e-6)
    np.testing.assert_allclose(l2, l0, rtol=1e-6)
    for a, b, c in zip(jax.tree.leaves(g0), jax.tree.leaves(g1), jax.tree.leaves(g2)):
        np.testing.assert_allclose(b, a, rtol=1e-4, atol=1e-6)
        np.testing.assert_allclose(c, a, rtol=1e-4, atol=1e-6)
    # The jaxpr of the blocks mode holds a checkpoint inside the layer scans; a bool from an old
    # checkpoint's config maps onto the named modes; anything else is refused.
    jaxpr = str(jax.make_jaxpr(lambda p: forewam_loss(p, batch, jax.random.key(3), config=CFG,
                                                      train=train_preset("forewam", remat="blocks"))[0])(params))
    assert "checkpoint" in jaxpr or "remat" in jaxpr
    assert train_preset("forewam", remat=True).remat == "passes"
    assert train_preset("forewam", remat=False).remat == "none"
    with pytest.raises(ValueError, match="remat"):
        train_preset("forewam", remat="layers")


def test_checkpoint_compatibility_ignores_execution_options():
    """A checkpoint runs with another attention kernel or layer unrolling; other fields still refuse."""
    from forewam_jax.train.checkpoint import check_compatible, config_to_dict

    meta = {"model_config": config_to_dict(CFG), "train_config": config_to_dict(LOOP_TC), "total_steps": 5}
    check_compatible(meta, CFG.replace(attention="xla", layer_unroll=2), LOOP_TC, 5)
    with pytest.raises(ValueError, match="another model config"):
        check_compatible(meta, CFG.replace(num_registers=2), LOOP_TC, 5)

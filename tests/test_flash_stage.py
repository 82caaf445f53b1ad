"""ForeWAM-Flash stage (train/flash_stage.py) on the tiny preset, CPU: a distillation step, the generator
moving toward the teacher's 10-step action distribution, the exported checkpoint as a policy, exact
resume, teacher validation and `train.py --stage flash`.

The teacher is built directly (no ForeWAM train-step compile): random tiny params whose action DiT is
fitted by flow matching on SyntheticData actions (frozen video prefill), saved as an ordinary ForeWAM
checkpoint. Every distillation here uses the same step configuration and batch size, so one compiled
Flash step serves the whole file."""

import functools
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from forewam_jax import flash, flow, get_config, init_params
from forewam_jax.model import KVCache
from forewam_jax.train import Checkpointer, SyntheticData, init_state, make_optimizer, restore_latest, train_preset
from forewam_jax.train import flash_stage as FS
from forewam_jax.train.checkpoint import read_meta

CFG = get_config("tiny")
B = 4
# Larger lrs than the defaults (a few CPU steps must show an effect); the default 4 fake updates per step.
FC = FS.FlashConfig(gen_lr=3e-5, fake_lr=1e-3, log_every=0, ckpt_every=0)
TEACHER_TOTAL = 40
N_EVAL = 64  # action samples per conditioning for the distribution distance


def _batch(data, i=0):
    return {k: jnp.asarray(v) for k, v in data.batch(i).items() if k in ("z", "text_context", "proprio", "actions")}


@pytest.fixture(scope="module")
def teacher_dir(tmp_path_factory):
    """A tiny ForeWAM checkpoint whose action DiT has learned SyntheticData's action distribution."""
    params = init_params(CFG, jax.random.key(0))
    batch = _batch(SyntheticData(CFG, 8, seed=0, num_batches=1))
    batch = {k: jnp.concatenate([v, v]) for k, v in batch.items()}
    kv, ctx = _prefill(params, batch, jax.random.key(9))  # the prefill, once: 2 future-noise draws each
    a = batch["actions"]
    opt = optax.adam(3e-3)

    def loss(ap, key):
        k1, k2 = jax.random.split(key)
        t = flow.sample_train_sigma(k1, (a.shape[0],), CFG.shift)
        eps = jax.random.normal(k2, a.shape)
        v = FS.action_velocity(ap, kv, ctx, flow.add_noise(a, eps, t), t, CFG)
        return jnp.mean((v - (eps - a)) ** 2)

    @jax.jit
    def step(ap, s, key):
        lv, g = jax.value_and_grad(loss)(ap, key)
        u, s = opt.update(g, s, ap)
        return optax.apply_updates(ap, u), s, lv

    ap, s = params["action_dit"], opt.init(params["action_dit"])
    losses = []
    for i in range(100):
        ap, s, lv = step(ap, s, jax.random.key(i))
        losses.append(float(lv))
    assert np.mean(losses[-20:]) < 0.3 * np.mean(losses[:5]), losses
    tc = train_preset("forewam", lr=1e-3, warmup_steps=1)
    state = init_state({**params, "action_dit": ap}, make_optimizer(tc, TEACHER_TOTAL), 0)
    state = state.replace(step=jnp.asarray(TEACHER_TOTAL, jnp.int32))
    ck = tmp_path_factory.mktemp("flash") / "teacher"
    c = Checkpointer(str(ck))
    stats = {"mode": "mean_std", "actions": {"mean": [0.0] * 7, "std": [1.0] * 7}}
    c.save(state, data_state={"index": TEACHER_TOTAL, "seed": 0}, config=CFG, train=tc, total_steps=TEACHER_TOTAL,
           extra_meta={"norm_stats": stats})
    c.close()
    return str(ck)


@pytest.fixture(scope="module")
def teacher(teacher_dir):
    return FS.load_teacher(teacher_dir)


# ---- sampling helpers: many noise draws for fixed conditionings -------------------------------------

@jax.jit
def _prefill(params, batch, key):
    return FS.flash_kv(params, batch, key, CFG)


@functools.lru_cache(maxsize=None)
def _velocity():
    return jax.jit(lambda ap, kv, ctx, x, t: FS.action_velocity(ap, kv, ctx, x, t, CFG))


def _eval_conditioning(teacher):
    """Two conditionings of the fixed batch, each repeated N_EVAL times (one prefill, fixed future noise)."""
    batch = {k: v[:2] for k, v in _batch(SyntheticData(CFG, B, seed=0, num_batches=1)).items()}
    kv, ctx = _prefill(teacher.params, batch, jax.random.key(7))
    rep = lambda x, ax: jnp.repeat(x, N_EVAL, axis=ax)  # noqa: E731
    return KVCache(k=rep(kv.k, 1), v=rep(kv.v, 1), ctx_k=rep(kv.ctx_k, 1), ctx_v=rep(kv.ctx_v, 1),
                   ctx_bias=rep(kv.ctx_bias, 0)), rep(ctx, 0)


def _samples(ap, cond, num_steps, seed):
    kv, ctx = cond
    noise = jax.random.normal(jax.random.key(seed), (ctx.shape[0], CFG.horizon, CFG.action_dim))
    v = _velocity()  # Euler on the policy's shifted grid, as denoise_actions (one compile for 2 and 10 steps)
    return np.asarray(flash.generate(lambda x, t: v(ap, kv, ctx, x, t), noise, num_steps, CFG.shift)).reshape(
        2, N_EVAL, -1)


def _energy(x, y):
    def md(a, b):
        return np.mean(np.sqrt(np.sum((a[:, None] - b[None]) ** 2, -1) + 1e-12))
    return 2 * md(x, y) - md(x, x) - md(y, y)


def _distance(a, b):
    return float(np.mean([_energy(a[i], b[i]) for i in range(a.shape[0])]))


# ---- tests --------------------------------------------------------------------------------------------

def test_defaults_resolve_from_teacher(teacher):
    fc = FS.FlashConfig().resolve(teacher.meta)
    assert fc.steps == TEACHER_TOTAL // 4                      # 25% of the teacher's total steps
    assert fc.gen_lr == pytest.approx(1e-3 * 0.01) and fc.fake_lr == pytest.approx(1e-3 * 0.2)
    assert fc.num_steps == 2 and fc.stochastic and fc.weight == "dmd" and fc.variant == "OneDP-S"
    assert FS.FlashConfig(steps=7, gen_lr=1.0).resolve(teacher.meta).steps == 7
    with pytest.raises(ValueError, match="weight"):
        FS.FlashConfig(weight="l2")
    with pytest.raises(ValueError, match="t_min"):
        FS.FlashConfig(t_min=0.5, t_max=0.4)


def test_one_distillation_step(teacher):
    state, hist = FS.distill(teacher, SyntheticData(CFG, B, seed=3), None, flash_config=FC.replace(steps=1))
    assert len(hist) == 1 and int(state.step) == 1
    m = hist[0]
    assert all(np.isfinite(m[k]) for k in ("loss_gen", "loss_fake", "grad_norm_gen", "grad_norm_fake")), m
    assert m["grad_norm_gen"] > 0 and m["grad_norm_fake"] > 0
    moved = [float(jnp.max(jnp.abs(a - b))) for a, b in zip(jax.tree.leaves(state.gen),
                                                             jax.tree.leaves(teacher.params["action_dit"]))]
    assert max(moved) > 0  # G (a copy of the teacher's action DiT) was updated


def test_generator_moves_toward_teacher_distribution(teacher):
    """On a fixed batch, G's 2-step samples get closer (energy distance, 2 x 64 draws) to the teacher's
    10-step samples; and G drops into the policy's computation (prefill of the exported params)."""
    t0 = time.time()
    cond = _eval_conditioning(teacher)
    ref = _samples(teacher.params["action_dit"], cond, 10, 100)
    floor = _distance(_samples(teacher.params["action_dit"], cond, 10, 102), ref)
    before = _distance(_samples(teacher.params["action_dit"], cond, 2, 101), ref)
    state, hist = FS.distill(teacher, SyntheticData(CFG, B, seed=0, num_batches=1), None,
                             flash_config=FC.replace(steps=40))
    after = _distance(_samples(state.gen, cond, 2, 101), ref)
    print(f"energy distance to the teacher's 10-step samples: 2-step teacher {before:.4f} -> Flash G {after:.4f} "
          f"(10-step vs 10-step floor {floor:.4f}); {time.time() - t0:.1f}s")
    assert np.isfinite(after) and after < 0.85 * before, (before, after, floor)

    # The distilled params are the policy's: the prefill of the exported params is the KV that G read
    # (teacher video K/V, G's own context K/V), so make_policy_fn(num_steps=2) computes G's samples.
    # (flash_kv is build_context + prefill as in policy_apply; with the exported params it is the policy's.)
    params = FS.policy_params(teacher.params, state.gen)
    batch = {k: v[:2] for k, v in _batch(SyntheticData(CFG, B, seed=0, num_batches=1)).items()}
    kv_t, ctx = _prefill(teacher.params, batch, jax.random.key(5))
    kv_p, _ = _prefill(params, batch, jax.random.key(5))
    for x, y in zip(jax.tree.leaves(kv_p), jax.tree.leaves(FS._kv_for(state.gen, kv_t, ctx, CFG))):
        np.testing.assert_allclose(x, y, rtol=1e-6, atol=1e-6)


class _Kill(Exception):
    pass


def test_resume_is_exact_and_export_is_a_policy_checkpoint(teacher, tmp_path):
    n, k = 4, 2
    ref_state, ref = FS.distill(teacher, SyntheticData(CFG, B, seed=1), None, flash_config=FC.replace(steps=n))

    def kill(step, _m):
        if step == k + 1:  # one step past the checkpoint is lost
            raise _Kill

    ck = str(tmp_path / "flash")
    fc = FC.replace(steps=n, ckpt_every=k)
    with pytest.raises(_Kill):
        FS.distill(teacher, SyntheticData(CFG, B, seed=1), ck, flash_config=fc, callback=kill)
    with pytest.raises(ValueError, match="resume"):
        FS.distill(teacher, SyntheticData(CFG, B, seed=1), ck, flash_config=fc)
    with pytest.raises(ValueError, match="another distillation config"):
        FS.distill(teacher, SyntheticData(CFG, B, seed=1), ck, flash_config=fc.replace(fake_lr=5e-4), resume=True)
    state, resumed = FS.distill(teacher, SyntheticData(CFG, B, seed=1), ck, flash_config=fc, resume=True)
    assert [m["step"] for m in resumed] == list(range(k + 1, n + 1))
    for a, b in zip(ref[k:], resumed):
        for key in ("loss_gen", "loss_fake", "grad_norm_gen", "grad_norm_fake"):
            assert a[key] == b[key], (a["step"], key, a[key], b[key])  # bit-exact on the CPU
    for x, y in zip(jax.tree.leaves((state.gen, state.fake)), jax.tree.leaves((ref_state.gen, ref_state.fake))):
        np.testing.assert_array_equal(x, y)

    # An ordinary ForeWAM checkpoint: the teacher's params with action_dit = G, the teacher's meta + flash.
    meta = read_meta(ck)
    assert meta["step"] == n and meta["data"]["index"] == n
    assert meta["flash"]["num_steps"] == 2 and meta["flash"]["teacher"] == teacher.path
    assert meta["flash"]["stochastic"] is True and meta["norm_stats"] == teacher.meta["norm_stats"]
    assert meta["model_config"] == teacher.meta["model_config"]
    st, _ = restore_latest(ck)
    for x, y in zip(jax.tree.leaves(st.params["action_dit"]), jax.tree.leaves(state.gen)):
        np.testing.assert_array_equal(x, y)
    for x, y in zip(jax.tree.leaves(st.params["video_dit"]), jax.tree.leaves(teacher.params["video_dit"])):
        np.testing.assert_array_equal(x, y)

    from forewam_jax.policy import load_checkpoint_policy
    from mjx_envs.evaluation import make_policy

    pol = make_policy(f"forewam:{ck}")          # evaluate.py --policy forewam:CKPT -> load_checkpoint_policy
    assert pol.num_steps == 2 and pol.name.endswith(":2steps")
    for x, y in zip(jax.tree.leaves(pol.params["action_dit"]), jax.tree.leaves(state.gen)):
        np.testing.assert_array_equal(x, y)
    assert make_policy(f"forewam:{ck}:4").num_steps == 4               # an explicit STEPS wins
    assert load_checkpoint_policy(teacher.path).num_steps == 10        # an ordinary checkpoint keeps 10

    # A Flash checkpoint is no teacher.
    with pytest.raises(ValueError, match="already a distilled"):
        FS.load_teacher(ck)


def test_bad_teacher_is_refused_naming_the_path(tmp_path, capsys):
    missing = str(tmp_path / "nope")
    with pytest.raises(ValueError, match="nope: no such checkpoint folder"):
        FS.load_teacher(missing)
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ValueError, match="empty is not a ForeWAM checkpoint folder"):
        FS.load_teacher(str(empty))
    la = tmp_path / "la_teacher"
    la.mkdir()
    (la / "params.msgpack").write_bytes(b"")
    with pytest.raises(ValueError, match="latent-action teacher folder"):
        FS.load_teacher(str(la))

    from forewam_jax.train.cli import main

    assert main(["--stage", "flash", "--teacher", missing, "--data", "synthetic"]) == 2
    assert f"{missing}: no such checkpoint folder" in capsys.readouterr().err
    assert main(["--stage", "flash", "--data", "synthetic"]) == 2
    assert "--teacher" in capsys.readouterr().err


def test_train_py_stage_flash(teacher_dir, tmp_path, capsys):
    from forewam_jax.train.cli import main

    ck = str(tmp_path / "run")
    args = ["--stage", "flash", "--teacher", teacher_dir, "--data", "synthetic", "--ckpt-dir", ck, "--batch-size",
            str(B), "--gen-lr", str(FC.gen_lr), "--fake-lr", str(FC.fake_lr), "--fake-updates", str(FC.fake_updates),
            "--log-every", "1", "--ckpt-every", "1"]
    assert main(args + ["--steps", "1"]) == 0
    out = capsys.readouterr().out
    assert "OneDP-S" in out and "flash step 1/1" in out and f"forewam:{ck}" in out
    meta = read_meta(ck)
    assert meta["step"] == 1 and meta["flash"]["num_steps"] == 2 and meta["flash"]["config"]["gen_lr"] == FC.gen_lr
    assert main(args + ["--steps", "2"]) == 2                       # a run is there: refuse without --resume
    assert "--resume" in capsys.readouterr().err
    assert main(args + ["--steps", "2", "--resume"]) == 0           # constant lrs: a resume may extend the run
    assert "resumed from" in capsys.readouterr().out and read_meta(ck)["step"] == 2
    assert main(args[:-4] + ["--ckpt-dir", teacher_dir]) == 2        # never into the teacher's folder
    assert "teacher's folder" in capsys.readouterr().err

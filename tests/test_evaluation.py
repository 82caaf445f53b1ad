"""evaluate.py end to end on the CPU (2 worlds, 32x32, a few steps), resume, flags, planning."""

import collections
import json
import sys

import numpy as np
import pytest

pytest.importorskip("mujoco")

from mjx_envs import sources  # noqa: E402

needs_sources = pytest.mark.skipif(not (sources.sources_available() and sources.libero_plus_available()),
                                   reason="LIBERO sources not fetched (python -m mjx_envs.sources)")

from mjx_envs import evaluation as E  # noqa: E402
from mjx_envs.cli import main  # noqa: E402
from mjx_envs.control import OSCConfig  # noqa: E402

ARGS = ["--suite", "libero_object", "--tasks", "0", "--episodes-per-task", "3", "--num-worlds", "2",
        "--max-steps", "3", "--wait-steps", "1", "--image-size", "32", "--no-progress"]


@needs_sources
def test_evaluate_end_to_end_and_resume(tmp_path, capsys):
    out = tmp_path / "run"
    rc = main(ARGS + ["--perturb", "camera", "--level", "2", "--policy", "zero", "--out", str(out), "--video", "1"])
    assert rc == 0
    res = json.loads((out / "results.json").read_text())
    eps = res["episodes"]
    assert len(eps) == 3 and {e["init_id"] for e in eps} == {0, 1, 2}
    for e in eps:
        assert e["axis"] == "camera" and e["level"] == 2 and e["success"] is False and e["steps"] == 3
        assert {"azimuth_deg", "distance_scale", "plus_task"} <= set(e["params"])
    assert res["summary"]["overall"]["episodes"] == 3
    # the cost of each finished batch, written as it ends (what a stopped run leaves behind)
    prog = json.loads((out / "timings.json").read_text())
    assert prog["timings"][0]["batch_s"] == res["summary"]["timings"][0]["batch_s"] and len(prog["timings"][0]["batch_s"]) == 2
    assert res["summary"]["axes"]["camera"]["levels"]["2"]["success_rate"] == 0.0
    assert (out / "success.png").stat().st_size > 0
    assert len(list((out / "videos").glob("*.mp4"))) == 1
    assert "libero_object" in capsys.readouterr().out  # the table

    lines = (out / "episodes.jsonl").read_text().splitlines()
    # a run with the same folder but without --resume refuses instead of mixing two runs
    assert main(ARGS + ["--perturb", "camera", "--level", "2", "--out", str(out)]) == 2
    assert "--resume" in capsys.readouterr().err
    # --resume after a "crash" that lost the last episode redoes only that one
    (out / "episodes.jsonl").write_text("\n".join(lines[:2]) + "\n" + '{"key": "torn')
    assert main(ARGS + ["--perturb", "camera", "--level", "2", "--out", str(out), "--resume"]) == 0
    err = capsys.readouterr().err
    assert "2 already done, 1 to run" in err
    res2 = json.loads((out / "results.json").read_text())
    assert sorted(e["key"] for e in res2["episodes"]) == sorted(e["key"] for e in eps)
    assert [e["params"] for e in sorted(res2["episodes"], key=lambda e: e["key"])] == \
        [e["params"] for e in sorted(eps, key=lambda e: e["key"])]  # same sampled perturbations


@needs_sources
def test_evaluate_layout_axis_adds_objects(tmp_path, capsys):
    """--perturb layout --layout add: LEVEL stand-ins per episode, in the scene with distractor slots."""
    out = tmp_path / "lay"
    args = ["--suite", "libero_spatial"] + ARGS[2:]
    assert main(args + ["--perturb", "layout", "--layout", "add", "--level", "2", "--out", str(out)]) == 0
    res = json.loads((out / "results.json").read_text())
    assert len(res["episodes"]) == 3 and res["summary"]["timings"][0]["distractor_slots"] == 5
    for e in res["episodes"]:
        assert e["params"]["kind"] == "add" and len(e["params"]["distractors"]) == 2 and e["steps"] == 3
        assert not e["failed"]


@pytest.mark.parametrize("flags,msg", [
    (["--level", "7"], "invalid choice"),
    (["--suite", "libero_100"], "invalid choice"),
    (["--num-worlds", "0"], "--num-worlds must be >= 1"),
    (["--tasks", "12"], "task ids in 0..9"),
    (["--policy", "banana"], "--policy must be"),
    (["--policy", "replay:/nonexistent.hdf5"], "does not exist"),
    (["--suite", "libero_plus", "--perturb", "camera"], "--plus-categories"),
    (["--plus-suites", "libero_goal"], "--plus-suites applies to --suite libero_plus only"),
    (["--suite", "libero_plus", "--plus-suites", "libero_90"], "invalid choice"),
    (["--layout", "swap"], "invalid choice"),
    (["--layer-unroll", "30"], "--layer-unroll apply to forewam:CKPT policies only"),
    (["--policy-dtype", "float16"], "invalid choice"),
    (["--naccdmax-per-world", "0"], "--naccdmax-per-world must be >= 1"),
    (["--substep-unroll", "0"], "--substep-unroll must be an int >= 1"),
    (["--warp-graph-mode", "CUDA"], "--warp-graph-mode must be one of WARP, NONE"),
    (["--render", "sometimes"], "invalid choice"),
    (["--osc-refresh", "joints"], "invalid choice"),
    (["--action-kv-layout", "slots"], "--action-kv-layout apply to forewam:CKPT policies only"),
    (["--action-kv-layout", "ring"], "invalid choice"),
    (["--policy", "forewam:/nonexistent", "--layer-unroll", "0"], "--layer-unroll must be >= 1"),
])
def test_bad_flags(tmp_path, capsys, flags, msg):
    try:
        rc = main(["--out", str(tmp_path / "x"), "--no-progress"] + flags)
    except SystemExit as e:  # argparse choices
        rc = e.code
    assert rc == 2
    assert msg in capsys.readouterr().err


@needs_sources
def test_libero_plus_plan_matches_task_list():
    from mjx_envs import libero_plus
    from mjx_envs.scene import PortSettings, build_scene
    from mjx_envs.perturb import Targets

    cache = {}

    def targets_for(suite, task, distractors=False):
        k = (suite, task, distractors)
        if k not in cache:
            cache[k] = Targets.from_model(*build_scene(suite, task, settings=PortSettings(distractors=distractors)))
        return cache[k]

    cfg = E.EvalConfig(suite="libero_plus", tasks=(0,), plus_categories=("camera", "noise", "layout"))
    specs = E.plan_episodes(cfg, targets_for)
    expect = [p for s in E.SUITES for p in libero_plus.load_tasks(s)
              if p.base_task == 0 and p.category in ("camera", "noise", "layout")]
    assert sorted(s.key for s in specs) == sorted(f"libero_plus/{p.name}" for p in expect)
    assert not [s for s in specs if s.skip_reason]  # _add_ tasks run with stand-in objects
    lay = [s for s in specs if s.axis == "layout"]
    assert lay and all(s.init_row is not None for s in lay)
    adds = [s for s in lay if "_add_" in s.key]
    assert adds and all(s.distractors for s in adds) and not any(s.distractors for s in lay if s not in adds)
    for s in adds:  # the base task's row layout, and one placed stand-in per upstream object
        p = next(p for p in expect if f"libero_plus/{p.name}" == s.key)
        assert s.init_row.shape == (cache[(s.suite, 0, True)].init_state_len,)
        placed = s.params["values"]["distractors"]
        assert [e["upstream_category"] for e in placed] == [c for _, c, _ in p.added_objects]
        assert int(s.params["arrays"]["distractor_on"].sum()) == len(p.added_objects)
    cam = next(s for s in specs if s.axis == "camera")
    p = next(p for p in expect if f"libero_plus/{p.name}" == cam.key)
    assert cam.params["values"]["azimuth_deg"] == p.azimuth_deg
    # --plus-suites (a --jobs worker's restriction): that suite's episodes of the full plan, same parameters
    import dataclasses

    goal = E.plan_episodes(dataclasses.replace(cfg, plus_suites=("libero_goal",)), targets_for)
    assert goal and [s.key for s in goal] == [s.key for s in specs if s.suite == "libero_goal"]
    full = {s.key: s for s in specs}
    assert all(json.dumps(s.params["values"], sort_keys=True, default=str)
               == json.dumps(full[s.key].params["values"], sort_keys=True, default=str) for s in goal)


def test_replay_policy_reads_libero_hdf5(tmp_path):
    import h5py

    path = tmp_path / "demo.hdf5"
    with h5py.File(path, "w") as f:
        for i in range(2):
            f.create_dataset(f"data/demo_{i}/actions", data=np.full((4, 7), 0.1 * (i + 1), np.float32))
    pol = E.make_policy(f"replay:{path}")
    ctx = E.PolicyContext(state=None, instructions=["a", "b", "c"], rng=None, env=None,
                          init_ids=np.array([1, 0, 5]), t=2)
    a = pol(None, ctx)
    np.testing.assert_allclose(a[:, 0, 0], [0.2, 0.1, 0.0])
    bad = tmp_path / "bad.hdf5"
    with h5py.File(bad, "w") as f:
        f.create_dataset("x", data=np.zeros(3))
    with pytest.raises(ValueError, match="no 'data' group"):
        E.make_policy(f"replay:{bad}")


def test_summary_and_table():
    recs = [dict(suite="libero_goal", task=t % 2, axis="light", level=1 + t % 2, success=bool(t % 3 == 0))
            for t in range(6)] + [dict(suite="libero_goal", task=0, axis="layout", level=1, success=False,
                                       skipped=True)]
    s = E.summarize(recs)
    assert s["overall"]["episodes"] == 6 and s["overall"]["successes"] == 2 and s["skipped"] == 1
    assert s["suites"]["libero_goal"]["tasks"]["0"]["successes"] == 1 == s["suites"]["libero_goal"]["tasks"]["1"]["successes"]
    assert s["axes"]["light"]["levels"]["2"]["episodes"] == 3
    table = E.format_table(s)
    assert "libero_goal" in table and "33.3" in table and "1 skipped" in table


@needs_sources
def test_evaluate_forewam_checkpoint(tmp_path, capsys):
    """A checkpoint written by train.py plugs into evaluate.py (tiny preset: 32x32 views, 8-step chunks)."""
    from forewam_jax.train.cli import main as train_main

    ck = tmp_path / "ckpt"
    assert train_main(["--data", "synthetic", "--preset", "tiny", "--steps", "1", "--ckpt-dir", str(ck),
                       "--log-every", "1"]) == 0
    out = tmp_path / "ev"
    args = [a for a in ARGS if a not in ("--image-size", "32")]
    assert main(args + ["--policy", f"forewam:{ck}:2", "--replan-steps", "2", "--out", str(out)]) == 0
    res = json.loads((out / "results.json").read_text())
    assert res["run"]["policy"].startswith("forewam:ckpt@1:2steps")
    # The same checkpoint run another way: the override reaches the policy and its recorded name.
    out2 = tmp_path / "ev_unrolled"
    assert main(args + ["--policy", f"forewam:{ck}:2", "--replan-steps", "2", "--layer-unroll", "2",
                        "--out", str(out2)]) == 0
    assert json.loads((out2 / "results.json").read_text())["run"]["policy"] == res["run"]["policy"] + ":layer_unroll=2"
    out3 = tmp_path / "ev_slots"
    assert main(args + ["--policy", f"forewam:{ck}:2", "--replan-steps", "2", "--action-kv-layout", "slots",
                        "--out", str(out3)]) == 0
    res3 = json.loads((out3 / "results.json").read_text())
    from forewam_jax.config import ACTION_KV_LAYOUTS

    assert E.ACTION_KV_LAYOUTS == ACTION_KV_LAYOUTS  # the flag offers the model's layouts
    assert res3["run"]["policy"] == res["run"]["policy"] + ":action_kv_layout=slots"
    assert [e["success"] for e in res3["episodes"]] == [e["success"] for e in res["episodes"]]
    assert len(res["episodes"]) == 3 and all(e["steps"] == 3 for e in res["episodes"])
    assert "fallback encoder" in capsys.readouterr().err
    assert main(["--policy", f"forewam:{tmp_path / 'nothing'}", "--out", str(tmp_path / "e2"), "--no-progress"]) == 2
    assert "does not exist" in capsys.readouterr().err


class _ImageCountingPolicy:
    """A vision policy stand-in: 3-step chunks of zeros; records whether each call got images."""
    name = "counting"
    multi_task = True
    needs_images = True

    def __init__(self):
        self.calls = []

    def __call__(self, obs, ctx):
        self.calls.append((ctx.t, "agentview_image" in obs and "robot0_eye_in_hand_image" in obs))
        return np.zeros((len(ctx.instructions), 3, 7), np.float32)


@needs_sources
@pytest.mark.parametrize("render", ["auto", "always"])
def test_a_vision_policy_gets_images_on_every_call(tmp_path, render):
    """Replanning every 2 steps over 5: the policy is called at steps 0, 2 and 4 and each call gets
    both images, whether the harness renders only the steps those calls read (auto) or every step;
    the episodes are the same."""
    pol = _ImageCountingPolicy()
    cfg = E.EvalConfig(suite="libero_goal", tasks=(0,), episodes_per_task=2, num_worlds=2, max_steps=5, num_wait=1,
                       replan_steps=2, image_size=32, render=render, out=str(tmp_path / render), progress=False)
    E.run_evaluation(cfg, policy=pol)
    assert pol.calls == [(0, True), (2, True), (4, True)]
    eps = json.loads((tmp_path / render / "results.json").read_text())["episodes"]
    assert [(e["steps"], e["success"], e["failed"]) for e in eps] == [(5, False, False)] * 2


def test_zero_and_random_policies_honour_the_replan_steps():
    """The stand-in policies return chunks of ``horizon`` actions (the evaluation's --replan-steps):
    a one-action chunk would make the loop call them, and render, on every step."""
    ctx = E.PolicyContext(state=None, instructions=["a", "b"], rng=None, env=None, init_ids=np.zeros(2, int), t=0)
    z = E.make_policy("zero", horizon=4)(None, ctx)
    assert z.shape == (2, 4, 7) and not z.any()
    rp = E.make_policy("random", seed=3, horizon=6)
    r1, r2 = rp(None, ctx), rp(None, ctx)
    assert r1.shape == r2.shape == (2, 6, 7) and np.abs(r1).max() <= 1 and not np.array_equal(r1, r2)
    np.testing.assert_array_equal(E.make_policy("random", seed=3, horizon=6)(None, ctx), r1)  # seeded
    for bad in (0, -2, 2.5, True):
        with pytest.raises(ValueError, match="horizon .* must be an int >= 1"):
            E.make_policy("zero", horizon=bad)


@needs_sources
def test_zero_policy_renders_only_on_replanning_steps(tmp_path, monkeypatch):
    """--policy zero --render replan --replan-steps 2 over 5 steps: the cameras run for the obs of
    policy steps 0, 2 and 4 only (the last wait step's and those of steps 1 and 3), as for a vision
    policy replanning every 2 steps; before 2026-12-25 the zero policy's one-action chunk made
    every step render."""
    from mjx_envs import env as ENV

    renders = []
    real = ENV.LiberoEnv.step

    def step(self, state, actions, render=None):
        renders.append(render)
        return real(self, state, actions, render=render)

    monkeypatch.setattr(ENV.LiberoEnv, "step", step)
    cfg = E.EvalConfig(suite="libero_goal", tasks=(0,), episodes_per_task=2, num_worlds=2, max_steps=5, num_wait=1,
                       replan_steps=2, image_size=32, render="replan", policy="zero", out=str(tmp_path / "o"),
                       progress=False)
    E.run_evaluation(cfg)
    assert renders == [True, False, True, False, True, False]  # the wait step, then policy steps 0-4


def test_env_options_reach_the_env(monkeypatch):
    """The speed options (substep unroll, MJX-warp's graph mode, CCD slots) are what the env is made
    with; unset, the evaluation leaves them to the env's own defaults."""
    import mjx_envs

    seen = []
    monkeypatch.setattr(mjx_envs, "make", lambda *a, **kw: seen.append(kw) or "env")
    rows = [("scene", np.zeros((2, 5)))]
    cfg = E.EvalConfig(suite="libero_goal", substep_unroll=3, warp_graph_mode="WARP_STAGED_EX", naccdmax_per_world=64,
                       osc_refresh="robot")
    assert E._make_env(cfg, rows, "libero_goal", [0], 4, {}, 32) == "env"
    kw = seen[-1]
    assert kw["osc_config"].substep_unroll == 3 and kw["warp_graph_mode"] == "WARP_STAGED_EX"
    assert kw["osc_config"].refresh == "robot"
    assert kw["naccdmax_per_world"] == 64 and kw["num_worlds"] == 4
    E._make_env(E.EvalConfig(suite="libero_goal"), rows, "libero_goal", [0], 4, {}, 32)
    assert "warp_graph_mode" not in seen[-1] and seen[-1]["osc_config"].substep_unroll == 1
    assert seen[-1]["osc_config"].refresh == OSCConfig().refresh
    with pytest.raises(ValueError, match="--osc-refresh must be one of"):
        E.EvalConfig(suite="libero_goal", osc_refresh="joints").validate()


@needs_sources
def test_too_few_ccd_slots_are_recorded_as_failed_episodes(tmp_path, monkeypatch):
    """--naccdmax-per-world reaches the env: one slot per world overflows libero_goal's convex
    narrowphase, and every episode is recorded as failed with the reason, not as a plain miss.
    The env's Warp graphs are released once it is done with (one env: once)."""
    released = []
    monkeypatch.setattr(E, "release_warp_graphs", lambda: released.append(1) or 0)
    assert main(["--suite", "libero_goal", "--tasks", "0", "--episodes-per-task", "2", "--num-worlds", "2",
                 "--max-steps", "2", "--wait-steps", "1", "--no-progress", "--policy", "zero", "--render", "never",
                 "--naccdmax-per-world", "1", "--out", str(tmp_path / "o")]) == 0
    eps = json.loads((tmp_path / "o" / "results.json").read_text())["episodes"]
    assert len(eps) == 2 and all(e["failed"] and not e["success"] for e in eps)
    assert all(e["reason"].startswith("unstable") for e in eps)
    assert released == [1]


@needs_sources
def test_tasks_of_one_scene_run_in_one_env(tmp_path, monkeypatch):
    """libero_goal's tasks share one scene: one env for both tasks (a batch mixes them, each world
    with its own task, instruction and init state); --no-merge-tasks builds one env per task, each
    after the one before is freed (its device memory, for the next)."""
    import weakref
    from mjx_envs.tasks import get_task

    args = ["--suite", "libero_goal", "--tasks", "0", "7", "--episodes-per-task", "2", "--num-worlds", "3",
            "--max-steps", "2", "--wait-steps", "1", "--no-progress", "--policy", "zero"]
    assert main(args + ["--out", str(tmp_path / "m")]) == 0
    res = json.loads((tmp_path / "m" / "results.json").read_text())
    tim = res["summary"]["timings"]
    assert [(t["tasks"], t["worlds"], len(t["batch_s"])) for t in tim] == [([0, 7], 3, 2)]
    eps = sorted(res["episodes"], key=lambda e: e["key"])
    assert [(e["task"], e["init_id"]) for e in eps] == [(0, 0), (0, 1), (7, 0), (7, 1)]
    for e in eps:
        t = get_task("libero_goal", e["task"])
        assert e["task_name"] == t.name and e["instruction"] == t.language
        assert e["steps"] == 2 and not e["success"] and not e["failed"]
    made, real_make = [], E._make_env

    def make(*a, **k):
        assert all(r() is None for r in made), "the previous group's env is still alive"
        env = real_make(*a, **k)
        made.append(weakref.ref(env))
        return env

    monkeypatch.setattr(E, "_make_env", make)
    assert main(args + ["--out", str(tmp_path / "s"), "--no-merge-tasks"]) == 0
    tim = json.loads((tmp_path / "s" / "results.json").read_text())["summary"]["timings"]
    assert [(t["tasks"], t["worlds"]) for t in tim] == [([0], 2), ([7], 2)] and len(made) == 2


@needs_sources
def test_sampled_layout_episodes_share_their_scenes_env(tmp_path):
    """Our layout axis shifts placement groups (and adds objects): libero_spatial's tasks 0 and 1
    have the same groups, task 3's differ (its objects start elsewhere); all three share the
    scene's env with distractor slots, each world shifting its own task's groups, and the records
    and parameters are those of one env per task."""
    args = ["--suite", "libero_spatial", "--tasks", "0", "1", "3", "--perturb", "layout", "--level", "4",
            "--episodes-per-task", "2", "--num-worlds", "4", "--max-steps", "2", "--wait-steps", "1",
            "--no-progress", "--policy", "zero", "--render", "never"]
    assert main(args + ["--out", str(tmp_path / "m")]) == 0
    res = json.loads((tmp_path / "m" / "results.json").read_text())
    assert [(t["tasks"], t["worlds"], t["distractor_slots"] > 0) for t in res["summary"]["timings"]] == [
        ([0, 1, 3], 4, True)]
    # both kinds ran in the shared env, task 3's shifts too (an env refuses a shift of a group not
    # of the world's task)
    assert {e["params"]["kind"] for e in res["episodes"]} == {"shift", "add"}
    assert any(e["params"]["kind"] == "shift" for e in res["episodes"] if e["task"] == 3)
    assert main(args + ["--out", str(tmp_path / "s"), "--no-merge-tasks"]) == 0
    sep = json.loads((tmp_path / "s" / "results.json").read_text())
    assert len(sep["summary"]["timings"]) == 3

    def recs(r):
        return sorted((e["key"], e["task"], e["init_id"], e["steps"], e["success"], e["failed"],
                       json.dumps(e["params"], sort_keys=True)) for e in r["episodes"])
    assert recs(res) == recs(sep) and len(recs(res)) == 6


@needs_sources
def test_tasks_of_one_union_scene_run_in_one_env(tmp_path):
    """libero_object's tasks differ in their objects: they share one union-scene env (each world
    parks the objects its task lacks); --no-merge-tasks gives the same records, one env per task."""
    args = ["--suite", "libero_object", "--tasks", "2", "6", "--episodes-per-task", "1", "--num-worlds", "2",
            "--max-steps", "3", "--wait-steps", "1", "--no-progress", "--policy", "zero", "--render", "never"]
    assert main(args + ["--out", str(tmp_path / "m")]) == 0
    res = json.loads((tmp_path / "m" / "results.json").read_text())
    assert [(t["tasks"], t["worlds"]) for t in res["summary"]["timings"]] == [([2, 6], 2)]
    assert main(args + ["--out", str(tmp_path / "s"), "--no-merge-tasks"]) == 0
    sep = json.loads((tmp_path / "s" / "results.json").read_text())
    assert [(t["tasks"], t["worlds"]) for t in sep["summary"]["timings"]] == [([2], 1), ([6], 1)]

    def recs(r):
        return sorted((e["key"], e["task_name"], e["instruction"], e["steps"], e["success"], e["failed"])
                      for e in r["episodes"])
    assert recs(res) == recs(sep) and len(recs(res)) == 2
    # background episodes share the union env too (textures planned by name), with the same parameters
    bg_args = args + ["--perturb", "background", "--level", "3"]
    assert main(bg_args + ["--out", str(tmp_path / "b")]) == 0
    bg = json.loads((tmp_path / "b" / "results.json").read_text())
    assert [(t["tasks"], t["worlds"]) for t in bg["summary"]["timings"]] == [([2, 6], 2)]
    assert main(bg_args + ["--out", str(tmp_path / "bs"), "--no-merge-tasks"]) == 0
    bgs = json.loads((tmp_path / "bs" / "results.json").read_text())
    assert recs(bg) == recs(bgs)
    params = sorted((e["key"], json.dumps(e["params"], sort_keys=True)) for e in bg["episodes"])
    assert params == sorted((e["key"], json.dumps(e["params"], sort_keys=True)) for e in bgs["episodes"])
    assert all(set(e["params"]["textures"]) == set(e["params"]["tints"]) == {"floor", "wall"}
               for e in bg["episodes"])


# LIBERO-Plus's layout tasks of base tasks 0 and 1, one with added objects and one without per task
# (added objects in libero_spatial only); source run here and in --jobs workers (other processes)
FEW_PLUS = """
def few(suite=None, category=None):
    out = []
    for p in real(suite, category):
        if p.base_task in (0, 1) and p.category == "layout":
            if not any(q.base_task == p.base_task and bool(q.added_objects) == bool(p.added_objects) for q in out):
                out.append(p)
    return out if suite in ("libero_spatial", "libero_object") else []
"""


def _few_plus_tasks(real):
    ns = {"real": real}
    exec(FEW_PLUS, ns)
    return ns["few"]


@needs_sources
def test_libero_plus_layout_tasks_share_their_scenes_env(tmp_path, monkeypatch):
    """LIBERO-Plus layout episodes (own init rows, fixture shifts, added objects) of tasks of one
    scene run in one env, and those of a union scene in its env: a scene with episodes that add
    objects runs all of its episodes in its env with distractor slots (libero_object's in its union
    scene with slots). Same records as one env per task and kind, and as --jobs workers, one per scene."""
    from mjx_envs import libero_plus

    monkeypatch.setattr(libero_plus, "load_tasks", _few_plus_tasks(libero_plus.load_tasks))
    args = ["--suite", "libero_plus", "--plus-categories", "layout", "--tasks", "0", "1", "--num-worlds", "4",
            "--max-steps", "2", "--wait-steps", "1", "--no-progress", "--policy", "zero", "--render", "never"]
    assert main(args + ["--out", str(tmp_path / "m")]) == 0
    res = json.loads((tmp_path / "m" / "results.json").read_text())

    def envs(r):
        return sorted((t["suite"], t["tasks"], t["distractor_slots"] > 0, t["worlds"]) for t in r["summary"]["timings"])
    assert envs(res) == [("libero_object", [0, 1], True, 4), ("libero_spatial", [0, 1], True, 4)]
    # the union env's slots: the stand-in categories of its tasks (task 0's five and task 1's
    # salad dressing), each task placing its own
    assert {t["suite"]: t["distractor_slots"] for t in res["summary"]["timings"]} == {"libero_object": 6,
                                                                                       "libero_spatial": 5}
    assert main(args + ["--out", str(tmp_path / "s"), "--no-merge-tasks"]) == 0
    sep = json.loads((tmp_path / "s" / "results.json").read_text())
    assert len(sep["summary"]["timings"]) == 8  # per task: its scene, and its scene with slots

    def recs(r):
        return sorted((e["key"], e["task"], e["steps"], e["success"], e["failed"],
                       json.dumps(e["params"], sort_keys=True)) for e in r["episodes"])
    assert recs(res) == recs(sep) and len(recs(res)) == 8
    # each episode loaded its own LIBERO-Plus state: a row after its task's 50 (one env holds both
    # of a task's layout episodes, so their rows are 50 and 51; one env per task and kind: 50)
    ids = collections.defaultdict(list)
    for e in res["episodes"]:
        ids[(e["suite"], e["task"])].append(e["init_id"])
    assert all(sorted(v) == [50, 51] for v in ids.values()) and len(ids) == 4
    assert all(e["init_id"] == 50 for e in sep["episodes"])
    # --jobs: one worker per base suite's shared scenes (libero_spatial's two envs are linked by
    # their tasks), the same envs and records as the one-process run
    code = ("import sys; from mjx_envs import libero_plus; real = libero_plus.load_tasks; exec(%r); "
            "libero_plus.load_tasks = few; from mjx_envs.evaluation import _worker_main; "
            "sys.exit(_worker_main(sys.argv[1]))" % FEW_PLUS)
    monkeypatch.setattr(E, "_worker_cmd", lambda path: [sys.executable, "-c", code, str(path)])
    assert main(args + ["--out", str(tmp_path / "j"), "--jobs", "2"]) == 0
    par = json.loads((tmp_path / "j" / "results.json").read_text())
    assert sorted(p.name for p in (tmp_path / "j" / "jobs").iterdir()) == ["libero_object_tasks0-1",
                                                                           "libero_spatial_tasks0-1"]
    assert envs(par) == envs(res) and recs(par) == recs(res)
    cfg = json.loads((tmp_path / "j" / "jobs" / "libero_object_tasks0-1" / "config.json").read_text())
    assert cfg["suite"] == "libero_plus" and cfg["plus_suites"] == ["libero_object"] and cfg["tasks"] == [0, 1]


def test_scripted_policy_skips_unsupported_tasks(tmp_path, capsys, monkeypatch):
    """A task the scripted expert has no plan for is recorded as skipped with the reason (every task
    of the four suites has one since 2026-12-18, so the expert's answer is replaced here)."""
    from mjx_envs import expert

    monkeypatch.setattr(expert, "supported", lambda suite, task: not (suite == "libero_10" and task == 9))
    out = tmp_path / "s"
    args = [{"libero_object": "libero_10", "0": "9"}.get(a, a) for a in ARGS]
    assert main(args + ["--policy", "scripted", "--out", str(out)]) == 0
    res = json.loads((out / "results.json").read_text())
    assert len(res["episodes"]) == 3 and all(e["skipped"] and "no plan" in e["reason"] for e in res["episodes"])
    assert res["summary"]["skipped"] == 3 and res["summary"]["overall"]["episodes"] == 0


# ---- --jobs: worker processes, one task id each ------------------------------------------------
def _fake_workers(monkeypatch, tmp_path, crash=()):
    """Workers that write the episodes of their task as run_evaluation would (keys, fields, timings)
    without simulating; task ids in ``crash`` write one episode and exit 3. Starts go to a log."""
    started = tmp_path / "started.txt"
    code = """
import json, sys
from pathlib import Path
c = json.loads(Path(sys.argv[1]).read_text()); ts = c["tasks"]; t = ts[0]; d = Path(c["out"])
open(%r, "a").write((f"{t}" if len(ts) == 1 else f"{c['suite']}:{ts}") + "\\n")
have = {json.loads(l)["key"] for l in (d / "episodes.jsonl").read_text().splitlines()} if (d / "episodes.jsonl").exists() else set()
suites = ["libero_spatial", "libero_object", "libero_goal", "libero_10"] if c["suite"] == "all" else [c["suite"]]
recs = [dict(key=f"{su}/{k}/none/{e}", suite=su, task=k, episode=e, init_id=e, axis="none", level=None,
             params={}, instruction="i", success=(e + k) %% 2 == 0, steps=e + 1, failed=False, reason="r")
        for su in suites for k in ts for e in range(c["episodes_per_task"])]
recs = [r for r in recs if r["key"] not in have]
crash = t in %r
with open(d / "episodes.jsonl", "a") as f:
    for r in recs[:1] if crash else recs:
        f.write(json.dumps(r) + "\\n")
if crash:
    sys.exit(3)
if c["video"]:
    (d / "videos").mkdir(exist_ok=True); (d / "videos" / f"ep_{t}.mp4").write_bytes(b"v")
(d / "results.json").write_text(json.dumps({"summary": {"timings": [{"task": t}]}}))
""" % (str(started), tuple(crash))
    monkeypatch.setattr(E, "_worker_cmd", lambda path: [sys.executable, "-c", code, str(path)])
    return started


# one worker per task (--no-merge-tasks: libero_object's tasks would share one union-scene worker)
JOBS = ["--suite", "libero_object", "--tasks", "0", "1", "2", "--episodes-per-task", "3", "--no-progress",
        "--jobs", "2", "--no-merge-tasks"]


@needs_sources
def test_jobs_merge_every_worker_once(tmp_path, monkeypatch, capsys):
    started = _fake_workers(monkeypatch, tmp_path)
    out = tmp_path / "run"
    assert main(JOBS + ["--out", str(out), "--video", "1"]) == 0
    assert started.read_text().splitlines()[0] == "0"  # the first worker runs alone
    keys = [json.loads(line)["key"] for line in (out / "episodes.jsonl").read_text().splitlines()]
    assert sorted(keys) == sorted(f"libero_object/{t}/none/{e}" for t in range(3) for e in range(3))
    res = json.loads((out / "results.json").read_text())
    assert res["summary"]["overall"]["episodes"] == 9 and res["summary"]["overall"]["successes"] == 5
    assert sorted(t["task"] for t in res["summary"]["timings"]) == [0, 1, 2]
    assert [v.name for v in (out / "videos").glob("*.mp4")] == ["ep_0.mp4"]  # --video 1: one, moved up


def test_worker_units_keep_tasks_of_one_scene_together():
    """--jobs units: one per task, one for the tasks of a shared scene; a one-task unit first (it
    runs alone and fills the caches), then the shared-scene units, then the other tasks."""
    todo = [E.EpisodeSpec(key=f"{su}/{t}/none/0", suite=su, task=t, episode=0, init_id=0, axis="none", level=None,
                          params={}, instruction="i")
            for su in ("libero_spatial", "libero_object", "libero_goal") for t in (0, 1, 2)]
    scene = {"libero_spatial": "S", "libero_goal": "G"}
    units = E._worker_units(E.EvalConfig(suite="all", jobs=4), todo,
                            lambda su, t: {scene[su]} if su in scene else set())
    assert list(units.items()) == [
        ("libero_object_task0", ("libero_object", (0,))), ("libero_spatial_tasks0-1-2", ("libero_spatial", (0, 1, 2))),
        ("libero_goal_tasks0-1-2", ("libero_goal", (0, 1, 2))), ("libero_object_task1", ("libero_object", (1,))),
        ("libero_object_task2", ("libero_object", (2,)))]
    # nothing shared: one unit per task id, named as before
    for cfg in (E.EvalConfig(suite="libero_object", jobs=2), E.EvalConfig(suite="libero_plus", jobs=2)):
        units = E._worker_units(cfg, todo[3:6], lambda su, t: set())
        assert list(units.items()) == [(f"task{t}", (None, (t,))) for t in (0, 1, 2)]
    # LIBERO-Plus: a task's episodes may use two envs (added objects need the scene with slots);
    # tasks linked through any shared env are one unit, named by suite: 0-1 share "A", 1-2 "B"
    keys = {("libero_spatial", 0): {"A"}, ("libero_spatial", 1): {"A", "B"}, ("libero_spatial", 2): {"B"},
            ("libero_goal", 0): {"C"}, ("libero_goal", 1): {"D"}, ("libero_goal", 2): {"D"}}
    plus = [s for s in todo if s.suite != "libero_object"]
    units = E._worker_units(E.EvalConfig(suite="libero_plus", jobs=3), plus, lambda su, t: keys.get((su, t), set()))
    assert list(units.items()) == [("libero_goal_task0", ("libero_goal", (0,))),
                                   ("libero_spatial_tasks0-1-2", ("libero_spatial", (0, 1, 2))),
                                   ("libero_goal_tasks1-2", ("libero_goal", (1, 2)))]
    # a unit's worker config: LIBERO-Plus restricted to the unit's base suite
    cfg = E.EvalConfig(suite="libero_plus")
    assert E._unit_config(cfg, "libero_goal", (1, 2)) == {"plus_suites": ("libero_goal",), "tasks": (1, 2)}
    assert E._unit_config(E.EvalConfig(suite="all"), "libero_goal", (1,)) == {"suite": "libero_goal", "tasks": (1,)}


@needs_sources
def test_jobs_run_tasks_of_one_scene_in_one_worker(tmp_path, monkeypatch, capsys):
    started = _fake_workers(monkeypatch, tmp_path)
    out = tmp_path / "run"
    args = ["--suite", "all", "--tasks", "0", "1", "3", "--episodes-per-task", "2", "--no-progress", "--jobs", "3"]
    assert main(args + ["--out", str(out)]) == 0
    # libero_spatial's and libero_goal's tasks share their scene; libero_object's, and libero_10's
    # (the living room's 0 and 1 and the kitchen's 3), a union scene: one worker per suite, the first alone
    lines = started.read_text().splitlines()
    assert lines[0] == "libero_spatial:[0, 1, 3]"
    assert sorted(lines[1:]) == sorted(["libero_goal:[0, 1, 3]", "libero_object:[0, 1, 3]", "libero_10:[0, 1, 3]"])
    assert sorted(p.name for p in (out / "jobs").iterdir()) == [
        "libero_10_tasks0-1-3", "libero_goal_tasks0-1-3", "libero_object_tasks0-1-3", "libero_spatial_tasks0-1-3"]
    keys = [json.loads(line)["key"] for line in (out / "episodes.jsonl").read_text().splitlines()]
    assert len(keys) == len(set(keys)) == 4 * 3 * 2


@needs_sources
def test_jobs_failed_worker_keeps_the_rest_and_resumes(tmp_path, monkeypatch, capsys):
    out = tmp_path / "run"
    started = _fake_workers(monkeypatch, tmp_path, crash={1, 2})
    assert main(JOBS + ["--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert "task 1 (exit 3" in err and str(out / "jobs" / "task1" / "log.txt") in err and "task 2 (exit 3" in err
    assert len((out / "episodes.jsonl").read_text().splitlines()) == 5  # 3 + 1 + 1
    # without --resume the folder is refused; with it only the four missing episodes run
    assert main(JOBS + ["--out", str(out)]) == 2
    assert "--resume" in capsys.readouterr().err
    started.unlink()
    _fake_workers(monkeypatch, tmp_path)
    assert main(JOBS + ["--out", str(out), "--resume"]) == 0
    assert "5 already done, 4 to run" in capsys.readouterr().err
    assert started.read_text().splitlines() == ["1", "2"]
    keys = [json.loads(line)["key"] for line in (out / "episodes.jsonl").read_text().splitlines()]
    assert len(keys) == len(set(keys)) == 9


@needs_sources
def test_jobs_runs_real_workers_like_one_process(tmp_path, capsys):
    """Two real workers (zero policy, 1 world, 2 steps) give the records of the one-process run."""
    args = ["--suite", "libero_object", "--tasks", "0", "1", "--episodes-per-task", "1", "--num-worlds", "1",
            "--max-steps", "2", "--wait-steps", "1", "--no-progress", "--policy", "zero", "--no-merge-tasks"]
    assert main(args + ["--out", str(tmp_path / "par"), "--jobs", "2"]) == 0
    assert main(args + ["--out", str(tmp_path / "ser")]) == 0

    def recs(d):
        return sorted(((r["key"], r["success"], r["steps"], r["failed"])
                       for r in json.loads((tmp_path / d / "results.json").read_text())["episodes"]))
    assert recs("par") == recs("ser") and len(recs("par")) == 2
    assert (tmp_path / "par" / "jobs" / "task1" / "log.txt").exists()

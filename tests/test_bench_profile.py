"""bench/step_profile.py: the per-kernel table, the env's graph-mode option, a CPU run end to end."""

from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pytest

pytest.importorskip("mujoco")
pytest.importorskip("jax")

import mjx_envs  # noqa: E402
from bench import step_profile as sp  # noqa: E402
from mjx_envs import sources  # noqa: E402

needs_sources = pytest.mark.skipif(not sources.sources_available(),
                                   reason="LIBERO sources missing (pip install -e .[libero])")


def test_kernel_table_sums_each_kernel_per_step_heaviest_first():
    """Two steps: kernel a launched 4 times (1 ms each), b twice (3 ms each)."""
    res = [SimpleNamespace(name="a", elapsed=1.0)] * 4 + [SimpleNamespace(name="b", elapsed=3.0)] * 2
    rows = sp.kernel_table(res, steps=2)
    assert [r["kernel"] for r in rows] == ["b", "a"]
    b, a = rows
    assert b["launches_per_step"] == 1 and b["ms_per_step"] == pytest.approx(3.0)
    assert b["us_per_launch"] == pytest.approx(3000.0) and b["share"] == pytest.approx(0.6)
    assert a["launches_per_step"] == 2 and a["ms_per_step"] == pytest.approx(2.0) and a["share"] == pytest.approx(0.4)
    assert sp.kernel_table([], steps=1) == []
    with pytest.raises(ValueError, match="steps must be >= 1"):
        sp.kernel_table(res, steps=0)


def test_busy_time_counts_overlaps_once():
    assert sp.busy_ms([]) == 0
    assert sp.busy_ms([(0, 2), (1, 3), (5, 6), (5.5, 5.8)]) == pytest.approx(4.0)  # [0, 3] and [5, 6]
    assert sp.busy_ms([(4, 5), (0, 1)]) == pytest.approx(2.0)  # any order


def test_trace_summary_per_stream_and_op():
    """Two steps on two streams named by metadata: busy time per stream (overlap once), op totals."""
    ev = [{"ph": "M", "name": "process_name", "pid": 1, "args": {"name": "/device:GPU:0"}},
          {"ph": "M", "name": "thread_name", "pid": 1, "tid": 7, "args": {"name": "Stream #7"}},
          {"ph": "X", "pid": 1, "tid": 7, "name": "fusion_1", "ts": 0, "dur": 1000},
          {"ph": "X", "pid": 1, "tid": 7, "name": "fusion_1", "ts": 500, "dur": 1000},  # overlaps the first
          {"ph": "X", "pid": 1, "tid": 7, "name": "warp_kernel", "ts": 4000, "dur": 2000},
          {"ph": "X", "pid": 2, "tid": 1, "name": "host_op", "ts": 0, "dur": 6000},
          {"ph": "i", "pid": 1, "tid": 7, "name": "marker", "ts": 10},
          {"ph": "X", "pid": 2, "tid": 1, "name": "$context.py:13501 capture_begin", "ts": 10, "dur": 0}]
    t = sp.summarize_trace(ev, steps=2)
    gpu = next(r for r in t["streams"] if r["stream"] == "/device:GPU:0 / Stream #7")
    assert gpu["busy_ms_per_step"] == pytest.approx(1.75) and gpu["ops_per_step"] == 1.5
    assert gpu["span_ms_per_step"] == pytest.approx(3.0)
    assert t["streams"][0]["stream"] == "2 / 1" and t["streams"][0]["busy_ms_per_step"] == pytest.approx(3.0)
    ops = {o["op"]: o for o in t["ops"]}
    assert ops["fusion_1"]["ms_per_step"] == pytest.approx(1.0) and ops["fusion_1"]["count_per_step"] == 1
    assert ops["warp_kernel"]["stream"] == "/device:GPU:0 / Stream #7" and "marker" not in ops
    assert t["captures_per_step"] == 0.5  # one Warp graph capture over the two steps
    assert [o["op"] for o in sp.summarize_trace(ev, steps=1, top=1)["ops"]] == ["host_op"]
    with pytest.raises(ValueError, match="steps must be >= 1"):
        sp.summarize_trace(ev, steps=0)


def test_trace_summary_device_kernels_and_families():
    """The device streams alone: kernels by time with one launch's args, and families of kernel names
    that differ only by their number; host ops are not in them."""
    ev = [{"ph": "M", "name": "process_name", "pid": 1, "args": {"name": "/device:GPU:0"}},
          {"ph": "X", "pid": 1, "tid": 7, "name": "loop_add_fusion_1", "ts": 0, "dur": 3},
          {"ph": "X", "pid": 1, "tid": 7, "name": "loop_add_fusion_12", "ts": 5, "dur": 5},
          {"ph": "X", "pid": 1, "tid": 7, "name": "loop_add_fusion_12", "ts": 20, "dur": 4},
          {"ph": "X", "pid": 1, "tid": 7, "name": "memcpy128", "ts": 30, "dur": 8, "args": {"bytes": 3670016}},
          {"ph": "X", "pid": 2, "tid": 1, "name": "host_op_3", "ts": 0, "dur": 100}]
    t = sp.summarize_trace(ev, steps=1)
    assert [o["op"] for o in t["device_ops"]] == ["loop_add_fusion_12", "memcpy128", "loop_add_fusion_1"]
    memcpy = t["device_ops"][1]
    assert memcpy["us_per_launch"] == 8 and memcpy["args"] == {"bytes": "3670016"}
    fams = {f["family"]: f for f in t["device_families"]}
    assert set(fams) == {"loop_add_fusion", "memcpy"}
    assert fams["loop_add_fusion"]["names"] == 2 and fams["loop_add_fusion"]["count_per_step"] == 3
    assert fams["loop_add_fusion"]["us_per_launch"] == pytest.approx(4.0)
    assert t["device_launches_per_step"] == 4


def test_env_refuses_an_unknown_graph_mode():
    with pytest.raises(ValueError, match="warp_graph_mode must be one of WARP, NONE"):
        mjx_envs.make("libero_goal", 0, num_worlds=1, render=False, warp_graph_mode="CUDA")


@needs_sources
def test_step_profile_runs_on_the_cpu(tmp_path):
    out = tmp_path / "p.json"
    assert sp.main(["--suite", "libero_goal", "--worlds", "1", "--steps", "1", "--no-render", "--out", str(out)]) == 0
    rep = json.loads(out.read_text())
    assert rep["device"].startswith("cpu") and rep["args"]["worlds"] == 1
    row = rep["modes"]["default"]  # the CPU has no CUDA graphs to compare: one row
    assert row["step_s"] > 0 and row["first_step_s"] > 0 and row["failed_worlds"] == 0
    # the queued steps: handing them over cannot take longer than their finishing
    assert 0 < row["dispatch_s_per_step"] <= row["queued_s_per_step"]
    with pytest.raises(SystemExit):
        sp.main(["--worlds", "0", "--out", str(out)])
    with pytest.raises(SystemExit):
        sp.main(["--substep-unroll", "0", "--out", str(out)])


@needs_sources
def test_step_profile_unroll_harness_and_trace_rows(tmp_path):
    """--substep-unroll 1 2: one row per factor; --harness: the evaluation loop's body per step;
    --trace: a profiler trace of the steps, summarized (on the CPU: the host's threads)."""
    out = tmp_path / "p.json"
    assert sp.main(["--suite", "libero_goal", "--worlds", "1", "--steps", "2", "--no-render", "--substep-unroll",
                    "1", "2", "--harness", "--replan", "2", "--trace", "1", "--trace-dir", str(tmp_path / "tr"),
                    "--out", str(out)]) == 0
    rep = json.loads(out.read_text())
    assert set(rep["modes"]) == {"default u=1", "default u=2", "harness default u=1", "harness default u=2"}
    for k, r in rep["modes"].items():
        assert r["step_s"] > 0 and r["failed_worlds"] == 0, k
    assert rep["modes"]["harness default u=2"]["replan"] == 2
    assert rep["modes"]["default u=1"]["warp_graphs_released"] == 0  # the CPU captures no graphs
    # each row's final joint positions against the first row that ran as many steps
    assert "qpos_max_abs_diff" not in rep["modes"]["default u=1"]
    diff = rep["modes"]["default u=2"]["qpos_max_abs_diff"]
    assert set(diff) == {"default u=1"} and diff["default u=1"] < 1e-6
    for tag in ("trace u=1", "trace u=2"):
        t = rep[tag]
        assert t["wall_s_per_step"] > 0 and "error" not in t, t
        assert t["streams"] and t["ops"] and all(r["busy_ms_per_step"] >= 0 for r in t["streams"])
        assert t["captures_per_step"] == 0
        assert t["mode"] == "default " + tag.split()[1]  # the row whose env went under the profiler


@needs_sources
def test_step_profile_writes_rows_before_the_trace(tmp_path, monkeypatch):
    """A run killed while its trace is taken (a call's time limit) keeps the step and harness rows."""
    def killed(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(sp, "_trace_row", killed)
    out = tmp_path / "p.json"
    with pytest.raises(KeyboardInterrupt):
        sp.main(["--suite", "libero_goal", "--worlds", "1", "--steps", "1", "--no-render", "--harness",
                 "--replan", "1", "--trace", "1", "--trace-dir", str(tmp_path / "tr"), "--out", str(out)])
    rep = json.loads(out.read_text())
    assert set(rep["modes"]) == {"default", "harness default"}
    assert rep["modes"]["default"]["step_s"] > 0 and rep["modes"]["harness default"]["step_s"] > 0


@needs_sources
def test_step_profile_refresh_rows_step_alike(tmp_path):
    """--refresh kinematics robot: one row per way the controller refreshes the robot's kinematics,
    and the robot's own JAX kinematics step the scene as MJX-warp's do (float32 rounding apart)."""
    out = tmp_path / "p.json"
    assert sp.main(["--suite", "libero_goal", "--worlds", "2", "--steps", "2", "--no-render", "--refresh",
                    "kinematics", "robot", "--out", str(out)]) == 0
    rep = json.loads(out.read_text())
    assert set(rep["modes"]) == {"default kinematics", "default robot"}
    assert rep["args"]["refresh"] == ["kinematics", "robot"]
    diff = rep["modes"]["default robot"]["qpos_max_abs_diff"]["default kinematics"]
    assert 0 <= diff < 1e-4, diff
    with pytest.raises(SystemExit):
        sp.main(["--refresh", "fast", "--out", str(out)])


def test_a_mode_named_twice_gets_a_row_of_its_own():
    """``--modes WARP_STAGED WARP_STAGED WARP``: the repeat is compared with the first row, not
    written over it, so that the GPU's run-to-run spread shows beside the other mode's."""
    rows = {}
    for name in ("WARP_STAGED", "WARP_STAGED", "WARP", "WARP_STAGED"):
        rows[sp._row_key(name, rows)] = {}
    assert list(rows) == ["WARP_STAGED", "WARP_STAGED #2", "WARP", "WARP_STAGED #3"]


@needs_sources
def test_donated_step_times_and_leaves_the_state_usable():
    """The donating step (``WARP+donate`` on a GPU) steps like the plain one: the state it hands
    back is the next step's input, and the worlds do not fail."""
    from types import SimpleNamespace

    args = SimpleNamespace(naccdmax_per_world=None, suite="libero_goal", task=0, worlds=1, image_size=32,
                           no_render=True, bundle=None)
    env = sp._env(args, None)
    r = sp.time_step(env, 2, donate=True)
    assert r["step_s"] > 0 and r["failed_worlds"] == 0
    assert sp._jit_step(env, True) is sp._jit_step(env, True) is not sp._jit_step(env, False)


@needs_sources
@pytest.mark.parametrize("backend, given, expected", [("gpu", None, "WARP_STAGED"), ("gpu", "WARP", "WARP"),
                                                      ("cpu", None, None), ("cpu", "NONE", "NONE")])
def test_env_graph_mode_default_is_staged_on_a_gpu(monkeypatch, backend, given, expected):
    """Unset, the env asks MJX-warp for WARP_STAGED on a GPU (one graph per call site: measured
    faster and leaner than MJX's WARP) and for MJX's own default elsewhere; a given mode wins."""
    from mjx_envs import env as ENV

    seen = []
    real = ENV.mjx.put_model

    def put_model(m, impl=None, graph_mode="unset", **kw):
        seen.append(graph_mode)
        return real(m, impl=impl, **kw)  # the CPU's own mode: this test is about what is asked for

    monkeypatch.setattr(ENV.jax, "default_backend", lambda: backend)
    monkeypatch.setattr(ENV.mjx, "put_model", put_model)
    mjx_envs.make("libero_goal", 0, num_worlds=1, render=False, warp_graph_mode=given)
    assert len(seen) == 1 and ENV.effective_warp_graph_mode(given) == expected
    assert (None if seen[0] is None else seen[0].name) == expected


@needs_sources
def test_step_profile_runs_tasks_in_the_env_the_evaluation_would():
    """--tasks: several tasks of a union group get their union scene (one model for all, each its
    own task's info and init states), tasks of one scene that scene, one task its own; a task
    given twice is refused."""
    from mjx_envs.scene import union_scene

    kw = sp.scene_kwargs("libero_object", [3, 1], None)
    (model, infos), rows = union_scene("libero_object", tuple(range(10)))
    assert kw["task"] == [3, 1] and [sc[0].nbody for sc in kw["scene"]] == [model.nbody] * 2
    assert [sc[1].task_name for sc in kw["scene"]] == [infos[3].task_name, infos[1].task_name]
    np.testing.assert_array_equal(kw["init_states"][0], rows[3])
    assert sp.scene_kwargs("libero_goal", [0, 2], None) == {"task": [0, 2], "bundle": None}
    assert sp.scene_kwargs("libero_goal", [4], "B") == {"task": 4, "bundle": "B"}
    with pytest.raises(ValueError, match="given twice"):
        sp.scene_kwargs("libero_goal", [1, 1], None)


@needs_sources
def test_every_per_world_model_field_is_staged_on_each_call(monkeypatch):
    """WARP_STAGED, the GPU default, copies an FFI input that MJX-warp does not list as staged only
    once, when it captures the call's graph: a per-world model field left out would freeze at its
    first values. Every MJX-warp call a step and a render make (traced here on the CPU) that takes
    one of the env's per-world model fields must list it."""
    import inspect

    import jax
    from mujoco.mjx.warp import ffi as mjxw_ffi

    from mjx_envs import env as ENV

    seen = []  # (shim, its flattened argument names, its staged inputs or None for all)
    real = mjxw_ffi.jax_callable_variadic_tuple

    def spy(func, *a, **kw):
        inner = real(func, *a, **kw)

        def call(*args, **kwargs):
            names = {p.name for p in mjxw_ffi.flatten_signature(inspect.signature(func), args).parameters.values()}
            seen.append((func.__name__, names, kw.get("stage_in_argnames")))
            return inner(*args, **kwargs)

        return call

    monkeypatch.setattr(mjxw_ffi, "jax_callable_variadic_tuple", spy)
    env = mjx_envs.make("libero_goal", 0, num_worlds=1, image_size=32)
    state, _ = env.reset(0, [0])
    jax.block_until_ready(env.step(state, np.zeros((1, 7), np.float32)))  # done before the env goes
    shims = {name for name, _, _ in seen}
    assert {"_step_shim", "_kinematics_shim"} <= shims and any("render" in s for s in shims), shims
    for field in ENV.PER_WORLD_MODEL_FIELDS:
        takers = [(name, staged) for name, names, staged in seen if field in names]
        assert takers, f"{field}: no MJX-warp call takes it (renamed?)"
        left_out = sorted({name for name, staged in takers if staged is not None and field not in staged})
        assert not left_out, f"{field} is not staged by {left_out}"

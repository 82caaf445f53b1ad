"""bench/eval_throughput.py: the LIBERO-Plus rows and their projection to the whole task list."""

import json

import pytest

pytest.importorskip("mujoco")

from bench import eval_throughput as et  # noqa: E402
from mjx_envs import libero_plus, sources  # noqa: E402

needs_sources = pytest.mark.skipif(not (sources.sources_available() and sources.libero_plus_available()),
                                   reason="LIBERO sources not fetched (python -m mjx_envs.sources)")


class _Task:
    def __init__(self, suite):
        self.suite = suite


def test_plus_projection_scales_each_suite_by_its_share_of_the_list(monkeypatch):
    """The list has 4 libero_spatial and 2 libero_goal tasks; 2 spatial episodes ran in 10 s (all the
    env steps): spatial projects to 10 * 4 / 2 = 20 s, goal (not run) to 2 x 5 s per episode times
    its episodes' length over spatial's ((300 + 10) / (220 + 10)), or 2 x 5 s with one max_steps."""
    monkeypatch.setattr(libero_plus, "load_tasks", lambda *a, **k: [_Task("libero_spatial")] * 4
                        + [_Task("libero_goal")] * 2)
    summary = {"suites": {"libero_spatial": {"episodes": 2}},
               "timings": [{"suite": "libero_spatial", "env_steps": 100}]}
    assert et.plus_projection(summary, 10.0) == pytest.approx((20.0 + 10.0 * 310 / 230) / 60, abs=0.05)
    assert et.plus_projection(summary, 10.0, max_steps=50) == pytest.approx(30.0 / 60, abs=0.05)
    # two suites run: each gets its share of the wall time by env steps (goal's episodes are longer)
    summary = {"suites": {"libero_spatial": {"episodes": 2}, "libero_goal": {"episodes": 1}},
               "timings": [{"suite": "libero_spatial", "env_steps": 100}, {"suite": "libero_goal", "env_steps": 300}]}
    # spatial: 60 s * 1/4 * 4/2 = 30 s; goal: 60 s * 3/4 * 2/1 = 90 s
    assert et.plus_projection(summary, 60.0) == pytest.approx(2.0)
    assert et.plus_projection({"suites": {}, "timings": []}, 1.0) is None


@needs_sources
def test_libero_plus_row_runs_the_selected_part(tmp_path):
    out = tmp_path / "r.json"
    assert et.main(["--suites", "libero_plus", "--plus-suites", "libero_goal", "--plus-categories", "camera",
                    "--tasks", "0", "--worlds", "64", "--max-steps", "2", "--render", "never",
                    "--json", str(out)]) == 0
    rows = json.loads(out.read_text())["rows"]
    expect = [p for p in libero_plus.load_tasks("libero_goal", "camera") if p.base_task == 0]
    assert len(rows) == 1 and rows[0]["episodes"] == len(expect) > 0
    assert rows[0]["envs"] == 1 and rows[0]["projected_full_libero_min"] is None
    assert rows[0]["projected_full_libero_plus_min"] > 0
    assert rows[0]["warp_graph_mode"] == "MJX default"  # the CPU: no graphs to choose
    # the env's first reset and step (their compilation) apart from the stepping after them
    r = rows[0]
    assert 0 < r["first_reset_and_step_s"] < r["build_and_first_batch_s"]
    assert r["stepping_world_steps_per_s"] > r["env_steps_per_s"] > 0


def test_a_run_stopped_by_sigterm_keeps_a_partial_row(tmp_path, monkeypatch):
    """A call's time limit (SIGTERM) mid-run: the row written names the episodes done so far in the
    workers' files, which workers had finished (with their timings), and main returns 124."""
    import os
    import signal
    import time

    from mjx_envs import evaluation

    def run(cfg):  # two --jobs workers: one finished, one mid-batch, then the limit arrives
        jobs = tmp_path / "out" / "jobs"
        for unit, n, done in (("libero_goal", 3, True), ("libero_10_2", 1, False)):
            (jobs / unit).mkdir(parents=True)
            (jobs / unit / "episodes.jsonl").write_text("".join(
                json.dumps({"key": f"{unit}/{i}", "steps": 7, "success": False}) + "\n" for i in range(n)))
            if done:
                (jobs / unit / "results.json").write_text(json.dumps(
                    {"summary": {"timings": [{"suite": "libero_goal", "env_steps": 21}]}}))
            else:  # its first batch done, the second in flight
                (jobs / unit / "timings.json").write_text(json.dumps(
                    {"wall_s": 3.0, "timings": [{"suite": "libero_10", "batch_s": [2.5]}]}))
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(5)
        raise AssertionError("SIGTERM did not stop the run")

    monkeypatch.setattr(evaluation, "run_evaluation", run)
    monkeypatch.setattr(et.tempfile, "mkdtemp", lambda prefix: str(tmp_path / "out"))
    old = signal.getsignal(signal.SIGTERM)
    try:
        rc = et.main(["--suites", "all", "--jobs", "4", "--json", str(tmp_path / "r.json")])
    finally:
        signal.signal(signal.SIGTERM, old)
    assert rc == 124
    (row,) = json.loads((tmp_path / "r.json").read_text())["rows"]
    assert row["episodes_done"] == 4 and row["env_steps_done"] == 4 * (7 + 10)
    assert [(w["unit"], w["episodes"], w["finished"]) for w in row["workers"]] == [
        ("libero_10_2", 1, False), ("libero_goal", 3, True)]
    assert row["workers"][1]["timings"] == [{"suite": "libero_goal", "env_steps": 21}]
    assert row["workers"][0]["timings"] == [{"suite": "libero_10", "batch_s": [2.5]}]
    assert row["timings"] is None  # no serial batch of its own
    assert row["jobs"] == 4 and 0 <= row["stopped_after_s"] < 5

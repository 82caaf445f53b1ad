"""bench/expert_success.py: parallel child processes and --resume (the children here are fakes that
write a row; the expert itself is tested in test_expert.py)."""

import json
import sys

import pytest

from bench import expert_success as es


def _fake_children(monkeypatch, tmp_path, crash=()):
    """Children that log their start and write a row (or crash for the keys in ``crash``)."""
    started = tmp_path / "started.txt"

    def cmd(args, suite, task, out):
        code = (f"import json,sys; open({str(started)!r},'a').write('{suite} {task}\\n'); "
                + (f"sys.exit('boom {task}')" if (suite, task) in crash else
                   f"json.dump(dict(suite={suite!r}, task={task}, language='l', worlds={args.worlds}, "
                   f"supported=True, successes={task}, success_rate={task}/{args.worlds}, failed=0, "
                   f"mean_steps_success=1.0, retries=0, wall_s=0.0), open({str(out)!r}, 'w'))"))
        return [sys.executable, "-c", code]

    monkeypatch.setattr(es, "_child_cmd", cmd)
    return started


def _run(out, *extra):
    es.main(["--suites", "libero_object", "--tasks", "0", "1", "2", "3", "--worlds", "4",
             "--out", str(out), *extra])
    return json.loads(out.read_text())


def test_parallel_jobs_keep_rows_in_task_order(monkeypatch, tmp_path):
    started = _fake_children(monkeypatch, tmp_path)
    rep = _run(tmp_path / "r.json", "--jobs", "3")
    assert rep["complete"] and [r["task"] for r in rep["rows"]] == [0, 1, 2, 3]
    assert [r["successes"] for r in rep["rows"]] == [0, 1, 2, 3]
    assert started.read_text().splitlines()[0] == "libero_object 0"  # the first task runs alone
    assert rep["suites"]["libero_object"]["success_rate"] == pytest.approx(6 / 16)


def test_resume_runs_only_missing_and_crashed_tasks(monkeypatch, tmp_path):
    out = tmp_path / "r.json"
    started = _fake_children(monkeypatch, tmp_path, crash={("libero_object", 2)})
    rep = _run(out, "--jobs", "2")
    assert "child exited" in rep["rows"][2]["error"] and "boom 2" in rep["rows"][2]["error"]
    started.unlink()
    _fake_children(monkeypatch, tmp_path)
    rep = _run(out, "--resume")
    assert started.read_text().splitlines() == ["libero_object 2"]  # 0, 1, 3 kept
    assert [r["successes"] for r in rep["rows"]] == [0, 1, 2, 3] and rep["complete"]


def test_resume_refuses_a_report_of_other_settings(monkeypatch, tmp_path, capsys):
    out = tmp_path / "r.json"
    _fake_children(monkeypatch, tmp_path)
    _run(out)
    with pytest.raises(SystemExit, match="--worlds 4, not 8"):
        es.main(["--suites", "libero_object", "--tasks", "0", "--worlds", "8", "--out", str(out), "--resume"])
    out.write_text("{not json")
    with pytest.raises(SystemExit, match="not valid JSON"):
        es.main(["--suites", "libero_object", "--tasks", "0", "--worlds", "4", "--out", str(out), "--resume"])
    assert out.read_text() == "{not json"  # nothing overwritten


@pytest.mark.parametrize("flags,msg", [(["--jobs", "0"], "at least 1"), (["--jobs", "2", "--no-isolate"], "cannot")])
def test_bad_job_flags(flags, msg, capsys):
    with pytest.raises(SystemExit):
        es.main(["--out", "x.json", *flags])
    assert msg in capsys.readouterr().err


def test_resume_keeps_rows_of_other_tasks_and_orders_rows_by_task(monkeypatch, tmp_path):
    """A report filled in over several device calls: the second call's --tasks (here given out of
    order, the slow task first) add rows; the first call's rows stay, and rows are in task order."""
    out = tmp_path / "r.json"
    _fake_children(monkeypatch, tmp_path)
    es.main(["--suites", "libero_object", "--tasks", "0", "2", "--worlds", "4", "--out", str(out)])
    es.main(["--suites", "libero_object", "libero_goal", "--tasks", "3", "1", "--worlds", "4", "--out", str(out),
             "--resume", "--jobs", "2"])
    rep = json.loads(out.read_text())
    assert [(r["suite"], r["task"]) for r in rep["rows"]] == [
        ("libero_object", 0), ("libero_object", 1), ("libero_object", 2), ("libero_object", 3),
        ("libero_goal", 1), ("libero_goal", 3)]
    assert rep["complete"]
    assert rep["suites"]["libero_object"] == {"tasks": 4, "success_rate": pytest.approx(6 / 16)}
    assert rep["suites"]["libero_goal"]["tasks"] == 2

"""mjx_envs.workers: the first-alone scheduler of the --jobs modes and the atomic JSON writer."""

import json
import subprocess
import sys
import time

import pytest

from mjx_envs.workers import run_first_alone, write_json_atomic


def _sleeper(path, seconds, rc=0):
    # records its start and end times, so the test can see which processes overlapped
    code = (f"import time,sys; t=time.time(); time.sleep({seconds}); "
            f"open({str(path)!r},'w').write(f'{{t}} {{time.time()}}'); sys.exit({rc})")
    return subprocess.Popen([sys.executable, "-c", code])


def test_first_unit_runs_alone_then_at_most_jobs_at_once(tmp_path):
    units = list(range(6))
    ended = []
    run_first_alone(units, 3, lambda u: _sleeper(tmp_path / f"{u}.txt", 0.6),
                    lambda u, rc: ended.append((u, rc)), poll_s=0.05)
    assert sorted(ended) == [(u, 0) for u in units]
    spans = {u: tuple(map(float, (tmp_path / f"{u}.txt").read_text().split())) for u in units}
    first_end = spans[0][1]
    assert all(spans[u][0] >= first_end - 0.05 for u in units[1:])  # nothing started before unit 0 ended
    # never more than 3 alive at once: at each start time count the spans that contain it
    for u in units:
        alive = sum(1 for a, b in spans.values() if a <= spans[u][0] < b)
        assert alive <= 3
    assert max(sum(1 for a, b in spans.values() if a <= spans[u][0] < b) for u in units) >= 2  # they do overlap


def test_exit_codes_reach_the_callback_and_polls_see_running_units(tmp_path):
    polled, ended = set(), {}
    run_first_alone(["ok", "bad"], 2, lambda u: _sleeper(tmp_path / u, 0.2, rc=0 if u == "ok" else 3),
                    lambda u, rc: ended.__setitem__(u, rc), on_poll=polled.add, poll_s=0.05)
    assert ended == {"ok": 0, "bad": 3}
    assert polled == {"ok", "bad"}


def test_a_failing_callback_kills_the_processes_still_running(tmp_path):
    procs = []

    def start(u):
        procs.append(_sleeper(tmp_path / str(u), 0.1 if u == 0 else 30))
        return procs[-1]

    def exited(u, rc):
        if u == 0:
            return
        raise AssertionError("unreachable: unit 1 sleeps 30 s")

    def poll(u):
        if u == 1:
            raise KeyboardInterrupt  # e.g. the user pressing Ctrl-C while the workers run

    t0 = time.time()
    with pytest.raises(KeyboardInterrupt):
        run_first_alone([0, 1], 2, start, exited, on_poll=poll, poll_s=0.05)
    assert time.time() - t0 < 10
    assert procs[1].poll() is not None  # killed, not left behind


def test_jobs_below_one_is_refused():
    with pytest.raises(ValueError, match="jobs must be at least 1"):
        run_first_alone([1], 0, None, None)


def test_write_json_atomic_keeps_the_old_file_when_writing_fails(tmp_path):
    path = tmp_path / "sub" / "r.json"
    write_json_atomic(path, {"rows": [1, 2]})
    assert json.loads(path.read_text()) == {"rows": [1, 2]}
    with pytest.raises(TypeError):
        write_json_atomic(path, {"rows": object()})  # not JSON: nothing is replaced
    assert json.loads(path.read_text()) == {"rows": [1, 2]}


def test_evaluation_module_without_a_config_says_how_to_use_it():
    r = subprocess.run([sys.executable, "-m", "mjx_envs.evaluation"], capture_output=True, text=True, timeout=120)
    assert r.returncode != 0
    assert "usage: python -m mjx_envs.evaluation CONFIG.json" in r.stderr

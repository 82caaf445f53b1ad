"""bench/step_profile.py: the per-kernel table, the env's graph-mode option, a CPU run end to end."""

from __future__ import annotations

import json
from types import SimpleNamespace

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

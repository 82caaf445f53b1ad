"""Scene bundles (scene.export_bundle_task / task_scene): everything a machine without the LIBERO
sources needs for a task (the ported scene, the init states and the BDDL the scripted expert plans
from) round-trips, and is used when the sources are gone."""

import numpy as np
import pytest

import mjx_envs.sources as sources
from mjx_envs import tasks
from mjx_envs.expert import supported
from mjx_envs.scene import bundle_dir, export_bundle_task, task_scene


def test_bundle_serves_scene_init_states_and_bddl_without_sources(tmp_path, monkeypatch):
    suite, task = "libero_object", 0
    (model_src, _), init_src = task_scene(suite, task)
    d = export_bundle_task(tmp_path, suite, task)
    assert d == bundle_dir(tmp_path, suite, task)
    assert {p.name for p in d.iterdir()} >= {"scene", "init_states.npy", "problem.bddl"}

    def gone(*a, **k):
        raise sources.SourceError("no LIBERO sources here (test)")

    for name in ("libero_root", "bddl_path", "init_states"):
        monkeypatch.setattr(sources, name, gone)
    monkeypatch.setattr(tasks, "_BUNDLED_BDDL", {})
    tasks._problem.cache_clear()
    with pytest.raises(sources.SourceError):  # without the bundle nothing can be planned
        supported(suite, task)

    (model, info), init = task_scene(suite, task, tmp_path)
    np.testing.assert_array_equal(init, init_src)
    assert model.nq == model_src.nq and model.nbody == model_src.nbody
    prob = tasks.get_task(suite, task).problem()
    assert "alphabet_soup" in str(prob.goal) and "basket" in str(prob.goal)
    assert supported(suite, task)  # the scripted expert plans from the bundled BDDL
    tasks._problem.cache_clear()

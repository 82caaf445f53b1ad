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


def test_generate_with_a_bundle_never_asks_the_sources(tmp_path, monkeypatch):
    """On the GPU host (no network, no LIBERO sources) `generate_task(..., bundle=B)` asked
    `supported()`, which read the BDDL from the sources and so tried to download them first (pip's
    retries against a dead network, 2026-12-20). With a bundle it plans from the bundle's BDDL."""
    from forewam_jax.data import record

    export_bundle_task(tmp_path / "bundle", "libero_object", 0)
    asked = []

    def gone(*a, **k):
        asked.append(a)
        raise sources.SourceError("no LIBERO sources here (test)")

    for name in ("libero_root", "bddl_path", "init_states"):
        monkeypatch.setattr(sources, name, gone)
    monkeypatch.setattr(tasks, "_BUNDLED_BDDL", {})
    tasks._problem.cache_clear()

    class Built(Exception):
        pass

    def make_env(suite, task, n, size, bundle):
        raise Built(bundle)

    monkeypatch.setattr(record, "make_env", make_env)
    run = lambda bundle: record.generate_task("libero_object", 0, episodes=1, num_worlds=1,  # noqa: E731
                                              image_size=32, out=tmp_path / "out", bundle=bundle, progress=False)
    try:
        with pytest.raises(Built):
            run(tmp_path / "bundle")
        assert asked == []  # the plan came from the bundle's BDDL
        monkeypatch.setattr(tasks, "_BUNDLED_BDDL", {})
        tasks._problem.cache_clear()
        with pytest.raises(Built):  # without one it asks (and, failing, leaves it to the expert)
            run(None)
        assert asked
    finally:
        tasks._problem.cache_clear()

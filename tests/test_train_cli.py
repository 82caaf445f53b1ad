"""`python train.py`: flags, honest refusal without data, checkpoints and resume through the CLI."""

import numpy as np
import pytest

from forewam_jax.train.checkpoint import read_meta
from forewam_jax.train.cli import main


def test_missing_dataset_is_refused_clearly(tmp_path, capsys):
    assert main(["--data", str(tmp_path / "nothing"), "--steps", "1"]) == 2
    assert "no such file or folder" in capsys.readouterr().err
    assert main(["--data", "synthetic", "--stage", "teacher"]) == 2
    assert "needs demonstrations" in capsys.readouterr().err
    assert main(["--data", "synthetic", "--demo-seed", "0"]) == 2
    assert "--demo-seed is the default data's recording seed" in capsys.readouterr().err


def test_demo_folder_trains_teacher_then_forewam(tmp_path, capsys):
    """--data DIR: the teacher is fitted first and saved; the ForeWAM checkpoint carries the action
    statistics the evaluation policy un-normalises with; a resume reuses the saved teacher."""
    import json

    import numpy as np

    from test_data import write_task

    data = tmp_path / "demos"
    data.mkdir()
    write_task(data / "task_demo.hdf5", [45, 50], size=32)
    ck = tmp_path / "run"
    args = ["--data", str(data), "--preset", "tiny", "--ckpt-dir", str(ck), "--teacher-steps", "3",
            "--log-every", "1", "--ckpt-every", "1"]
    assert main(args + ["--steps", "1"]) == 0
    out = capsys.readouterr().out
    assert "teacher mse" in out and (ck / "teacher" / "params.msgpack").exists()
    meta = read_meta(str(ck))
    stats = meta["norm_stats"]
    assert stats["mode"] == "mean_std"
    assert len(stats["actions"]["mean"]) == 7 and np.all(np.asarray(stats["actions"]["std"]) > 0)
    assert len(stats["proprio"]["mean"]) == 8
    from forewam_jax.config import get_config

    assert json.loads((ck / "teacher" / "config.json").read_text())["code_dim"] == get_config("tiny").la_dim
    assert main(args + ["--steps", "2", "--resume"]) == 2  # the schedule's total must stay
    capsys.readouterr()
    assert main(args + ["--steps", "1", "--resume"]) == 0
    assert "teacher from" in capsys.readouterr().out


def test_synthetic_run_checkpoints_and_resumes(tmp_path, capsys):
    ck = str(tmp_path / "run")
    args = ["--data", "synthetic", "--preset", "tiny", "--ckpt-dir", ck, "--ckpt-every", "2", "--log-every", "1"]
    assert main(args + ["--steps", "2"]) == 0
    assert read_meta(ck)["step"] == 2
    assert main(args + ["--steps", "3"]) == 2  # folder holds a run: refuse without --resume
    assert "--resume" in capsys.readouterr().err
    # The cosine schedule depends on the total: a resume must keep --steps, and says so otherwise.
    assert main(args + ["--steps", "3", "--resume"]) == 2
    assert "steps" in capsys.readouterr().err
    assert main(args + ["--steps", "2", "--resume"]) == 0
    assert "resumed from" in capsys.readouterr().out
    assert read_meta(ck)["step"] == 2


def test_init_from_converted_wan_weights(tmp_path, capsys):
    """--init-from DIR (python -m forewam_jax.convert): the converted video DiT replaces the random one,
    the action DiT is interpolated from it, and a checkpoint converted for another size is refused
    with the leaf and shapes named."""
    import jax
    import ml_dtypes
    from test_convert_dit import COMFY, _random_wan

    from forewam_jax import convert as cv
    from forewam_jax.config import get_config
    from forewam_jax.model import init_params
    from forewam_jax.train.init import init_from_converted
    from forewam_jax.weights.dit import interpolate_action_dit
    from forewam_jax.weights.io import write_safetensors

    cfg = get_config("tiny")
    src = tmp_path / "dit.safetensors"
    write_safetensors(str(src), {COMFY + k: v for k, v in _random_wan(cfg.video, ml_dtypes.bfloat16).items()})
    conv = tmp_path / "wan"
    assert cv.main(["--dit", str(src), "--out", str(conv), "--preset", "tiny", "--dtype", "float32"]) == 0
    ref, _ = cv.load_converted(str(conv))
    params = init_from_converted(init_params(cfg, jax.random.key(0)), str(conv), cfg, seed=0)
    for a, b in zip(jax.tree.leaves(params["video_dit"]), jax.tree.leaves(ref["video_dit"])):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    want = interpolate_action_dit(ref["video_dit"], cfg, jax.random.PRNGKey(0))
    for a, b in zip(jax.tree.leaves(params["action_dit"]), jax.tree.leaves(want)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b, np.float32))

    ck = tmp_path / "run"
    assert main(["--data", "synthetic", "--preset", "tiny", "--steps", "1", "--batch-size", "2", "--ckpt-dir", str(ck),
                 "--init-from", str(conv), "--log-every", "1"]) == 0
    assert "init from" in capsys.readouterr().out
    bigger = get_config("tiny", video=cfg.video.__class__(**{**cfg.video.__dict__, "dim": 128, "num_heads": 4}))
    with pytest.raises(ValueError, match=r"video_dit.*shape"):
        init_from_converted(init_params(bigger, jax.random.key(0)), str(conv), bigger)
    assert main(["--data", "synthetic", "--preset", "tiny", "--steps", "1", "--ckpt-dir", str(tmp_path / "r2"),
                 "--init-from", str(tmp_path / "nothing")]) == 2
    assert "manifest.json" in capsys.readouterr().err


def test_demo_seed_picks_the_default_recording(monkeypatch, tmp_path):
    """The default data is recorded with --demo-seed when given, else with --seed: several model
    seeds can train on one recording (bench/ablation.py)."""
    from forewam_jax.train import cli

    seen = []

    class Stop(Exception):
        pass

    def fake_default_data(cfg, episodes, worlds, seed):
        seen.append(seed)
        raise Stop

    monkeypatch.setattr(cli, "default_data", fake_default_data)
    for argv in (["--seed", "3", "--demo-seed", "0"], ["--seed", "3"]):
        with pytest.raises(Stop):
            main(argv + ["--steps", "1", "--ckpt-dir", str(tmp_path / "run")])
    assert seen == [0, 3]

"""`python train.py`: flags, honest refusal without data, checkpoints and resume through the CLI."""

from forewam_jax.train.checkpoint import read_meta
from forewam_jax.train.cli import main


def test_no_data_is_refused_clearly(capsys):
    assert main([]) == 2
    assert "--data synthetic" in capsys.readouterr().err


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

"""bench/ablation.py: the interval it reports and the flags it refuses (its runs are train.py and
evaluate.py, tested on their own)."""

import pytest

from bench.ablation import parse, wilson


def test_wilson_interval():
    # 41/50: RESULTS.md's 69-90% for the GPU run; the interval holds p and stays inside [0, 1]
    lo, hi = wilson(41, 50)
    assert (round(100 * lo), round(100 * hi)) == (69, 90)
    assert wilson(0, 50)[0] == 0.0 and 0 < wilson(0, 50)[1] < 0.1
    assert wilson(50, 50)[1] == 1.0 and 0.9 < wilson(50, 50)[0] < 1
    a, b = wilson(26, 50), wilson(260, 500)
    assert a[0] < b[0] < 0.52 < b[1] < a[1]  # more episodes, narrower


@pytest.mark.parametrize("flag", ["--seed 3", "--ablation base", "--ckpt-dir x", "--resume"])
def test_per_run_flags_are_refused_in_train_args(flag, capsys):
    with pytest.raises(SystemExit):
        parse(["--work", "w", f"--train-args={flag}"])
    assert "is set per run by this script" in capsys.readouterr().err


def test_unknown_ablation_is_refused(capsys):
    with pytest.raises(SystemExit):
        parse(["--work", "w", "--ablations", "nope"])
    assert "invalid choice" in capsys.readouterr().err

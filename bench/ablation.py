"""The paper's Table 4 ablations (train.py's ``--ablation`` presets) on one task's demonstrations, over seeds.

    python bench/ablation.py --work runs/ablation                  # CPU: base vs forewam on the default run's demos, seeds 0-2
    python bench/ablation.py --work runs/ablation --ablations base fkv_only la_only forewam --seeds 0
    python bench/ablation.py --work W --train-args="--preset small --steps 2500 --batch-size 32 --bf16 --data D --latent-cache C" \\
        --eval-args="--bundle B" --eval-worlds 50                  # a GPU run on your own demos

For each (ablation, seed): ``train.py --ablation A --seed S --ckpt-dir WORK/A_sS`` (by default on the
embedded default data, the scripted demos of LIBERO-Object task 0, recorded once with ``--demo-seed``
for all seeds; the model's seed changes its initialisation, its random VAE and its data order), resumed
when the folder holds a checkpoint; then ``evaluate.py --policy forewam:WORK/A_sS`` into
WORK/eval_A_sS (resumed: finished episodes are kept). Prints each run's success and the pooled success
of each ablation over its seeds with a 95% Wilson interval, and writes WORK/ablation.json.
"""

from __future__ import annotations

import argparse
import json
import math
import shlex
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95% Wilson score interval of k successes in n trials."""
    if n == 0:
        return 0.0, 1.0
    p = k / n
    mid = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, mid - half), min(1.0, mid + half)


def parse(argv=None):
    from forewam_jax.train.losses import TRAIN_PRESETS

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    ap.add_argument("--work", type=Path, required=True, help="one folder per run and evaluation, and ablation.json")
    ap.add_argument("--ablations", nargs="+", default=["base", "forewam"], choices=sorted(TRAIN_PRESETS))
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    ap.add_argument("--demo-seed", type=int, default=0, help="the default data's recording (ignored with --data)")
    ap.add_argument("--train-args", default="", help="more train.py flags, one string")
    ap.add_argument("--suite", default="libero_object", help="evaluation suite (the default data's)")
    ap.add_argument("--task", type=int, default=0, help="evaluation task (the default data's)")
    ap.add_argument("--episodes", type=int, default=50, help="evaluation episodes per run (init states 0..N-1)")
    ap.add_argument("--eval-worlds", type=int, default=25)
    ap.add_argument("--replan-steps", type=int, default=4)
    ap.add_argument("--eval-args", default="", help="more evaluate.py flags, one string")
    args = ap.parse_args(argv)
    for flag in ("--ablation", "--seed", "--ckpt-dir", "--resume"):
        if flag in shlex.split(args.train_args):
            ap.error(f"--train-args: {flag} is set per run by this script")
    return args


def _final_loss(ck: Path) -> float | None:
    f = ck / "metrics.jsonl"
    lines = [x for x in f.read_text().splitlines() if x.strip()] if f.exists() else []
    return json.loads(lines[-1])["loss"] if lines else None


def run_one(args, ablation: str, seed: int) -> dict:
    from forewam_jax.train.checkpoint import read_meta
    from forewam_jax.train.cli import main as train_main
    from mjx_envs.cli import main as eval_main

    ck, ev = args.work / f"{ablation}_s{seed}", args.work / f"eval_{ablation}_s{seed}"
    extra = shlex.split(args.train_args)
    argv = ["--ablation", ablation, "--seed", str(seed), "--ckpt-dir", str(ck)] + extra
    if "--data" not in extra:
        argv += ["--demo-seed", str(args.demo_seed)]
    if ck.exists() and read_meta(str(ck)) is not None:
        argv.append("--resume")
    t0 = time.perf_counter()
    if train_main(argv) != 0:
        raise SystemExit(f"train.py {' '.join(argv)} failed")
    t_train = time.perf_counter() - t0
    eargv = ["--suite", args.suite, "--tasks", str(args.task), "--policy", f"forewam:{ck}", "--episodes-per-task",
             str(args.episodes), "--num-worlds", str(args.eval_worlds), "--replan-steps", str(args.replan_steps),
             "--out", str(ev), "--resume", "--no-progress"] + shlex.split(args.eval_args)
    t0 = time.perf_counter()
    if eval_main(eargv) != 0:
        raise SystemExit(f"evaluate.py {' '.join(eargv)} failed")
    overall = json.loads((ev / "results.json").read_text())["summary"]["overall"]
    return {"ablation": ablation, "seed": seed, "step": read_meta(str(ck))["step"], "final_loss": _final_loss(ck),
            "episodes": overall["episodes"], "successes": overall["successes"],
            "train_s": t_train, "eval_s": time.perf_counter() - t0, "train_argv": argv, "eval_argv": eargv}


def main(argv=None) -> int:
    args = parse(argv)
    from bench._report import device_name

    args.work.mkdir(parents=True, exist_ok=True)
    rows = [run_one(args, a, s) for s in args.seeds for a in args.ablations]  # seed by seed: partial runs compare
    print(f"\ndevice {device_name()}; {args.suite} task {args.task}, {args.episodes} episodes per run")
    print(f"{'ablation':>10} {'seed':>5} {'step':>6} {'final loss':>10} {'success':>12}")
    for r in rows:
        loss = "-" if r["final_loss"] is None else f"{r['final_loss']:.4f}"
        print(f"{r['ablation']:>10} {r['seed']:>5} {r['step']:>6} {loss:>10} "
              f"{r['successes']:>4}/{r['episodes']:<3} {100 * r['successes'] / max(r['episodes'], 1):5.1f}%")
    pooled = []
    for a in args.ablations:
        k = sum(r["successes"] for r in rows if r["ablation"] == a)
        n = sum(r["episodes"] for r in rows if r["ablation"] == a)
        lo, hi = wilson(k, n)
        pooled.append({"ablation": a, "successes": k, "episodes": n, "wilson95": [lo, hi]})
        print(f"{a:>10} pooled {k}/{n} = {100 * k / max(n, 1):.1f}% (95% Wilson {100 * lo:.0f}-{100 * hi:.0f}%)")
    out = {"device": device_name(), "args": {k: str(v) for k, v in vars(args).items()}, "runs": rows, "pooled": pooled}
    (args.work / "ablation.json").write_text(json.dumps(out, indent=1))
    print(f"wrote {args.work / 'ablation.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

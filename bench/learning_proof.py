"""Does a trained ForeWAM policy solve its training task? Demos -> latent cache -> teacher + ForeWAM
training -> closed-loop evaluation in the MJX port, against the zero and random policies.

    python bench/learning_proof.py --work runs/proof --preset small --suite libero_object --task 0 \\
        --demos 50 --steps 3000 --batch-size 32 --bf16 --bundle /tmp/bundle
    python bench/learning_proof.py --work runs/proof ... --stages eval      # a later call: evaluate only

Every stage is idempotent and resumable, so one experiment can be spread over several time-limited
calls (the device tool's 10 minutes): `data` records the scripted demos (skipped if present), `cache`
encodes their VAE latents with the model's own VAE (`init_vae(cfg, key(seed))`: the weights the
checkpoint's policy encodes with), `train` runs `train.py` (resuming the run in WORK/ckpt;
`--train-seconds` stops it cleanly with a checkpoint), `flash` (optional) distils it to 2 steps
(`train.py --stage flash`), `eval` evaluates the latest checkpoint and the
zero/random baselines over `--episodes` episodes. Prints a table and writes WORK/proof.json (with the
loss curve, every config and the wall time of each stage).

The demonstrations are recorded from the task's LIBERO init states 0..demos-1 (as the expert's noise
varies, no two trajectories are equal); the evaluation uses LIBERO's 50 init states, so with 50 demos
every evaluation init state was also a demo's start state: this measures fitting the training task, as
the training issue asks, not generalisation to new layouts.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench._report import save_json  # noqa: E402


def parse(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", required=True, type=Path, help="experiment folder (data/, cache/, ckpt/, eval_*/)")
    ap.add_argument("--stages", default="data,cache,train,eval", help="comma-separated subset, in this order")
    ap.add_argument("--preset", default="small")
    ap.add_argument("--ablation", default="forewam")
    ap.add_argument("--suite", default="libero_object")
    ap.add_argument("--task", type=int, default=0)
    ap.add_argument("--demos", type=int, default=50)
    ap.add_argument("--demo-worlds", type=int, default=50)
    ap.add_argument("--steps", type=int, default=3000, help="total ForeWAM optimizer steps")
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--lr", type=float, default=1e-4)
    ap.add_argument("--warmup-steps", type=int, default=200)
    ap.add_argument("--teacher-steps", type=int, default=500)
    ap.add_argument("--bf16", action="store_true")
    ap.add_argument("--train-seconds", type=float, default=None, help="stop training (checkpointed) after this long")
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--eval-worlds", type=int, default=50)
    ap.add_argument("--replan-steps", type=int, default=8)
    ap.add_argument("--denoise-steps", type=int, default=10)
    ap.add_argument("--flash-steps", type=int, default=None, help="distillation steps (default: train.py's)")
    ap.add_argument("--eval-2step", action="store_true", help="also evaluate the checkpoint with 2 denoising steps")
    ap.add_argument("--max-steps", type=int, default=None, help="episode length (default: the suite's, as LIBERO)")
    ap.add_argument("--baselines", default="zero,random", help="comma-separated baseline policies ('' for none)")
    ap.add_argument("--bundle", default=None, help="ported scenes (bench/env_throughput.py export-bundle)")
    ap.add_argument("--seed", type=int, default=0)
    return ap.parse_args(argv)


def _load(path: Path) -> dict:
    return json.loads(path.read_text()) if path.exists() else {}


def stage_data(args, cfg) -> dict:
    from forewam_jax.data.record import generate

    rows = generate(args.suite, [args.task], episodes=args.demos, num_worlds=args.demo_worlds,
                    image_size=cfg.image_size[0], out=args.work / "data", seed=args.seed, bundle=args.bundle)
    return {"rows": rows}


def stage_cache(args, cfg) -> dict:
    import jax

    from forewam_jax.data.cache import build_latent_cache
    from forewam_jax.model import init_vae

    c = build_latent_cache(args.work / "data", args.work / "cache", cfg, init_vae(cfg, jax.random.key(args.seed)),
                           batch_size=16)
    return {"mbytes": c.nbytes() / 1e6}


def stage_train(args, cfg) -> dict:
    from forewam_jax.train.checkpoint import read_meta
    from forewam_jax.train.cli import main as train_main

    ck = args.work / "ckpt"
    argv = ["--data", str(args.work / "data"), "--latent-cache", str(args.work / "cache"), "--preset", args.preset,
            "--ablation", args.ablation, "--steps", str(args.steps), "--batch-size", str(args.batch_size),
            "--lr", str(args.lr), "--warmup-steps", str(args.warmup_steps), "--teacher-steps", str(args.teacher_steps),
            "--ckpt-dir", str(ck), "--ckpt-every", "250", "--log-every", "50", "--seed", str(args.seed)]
    argv += ["--bf16"] if args.bf16 else []
    argv += ["--max-seconds", str(args.train_seconds)] if args.train_seconds else []
    if ck.exists() and read_meta(str(ck)) is not None:
        argv.append("--resume")
    rc = train_main(argv)
    if rc != 0:
        raise SystemExit(f"train.py failed with exit code {rc}")
    curve = [json.loads(line) for line in (ck / "metrics.jsonl").read_text().splitlines() if line.strip()]
    return {"step": read_meta(str(ck))["step"], "argv": argv,
            "curve": [{k: m[k] for k in ("step", "loss", "loss_video", "loss_action", "loss_la") if k in m}
                      for m in curve if m["step"] % 50 == 0 or m["step"] == curve[-1]["step"]]}


def stage_eval(args, cfg) -> dict:
    from mjx_envs.cli import main as eval_main

    out = {}
    policies = [("forewam", f"forewam:{args.work / 'ckpt'}:{args.denoise_steps}")]
    if args.eval_2step:
        policies.append(("forewam_2step", f"forewam:{args.work / 'ckpt'}:2"))
    if (args.work / "flash").exists():
        policies.append(("flash", f"forewam:{args.work / 'flash'}:2"))
    policies += [(b, b) for b in args.baselines.split(",") if b]
    for name, spec in policies:
        d = args.work / f"eval_{name}"
        argv = ["--suite", args.suite, "--tasks", str(args.task), "--policy", spec, "--episodes-per-task",
                str(args.episodes), "--num-worlds", str(args.eval_worlds), "--replan-steps", str(args.replan_steps),
                "--out", str(d), "--resume", "--no-progress", "--image-size", str(cfg.image_size[0])]
        argv += ["--bundle", args.bundle] if args.bundle else []
        argv += ["--max-steps", str(args.max_steps)] if args.max_steps else []
        t0 = time.perf_counter()
        rc = eval_main(argv)
        if rc != 0:
            raise SystemExit(f"evaluate.py --policy {spec} failed with exit code {rc}")
        res = json.loads((d / "results.json").read_text())
        out[name] = {"policy": res["run"]["policy"], **res["summary"]["overall"],
                     "seconds": time.perf_counter() - t0}
    return out


def stage_flash(args, cfg) -> dict:
    """ForeWAM-Flash: OneDP distillation of the trained checkpoint to 2 steps (train.py --stage flash)."""
    from forewam_jax.train.checkpoint import read_meta
    from forewam_jax.train.cli import main as train_main

    fl = args.work / "flash"
    argv = ["--stage", "flash", "--teacher", str(args.work / "ckpt"), "--data", str(args.work / "data"),
            "--latent-cache", str(args.work / "cache"), "--ckpt-dir", str(fl), "--batch-size", str(args.batch_size),
            "--ckpt-every", "100", "--log-every", "50", "--seed", str(args.seed)]
    argv += ["--steps", str(args.flash_steps)] if args.flash_steps else []
    argv += ["--bf16"] if args.bf16 else []
    if fl.exists() and read_meta(str(fl)) is not None:
        argv.append("--resume")
    rc = train_main(argv)
    if rc != 0:
        raise SystemExit(f"train.py --stage flash failed with exit code {rc}")
    return {"step": read_meta(str(fl))["step"], "argv": argv}


STAGES = {"data": stage_data, "cache": stage_cache, "train": stage_train, "flash": stage_flash, "eval": stage_eval}


def main(argv=None) -> int:
    args = parse(argv)
    from bench._report import device_name
    from forewam_jax.config import get_config

    cfg = get_config(args.preset)
    args.work.mkdir(parents=True, exist_ok=True)
    report_path = args.work / "proof.json"
    report = _load(report_path)
    report.setdefault("stages", {})
    report["config"] = {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()}
    for name in args.stages.split(","):
        if name not in STAGES:
            raise SystemExit(f"--stages: unknown stage {name!r}; expected a subset of {','.join(STAGES)}")
        t0 = time.perf_counter()
        print(f"[proof] stage {name}", flush=True)
        res = STAGES[name](args, cfg)
        prev = report["stages"].get(name, {})
        res["seconds"] = time.perf_counter() - t0 + (prev.get("seconds", 0.0) if name == "train" else 0.0)
        res["device"] = device_name()
        report["stages"][name] = res
        save_json(report_path, report, indent=1)
    ev = report["stages"].get("eval")
    if ev:
        print(f"\n{'policy':<40} {'episodes':>8} {'success':>8}")
        for name, r in ev.items():
            if isinstance(r, dict):
                print(f"{r['policy']:<40} {r['episodes']:>8} {100 * r['success_rate']:>7.1f}%")
    print(f"[proof] report: {report_path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

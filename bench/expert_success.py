"""Success rate of the scripted expert (mjx_envs/expert.py) under LIBERO's evaluation protocol.

    python bench/expert_success.py --suites libero_object --tasks 0 --worlds 4          # CPU smoke run
    python bench/expert_success.py --bundle .gpu/scenes --out bench/results/expert_success_h100.json  # GPU

For every (suite, task): one env of --worlds worlds (init ids 0..N-1, cycled over the 50 LIBERO
init states), the expert seeded with --seed, ``run_episode`` (10 wait steps, then the suite's max
steps). Prints one row per task (successes / worlds, mean policy steps of the successful worlds,
failed worlds, retries, wall time; then where the failures ended, as plan step/stage counts) and
writes JSON (--out) after every task (``complete`` once all have run; rows also carry the plan).
Tasks without a plan are listed as unsupported. --bundle DIR loads ported scenes + init states
from DIR/<suite>_task<k>/ (written by ``python bench/env_throughput.py export-bundle``), so a
GPU host needs no LIBERO sources.
By default each task runs in its own child process (--no-isolate: all in this process), because
MJX-Warp buffers of several envs are not released (BENCHMARKS.md).
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from bench._report import save_json  # noqa: E402

SUITES = ("libero_spatial", "libero_object", "libero_goal", "libero_10")


def make_env(suite, task, n, bundle: Path | None):
    import mjx_envs

    return mjx_envs.make(suite, task, num_worlds=n, render=False, bundle=bundle)


def run_task(suite: str, task: int, n: int, seed: int, noise: float, bundle: Path | None) -> dict:
    import jax

    from mjx_envs.env import run_episode
    from mjx_envs.expert import PLAN_MODE_NAMES, STAGES, ScriptedExpert, expert_policy

    t0 = time.perf_counter()
    env = make_env(suite, task, n, bundle)
    row = {"suite": suite, "task": task, "language": env.language, "worlds": n}
    try:
        expert = ScriptedExpert(env, noise=noise)
    except ValueError as e:
        row.update(supported=False, error=str(e))
        return row
    policy, callback = expert_policy(expert, seed=seed)
    r = run_episode(env, policy, rng=jax.random.PRNGKey(seed), init_ids=np.arange(n) % env.n_init,
                    callback=callback)
    es = policy.expert_state
    succ = np.asarray(r["success"])
    steps = np.asarray(r["steps"])
    # where the failed worlds were when the episode ended: "plan step k (what)/stage" -> count
    plan = [f"{k}: {PLAN_MODE_NAMES.get(s.mode, s.mode)} {s.obj} -> {s.target}" for k, s in enumerate(expert.plan)]
    last = [f"{int(k)}/{STAGES[int(st)]}" for k, st in zip(np.asarray(es.plan_step), np.asarray(es.stage))]
    failed_at = {}
    for i in np.flatnonzero(~succ):
        failed_at[last[i]] = failed_at.get(last[i], 0) + 1
    row.update(supported=True, successes=int(succ.sum()), success_rate=float(succ.mean()),
               failed=int(np.asarray(r["failed"]).sum()),
               mean_steps_success=float(steps[succ].mean()) if succ.any() else None,
               retries=int(np.asarray(es.retries).sum()),
               final_stage=np.asarray(es.stage).tolist(), success_per_world=succ.astype(int).tolist(),
               plan=plan, final_plan_step=np.asarray(es.plan_step).tolist(),
               failed_at=dict(sorted(failed_at.items(), key=lambda kv: -kv[1])),
               wall_s=time.perf_counter() - t0)
    return row


def _print_row(r):
    if not r.get("supported", False):
        print(f"{r['suite']:>15} {r['task']:>4}  unsupported ({r.get('error', '')[:80]})", flush=True)
        return
    ms = r["mean_steps_success"]
    print(f"{r['suite']:>15} {r['task']:>4} {r['successes']:>5}/{r['worlds']:<5} {100 * r['success_rate']:6.1f}% "
          f"{(f'{ms:.0f}' if ms is not None else '-'):>6} {r['failed']:>6} {r['retries']:>7} {r['wall_s']:8.0f}  "
          f"{r['language']}", flush=True)
    if r.get("failed_at"):  # failures by the plan step and stage they ended in
        print(f"{'':>21}failed at (plan step/stage): "
              + ", ".join(f"{k} x{v}" for k, v in r["failed_at"].items()), flush=True)


def _child_cmd(args, suite: str, task: int, out: Path) -> list[str]:
    return [sys.executable, __file__, "--_child", "--suites", suite, "--tasks", str(task),
            "--worlds", str(args.worlds), "--seed", str(args.seed), "--noise", str(args.noise),
            "--out", str(out)] + (["--bundle", str(args.bundle)] if args.bundle else [])


def _child_row(args, suite: str, task: int, returncode: int, stderr: str, out: Path) -> dict:
    if returncode != 0 or not out.exists():
        return {"suite": suite, "task": task, "worlds": args.worlds, "supported": False,
                "error": f"child exited {returncode}: {stderr.strip().splitlines()[-1:]}"}
    return json.loads(out.read_text())


def _previous_rows(args) -> dict:
    """Rows of an earlier run of the same settings in --out, keyed by (suite, task) (for --resume).

    All of them: main() reruns this run's tasks whose child crashed and keeps the rest, also rows of
    tasks outside this run's --suites/--tasks (a report filled in over several calls)."""
    path = Path(args.out)
    if not path.exists():
        return {}
    try:
        old = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise SystemExit(f"--resume: {path} is not valid JSON ({e}); move it away or drop --resume")
    for key in ("worlds", "seed", "noise"):
        if old.get(key) != getattr(args, key):
            raise SystemExit(f"--resume: {path} was written with --{key} {old.get(key)}, "
                             f"not {getattr(args, key)}; use another --out")
    return {(r["suite"], r["task"]): r for r in old.get("rows", [])}


def _crashed(row) -> bool:
    return not row.get("supported") and str(row.get("error", "")).startswith("child exited")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--suites", nargs="+", default=list(SUITES), choices=SUITES)
    ap.add_argument("--tasks", type=int, nargs="+", default=list(range(10)))
    ap.add_argument("--worlds", type=int, default=50)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--noise", type=float, default=1.0)
    ap.add_argument("--bundle", type=Path, help="folder written by `env_throughput.py export-bundle`")
    ap.add_argument("--no-isolate", action="store_true", help="run all tasks in this process")
    ap.add_argument("--jobs", type=int, default=1,
                    help="child processes at once (the first task runs alone to fill the kernel caches)")
    ap.add_argument("--resume", action="store_true", help="keep the rows of tasks already in --out")
    ap.add_argument("--out", default="bench/results/expert_success.json")
    ap.add_argument("--_child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.jobs < 1:
        ap.error(f"--jobs must be at least 1, got {args.jobs}")
    if args.jobs > 1 and args.no_isolate:
        ap.error("--jobs > 1 runs tasks in child processes; it cannot be combined with --no-isolate")

    if args._child:  # one task, JSON row to --out
        r = run_task(args.suites[0], args.tasks[0], args.worlds, args.seed, args.noise, args.bundle)
        Path(args.out).write_text(json.dumps(r))
        return

    import jax

    dev = jax.devices()[0]
    device = f"{dev.platform}:{getattr(dev, 'device_kind', '')}"
    print(f"device {device}  jax {jax.__version__}  worlds/task {args.worlds}  seed {args.seed}  "
          f"jobs {args.jobs}", flush=True)
    print(f"{'suite':>15} {'task':>4} {'succ':>11} {'rate':>7} {'steps':>6} {'failed':>6} {'retries':>7} "
          f"{'wall_s':>8}  language", flush=True)
    keys = [(s, t) for s in args.suites for t in args.tasks]
    done = _previous_rows(args) if args.resume else {}
    done = {k: r for k, r in done.items() if not (k in keys and _crashed(r))}  # crashed: run again
    for k in keys:
        if k in done:
            print(f"{k[0]:>15} {k[1]:>4}  (kept from {args.out})", flush=True)

    def finish(k, r):
        done[k] = r
        _print_row(r)
        # a stopped run keeps its rows; rows stay in (suite, task) order whatever finished first
        _write(args, device, jax.__version__, _ordered(done), complete=False)

    pending = [k for k in keys if k not in done]
    with tempfile.TemporaryDirectory() as tmp:
        if args.no_isolate:
            for k in pending:
                finish(k, run_task(k[0], k[1], args.worlds, args.seed, args.noise, args.bundle))
        else:
            from mjx_envs.workers import run_first_alone

            files = {}  # key -> (row file, log file)

            def start(k):
                out = Path(tmp) / f"{k[0]}_{k[1]}.json"
                log = open(Path(tmp) / f"{k[0]}_{k[1]}.log", "w+")  # files, not pipes: a chatty child never blocks
                files[k] = (out, log)
                return subprocess.Popen(_child_cmd(args, k[0], k[1], out), stdout=log, stderr=subprocess.STDOUT,
                                        text=True)

            def exited(k, rc):
                out, log = files.pop(k)
                log.seek(0)
                finish(k, _child_row(args, k[0], k[1], rc, log.read(), out))
                log.close()

            run_first_alone(pending, args.jobs, start, exited, poll_s=0.2)
    for s, v in _write(args, device, jax.__version__, _ordered(done), complete=True).items():
        print(f"{s}: mean success {100 * v['success_rate']:.1f}% over {v['tasks']} supported tasks")
    print(f"wrote {args.out}")


def _ordered(done: dict) -> list:
    """Rows in (suite, task) order, whatever order they ran or were asked for in."""
    return [done[k] for k in sorted(done, key=lambda k: (SUITES.index(k[0]), k[1]))]


def _write(args, device: str, jax_version: str, rows: list, complete: bool) -> dict:
    """The JSON report (atomically replaced): rows so far (also kept ones of other tasks), per-suite
    means over every suite with rows, ``complete`` (all of this run's tasks done)."""
    ok = [r for r in rows if r.get("supported")]
    by_suite = {}
    for s in SUITES:
        rs = [r for r in ok if r["suite"] == s]
        if rs:
            by_suite[s] = {"tasks": len(rs), "success_rate": float(np.mean([r["success_rate"] for r in rs]))}
    out = {"device": device, "host": platform.node(), "jax": jax_version, "worlds": args.worlds,
           "seed": args.seed, "noise": args.noise, "complete": complete, "suites": by_suite, "rows": rows}
    save_json(args.out, out)
    return by_suite


if __name__ == "__main__":
    main()

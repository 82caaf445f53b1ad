"""Evaluation throughput: episodes per hour of the batched LIBERO harness (zero/random/scripted policy).

    python bench/eval_throughput.py --bundle .gpu/scenes --suites libero_object --tasks 0 --worlds 10 25 50

Runs `mjx_envs.evaluation.run_evaluation` per worlds-per-batch setting (fresh output folders) and
reports wall time, the part spent building envs and compiling (first batch of each task), the
first reset and step of each env (their compilation included) and the world-steps per second after
them, episodes per hour, world-steps per second, and (with 50 episodes per task) the projection to the full LIBERO
(2,000 episodes: 4 suites x 10 tasks x 50) as 40 x the measured mean cost of one task. Prints a table and writes JSON (`--json`).

    python bench/eval_throughput.py --bundle B --suites libero_plus --plus-suites libero_spatial --worlds 500

``--suites libero_plus`` runs LIBERO-Plus's own task list (one episode per task; ``--plus-suites``,
``--plus-categories`` and ``--tasks`` select a part) and projects the whole list (10,030 episodes) from
the part: each base suite's measured wall time, scaled by its share of the list's episodes, and
base suites not run at the mean cost per episode-step of those that ran times their episodes'
length (their suite's max steps, 220-520, plus the wait): a step costs about the same in every
suite. A suite whose scenes hold fewer episodes per batch (libero_10's six) costs more than that.
"""

from __future__ import annotations

import argparse
import collections
import itertools
import json
import os
import signal
import shutil
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")


from bench._report import device_name, write_json  # noqa: E402


def plus_projection(summary: dict, wall: float, max_steps: int | None = None) -> float | None:
    """Minutes for LIBERO-Plus's whole task list from a run of part of it (module docstring): per base
    suite, the wall time attributed to it (its share of the run's env steps) times the list's
    episodes of that suite over the run's; suites not run at the run's mean wall time per episode
    scaled by their episodes' length over the run's (a step costs about the same whatever the
    suite: BENCHMARKS.md), each episode being its suite's max steps plus the wait steps, or
    ``max_steps`` plus the wait for every suite when given."""
    from mjx_envs import libero_plus
    from mjx_envs.env import NUM_WAIT_STEPS
    from mjx_envs.tasks import MAX_STEPS

    eps = {su: v["episodes"] for su, v in summary["suites"].items() if v["episodes"]}
    if not eps:
        return None
    steps = {su: sum(t["env_steps"] for t in summary["timings"] if t["suite"] == su) for su in eps}
    total_steps = sum(steps.values()) or 1
    listed = collections.Counter(p.suite for p in libero_plus.load_tasks())
    length = {su: (MAX_STEPS[su] if max_steps is None else max_steps) + NUM_WAIT_STEPS for su in set(listed) | set(eps)}
    per_ep_step = wall / sum(n * length[su] for su, n in eps.items())
    minutes = 0.0
    for su, n in listed.items():
        if su in eps:
            minutes += wall * steps[su] / total_steps * n / eps[su]
        else:
            minutes += per_ep_step * length[su] * n
    return round(minutes / 60, 1)


class Stopped(Exception):
    """SIGTERM (a call's time limit, ``timeout``) arrived mid-run."""


def partial_row(out: str, wall: float) -> dict:
    """What a run stopped mid-way had done: its episodes so far (the main episode file and each
    ``--jobs`` worker's), the env timings of its finished batches (``timings.json``, written after
    every batch), and per worker whether it finished and its timings."""
    from pathlib import Path

    from mjx_envs.env import NUM_WAIT_STEPS
    from mjx_envs.evaluation import _read_done

    def timings(d: Path):
        f = d / "timings.json"
        return json.loads(f.read_text())["timings"] if f.exists() else None

    out = Path(out)
    recs = _read_done(out / "episodes.jsonl", quiet=True)
    workers = []
    for d in sorted(p.parent for p in (out / "jobs").glob("*/episodes.jsonl")):
        mine = _read_done(d / "episodes.jsonl", quiet=True)
        recs.update(mine)
        res = d / "results.json"
        workers.append({"unit": d.name, "episodes": len(mine), "finished": res.exists(),
                        "timings": json.loads(res.read_text())["summary"]["timings"] if res.exists() else timings(d),
                        "last_write_s": round(os.path.getmtime(d / "episodes.jsonl") - (time.time() - wall), 1)})
    return {"stopped_after_s": round(wall, 1), "episodes_done": len(recs),
            "env_steps_done": sum(r["steps"] + NUM_WAIT_STEPS for r in recs.values()),
            "timings": timings(out), "workers": workers}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--suites", nargs="+", default=["libero_object"])
    ap.add_argument("--tasks", type=int, nargs="+", default=[0])
    ap.add_argument("--worlds", type=int, nargs="+", default=[50])
    ap.add_argument("--episodes-per-task", type=int, default=50)
    ap.add_argument("--policy", default="zero")
    ap.add_argument("--perturb", default="none")
    ap.add_argument("--image-size", type=int, default=224)
    ap.add_argument("--max-steps", type=int, default=None)
    ap.add_argument("--bundle", default=None)
    ap.add_argument("--render", nargs="+", default=["always"], choices=["always", "replan", "never"],
                    help="rows with the two 224x224 cameras on every step, on the steps a replanning policy "
                         "reads (every --replan-steps; evaluate.py's default for vision policies), or none")
    ap.add_argument("--replan-steps", type=int, default=5, help="evaluate.py --replan-steps (for --render replan)")
    ap.add_argument("--naccdmax-per-world", type=int, default=None, help="evaluate.py --naccdmax-per-world")
    ap.add_argument("--substep-unroll", type=int, default=1, help="evaluate.py --substep-unroll")
    ap.add_argument("--warp-graph-mode", default=None, help="evaluate.py --warp-graph-mode")
    ap.add_argument("--osc-refresh", default=None, help="evaluate.py --osc-refresh")
    ap.add_argument("--jobs", type=int, nargs="+", default=[1],
                    help="worker processes (evaluate.py --jobs): rows for each value, same tasks")
    ap.add_argument("--merge", nargs="+", default=["on"], choices=["on", "off"],
                    help="rows with tasks of one scene sharing one env (evaluate.py's default) and/or one env per "
                         "task (--no-merge-tasks)")
    ap.add_argument("--plus-suites", nargs="+", default=None,
                    help="--suites libero_plus: base suites whose LIBERO-Plus tasks run (default all four)")
    ap.add_argument("--plus-categories", nargs="+", default=None, help="--suites libero_plus: categories (default all)")
    ap.add_argument("--check-done-every", type=int, nargs="+", default=[0],
                    help="EvalConfig.check_done_every: the host reads the done flags every K steps (0: every "
                         "--replan-steps, the default; 1: after every step, as before 2026-12-22); several compare")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)

    def stop(signum, frame):
        raise Stopped(f"signal {signum}")

    signal.signal(signal.SIGTERM, stop)

    from mjx_envs.env import effective_warp_graph_mode
    from mjx_envs.evaluation import EvalConfig, run_evaluation

    rows = []
    for merge, jobs, n, render, check, suite in itertools.product(args.merge, args.jobs, args.worlds, args.render,
                                                                  args.check_done_every, args.suites):
        out = tempfile.mkdtemp(prefix="evalbench_")
        plus = suite == "libero_plus"
        done_every = check or args.replan_steps  # 0 = EvalConfig's default
        cfg = EvalConfig(suite=suite, tasks=tuple(args.tasks), episodes_per_task=args.episodes_per_task,
                         num_worlds=n, policy=args.policy, perturb=args.perturb, image_size=args.image_size,
                         max_steps=args.max_steps, out=out, bundle=args.bundle, render=render, progress=False,
                         replan_steps=args.replan_steps, naccdmax_per_world=args.naccdmax_per_world, jobs=jobs, merge_tasks=merge == "on",
                         check_done_every=check or None, substep_unroll=args.substep_unroll,
                         warp_graph_mode=args.warp_graph_mode, osc_refresh=args.osc_refresh,
                         plus_suites=tuple(args.plus_suites) if plus and args.plus_suites else None,
                         plus_categories=tuple(args.plus_categories) if plus and args.plus_categories else None)
        t0 = time.time()
        try:
            s = run_evaluation(cfg)
        except Stopped:  # keep what the run had done: the row says it was stopped
            row = {"suite": suite, "merge": merge, "jobs": jobs, "worlds": n, "render": render,
                   "check_done_every": done_every, **partial_row(out, time.time() - t0)}
            rows.append(row)
            write_json(args.json, args, rows)
            print(f"[eval_throughput] stopped after {row['stopped_after_s']} s: {row['episodes_done']} episodes done; "
                  f"workers finished {[w['unit'] for w in row['workers'] if w['finished']]}; partial row in {args.json}")
            return 124
        wall = time.time() - t0
        tim = s["timings"]
        first = sum(t["env_build_s"] + t["batch_s"][0] for t in tim)
        # each env's first reset + step (its compilation) apart from the stepping after it
        first_steps = [t["first_step_s"][0] for t in tim if (t.get("first_step_s") or [None])[0] is not None]
        stepping = sum(sum(t["batch_s"]) for t in tim) - sum(first_steps)
        steady_batches = [b for t in tim for b in t["batch_s"][1:]]
        eps = s["overall"]["episodes"]
        env_steps = sum(t["env_steps"] for t in tim)
        n_tasks = len({(t["suite"], k) for t in tim for k in t.get("tasks", [t["task"]])})
        per_task = wall / max(n_tasks, 1)
        rows.append({"suite": suite, "tasks": n_tasks, "envs": len(tim), "merge": merge, "jobs": jobs, "worlds": n, "render": render,
                     "check_done_every": done_every, "episodes": eps, "wall_s": round(wall, 1),
                     "warp_graph_mode": effective_warp_graph_mode(args.warp_graph_mode) or "MJX default",
                     "osc_refresh": args.osc_refresh or "default",
                     "build_and_first_batch_s": round(first, 1),
                     "first_reset_and_step_s": round(sum(first_steps), 1) if first_steps else None,
                     "stepping_world_steps_per_s": (round(env_steps / stepping, 1) if first_steps and stepping > 0
                                                    else None),
                     "steady_batch_s": round(sum(steady_batches) / len(steady_batches), 2) if steady_batches else None,
                     "episodes_per_hour": round(3600 * eps / wall), "env_steps_per_s": round(env_steps / wall, 1),
                     "success_rate": s["overall"]["success_rate"],
                     # 40 tasks x the measured cost of one task's 50 episodes (only with 50 episodes per task)
                     "projected_full_libero_min": (round(40 * per_task / 60, 1) if args.episodes_per_task == 50
                                                   and not plus else None),
                     "projected_full_libero_plus_min": plus_projection(s, wall, args.max_steps) if plus else None,
                     "timings": tim})
        shutil.rmtree(out, ignore_errors=True)
        if args.json:
            write_json(args.json, args, rows)  # after every row: a run stopped by a time limit keeps its rows
    print(f"device: {device_name()}  policy {args.policy}  image {args.image_size}")
    print("| suite | tasks | envs (merge) | jobs | worlds/batch | cameras | done read every | episodes | wall (s) | env build + first batch (s) | "
          "first reset + step, compile incl. (s) | episodes/h | world steps/s | after the first step | "
          "full LIBERO (2,000) / LIBERO-Plus (10,030) projected (min) |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['suite']} | {r['tasks']} | {r['envs']} ({r['merge']}) | {r['jobs']} | {r['worlds']} | {'none' if r['render'] == 'never' else '2 x ' + str(args.image_size) + chr(178) + ('' if r['render'] == 'always' else f' every {args.replan_steps}')} | {r['check_done_every']} | {r['episodes']} | {r['wall_s']} | "
              f"{r['build_and_first_batch_s']} | {r['first_reset_and_step_s']} | {r['episodes_per_hour']:,} | {r['env_steps_per_s']:,} | "
              f"{r['stepping_world_steps_per_s']} | "
              f"{r['projected_full_libero_min'] if r['projected_full_libero_plus_min'] is None else r['projected_full_libero_plus_min']} |")
    write_json(args.json, args, rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Command line of ``python evaluate.py`` (flags -> :class:`mjx_envs.evaluation.EvalConfig`)."""

from __future__ import annotations

import argparse
import sys

from mjx_envs import evaluation as E
from mjx_envs.control import REFRESH_MODES
from mjx_envs.perturb import AXES, LAYOUT_KINDS, LEVELS


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="python evaluate.py",
        description="Batched LIBERO / LIBERO-Plus evaluation on MJX: every world of a batch is one episode.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--suite", default="libero_object", choices=E.SUITE_CHOICES)
    ap.add_argument("--perturb", default="none", choices=E.PERTURB_CHOICES,
                    help="perturbation axis sampled per episode ('all': every axis in turn)")
    ap.add_argument("--level", type=int, default=3, choices=LEVELS, help="perturbation difficulty")
    ap.add_argument("--episodes-per-task", type=int, default=50)
    ap.add_argument("--num-worlds", type=int, default=50, help="episodes simulated together (one batch)")
    ap.add_argument("--policy", default="zero",
                    help="zero | random | scripted | replay:FILE (.hdf5 LIBERO layout, .npy) | forewam:CKPT[:STEPS]")
    ap.add_argument("--replan-steps", type=int, default=5, help="actions executed from each predicted chunk")
    ap.add_argument("--max-steps", type=int, default=None,
                    help="policy steps per episode (default per suite: 220/280/300/520)")
    ap.add_argument("--wait-steps", type=int, default=E.NUM_WAIT_STEPS)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--out", default="runs/eval", help="output folder (episodes.jsonl, results.json, success.png)")
    ap.add_argument("--video", type=int, default=0, help="write mp4s of the first N episodes")
    ap.add_argument("--resume", action="store_true", help="skip episodes already in OUT/episodes.jsonl")
    ap.add_argument("--image-size", type=int, default=224, help="camera resolution (a ForeWAM policy sets its own)")
    ap.add_argument("--tasks", type=int, nargs="+", default=None, help="task ids 0..9 (default all)")
    ap.add_argument("--plus-categories", nargs="+", default=None, choices=AXES,
                    help="--suite libero_plus: only these LIBERO-Plus categories")
    ap.add_argument("--plus-suites", nargs="+", default=None, choices=E.SUITES,
                    help="--suite libero_plus: only the LIBERO-Plus tasks of these base suites (default all four)")
    ap.add_argument("--bundle", default=None, help="ported-scene folder (bench/env_throughput.py export-bundle)")
    ap.add_argument("--text-cache", default=None,
                    help="forewam policies: instruction embeddings from `python -m forewam_jax.text embed`")
    ap.add_argument("--robot-init", default="libero_plus", choices=("libero_plus", "joints"),
                    help="robot axis: libero_plus = as upstream (init-state joints, the perturbed init_qpos drives "
                         "the controller's reset pose and null space); joints = also start the joints there")
    ap.add_argument("--layout", default="mixed", choices=LAYOUT_KINDS,
                    help="layout axis: shift (placement groups moved by LEVEL cm), add (LEVEL stand-in objects at "
                         "LIBERO-Plus's added-object places), mixed (one of the two per episode, as LIBERO-Plus mixes them)")
    ap.add_argument("--render", default="auto", choices=E.RENDER_CHOICES,
                    help="auto: render only for image policies (forewam) or --video, and only the steps whose "
                         "images a replanning policy call reads (every step with --video); replan: so even for "
                         "a policy that reads none (a vision policy's cost with --policy zero); always: every step")
    ap.add_argument("--policy-dtype", default=None, choices=("bfloat16", "float32"),
                    help="forewam policies: compute dtype (default: the checkpoint's; bfloat16 is the fast one on a GPU)")
    ap.add_argument("--attention", default=None, choices=("auto", "xla", "cudnn"),
                    help="forewam policies: attention kernel (default: the checkpoint's, normally auto)")
    ap.add_argument("--layer-unroll", type=int, default=None,
                    help="forewam policies: DiT layers per scan iteration (30 unrolls the 1.3B model: faster at "
                         "batch 1, compiles longer; default: the checkpoint's, 1)")
    ap.add_argument("--action-kv-layout", default=None, choices=E.ACTION_KV_LAYOUTS,
                    help="forewam policies: how a denoising step joins its keys and values to the cache's "
                         "(concat: copied each layer and step; slots: written in place; default: the checkpoint's, concat)")
    ap.add_argument("--jobs", type=int, default=1,
                    help="worker processes at once, one task id each, or one per shared scene (overlaps env builds, "
                         "compilation and host work; each loads its own policy)")
    ap.add_argument("--no-merge-tasks", action="store_true",
                    help="one env per task, also where tasks share a scene (libero_spatial, libero_goal) or a "
                         "union scene (libero_object, libero_10); by default they share one env and a "
                         "batch may mix them")
    ap.add_argument("--naccdmax-per-world", type=int, default=None,
                    help="CCD slots per world (default: as many as contacts, 512). MJX-warp's convex-collision "
                         "scratch memory scales with num-worlds x this: batches of ~2,000 worlds and more need "
                         "96-128 to fit an 80 GB GPU; a world that needs more slots is recorded as failed")
    ap.add_argument("--substep-unroll", type=int, default=1,
                    help="the control step's 25 physics substeps per iteration of their loop (1: a rolled loop; "
                         "25: none). Speed only, results are the same; more compiles longer")
    ap.add_argument("--osc-refresh", default=None, choices=REFRESH_MODES,
                    help="where the controller's robot kinematics come from each substep: kinematics (MJX-warp's "
                         "kinematics over the whole scene, the default), robot (the robot's chain in JAX: one "
                         "MJX-warp call a substep instead of three), forward. Speed only, results agree to float32")
    ap.add_argument("--warp-graph-mode", default=None,
                    help="how MJX-warp replays its kernels on a GPU: WARP_STAGED (the default on a GPU: one graph "
                         "per call site, inputs copied into staging buffers), WARP_STAGED_EX (the same, copies "
                         "outside the graph), WARP (MJX's own default: a graph per call site and buffer addresses, "
                         "some captured anew every step), NONE (every kernel launched). Speed and memory only")
    ap.add_argument("--no-progress", action="store_true")
    return ap


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    cfg = E.EvalConfig(
        suite=args.suite, perturb=args.perturb, level=args.level, episodes_per_task=args.episodes_per_task,
        num_worlds=args.num_worlds, policy=args.policy, replan_steps=args.replan_steps, max_steps=args.max_steps,
        num_wait=args.wait_steps, seed=args.seed, out=args.out, video=args.video, resume=args.resume,
        image_size=args.image_size, tasks=tuple(args.tasks) if args.tasks else None,
        plus_categories=tuple(args.plus_categories) if args.plus_categories else None,
        plus_suites=tuple(args.plus_suites) if args.plus_suites else None, bundle=args.bundle,
        text_cache=args.text_cache, render=args.render, robot_init=args.robot_init, layout=args.layout,
        progress=not args.no_progress, policy_dtype=args.policy_dtype, attention=args.attention,
        layer_unroll=args.layer_unroll, action_kv_layout=args.action_kv_layout, jobs=args.jobs, merge_tasks=not args.no_merge_tasks,
        naccdmax_per_world=args.naccdmax_per_world, substep_unroll=args.substep_unroll,
        warp_graph_mode=args.warp_graph_mode, osc_refresh=args.osc_refresh)
    try:
        E.run_evaluation(cfg)
    except ValueError as e:
        print(f"evaluate.py: error: {e}", file=sys.stderr)
        return 2
    except RuntimeError as e:  # a --jobs worker failed (its log is named)
        print(f"evaluate.py: error: {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Where one LIBERO control step's GPU time goes: MJX-warp's kernels, one by one.

    python bench/step_profile.py --bundle /tmp/bundle --suite libero_object --worlds 500      # GPU
    python bench/step_profile.py --suite libero_goal --worlds 1 --steps 1 --no-render         # CPU smoke run
    python bench/step_profile.py --bundle /tmp/bundle --suite libero_spatial --worlds 500 --modes WARP \
        --substep-unroll 1 5 --harness --trace 3                                             # GPU, the gap

The environment benchmark found a control step's time nearly flat in the number of worlds (97 ms at
1,024 worlds, 114 ms at 1,536; BENCHMARKS.md). Is the step bound by the sequence of small kernels
(launch and tail latency) or by a few heavy ones (the convex narrowphase's EPA, the solver)? This
script times the same jitted env step (task T of the suite, init states cycled over the worlds, the
wait action) three ways, each in its own env:

- ``WARP``: MJX's default on a GPU, each call site's kernels captured as a CUDA graph and replayed;
- ``NONE``: every kernel launched on each call (what the graph saves is the difference);
- ``NONE`` under Warp's activity timing (``wp.timing_begin``): each kernel's GPU time, summed per
  kernel name over one control step (25 substeps) and printed as a table, heaviest first.

If the kernels' summed time is far below the step's wall time, the step waits on launches and on
the gaps between dependent kernels; if it is close, the heaviest kernels are where the time goes.

Three more questions, each optional:

- ``--substep-unroll 1 5 25``: each timing again with the control step's 25 substeps unrolled by
  that factor in its ``lax.scan`` (``OSCConfig.substep_unroll``; 1 is the rolled loop). A rolled loop
  on the GPU runs as a while loop whose condition the host reads between iterations, each iteration
  a few FFI calls: unrolling trades compile time for those waits.
- ``--refresh kinematics robot``: each timing again per way the controller refreshes the robot's
  kinematics every substep (``OSCConfig.refresh``): ``kinematics`` (the default) with MJX-warp's
  kinematics and com_pos, three MJX-warp calls a substep; ``robot`` in JAX, leaving one (its
  ``mjx.step``). Each row's final qpos is compared with the first row's.
- ``--harness``: the evaluation's own loop (``run_episode``'s body: ``env.step`` with the cameras
  only on one step in ``--replan`` as a policy replanning that often needs, the on-device tallies,
  the host reading the done flags once per replan), per control step, against the jitted step alone.
- ``--trace N``: N steps under ``jax.profiler`` (of the first mode named), the trace summarized on the spot: per
  GPU stream the time busy per control step, and the heaviest ops by name (Warp's kernels and XLA's
  fusions alike), so that what fills the gap between the kernels' time and the step's wall is named.
On the CPU (no CUDA graphs, no CUDA activity to time) it times one env in MJX's default mode there
and prints no kernel table. Prints tables and writes JSON (``--out``) with the device.
"""

from __future__ import annotations

import argparse
import collections
import os
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")  # Warp allocates outside JAX's pool

import numpy as np  # noqa: E402

from bench._report import save_json  # noqa: E402
from bench._trace import busy_ms, print_summary, profile_calls, summarize_trace  # noqa: E402,F401 (tests use busy_ms, summarize_trace here)
from mjx_envs.control import REFRESH_MODES  # noqa: E402
from mjx_envs.tasks import SUITES  # noqa: E402


def kernel_table(results, steps: int) -> list[dict]:
    """Warp timing results (objects with ``name`` and ``elapsed`` in ms) over ``steps`` control steps
    -> rows per kernel name, heaviest first: ``{"kernel", "launches_per_step", "ms_per_step",
    "us_per_launch", "share"}`` (share of all kernels' time)."""
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    total_ms = collections.defaultdict(float)
    count = collections.Counter()
    for r in results:
        total_ms[r.name] += float(r.elapsed)
        count[r.name] += 1
    grand = sum(total_ms.values()) or 1.0
    rows = [{"kernel": k, "launches_per_step": count[k] / steps, "ms_per_step": ms / steps,
             "us_per_launch": 1e3 * ms / count[k], "share": ms / grand} for k, ms in total_ms.items()]
    return sorted(rows, key=lambda r: -r["ms_per_step"])


def _env(args, graph_mode, unroll: int = 1, refresh: str = "kinematics"):
    import mjx_envs
    from mjx_envs.control import OSCConfig

    kw = {} if args.naccdmax_per_world is None else {"naccdmax_per_world": args.naccdmax_per_world}
    kw.update(scene_kwargs(args.suite, getattr(args, "tasks", None) or [args.task], args.bundle))
    return mjx_envs.make(args.suite, num_worlds=args.worlds, image_size=args.image_size,
                         render=not args.no_render, warp_graph_mode=graph_mode,
                         osc_config=OSCConfig(substep_unroll=unroll, refresh=refresh), **kw)


def _row_tag(args, refresh: str, unroll: int) -> str:
    """A row name's suffix for its unroll and refresh values, empty where the flag was left as default."""
    return (("" if args.substep_unroll == [1] else f" u={unroll}")
            + ("" if args.refresh == ["kinematics"] else f" {refresh}"))


def scene_kwargs(suite: str, tasks: list[int], bundle) -> dict:
    """``mjx_envs.make`` arguments of the env the evaluation runs ``tasks`` in: one task's own scene;
    several tasks of one scene together; several of a union group (mjx_envs.scene.union_groups,
    libero_object's and libero_10's) in their union scene. ValueError for tasks of different
    scenes that share no union."""
    from mjx_envs.scene import union_groups, union_scene, union_task_scenes

    if len(set(tasks)) != len(tasks):
        raise ValueError(f"--tasks {tasks}: a task is given twice")
    if len(tasks) == 1:
        return {"task": tasks[0], "bundle": bundle}
    group = next((g for g in union_groups(suite, bundle) if set(tasks) <= set(g)), None)
    if group is None:  # tasks of one scene (libero_spatial, libero_goal), or make's error names the clash
        return {"task": list(tasks), "bundle": bundle}
    scenes = union_task_scenes(union_scene(suite, group, bundle), group, tasks)
    return {"task": list(tasks), "scene": [s for s, _ in scenes], "init_states": [rows for _, rows in scenes]}


def trace_steps(env, steps: int, trace_dir: Path, top: int, donate: bool = False) -> dict:
    """``steps`` jitted env steps (after a warm-up) under ``jax.profiler.trace`` with a perfetto
    trace, summarized by :func:`summarize_trace` (the raw trace stays in ``trace_dir``)."""
    import jax

    from mjx_envs.env import WAIT_ACTION

    n = env.num_worlds
    state, _ = env.reset(jax.random.PRNGKey(0), np.arange(n) % env.n_init)
    step = _jit_step(env, donate)
    act = np.tile(np.asarray(WAIT_ACTION, np.float32), (n, 1))
    state, obs = step(env.params, state, act)
    jax.block_until_ready(obs)

    def run():
        nonlocal state
        state, obs = step(env.params, state, act)
        return obs

    t = profile_calls(run, steps, trace_dir, top)
    return {"wall_s_per_step": t.pop("wall_s"), **t}


def time_harness(env, steps: int, replan: int) -> dict:
    """The evaluation loop's body per control step (``run_episode``: ``env.step`` rendering only the
    step before each replan, ``_tally``, the done flags read by the host once per ``replan`` steps),
    median over ``steps`` steps rounded up to whole replans, after one warm-up replan (both step
    variants compiled)."""
    import jax

    from mjx_envs.env import WAIT_ACTION, _tally

    n = env.num_worlds
    state, obs = env.reset(jax.random.PRNGKey(0), np.arange(n) % env.n_init)
    act = np.tile(np.asarray(WAIT_ACTION, np.float32), (n, 1))
    success = jax.numpy.zeros(n, bool)
    count = jax.numpy.zeros(n, jax.numpy.int32)

    def replan_block():
        nonlocal state, obs, success, count
        for j in range(replan):
            if j == 0:
                bool(np.asarray(state.done).all())  # the host's done check, once per replan
            done_before = state.done
            state, obs = env.step(state, act, render=env.render_images and j == replan - 1)
            count, success = _tally(done_before, state.goal, count, success)

    t0 = time.perf_counter()
    replan_block()
    jax.block_until_ready(count)
    first = time.perf_counter() - t0
    walls = []
    for _ in range(max(1, -(-steps // replan))):
        t0 = time.perf_counter()
        replan_block()
        jax.block_until_ready((count, obs))
        walls.append((time.perf_counter() - t0) / replan)
    return {"first_replan_s": first, "step_s": statistics.median(walls), "replan": replan,
            "failed_worlds": int(np.asarray(state.failed).sum())}


def _jit_step(env, donate: bool = False):
    """One jitted ``env.step_fn`` per env, so that the timings and the trace share its compile;
    ``donate``: the state argument donated (its buffers reused for the new state, so that each
    step's FFI calls may see the same addresses as the last: MJX-warp's WARP mode replays a graph
    only for addresses it captured with)."""
    import jax

    cache = env.__dict__.setdefault("_profile_steps", {})
    if donate not in cache:
        cache[donate] = jax.jit(env.step_fn, donate_argnums=(1,) if donate else ())
    return cache[donate]


def time_step(env, steps: int, timing: bool = False, donate: bool = False) -> dict:
    """Median wall seconds of ``steps`` jitted env steps after one warm-up (compile) step; with
    ``timing``, also Warp's kernel activity over those steps (``kernels``); ``donate``: the step
    donates its state argument (:func:`_jit_step`)."""
    import jax

    from mjx_envs.env import WAIT_ACTION

    n = env.num_worlds
    state, obs = env.reset(jax.random.PRNGKey(0), np.arange(n) % env.n_init)
    step = _jit_step(env, donate)
    act = np.tile(np.asarray(WAIT_ACTION, np.float32), (n, 1))
    t0 = time.perf_counter()
    state, obs = step(env.params, state, act)
    jax.block_until_ready(obs)
    first = time.perf_counter() - t0
    if timing:
        import warp as wp

        wp.timing_begin(cuda_filter=wp.TIMING_KERNEL)
    walls = []
    for _ in range(steps):
        t0 = time.perf_counter()
        state, obs = step(env.params, state, act)
        jax.block_until_ready(obs)
        walls.append(time.perf_counter() - t0)
    out = {"first_step_s": first, "step_s": statistics.median(walls),
           "failed_worlds": int(np.asarray(state.failed).sum())}
    if not timing:
        # the same steps queued back to back: how long the host takes to hand them over (dispatch;
        # the FFI calls' host work included) against their end: dispatch close to the whole means
        # the host, not the GPU, sets the pace
        t0 = time.perf_counter()
        for _ in range(steps):
            state, obs = step(env.params, state, act)
        t1 = time.perf_counter()
        jax.block_until_ready(obs)
        t2 = time.perf_counter()
        out.update(dispatch_s_per_step=(t1 - t0) / steps, queued_s_per_step=(t2 - t0) / steps)
    if timing:
        out["kernels"] = kernel_table(wp.timing_end(), steps)
    # the final joint positions after the same actions from the same reset: the graph modes must
    # agree (main compares each row with the first one that ran as many steps)
    out["steps_run"] = 1 + steps * (1 if timing else 2)
    out["_final_qpos"] = np.asarray(state.data.qpos, np.float64)
    return out


def _row_key(name: str, taken) -> str:
    """``name``, or ``name #2``, ``#3``... where rows of that name exist already: a mode named twice
    gets a row of its own, so that its run-to-run spread shows beside the other modes'."""
    n = 1
    while (key := name + (f" #{n}" if n > 1 else "")) in taken:
        n += 1
    return key


def _trace_row(report: dict, env, args, unroll: int, tag: str, donate: bool = False, mode: str = "") -> None:
    """--trace: the env's steps under the profiler into ``report["trace" + tag]`` (``mode``: the row
    whose env it is), and printed."""
    try:
        t = trace_steps(env, args.trace, args.trace_dir / f"u{unroll}{tag.replace(' ', '_')}{'_donate' if donate else ''}",
                        args.top, donate)
    except Exception as e:  # noqa: BLE001 - a profiler that cannot run here: keep the rows, say why
        t = {"wall_s_per_step": float("nan"), "error": f"{type(e).__name__}: {e}"}
    t["mode"] = mode
    report[f"trace{tag}"] = t
    print(f"\ntrace{tag} ({mode}): {1e3 * t['wall_s_per_step']:.2f} ms a step under the profiler, "
          f"{t.get('captures_per_step', float('nan')):.1f} Warp graph captures a step; " + t.get("error", f"{t.get('trace')}"))
    print_summary(t, args.top)
    print(flush=True)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--suite", default="libero_object", choices=SUITES)
    ap.add_argument("--task", type=int, default=0)
    ap.add_argument("--tasks", type=int, nargs="+", default=None,
                    help="several tasks in one env, as the evaluation merges them (one scene, or their union "
                         "scene: e.g. --suite libero_10 --tasks 0 1 2 3 4 5 6 7 8 9); overrides --task")
    ap.add_argument("--worlds", type=int, default=500)
    ap.add_argument("--steps", type=int, default=5, help="timed control steps after the warm-up step")
    ap.add_argument("--image-size", type=int, default=224)
    ap.add_argument("--no-render", action="store_true", help="physics only (no cameras)")
    ap.add_argument("--bundle", type=Path, help="folder written by `env_throughput.py export-bundle`")
    ap.add_argument("--naccdmax-per-world", type=int, default=None, help="CCD slots per world (mjx_envs/env.py)")
    ap.add_argument("--top", type=int, default=25, help="kernels shown in the table (the JSON has all)")
    ap.add_argument("--modes", nargs="+", default=["WARP", "NONE", "NONE+timing"],
                    choices=["WARP", "NONE", "NONE+timing", "WARP_STAGED", "WARP_STAGED_EX", "WARP+donate"],
                    help="GPU: which timings to run (the staged modes: one graph per call site, inputs copied "
                         "into staging buffers, against WARP's graph per buffer addresses; +donate: WARP with "
                         "the step's state argument donated)")
    ap.add_argument("--refresh", nargs="+", default=["kinematics"], choices=REFRESH_MODES,
                    help="each timing once per value: how the controller refreshes the robot's kinematics each "
                         "substep (OSCConfig.refresh; robot: in JAX, one MJX-warp call a substep instead of three)")
    ap.add_argument("--substep-unroll", type=int, nargs="+", default=[1],
                    help="each timing once per value: the substeps' scan unrolled this many (1: rolled)")
    ap.add_argument("--harness", action="store_true",
                    help="also time the evaluation loop's body (env.step, tallies, done checks) per step")
    ap.add_argument("--replan", type=int, default=5, help="--harness: cameras and done check once per this many steps")
    ap.add_argument("--trace", type=int, default=0, metavar="N",
                    help="also N steps under jax.profiler (the first mode named), summarized per stream and op")
    ap.add_argument("--trace-dir", type=Path, default=Path("/tmp/step_profile_trace"))
    ap.add_argument("--out", default="bench/results/step_profile.json")
    args = ap.parse_args(argv)
    if args.worlds < 1 or args.steps < 1:
        ap.error(f"--worlds and --steps must be >= 1, got {args.worlds} and {args.steps}")
    if min(args.substep_unroll) < 1 or args.replan < 1 or args.trace < 0:
        ap.error(f"--substep-unroll and --replan must be >= 1 and --trace >= 0, got {args.substep_unroll}, "
                 f"{args.replan} and {args.trace}")

    import jax

    from mjx_envs.env import release_warp_graphs

    dev = jax.devices()[0]
    device = f"{dev.platform}:{getattr(dev, 'device_kind', '')}"
    print(f"device {device}  jax {jax.__version__}  {args.suite} task(s) {args.tasks or args.task}  {args.worlds} worlds  "
          f"{'physics only' if args.no_render else f'2 cameras at {args.image_size}'}", flush=True)
    gpu = dev.platform == "gpu"
    report = {"device": device, "jax": jax.__version__, "args": {k: (str(v) if isinstance(v, Path) else v)
                                                                  for k, v in vars(args).items()}, "modes": {}}
    # on the CPU MJX-warp has no graphs (its default there is JAX's capture): one plain row
    plan = ([(m.split("+")[0], m.endswith("+timing"), m.endswith("+donate")) for m in args.modes] if gpu
            else [(None, False, False)])
    reference_qpos: dict[int, tuple[str, np.ndarray]] = {}  # steps run -> (first row, its final qpos)
    traced: set[tuple[str, int, bool]] = set()  # (refresh, unroll, donate) already under the profiler
    for refresh, unroll in [(rf, u) for rf in args.refresh for u in args.substep_unroll]:
        tag = _row_tag(args, refresh, unroll)
        for mode, timing, donate in plan:
            env = _env(args, mode, unroll, refresh)
            r = time_step(env, args.steps, timing=timing, donate=donate)
            key = (mode or "default") + (" + kernel timing" if timing else "") + (" + donate" if donate else "") + tag
            key = _row_key(key, report["modes"])
            qpos = r.pop("_final_qpos")
            ref = reference_qpos.setdefault(r["steps_run"], (key, qpos))
            if ref[0] != key:
                d = np.abs(qpos - ref[1]).reshape(qpos.shape[0], -1).max(axis=1)  # [worlds]
                r["qpos_max_abs_diff"] = {ref[0]: float(d.max())}
                r["qpos_diff_worlds"] = {ref[0]: {"median": float(np.median(d)), "over_1e-6": int((d > 1e-6).sum()),
                                                  "worlds": int(d.size)}}
            report["modes"][key] = r
            save_json(args.out, report)  # each row as it ends: a time limit loses only the one in flight
            queued = (f"   queued: dispatch {1e3 * r['dispatch_s_per_step']:8.2f} ms, done {1e3 * r['queued_s_per_step']:8.2f} ms"
                      " a step" if "dispatch_s_per_step" in r else "")
            diff = "".join(f"   qpos vs {k}: max |diff| {v:.3g}, median over worlds {r['qpos_diff_worlds'][k]['median']:.3g},"
                           f" {r['qpos_diff_worlds'][k]['over_1e-6']} of {r['qpos_diff_worlds'][k]['worlds']} worlds over 1e-6"
                           for k, v in r.get("qpos_max_abs_diff", {}).items())
            print(f"{key:<28} step {1e3 * r['step_s']:9.2f} ms   first (compile) {r['first_step_s']:7.1f} s   "
                  f"failed worlds {r['failed_worlds']}{queued}{diff}", flush=True)
            if args.harness and not timing and not donate:
                h = time_harness(env, args.steps, args.replan)
                report["modes"][f"harness {key}"] = h
                save_json(args.out, report)
                print(f"{'harness ' + key:<28} step {1e3 * h['step_s']:9.2f} ms   (cameras and done check once per "
                      f"{args.replan} steps; first replan {h['first_replan_s']:.1f} s)", flush=True)
            # the profiler's trace: of the first mode named (per unroll value, with and without donation)
            if args.trace and not timing and (refresh, unroll, donate) not in traced:
                traced.add((refresh, unroll, donate))
                _trace_row(report, env, args, unroll, tag + (" donate" if donate else ""), donate, key)
            del env
            # the graphs MJX-warp captured for this env: as many as call sites when each call site's
            # buffers keep their addresses, more when calls capture anew (and their memory with them)
            r["warp_graphs_released"] = release_warp_graphs()
            if gpu:
                print(f"{'':<28} {r['warp_graphs_released']} Warp graphs held after its steps", flush=True)
            save_json(args.out, report)
    # the kernel table: of the first refresh and unroll values' timed row
    timed = report["modes"].get("NONE + kernel timing" + _row_tag(args, args.refresh[0], args.substep_unroll[0]))
    if timed is not None:
        ks = timed["kernels"]
        total = sum(k["ms_per_step"] for k in ks)
        report["kernel_ms_per_step"] = total
        print(f"\n{len(ks)} kernels, {sum(k['launches_per_step'] for k in ks):.0f} launches and {total:.2f} ms of "
              f"kernel time per control step{tag0}; step wall {1e3 * timed['step_s']:.2f} ms timed"
              + "".join(f", {1e3 * report['modes'][m + tag0]['step_s']:.2f} ms {what}"
                        for m, what in (("NONE", "untimed"), ("WARP", "with graphs")) if m + tag0 in report["modes"]))
        print(f"{'kernel':<72} {'launches':>9} {'ms/step':>9} {'us/launch':>10} {'share':>7}")
        for k in ks[:args.top]:
            print(f"{k['kernel'][:72]:<72} {k['launches_per_step']:9.0f} {k['ms_per_step']:9.3f} "
                  f"{k['us_per_launch']:10.1f} {100 * k['share']:6.1f}%")
        save_json(args.out, report)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

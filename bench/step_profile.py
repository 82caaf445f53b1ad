"""Where one LIBERO control step's GPU time goes: MJX-warp's kernels, one by one.

    python bench/step_profile.py --bundle /tmp/bundle --suite libero_object --worlds 500      # GPU
    python bench/step_profile.py --suite libero_goal --worlds 1 --steps 1 --no-render         # CPU smoke run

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


def _env(args, graph_mode):
    import mjx_envs

    kw = {} if args.naccdmax_per_world is None else {"naccdmax_per_world": args.naccdmax_per_world}
    return mjx_envs.make(args.suite, args.task, num_worlds=args.worlds, image_size=args.image_size,
                         render=not args.no_render, bundle=args.bundle, warp_graph_mode=graph_mode, **kw)


def time_step(env, steps: int, timing: bool = False) -> dict:
    """Median wall seconds of ``steps`` jitted env steps after one warm-up (compile) step; with
    ``timing``, also Warp's kernel activity over those steps (``kernels``)."""
    import jax

    from mjx_envs.env import WAIT_ACTION

    n = env.num_worlds
    state, obs = env.reset(jax.random.PRNGKey(0), np.arange(n) % env.n_init)
    step = jax.jit(env.step_fn)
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
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--suite", default="libero_object", choices=SUITES)
    ap.add_argument("--task", type=int, default=0)
    ap.add_argument("--worlds", type=int, default=500)
    ap.add_argument("--steps", type=int, default=5, help="timed control steps after the warm-up step")
    ap.add_argument("--image-size", type=int, default=224)
    ap.add_argument("--no-render", action="store_true", help="physics only (no cameras)")
    ap.add_argument("--bundle", type=Path, help="folder written by `env_throughput.py export-bundle`")
    ap.add_argument("--naccdmax-per-world", type=int, default=None, help="CCD slots per world (mjx_envs/env.py)")
    ap.add_argument("--top", type=int, default=25, help="kernels shown in the table (the JSON has all)")
    ap.add_argument("--modes", nargs="+", default=["WARP", "NONE", "NONE+timing"],
                    choices=["WARP", "NONE", "NONE+timing"], help="GPU: which of the three timings to run")
    ap.add_argument("--out", default="bench/results/step_profile.json")
    args = ap.parse_args(argv)
    if args.worlds < 1 or args.steps < 1:
        ap.error(f"--worlds and --steps must be >= 1, got {args.worlds} and {args.steps}")

    import jax

    dev = jax.devices()[0]
    device = f"{dev.platform}:{getattr(dev, 'device_kind', '')}"
    print(f"device {device}  jax {jax.__version__}  {args.suite} task {args.task}  {args.worlds} worlds  "
          f"{'physics only' if args.no_render else f'2 cameras at {args.image_size}'}", flush=True)
    gpu = dev.platform == "gpu"
    report = {"device": device, "jax": jax.__version__, "args": {k: (str(v) if isinstance(v, Path) else v)
                                                                  for k, v in vars(args).items()}, "modes": {}}
    # on the CPU MJX-warp has no graphs (its default there is JAX's capture): one plain row
    plan = ([(m.split("+")[0], m.endswith("+timing")) for m in args.modes] if gpu else [(None, False)])
    for mode, timing in plan:
        env = _env(args, mode)
        r = time_step(env, args.steps, timing=timing)
        key = (mode or "default") + (" + kernel timing" if timing else "")
        report["modes"][key] = r
        queued = (f"   queued: dispatch {1e3 * r['dispatch_s_per_step']:8.2f} ms, done {1e3 * r['queued_s_per_step']:8.2f} ms"
                  " a step" if "dispatch_s_per_step" in r else "")
        print(f"{key:<22} step {1e3 * r['step_s']:9.2f} ms   first (compile) {r['first_step_s']:7.1f} s   "
              f"failed worlds {r['failed_worlds']}{queued}", flush=True)
        del env
        save_json(args.out, report)
    timed = report["modes"].get("NONE + kernel timing")
    if timed is not None:
        ks = timed["kernels"]
        total = sum(k["ms_per_step"] for k in ks)
        report["kernel_ms_per_step"] = total
        print(f"\n{len(ks)} kernels, {sum(k['launches_per_step'] for k in ks):.0f} launches and {total:.2f} ms of "
              f"kernel time per control step; step wall {1e3 * timed['step_s']:.2f} ms timed"
              + "".join(f", {1e3 * report['modes'][m]['step_s']:.2f} ms {what}"
                        for m, what in (("NONE", "untimed"), ("WARP", "with graphs")) if m in report["modes"]))
        print(f"{'kernel':<72} {'launches':>9} {'ms/step':>9} {'us/launch':>10} {'share':>7}")
        for k in ks[:args.top]:
            print(f"{k['kernel'][:72]:<72} {k['launches_per_step']:9.0f} {k['ms_per_step']:9.3f} "
                  f"{k['us_per_launch']:10.1f} {100 * k['share']:6.1f}%")
        save_json(args.out, report)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

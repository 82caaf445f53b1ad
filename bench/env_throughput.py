"""Batched LIBERO-MJX throughput: control steps/s (physics + OSC) and observations/s (two cameras).

    python bench/env_throughput.py --worlds 1 2 --steps 2 --image-size 64            # CPU smoke run
    python bench/env_throughput.py --worlds 256 1024 4096 --steps 20 --image-size 224   # GPU
    python bench/env_throughput.py export-bundle .gpu/scenes   # portable scenes for a machine
                                                                # without the LIBERO sources
    python bench/env_throughput.py --bundle .gpu/scenes ...     # use them

Task 0 of each suite (--suites), init states cycled over the worlds, smooth random actions in
[-1, 1]. Each row: one env of N worlds; `physics` = env.step with render=False, `render` = env.step
with both 224x224 (or --image-size) cameras. Times are medians over --steps jitted steps after one
warm-up step, each ended with block_until_ready. Prints a table and writes JSON with the device.
`--refresh kinematics robot` gives one row per way the controller refreshes the robot's kinematics
each substep (OSCConfig.refresh; robot makes one MJX-warp call a substep instead of the default's three).
`mem_gb`: on a GPU the device memory in use when the row ends (CUDA's count, so JAX and Warp buffers
alike; JAX's preallocation is off unless XLA_PYTHON_CLIENT_PREALLOCATE says otherwise), on the CPU the
process's peak RSS. Both can include earlier rows of the same process (the RSS peak always; on the GPU
what an earlier env did not release), so give one world count per process for a per-row figure.
"""

from __future__ import annotations

import argparse
import os
import platform
import resource
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
# Warp allocates its buffers (and CUDA graphs) outside JAX's pool: JAX must not take 75% of the card
os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from bench._report import save_json  # noqa: E402
from mjx_envs.control import REFRESH_MODES, OSCConfig  # noqa: E402

SUITES = ("libero_spatial", "libero_object", "libero_goal", "libero_10")


def export_bundle(out: Path, suites=SUITES, tasks=(0,)) -> None:
    """Copy each task's ported scene folder and its init states into `out/<suite>_task<k>/`, and
    the union scenes whose tasks are all exported into `out/<suite>_union<t0-t1-..>/`.
    (A whole suite is about 64 MB; `tar -cJf` with XZ_OPT=-9 shrinks it a lot, the tasks share meshes.)"""
    from mjx_envs.scene import export_bundle_union, union_groups

    for suite in suites:
        for task in tasks:
            _export_task(out, suite, task)
        for g in union_groups(suite):
            if set(g) <= set(tasks):
                dst = export_bundle_union(out, suite, g)
                print(f"bundled {suite} union scene of tasks {list(g)}: "
                      f"{sum(f.stat().st_size for f in dst.rglob('*') if f.is_file()) / 1e6:.1f} MB")


def _export_task(out: Path, suite: str, task: int) -> None:
    from mjx_envs.scene import export_bundle_task

    dst = export_bundle_task(out, suite, task)
    print(f"bundled {suite} task {task}: {sum(f.stat().st_size for f in dst.rglob('*') if f.is_file()) / 1e6:.1f} MB")


def make_env(suite, task, n, image_size, render, bundle: Path | None, **buffers):
    import mjx_envs

    return mjx_envs.make(suite, task, num_worlds=n, image_size=image_size, render=render, bundle=bundle, **buffers)


def memory_in_use() -> dict:
    """Memory in GB when a row ends: ``{"device_used_gb", "jax_peak_gb"}`` on a GPU (CUDA's used =
    total - free, which counts Warp's buffers that JAX does not see), else ``{"host_peak_rss_gb"}``.
    The two peaks are since the process started, not per row."""
    dev = jax.devices()[0]
    if dev.platform == "gpu":
        import warp as wp

        d = wp.get_device(f"cuda:{dev.id}")
        out = {"device_used_gb": (d.total_memory - d.free_memory) / 1e9}
        stats = dev.memory_stats() or {}
        if "peak_bytes_in_use" in stats:
            out["jax_peak_gb"] = stats["peak_bytes_in_use"] / 1e9
        return out
    return {"host_peak_rss_gb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6}  # Linux: kB


def smooth_actions(n: int, steps: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    a = np.cumsum(rng.normal(0, 0.3, (steps + 1, n, 7)), axis=0)
    return np.clip(np.tanh(a), -1, 1).astype(np.float32)


def bench(env, steps: int) -> dict:
    n = env.num_worlds
    state, obs = env.reset(jax.random.PRNGKey(0), np.arange(n) % env.n_init)
    step = jax.jit(env.step_fn)
    acts = jnp.asarray(smooth_actions(n, steps))
    t0 = time.perf_counter()
    state, obs = step(env.params, state, acts[0])
    jax.block_until_ready(obs)
    first = time.perf_counter() - t0
    times = []
    for i in range(steps):
        t0 = time.perf_counter()
        state, obs = step(env.params, state, acts[i + 1])
        jax.block_until_ready(obs)
        times.append(time.perf_counter() - t0)
    med = statistics.median(times)
    # contacts in the shared buffer after the last step (all worlds): sizes naconmax_per_world
    nacon = int(np.asarray(state.data._impl.nacon).reshape(-1)[0])
    # the broadphase's candidate geom pairs (all types; the convex ones each take a CCD slot): sizes
    # naccdmax_per_world
    ncollision = int(np.asarray(state.data._impl.ncollision).reshape(-1)[0])
    return {"contacts_per_world": nacon / n, "collision_pairs_per_world": ncollision / n, "step_s": med, "first_step_s": first, "control_steps_per_s": n / med,
            "failed_worlds": int(np.asarray(state.failed).sum()),
            "nonfinite_eef": int((~np.isfinite(np.asarray(obs["robot0_eef_pos"]))).any(-1).sum()),
            **memory_in_use()}


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] == "export-bundle":
        ep = argparse.ArgumentParser(prog="env_throughput.py export-bundle",
                                     description="write ported scenes + init states for a machine without LIBERO sources")
        ep.add_argument("dir", nargs="?", default=".gpu/scenes", type=Path)
        ep.add_argument("suites", nargs="*", help=f"default: all of {', '.join(SUITES)}")
        ep.add_argument("--all-tasks", action="store_true", help="all 10 tasks per suite (default: task 0)")
        ea = ep.parse_args(argv[1:])
        if set(ea.suites) - set(SUITES):
            ep.error(f"unknown suite(s) {sorted(set(ea.suites) - set(SUITES))}: expected {', '.join(SUITES)}")
        export_bundle(ea.dir, suites=tuple(ea.suites) or SUITES, tasks=tuple(range(10)) if ea.all_tasks else (0,))
        return
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--suites", nargs="+", default=list(SUITES), choices=SUITES)
    ap.add_argument("--task", type=int, default=0)
    ap.add_argument("--worlds", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--steps", type=int, default=3)
    ap.add_argument("--image-size", type=int, default=224)
    ap.add_argument("--render-worlds", type=int, nargs="*", help="world counts of the render rows (default: --worlds)")
    ap.add_argument("--no-render", action="store_true", help="physics rows only")
    ap.add_argument("--bundle", type=Path, help="folder written by `export-bundle` (no LIBERO sources needed)")
    ap.add_argument("--naconmax-per-world", type=int, default=None,
                    help="contact buffer per world (default: the env's, mjx_envs.env.NACONMAX_PER_WORLD)")
    ap.add_argument("--njmax", type=int, default=None, help="constraint rows per world (default: the env's)")
    ap.add_argument("--naccdmax-per-world", type=int, default=None,
                    help="CCD slots per world (default: the env's, as many as contacts); the convex narrowphase's "
                         "scratch buffers scale with it (mjx_envs/env.py), a world that needs more is reported failed")
    ap.add_argument("--refresh", nargs="+", default=["kinematics"], choices=REFRESH_MODES,
                    help="the controller's refresh of the robot's kinematics each substep (OSCConfig.refresh): "
                         "one row per mode")
    ap.add_argument("--out", default="bench/results/env_throughput.json")
    args = ap.parse_args(argv)
    buffers = {k: v for k, v in (("naconmax_per_world", args.naconmax_per_world), ("njmax", args.njmax),
                                 ("naccdmax_per_world", args.naccdmax_per_world)) if v is not None}

    dev = jax.devices()[0]
    device = f"{dev.platform}:{getattr(dev, 'device_kind', '')}"
    print(f"device {device}  jax {jax.__version__}", flush=True)
    cols = ["suite", "worlds", "mode", "refresh", "step_ms", "control_steps/s", "obs/s", "frames/s", "failed", "contacts/world",
            "pairs/world", "first_s", "mem_gb"]
    print(" | ".join(f"{c:>15}" for c in cols), flush=True)
    rows = []
    render_worlds = [] if args.no_render else (args.worlds if args.render_worlds is None else args.render_worlds)
    plan = [(n, "physics", rf) for n in args.worlds for rf in args.refresh] + \
        [(n, "render", rf) for n in render_worlds for rf in args.refresh]
    for suite in args.suites:
        for n, mode, rf in plan:
            env = make_env(suite, args.task, n, args.image_size, mode == "render", args.bundle,
                           osc_config=OSCConfig(refresh=rf), **buffers)
            r = bench(env, args.steps)
            r.update(suite=suite, worlds=n, mode=mode, refresh=rf, image_size=args.image_size if mode == "render" else None,
                     naconmax_per_world=env.naconmax // n, naccdmax_per_world=env.naccdmax // n, njmax=env.njmax)
            if mode == "render":
                r["obs_per_s"] = r["control_steps_per_s"]
                r["frames_per_s"] = 2 * r["control_steps_per_s"]
            rows.append(r)
            vals = [suite, n, mode, rf, f"{r['step_s'] * 1e3:.1f}", f"{r['control_steps_per_s']:.1f}",
                    f"{r.get('obs_per_s', 0):.1f}", f"{r.get('frames_per_s', 0):.1f}", r["failed_worlds"],
                    f"{r['contacts_per_world']:.1f}", f"{r['collision_pairs_per_world']:.1f}", f"{r['first_step_s']:.1f}",
                    f"{r.get('device_used_gb', r.get('host_peak_rss_gb', 0)):.2f}"]
            print(" | ".join(f"{v:>15}" for v in vals), flush=True)
            del env
            save_json(args.out, {"device": device, "host": platform.node(), "jax": jax.__version__,
                                 "steps": args.steps, "rows": rows})  # after every row: a killed run keeps its rows
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()

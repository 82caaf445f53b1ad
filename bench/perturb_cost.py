"""What each LIBERO-Plus perturbation axis costs per env step (both cameras rendered).

    python bench/perturb_cost.py --bundle .gpu/scenes --suite libero_object --worlds 50 --image-size 224

One env, every world perturbed on one axis at a time (fixed parameters, no LIBERO-Plus sources needed;
the noise row mixes all 50 noise ids over the worlds), median env-step time of `--steps` steps after a
warm-up. The rows `slots_parked` and `slots_add5` run the scene with the layout axis's 5 distractor
slots (all parked; all 5 placed, which needs the LIBERO-Plus wheel for the places). Prints a table,
writes JSON (`--json`).
"""

from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")

import jax  # noqa: E402
import numpy as np  # noqa: E402

from bench._report import device_name, write_json  # noqa: E402


def axis_items(t, axis: str, n: int) -> list[dict]:
    from mjx_envs import perturb as P

    r = np.random.default_rng(0)
    if axis in ("none", "slots_parked"):
        return [{} for _ in range(n)]
    out = []
    for i in range(n):
        if axis == "camera":
            v = dict(azimuth_deg=float(r.uniform(-60, 60)), elevation_deg=15.0, distance_scale=1.0, yaw_deg=0.0,
                     pitch_deg=0.0)
        elif axis == "light":
            v = dict(light_seed=i)
        elif axis == "background":
            v = dict(background_seed=i)
        elif axis == "noise":
            v = dict(noise_id=1 + i % 50)
        elif axis == "slots_add5":
            v = {"kind": "add", "distractors": P.sample_distractors(t, 5, r)}
            out.append(P.params_for(t, "layout", v, 5, r))
            continue
        elif axis == "layout":
            g = len(t.group_names)
            v = dict(shift_m=[0.02] * g, shift_angle=list(r.uniform(0, 6.28, g)))
        else:
            raise ValueError(axis)
        out.append(P.params_for(t, axis, v, 3, r))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--suite", default="libero_object")
    ap.add_argument("--task", type=int, default=0)
    ap.add_argument("--worlds", type=int, default=50)
    ap.add_argument("--image-size", type=int, default=224)
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--axes", nargs="+", default=["none", "camera", "light", "background", "noise", "layout",
                                                  "slots_parked", "slots_add5"])
    ap.add_argument("--bundle", default=None)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)

    import mjx_envs
    from mjx_envs import perturb as P

    n = args.worlds
    env = mjx_envs.make(args.suite, args.task, num_worlds=n, image_size=args.image_size, render=True,
                        bundle=args.bundle)
    rows = []
    a = np.zeros((n, 7), np.float32)
    plain, slotted = env, None
    for axis in args.axes:
        if axis.startswith("slots_"):
            if slotted is None:
                from mjx_envs.scene import task_scene

                scene, st = task_scene(args.suite, args.task, args.bundle, distractors=True)
                slotted = mjx_envs.make(args.suite, args.task, num_worlds=n, image_size=args.image_size,
                                        render=True, scene=scene, init_states=st)
            env = slotted
        else:
            env = plain
        pert = P.stack(axis_items(env.targets, axis, n), env.targets)
        s, o = env.reset(0, np.arange(n) % env.n_init, perturb=pert)
        t0 = time.perf_counter()
        s, o = env.step(s, a)
        jax.block_until_ready(o["agentview_image"])
        first = time.perf_counter() - t0
        ts = []
        for _ in range(args.steps):
            t0 = time.perf_counter()
            s, o = env.step(s, a)
            jax.block_until_ready(o["agentview_image"])
            ts.append(time.perf_counter() - t0)
        med = float(np.median(ts))
        rows.append({"axis": axis, "step_s": med, "first_step_s": first, "obs_per_s": n / med,
                     "failed": int(np.asarray(s.failed).sum())})
    base = rows[0]["step_s"]
    print(f"device: {device_name()}  {args.suite} task {args.task}, {n} worlds, "
          f"2 x {args.image_size}^2 images")
    print("| axis | env step (ms) | x unperturbed | obs/s | failed worlds |")
    print("|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['axis']} | {1e3 * r['step_s']:.1f} | {r['step_s'] / base:.2f} | {r['obs_per_s']:,.0f} | {r['failed']} |")
    write_json(args.json, args, rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())

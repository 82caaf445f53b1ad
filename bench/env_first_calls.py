"""What an env's first reset and steps cost, compilation included, against the calls after them.

An evaluation builds one env per scene and pays its compilation once per env; with the cameras
only on the steps a replanning policy reads, it calls ``step(render=True)`` and
``step(render=False)``. This times the first and second call of each (wall seconds, blocked on
the result), with the env build, and prints a table (JSON with ``--out``):

    python bench/env_first_calls.py --suite libero_10 --task 3 --worlds 50 --image-size 224 \
        --bundle /tmp/bundle --out bench/results/env_first_calls.json

Only the public env API is used, so the same command compares two checkouts of the repo.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def measure(suite: str, task: int, worlds: int, image_size: int, bundle: str | None) -> dict:
    import jax
    import numpy as np

    import mjx_envs
    from mjx_envs.env import WAIT_ACTION

    t0 = time.perf_counter()
    env = mjx_envs.make(suite, task=task, num_worlds=worlds, image_size=image_size, bundle=bundle)
    row = {"env_build_s": time.perf_counter() - t0}
    act = np.tile(np.asarray(WAIT_ACTION, np.float32), (worlds, 1))

    def timed(name, fn):
        t = time.perf_counter()
        out = jax.block_until_ready(fn())
        row[name] = time.perf_counter() - t
        return out

    s, _ = timed("reset_first_s", lambda: env.reset(0, np.arange(worlds) % env.n_init))
    timed("reset_second_s", lambda: env.reset(1, np.arange(worlds) % env.n_init))
    s, _ = timed("step_render_first_s", lambda: env.step(s, act, render=True))
    s, _ = timed("step_render_second_s", lambda: env.step(s, act, render=True))
    s, _ = timed("step_blind_first_s", lambda: env.step(s, act, render=False))
    s, _ = timed("step_blind_second_s", lambda: env.step(s, act, render=False))
    firsts = ("reset_first_s", "step_render_first_s", "step_blind_first_s")
    seconds = ("reset_second_s", "step_render_second_s", "step_blind_second_s")
    row["first_calls_s"] = sum(row[k] for k in firsts)
    row["compile_s"] = sum(row[a] - row[b] for a, b in zip(firsts, seconds))  # first calls less a warm call
    return row


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--suite", default="libero_10")
    ap.add_argument("--task", type=int, default=3)
    ap.add_argument("--worlds", type=int, default=50)
    ap.add_argument("--image-size", type=int, default=224)
    ap.add_argument("--bundle", default=None, help="scene bundle folder (machines without the LIBERO sources)")
    ap.add_argument("--label", default="", help="a name for this checkout's row (e.g. its commit)")
    ap.add_argument("--out", default=None, help="JSON file: rows are appended to the list it holds")
    a = ap.parse_args(argv)
    if a.worlds < 1 or a.image_size < 1:
        ap.error("--worlds and --image-size must be positive")
    import jax

    row = {"label": a.label, "suite": a.suite, "task": a.task, "worlds": a.worlds, "image_size": a.image_size,
           "device": str(jax.devices()[0].device_kind), "host": platform.node(),
           **measure(a.suite, a.task, a.worlds, a.image_size, a.bundle)}
    cols = ("env_build_s", "reset_first_s", "reset_second_s", "step_render_first_s", "step_render_second_s",
            "step_blind_first_s", "step_blind_second_s", "first_calls_s", "compile_s")
    print(f"{a.suite} task {a.task}, {a.worlds} worlds, {a.image_size}^2, {row['device']}  {a.label}")
    print("  ".join(f"{c[:-2]:>20}" for c in cols))
    print("  ".join(f"{row[c]:>20.2f}" for c in cols))
    if a.out:
        out = Path(a.out)
        rows = json.loads(out.read_text()) if out.exists() else []
        rows.append(row)
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = out.with_suffix(out.suffix + ".tmp")
        tmp.write_text(json.dumps(rows, indent=1))
        tmp.replace(out)
    return 0


if __name__ == "__main__":
    sys.exit(main())

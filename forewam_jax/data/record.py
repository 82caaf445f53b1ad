"""Scripted-expert demonstrations in batched MJX worlds, written as LIBERO-layout HDF5 files.

    python -m forewam_jax.data generate --suite libero_object --tasks 0 1 --episodes-per-task 50 \
        --num-worlds 64 --image-size 128 --out data/             # -> data/libero_object/<task>_demo.hdf5

Protocol (LIBERO's evaluation, ``mjx_envs.env.run_episode``): reset to init state ``init_id`` (episode
index mod 50, continuing over rounds), 10 wait steps with [0,0,0,0,0,0,-1], then up to the suite's max
steps (220/280/300/520) of ``mjx_envs.expert.ScriptedExpert`` actions; success = the goal held after a
policy step. ``num_worlds`` episodes run together per round; rounds continue until
``episodes_per_task`` successes (or ``max_rounds``); failures are counted and reported, never stored.

Recorded per policy step t (like LIBERO's datasets): the observation *before* action t, action t, the
flattened MuJoCo state [time, qpos, qvel]; a demo ends with the action after which the goal first held
(dones/rewards 1 there). Wait steps: NOT recorded (choice). The LIBERO datasets contain no wait steps
either (they are the human demos replayed from their first state); our first step is the state after
the 10 waits, i.e. exactly the first observation a policy gets at evaluation time, with the objects
settled. The file/demo attributes ``num_wait_steps`` and ``init_id`` say how to reproduce it.

Observations: ``obs/agentview_rgb``, ``obs/eye_in_hand_rgb`` (uint8, robosuite orientation as the env
renders them), ``ee_pos``, ``ee_ori`` (axis-angle), ``ee_states``, ``ee_quat`` (xyzw), ``gripper_states``,
``joint_states``, ``proprio`` [8]; ``robot_states`` = gripper qpos | eef pos | eef quat.

Resumable: a task whose output file exists is skipped (files are written atomically, so one exists
only when complete). A task the expert has no plan for is skipped with a message. Memory: a round keeps
all worlds' frames on the host (~2 * H * W * 3 bytes * max_steps per world: 28 MB at 128x128 for
libero_object).
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

from forewam_jax.data.hdf5 import write_demos

__all__ = ["generate", "generate_task", "make_env", "output_path"]


def make_env(suite: str, task: int, n: int, image_size: int, bundle: Path | None = None):
    """The env (render on); ``bundle``: ported scenes + init states (bench/env_throughput.py export-bundle)."""
    import mjx_envs

    return mjx_envs.make(suite, task, num_worlds=n, image_size=image_size, render=True, bundle=bundle)


def output_path(out: Path, suite: str, task: int) -> Path:
    from mjx_envs.tasks import get_task

    return Path(out) / suite / f"{get_task(suite, task).name}_demo.hdf5"


def _host_obs(obs: dict) -> dict:
    o = {k: np.asarray(v) for k, v in obs.items()}
    return {
        "agentview_rgb": o["agentview_image"], "eye_in_hand_rgb": o["robot0_eye_in_hand_image"],
        "ee_pos": o["robot0_eef_pos"], "ee_ori": o["proprio"][:, 3:6],
        "ee_states": np.concatenate([o["robot0_eef_pos"], o["proprio"][:, 3:6]], -1),
        "ee_quat": o["robot0_eef_quat"], "gripper_states": o["robot0_gripper_qpos"],
        "joint_states": o["robot0_joint_pos"], "proprio": o["proprio"],
    }


def _flat_state(state) -> np.ndarray:
    d = state.data
    return np.concatenate([np.asarray(d.time).reshape(-1, 1), np.asarray(d.qpos), np.asarray(d.qvel)], -1)


def run_round(env, expert, act, rng_seed: int, init_ids: np.ndarray, protocol, progress=None):
    """One batched episode; -> (list of per-world demo dicts or None for failures, info)."""
    import jax
    import jax.numpy as jnp

    n = env.num_worlds
    key = jax.random.PRNGKey(rng_seed)
    k_env, k_exp = jax.random.split(key)
    state, obs = env.reset(k_env, init_ids)
    wait = np.tile(np.asarray(protocol.wait_action, np.float32), (n, 1))
    for _ in range(protocol.num_wait):
        state, obs = env.step(state, wait)
    state = state.replace(success=jnp.zeros(n, bool), done=state.failed, goal=jnp.zeros(n, bool))
    es = expert.init(state, k_exp)
    steps_obs, steps_act, steps_state = [], [], []
    length = np.zeros(n, np.int64)  # > 0: succeeded after that many policy steps
    max_steps = protocol.steps_for(env.suite)
    for t in range(max_steps):
        active = ~np.asarray(state.done)
        if not active.any():
            break
        steps_obs.append(_host_obs(obs))
        steps_state.append(_flat_state(state))
        a, es = act(es, state)
        steps_act.append(np.asarray(a))
        state, obs = env.step(state, a)
        first = np.asarray(state.goal) & active & (length == 0)
        length[first] = t + 1
        if progress is not None:
            progress(t, max_steps)
    failed = np.asarray(state.failed)
    demos = []
    for w in range(n):
        L = int(length[w])
        if L == 0:
            demos.append(None)
            continue
        o = {k: np.stack([s[k][w] for s in steps_obs[:L]]) for k in steps_obs[0]}
        o["agentview_rgb"] = np.ascontiguousarray(o["agentview_rgb"])
        demos.append({
            "actions": np.stack([s[w] for s in steps_act[:L]]).astype(np.float64),
            "obs": o,
            "states": np.stack([s[w] for s in steps_state[:L]]),
            "robot_states": np.concatenate([o["gripper_states"], o["ee_pos"], o["ee_quat"]], -1),
            "attrs": {"init_id": int(init_ids[w]), "seed": int(rng_seed), "world": w,
                      "num_wait_steps": protocol.num_wait, "init_state": steps_state[0][w]},
        })
    return demos, {"failed_worlds": int(failed.sum()), "steps": len(steps_act)}


def generate_task(suite: str, task: int, *, episodes: int, num_worlds: int, image_size: int, out: Path,
                  seed: int = 0, bundle: Path | None = None, noise: float = 1.0, max_rounds: int | None = None,
                  progress: bool = True, print_fn=print) -> dict:
    """Generate one task's file (skipped if it exists). -> summary row."""
    import jax

    from mjx_envs.env import EpisodeProtocol
    from mjx_envs.expert import ScriptedExpert
    from mjx_envs.tasks import get_task

    t0 = time.perf_counter()
    info = get_task(suite, task)
    path = output_path(out, suite, task)
    row = {"suite": suite, "task": task, "name": info.name, "language": info.language, "path": str(path)}
    if path.exists():
        print_fn(f"[generate] {suite} task {task}: {path} exists, skipped")
        return row | {"status": "exists"}
    try:
        from mjx_envs.expert import supported

        # with a bundle, from the bundle's BDDL: a GPU host without network cannot fetch the sources
        if not supported(suite, task, bundle):
            print_fn(f"[generate] {suite} task {task} ({info.language!r}): the scripted expert has no plan "
                     "for this task, skipped")
            return row | {"status": "unsupported"}
    except (OSError, ValueError, RuntimeError):  # no LIBERO sources (a bundle): the expert's constructor decides
        pass
    env = make_env(suite, task, num_worlds, image_size, bundle)
    try:
        expert = ScriptedExpert(env, noise=noise)
    except ValueError as e:
        print_fn(f"[generate] {suite} task {task}: unsupported by the scripted expert ({e}), skipped")
        return row | {"status": "unsupported", "error": str(e)}
    act = jax.jit(expert.act)
    protocol = EpisodeProtocol()
    max_rounds = max_rounds or max(4, 3 * -(-episodes // num_worlds))
    from tqdm import tqdm

    bar = tqdm(total=episodes, desc=f"{suite}/{task}", unit="demo", disable=not progress, file=sys.stderr)
    demos, failures, attempts, rounds, steps = [], 0, 0, 0, 0
    while len(demos) < episodes and rounds < max_rounds:
        init_ids = (attempts + np.arange(num_worlds)) % env.n_init
        round_seed = int(seed) * 1_000_003 + rounds

        def prog(t, m):
            if t % 20 == 0:
                bar.set_postfix_str(f"round {rounds + 1} step {t}/{m} failures {failures}")

        got, rinfo = run_round(env, expert, act, round_seed, init_ids, protocol, prog)
        rounds += 1
        attempts += num_worlds
        steps += rinfo["steps"] * num_worlds
        for d in got:
            if d is None:
                failures += 1
            elif len(demos) < episodes:
                demos.append(d)
                bar.update(1)
    bar.close()
    wall = time.perf_counter() - t0
    row |= {"episodes": len(demos), "requested": episodes, "failures": failures, "attempts": attempts,
            "rounds": rounds, "wall_s": round(wall, 2), "env_steps": steps}
    if not demos:
        print_fn(f"[generate] {suite} task {task}: no successful episode in {attempts} attempts, nothing written")
        return row | {"status": "failed"}
    try:
        pname, pdomain = info.problem().problem_name, info.problem().domain
    except (OSError, ValueError):  # no LIBERO sources next to a bundle
        pname, pdomain = "", "robosuite"
    write_demos(
        path, demos, language=info.language,
        problem_info={"problem_name": pname, "domain_name": pdomain},
        env_args={"type": 1, "env_name": pname, "problem_name": pname,
                  "bddl_file": info.bddl_file,
                  "env_kwargs": {"control_freq": 20, "camera_heights": image_size, "camera_widths": image_size,
                                 "camera_names": ["robot0_eye_in_hand", "agentview"], "controller": "OSC_POSE",
                                 "backend": "mujoco-mjx-warp"}},
        bddl_file=info.bddl_file,
        attrs={"suite": suite, "task_id": task, "task_name": info.name, "generator": "mjx_envs.expert.ScriptedExpert",
               "noise": noise, "seed": seed, "image_size": image_size, "num_wait_steps": protocol.num_wait,
               "max_steps": protocol.steps_for(suite), "requested_episodes": episodes, "failures": failures,
               "attempts": attempts, "env_name": pname})
    status = "ok" if len(demos) == episodes else "partial"
    print_fn(f"[generate] {suite} task {task}: {len(demos)}/{episodes} demos, {failures} failed episodes of "
             f"{attempts}, {wall:.1f} s -> {path}" + ("" if status == "ok" else " (PARTIAL: fewer than asked)"))
    return row | {"status": status}


def generate(suite: str, tasks=None, *, episodes: int, num_worlds: int, image_size: int = 128, out, seed: int = 0,
             bundle=None, noise: float = 1.0, max_rounds: int | None = None, progress: bool = True,
             print_fn=print) -> list[dict]:
    from mjx_envs.tasks import MAX_STEPS, get_task

    if suite not in MAX_STEPS:
        raise ValueError(f"unknown suite {suite!r}: expected one of {sorted(MAX_STEPS)}")
    if tasks is None:
        tasks = []
        while True:
            try:
                get_task(suite, len(tasks))
            except ValueError:
                break
            tasks.append(len(tasks))
    rows = []
    for t in tasks:
        rows.append(generate_task(suite, int(t), episodes=episodes, num_worlds=num_worlds, image_size=image_size,
                                  out=Path(out), seed=seed, bundle=None if bundle is None else Path(bundle),
                                  noise=noise, max_rounds=max_rounds, progress=progress, print_fn=print_fn))
    fails = sum(r.get("failures", 0) for r in rows)
    print_fn(f"[generate] done: {sum(r.get('episodes', 0) for r in rows)} demos written, {fails} failed episodes; "
             + json.dumps({r["task"]: r["status"] for r in rows}))
    return rows

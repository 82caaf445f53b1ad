"""Replay the real LIBERO's recorded rollouts on our ported scenes in MuJoCo C, under any MuJoCo build.

The fixtures of tools/libero_reference.py hold, per task, a 70-step rollout of the real LIBERO (seeded
smooth random actions): qpos, qvel, the controller's goal and gripper ramp, eef pose and contact count
after every control step. This tool starts MuJoCo C on our ported model from LIBERO's own recorded
state at a step K and replays LIBERO's actions through robosuite's OSC_POSE (numpy), so that any gap
that opens is the physics', not the starting state's. Run under LIBERO's MuJoCo (3.17.0) it tests
the port's model alone; under ours (4.0.1) it shows what the MuJoCo version changes (FIDELITY.md).

    python tools/c_replay.py compare --suite libero_10 --task 0 --from-step 40   # ours and LIBERO's MuJoCo
    python tools/c_replay.py export --suite libero_10 --task 0 --out DIR         # the project's venv
    OTHER_PYTHON tools/c_replay.py replay DIR --from-step 40                     # needs only mujoco, numpy

``export`` writes DIR/model.xml (the scene's MJCF as the env loads it, see ``scene.scene_mjcf``) beside
a copy of the scene's assets, and DIR/replay.npz (the model's body frames with LIBERO's seed-0 fixture
poses, the qpos/qvel maps, the OSC's indices and gains, and the recorded rollout). ``compare`` exports
and runs ``replay`` under this interpreter and under a venv with ``--mujoco VERSION`` (default: the
version the fixture was recorded with), which it creates with pip on first use
(~/.cache/forewam/mujoco-VERSION).

This file imports nothing of the project at module level: ``replay`` and :class:`NumpyOSC` run in
a bare venv. tests/test_control.py checks NumpyOSC against our JAX controller.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import venv
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
FIXTURES = ROOT / "tests" / "fixtures" / "libero"
ROLLOUT_KEYS = ("actions", "qpos", "qvel", "time", "robot0_eef_pos", "osc_goal_pos", "osc_goal_ori",
                "gripper_current_action", "ncon")
# MjModel arrays an MJCF round trip may change without changing the physics: computed at compile from
# the configuration of that moment (bounding boxes, reference frames, inverse weights), the string
# table (file paths), and site sizes' unused components (MjSpec writes a sphere's radius only).
EXPORT_SKIP = ("_sizes", "body_ipos", "body_iquat", "bvh_aabb", "cam_mat0", "cam_poscom0", "light_poscom0",
               "body_sameframe", "body_invweight0", "dof_invweight0", "site_size")


# ----------------------------------------------------------------------------------------------
# robosuite's OSC_POSE + PandaGripper in numpy on MuJoCo C
# ----------------------------------------------------------------------------------------------
def osc_arrays(idx, cfg) -> dict:
    """The indices and gains :class:`NumpyOSC` needs, as plain arrays, from a
    ``mjx_envs.control.RobotIndex`` and ``OSCConfig`` (read by attribute only)."""
    return dict(site=idx.site, arm_dof=idx.arm_dof, arm_qpos=idx.arm_qpos, arm_act=idx.arm_act,
                grip_act=idx.grip_act, arm_lo=idx.arm_ctrl_lo, arm_hi=idx.arm_ctrl_hi, grip_lo=idx.grip_ctrl_lo,
                grip_hi=idx.grip_ctrl_hi, kp=cfg.kp, damping_ratio=cfg.damping_ratio,
                nullspace_kp=cfg.nullspace_kp, init_qpos=np.asarray(cfg.init_qpos), input_min=cfg.input_min,
                input_max=cfg.input_max, output_min=np.asarray(cfg.output_min),
                output_max=np.asarray(cfg.output_max), gripper_speed=cfg.gripper_speed,
                substeps=cfg.substeps, obs_substep=cfg.obs_substep)


class NumpyOSC:
    """robosuite 1.4's OSC_POSE (delta pose, axis-angle; kp 150, critical damping, null-space
    posture) and the PandaGripper ramp, stepped in robosuite's order: per substep mj_forward, the
    controller, mj_step; the goal is set at substep 0. ``p``: :func:`osc_arrays`."""

    def __init__(self, m, p: dict):
        self.m, self.p = m, {k: np.asarray(v) for k, v in p.items()}
        self.site = int(self.p["site"])
        self.goal_pos = None
        self.goal_ori = None
        self.grip = np.zeros(2)

    def eef(self, d):
        return d.site_xpos[self.site].copy(), d.site_xmat[self.site].reshape(3, 3).copy()

    def reset(self, d):
        self.goal_pos, self.goal_ori = self.eef(d)
        self.grip = np.zeros(2)

    def set_goal(self, d, action):
        import mujoco

        p = self.p
        lo_in, hi_in = float(p["input_min"]), float(p["input_max"])
        a = np.clip(np.asarray(action[:6], float), lo_in, hi_in)
        hi, lo = p["output_max"], p["output_min"]
        delta = (a - (hi_in + lo_in) / 2) * (hi - lo) / (hi_in - lo_in) + (hi + lo) / 2
        pos, rot = self.eef(d)
        if np.any(delta[3:] != 0.0):  # all-zero rotation input keeps the previous goal (robosuite)
            angle = np.linalg.norm(delta[3:])
            quat, r = np.zeros(4), np.zeros(9)
            mujoco.mju_axisAngle2Quat(quat, delta[3:] / angle, angle)
            mujoco.mju_quat2Mat(r, quat)
            self.goal_ori = r.reshape(3, 3) @ rot
        self.goal_pos = pos + delta[:3]

    def torques(self, d, clip=True):
        import mujoco

        m, p = self.m, self.p
        dof = p["arm_dof"]
        jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
        mujoco.mj_jacSite(m, d, jp, jr, self.site)
        jp, jr = jp[:, dof], jr[:, dof]
        full = np.zeros((m.nv, m.nv))
        mujoco.mj_fullM(m, d, full)
        mm = full[np.ix_(dof, dof)]
        q, qd = d.qpos[p["arm_qpos"]], d.qvel[dof]
        pos, rot = self.eef(d)
        kp = float(p["kp"])
        kd = 2 * np.sqrt(kp) * float(p["damping_ratio"])
        e_ori = 0.5 * sum(np.cross(rot[:, i], self.goal_ori[:, i]) for i in range(3))
        force = kp * (self.goal_pos - pos) - kd * (jp @ qd)
        torque = kp * e_ori - kd * (jr @ qd)
        minv = np.linalg.inv(mm)
        jf = np.vstack([jp, jr])
        lam_p = np.linalg.pinv(jp @ minv @ jp.T)
        lam_r = np.linalg.pinv(jr @ minv @ jr.T)
        lam = np.linalg.pinv(jf @ minv @ jf.T)
        null = np.eye(len(dof)) - (minv @ jf.T @ lam) @ jf
        tau = jp.T @ lam_p @ force + jr.T @ lam_r @ torque + d.qfrc_bias[dof]
        kn = float(p["nullspace_kp"])
        tau = tau + null.T @ (mm @ (kn * (p["init_qpos"] - q) - 2 * np.sqrt(kn) * qd))
        return np.clip(tau, p["arm_lo"], p["arm_hi"]) if clip else tau

    def gripper(self, a6):
        p = self.p
        self.grip = np.clip(self.grip + np.array([-1.0, 1.0]) * float(p["gripper_speed"]) * np.sign(a6), -1, 1)
        lo, hi = p["grip_lo"], p["grip_hi"]
        return (hi + lo) / 2 + (hi - lo) / 2 * self.grip

    def step(self, d, action, stale=None):
        """One control step (robosuite env.step). Returns the eef position observed after substep
        ``obs_substep``. ``stale``: MjData the controller still caches (first step after a reset),
        used for the goal and substep 0."""
        import mujoco

        obs = None
        for k in range(int(self.p["substeps"])):
            mujoco.mj_forward(self.m, d)
            src = stale if (k == 0 and stale is not None) else d
            if k == 0:
                self.set_goal(src, action)
            d.ctrl[self.p["arm_act"]] = self.torques(src)
            d.ctrl[self.p["grip_act"]] = self.gripper(action[6])
            mujoco.mj_step(self.m, d)
            if k + 1 == int(self.p["obs_substep"]):
                obs = d.site_xpos[self.site].copy()
        return obs


# ----------------------------------------------------------------------------------------------
# export (the project's venv)
# ----------------------------------------------------------------------------------------------
def _model_mismatch(a, b, skip: tuple[str, ...], atol=1e-5) -> list[tuple[str, float]]:
    """Numeric MjModel arrays, other than ``skip`` and the string table's ``*_pathadr``, that differ
    between a and b (beyond atol)."""
    out = []
    for f in dir(a):
        x = getattr(a, f, None)
        if f in skip or f.endswith("_pathadr") or not isinstance(x, np.ndarray):
            continue
        if not np.issubdtype(x.dtype, np.number):
            continue
        y = getattr(b, f)
        if x.shape != y.shape:
            out.append((f, float("inf")))
        elif x.size and not np.allclose(x, y, atol=atol, rtol=0, equal_nan=True):
            out.append((f, float(np.abs(x.astype(float) - y.astype(float)).max())))
    return out


def export(suite: str, task: int, out: Path, fixtures: Path = FIXTURES, rollout: str = "random") -> Path:
    """Write DIR/model.xml + assets and DIR/replay.npz (module docstring) for the fixture's recorded
    ``rollout`` (``random``: 70 steps of smooth random actions; ``grasp``: a scripted approach and
    grasp, LIBERO-Object and -Spatial task 0). The written MJCF is compiled again here and must give
    the loaded model's numbers, else ValueError names the fields."""
    import mujoco

    from mjx_envs import scene
    from mjx_envs.control import OSCConfig, RobotIndex

    ref_json, ref_npz = scene.reference_paths(suite, task, fixtures)
    for f in (ref_json, ref_npz):
        if not f.exists():
            raise FileNotFoundError(f"{f}: no LIBERO reference fixture for {suite} task {task} (tools/libero_reference.py)")
    ref = json.loads(ref_json.read_text())
    z = np.load(ref_npz)
    if f"{rollout}_actions" not in z.files:
        have = sorted({k[:-len("_actions")] for k in z.files if k.endswith("_actions")})
        raise KeyError(f"{ref_npz}: no recorded {rollout!r} rollout ('{rollout}_actions'); it has {have}")
    (model, info), _ = scene.task_scene(suite, task)
    # LIBERO's fixture placement of the recorded episode (seed 0), by root body. Only these poses are
    # set on the replay's model, after compiling, as LIBERO does; every other frame is left to the
    # replaying MuJoCo's compiler (builds differ by ~1e-8, which a chaotic rollout amplifies).
    poses = {v["root_body"]: (np.asarray(v["pos"], float), np.asarray(v["quat_wxyz"], float))
             for v in ref["fixture_poses_seed0"].values()}
    scene.set_fixture_poses(model, poses)
    folder = Path(info.scene_xml).parent
    out = Path(out)
    if out.exists() and not (out / "replay.npz").exists():  # replace earlier exports only
        raise FileExistsError(f"--out {out} exists and is not a c_replay export (no replay.npz): not overwriting it")
    tmp = out.with_name(out.name + f".tmp{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    shutil.copytree(folder, tmp)
    (tmp / "model.xml").write_text(scene.scene_mjcf(folder))
    again = mujoco.MjModel.from_xml_path(str(tmp / "model.xml"))
    # body frames: the fixture poses were set on `model` after compiling
    bad = _model_mismatch(model, again, skip=EXPORT_SKIP + ("body_pos", "body_quat"))
    heavy = model.body_mass > 0  # massless roots' inertial frames are cosmetic (scene._compile)
    for f in ("body_ipos", "body_iquat"):
        if not np.allclose(getattr(model, f)[heavy], getattr(again, f)[heavy], atol=1e-5, rtol=0):
            bad.append((f, float(np.abs(getattr(model, f)[heavy] - getattr(again, f)[heavy]).max())))
    if bad:
        shutil.rmtree(tmp, ignore_errors=True)
        raise ValueError(f"{suite} task {task}: the written MJCF compiles to other numbers in {bad}")
    names = sorted(poses)
    arrays = dict(fixture_bodies=np.array(names, dtype=str),
                  fixture_pos=np.array([poses[b][0] for b in names]).reshape(-1, 3),
                  fixture_quat=np.array([poses[b][1] for b in names]).reshape(-1, 4))
    rec = {k: z[f"{rollout}_{k}"] for k in ROLLOUT_KEYS}
    np.savez(tmp / "replay.npz", qpos_map=info.qpos_from_libero, qvel_map=info.qvel_from_libero,
             **arrays, **{f"osc_{k}": v for k, v in osc_arrays(RobotIndex.from_model(model), OSCConfig()).items()},
             **{f"ref_{k}": v for k, v in rec.items()},
             meta=json.dumps({"suite": suite, "task": task, "rollout": rollout, "reference_versions": ref["versions"]}))
    shutil.rmtree(out, ignore_errors=True)
    tmp.rename(out)
    return out


# ----------------------------------------------------------------------------------------------
# replay (any venv with mujoco and numpy)
# ----------------------------------------------------------------------------------------------
def replay(folder: Path, from_step: int, nudge: float = 0.0) -> dict:
    """MuJoCo C from LIBERO's recorded state after step ``from_step`` (>= 1; row 0 is the reset,
    whose first step has robosuite's stale-controller quirk), then LIBERO's actions. ``nudge``
    (rad) is added to the first arm joint at the start: how sensitive the rollout itself is. Returns
    per-step eef error (mm), max |qpos| error and contact counts against LIBERO's records."""
    import mujoco

    folder = Path(folder)
    for f in ("model.xml", "replay.npz"):
        if not (folder / f).exists():
            raise FileNotFoundError(f"{folder / f} missing: write the folder with `c_replay.py export`")
    z = np.load(folder / "replay.npz")
    meta = json.loads(str(z["meta"]))
    n = len(z["ref_actions"])
    if not 1 <= from_step < n:
        raise ValueError(f"--from-step {from_step}: expected 1..{n - 1} (the rollout has {n} steps)")
    m = mujoco.MjModel.from_xml_path(str(folder / "model.xml"))
    for b, pos, quat in zip(z["fixture_bodies"].tolist(), z["fixture_pos"], z["fixture_quat"]):
        i = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, str(b))
        if i < 0:
            raise ValueError(f"{folder / 'replay.npz'}: fixture body {b!r} is not in model.xml")
        m.body_pos[i], m.body_quat[i] = pos, quat
    qm, vm = z["qpos_map"], z["qvel_map"]
    d = mujoco.MjData(m)
    k0 = from_step
    d.qpos[qm] = z["ref_qpos"][k0]
    d.qvel[vm] = z["ref_qvel"][k0]
    d.time = float(z["ref_time"][k0])
    osc = NumpyOSC(m, {k[4:]: z[k] for k in z.files if k.startswith("osc_")})
    d.qpos[osc.p["arm_qpos"][0]] += nudge
    mujoco.mj_forward(m, d)
    osc.goal_pos = z["ref_osc_goal_pos"][k0].copy()
    osc.goal_ori = z["ref_osc_goal_ori"][k0].reshape(3, 3).copy()
    osc.grip = z["ref_gripper_current_action"][k0].astype(float).copy()
    eef_err, q_err, ncon = [], [], []
    for t in range(k0, n):
        obs = osc.step(d, z["ref_actions"][t])
        eef_err.append(float(np.linalg.norm(obs - z["ref_robot0_eef_pos"][t + 1])))
        q_err.append(float(np.abs(d.qpos[qm] - z["ref_qpos"][t + 1]).max()))
        ncon.append(int(d.ncon))
    ref_ncon = [int(c) for c in z["ref_ncon"][k0 + 1:]]
    return {**meta, "mujoco": mujoco.__version__, "from_step": k0, "nudge": nudge, "steps": n - k0,
            "eef_err_max_mm": 1e3 * max(eef_err), "eef_err_final_mm": 1e3 * eef_err[-1],
            "qpos_err_max": max(q_err), "ncon_equal_steps": sum(a == b for a, b in zip(ncon, ref_ncon)),
            "first_ncon_diff_step": next((k0 + 1 + i for i, (a, b) in enumerate(zip(ncon, ref_ncon)) if a != b), None),
            "eef_err_mm": [1e3 * e for e in eef_err], "ncon": ncon, "ref_ncon": ref_ncon}


def _row(r: dict) -> str:
    first = r["first_ncon_diff_step"]
    return (f"{r['suite']:>14} {r['task']:>4} {r['rollout']:>7} {r['mujoco']:>8} {r['from_step']:>5} {r['eef_err_max_mm']:>10.3f} "
            f"{r['eef_err_final_mm']:>10.3f} {r['qpos_err_max']:>10.2e} {r['ncon_equal_steps']:>4}/{r['steps']:<4} "
            f"{'-' if first is None else first:>6}")


HEADER = (f"{'suite':>14} {'task':>4} {'rollout':>7} {'mujoco':>8} {'from':>5} {'eef max mm':>10} {'eef end mm':>10} "
          f"{'|dq| max':>10} {'ncon =':>9} {'1st !=':>6}")


def other_python(version: str) -> Path:
    """A venv with mujoco==version and numpy (created with pip on first use)."""
    root = Path(os.environ.get("FOREWAM_CACHE", Path.home() / ".cache" / "forewam")) / f"mujoco-{version}"
    py = root / "bin" / "python"
    ok = py.exists() and subprocess.run([str(py), "-c", f"import mujoco; assert mujoco.__version__ == '{version}'"],
                                        capture_output=True).returncode == 0
    if not ok:
        print(f"[c_replay] creating {root} with mujoco=={version} (pip)", flush=True)
        venv.create(root, with_pip=True, clear=True)
        subprocess.run([str(py), "-m", "pip", "install", "-q", f"mujoco=={version}", "numpy"], check=True)
    return py


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    sub = ap.add_subparsers(dest="cmd", required=True)
    e = sub.add_parser("export", help="write model.xml + replay.npz (the project's venv)")
    e.add_argument("--suite", required=True)
    e.add_argument("--task", type=int, required=True)
    e.add_argument("--out", type=Path, required=True)
    e.add_argument("--rollout", default="random", choices=("random", "grasp"))
    r = sub.add_parser("replay", help="replay an exported folder under this interpreter's mujoco")
    r.add_argument("folder", type=Path)
    r.add_argument("--from-step", type=int, default=10)
    r.add_argument("--nudge", type=float, default=0.0, help="rad added to the first arm joint at the start")
    r.add_argument("--json", action="store_true", help="print the result as one JSON line")
    c = sub.add_parser("compare", help="export, then replay under ours and another MuJoCo")
    c.add_argument("--suite", required=True, nargs="+")
    c.add_argument("--task", type=int, nargs="+", default=[0])
    c.add_argument("--rollout", nargs="+", default=["random"], choices=("random", "grasp"))
    c.add_argument("--from-step", type=int, default=10)
    c.add_argument("--mujoco", default=None, help="the other MuJoCo (default: the fixture's, LIBERO's 3.17.0)")
    c.add_argument("--work", type=Path, default=Path("/tmp/c_replay"))
    c.add_argument("--out", type=Path, default=None, help="write all rows as JSON")
    a = ap.parse_args(argv)
    if a.cmd == "export":
        print(export(a.suite, a.task, a.out, rollout=a.rollout))
        return 0
    if a.cmd == "replay":
        res = replay(a.folder, a.from_step, a.nudge)
        print(json.dumps(res) if a.json else HEADER + "\n" + _row(res))
        return 0
    rows = []
    print(HEADER, flush=True)
    for suite in a.suite:
        for task in a.task:
            for rollout in a.rollout:
                folder = export(suite, task, a.work / f"{suite}_{task}_{rollout}", rollout=rollout)
                meta = json.loads(str(np.load(folder / "replay.npz")["meta"]))
                py = other_python(a.mujoco or meta["reference_versions"]["mujoco"])
                for res in (replay(folder, a.from_step), _replay_in(py, folder, a.from_step)):
                    rows.append(res)
                    print(_row(res), flush=True)
    if a.out:
        a.out.write_text(json.dumps(rows, indent=1))
    return 0


def _replay_in(py: Path, folder: Path, from_step: int) -> dict:
    p = subprocess.run([str(py), __file__, "replay", str(folder), "--from-step", str(from_step), "--json"],
                       capture_output=True, text=True)
    if p.returncode != 0:
        raise RuntimeError(f"replay under {py} failed:\n{p.stderr[-2000:]}")
    return json.loads(p.stdout.strip().splitlines()[-1])


if __name__ == "__main__":
    sys.exit(main())

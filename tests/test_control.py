"""OSC_POSE / Panda gripper port (mjx_envs/control.py) against a MuJoCo-C numpy reference.

The test model is robosuite's Panda + PandaGripper (collision geoms only) on a floor, with LIBERO's
MuJoCo options. The reference re-derives robosuite's control law with mj_jacSite / mj_fullM /
qfrc_bias and steps MuJoCo C in robosuite's order (mj_forward, controller, mj_step).
"""

from __future__ import annotations

import functools
import os

import numpy as np
import pytest

mujoco = pytest.importorskip("mujoco")
jax = pytest.importorskip("jax")
jnp = jax.numpy
from mujoco import mjx  # noqa: E402

from mjx_envs import control  # noqa: E402
from mjx_envs.control import OSCConfig, OSCController, validate_action  # noqa: E402
from mjx_envs.scene import apply_libero_options  # noqa: E402
from tools.c_replay import NumpyOSC, osc_arrays  # noqa: E402

CFG = OSCConfig()
GRIPPER_INIT = CFG.gripper_init_qpos  # PandaGripper.init_qpos
BASE_POS = (-0.66, 0.0, 0.912)  # MountedPanda base on the LIBERO tabletop
NACON, NJMAX = 64, 256


# ----------------------------------------------------------------------------------------------
# test model
# ----------------------------------------------------------------------------------------------
def _robosuite_assets():
    try:
        from mjx_envs import sources
    except ImportError:
        sources = None
    if sources is not None and hasattr(sources, "robosuite_root"):
        try:
            return str(sources.robosuite_root(download=True))
        except Exception as e:  # offline, pip missing, checksum mismatch
            pytest.skip(f"robosuite assets unavailable (mjx_envs.sources): {e}")
    pytest.skip("mjx_envs.sources.robosuite_root missing; cannot fetch robosuite's Panda")


def _strip_visual(spec):
    for g in list(spec.geoms):
        if g.contype == 0 and g.conaffinity == 0:
            spec.delete(g)
    used = {g.meshname for g in spec.geoms}
    for me in list(spec.meshes):
        if me.name not in used:
            spec.delete(me)
    for mt in list(spec.materials):
        spec.delete(mt)


@functools.lru_cache(maxsize=None)
def build_panda() -> mujoco.MjModel:
    """robosuite Panda (robot0_) + PandaGripper (gripper0_) at the tabletop base pose, LIBERO options."""
    root = _robosuite_assets()
    robot = mujoco.MjSpec.from_file(os.path.join(root, "robots/panda/robot.xml"))
    grip = mujoco.MjSpec.from_file(os.path.join(root, "grippers/panda_gripper.xml"))
    for s in (robot, grip):
        s.compiler.degree = False
        _strip_visual(s)
    robot.meshdir = os.path.join(root, "robots/panda")
    grip.meshdir = os.path.join(root, "grippers")
    # robosuite's Panda model / RobotModel defaults
    for i, j in enumerate(robot.joints):
        dmp = np.array(j.damping, dtype=float)
        dmp[0] = (0.1, 0.1, 0.1, 0.1, 0.1, 0.01, 0.01)[i]
        j.damping = dmp
        j.armature = 5.0 / (i + 1)
        j.frictionloss = 0.1
    w = mujoco.MjSpec()
    w.compiler.degree = False
    w.compiler.autolimits = True
    apply_libero_options(w.option)
    w.worldbody.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[3, 3, 0.125])
    w.attach(robot, prefix="robot0_", frame=w.worldbody.add_frame(pos=list(BASE_POS)))
    w.attach(grip, prefix="gripper0_", frame=w.body("robot0_right_hand").add_frame())
    return w.compile()


def init_data(m, arm_offset=None, qvel=None) -> mujoco.MjData:
    d = mujoco.MjData(m)
    q = np.asarray(CFG.init_qpos)
    if arm_offset is not None:
        q = q + arm_offset
    d.qpos[:7] = q
    d.qpos[7:9] = GRIPPER_INIT
    if qvel is not None:
        d.qvel[:] = qvel
    mujoco.mj_forward(m, d)
    return d


# ----------------------------------------------------------------------------------------------
# numpy / MuJoCo-C reference of robosuite's OSC_POSE + PandaGripper
# ----------------------------------------------------------------------------------------------
class RefOSC(NumpyOSC):
    """The numpy reference (tools/c_replay.py, which replays LIBERO's rollouts with it) on our
    RobotIndex and OSCConfig; ``idx`` for the tests' own lookups."""

    def __init__(self, m, cfg=CFG):
        self.idx = control.RobotIndex.from_model(m)
        self.cfg = cfg
        super().__init__(m, osc_arrays(self.idx, cfg))


# ----------------------------------------------------------------------------------------------
# MJX fixtures
# ----------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def panda():
    m = build_panda()
    mx = mjx.put_model(m, impl="warp")
    ctl = OSCController(m)
    return m, mx, ctl


def to_mjx(m, d):
    return mjx.put_data(m, d, impl="warp", naconmax=NACON, njmax=NJMAX)


@functools.lru_cache(maxsize=None)
def _jitted(ctl):
    fwd = jax.jit(ctl.refresh)
    tq = jax.jit(ctl.arm_torques)
    sg = jax.jit(ctl.set_goal)
    cs = jax.jit(ctl.control_step)
    return fwd, tq, sg, cs


# ----------------------------------------------------------------------------------------------
# static checks (no MJX)
# ----------------------------------------------------------------------------------------------
def test_config_defaults():
    c = OSCConfig()
    assert c.kp == 150.0 and np.isclose(c.kd, 2 * np.sqrt(150.0)) and c.nullspace_kp == 10.0
    assert c.output_max == (0.05,) * 3 + (0.5,) * 3 and c.output_min == (-0.05,) * 3 + (-0.5,) * 3
    assert c.substeps == 25 and c.obs_substep == 24 and c.gripper_speed == 0.01
    np.testing.assert_allclose(c.init_qpos, [0, -0.1610, 0, -2.4446, 0, 2.2268, np.pi / 4], atol=1e-4)
    assert c.gripper_init_qpos == (0.020833, -0.020833) and c.first_step_quirk


def test_index_and_mass_layout():
    m = build_panda()
    ix = control.RobotIndex.from_model(m)
    assert list(ix.arm_dof) == list(range(7)) and list(ix.arm_qpos) == list(range(7))
    np.testing.assert_allclose(ix.arm_ctrl_hi, [80] * 5 + [12] * 2)
    np.testing.assert_allclose(ix.grip_ctrl_lo, [0.0, -0.04])
    np.testing.assert_allclose(ix.grip_ctrl_hi, [0.04, 0.0])
    assert mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_SITE, ix.site) == "gripper0_grip_site"
    d = init_data(m, arm_offset=np.linspace(-0.2, 0.2, 7))
    full = np.zeros((m.nv, m.nv))
    mujoco.mj_fullM(m, d, full)
    np.testing.assert_array_equal(np.asarray(d.M)[ix.m_index], full[:7, :7])


def test_validate_action():
    a = validate_action([0.1] * 7)
    assert a.shape == (7,) and a.dtype == np.float32
    assert validate_action(np.zeros((3, 7)), batch_shape=(3,)).shape == (3, 7)
    for bad in ([0.0] * 6, np.zeros((2, 8)), 1.0, [0.0] * 6 + [np.nan], [np.inf] + [0.0] * 6, "abc"):
        with pytest.raises(ValueError):
            validate_action(bad)
    with pytest.raises(ValueError):
        validate_action(np.zeros((2, 7)), batch_shape=(3,))


def test_axisangle_and_orientation_error():
    rng = np.random.default_rng(0)
    for _ in range(5):
        v = rng.normal(size=3)
        th = np.linalg.norm(v)
        quat = np.zeros(4)
        mujoco.mju_axisAngle2Quat(quat, v / th, th)
        r = np.zeros(9)
        mujoco.mju_quat2Mat(r, quat)
        np.testing.assert_allclose(control.axisangle_to_mat(jnp.asarray(v)), r.reshape(3, 3), atol=1e-6)
    np.testing.assert_allclose(control.axisangle_to_mat(jnp.zeros(3)), np.eye(3))
    # small rotation about z: error ~ the rotation vector
    r = np.asarray(control.axisangle_to_mat(jnp.array([0.0, 0.0, 0.01])))
    np.testing.assert_allclose(control.orientation_error(jnp.asarray(r), jnp.eye(3)), [0, 0, 0.01], atol=1e-6)


def test_gripper_ramp_formula():
    m = build_panda()
    ctl = OSCController(m)
    s = control.ControllerState(jnp.zeros(3), jnp.eye(3), jnp.zeros(2), jnp.array(False))
    step = jax.jit(ctl.gripper_ctrl)
    seen = []
    for k in range(CFG.substeps * 5):
        s, ctrl = step(s, jnp.float32(1.0))  # +1 closes
        ca = np.asarray(s.gripper)
        np.testing.assert_allclose(ctrl, [0.02 + 0.02 * ca[0], -0.02 + 0.02 * ca[1]], atol=1e-7)
        if (k + 1) % CFG.substeps == 0:
            seen.append(ca[0])
    np.testing.assert_allclose(seen, [-0.25, -0.5, -0.75, -1.0, -1.0], atol=1e-5)
    np.testing.assert_allclose(s.gripper, [-1.0, 1.0])
    np.testing.assert_allclose(ctrl, [0.0, 0.0], atol=1e-7)  # fully closed command
    for _ in range(CFG.substeps * 8):
        s, ctrl = step(s, jnp.float32(-0.3))  # any negative opens at full speed
    np.testing.assert_allclose(s.gripper, [1.0, -1.0])
    np.testing.assert_allclose(ctrl, [0.04, -0.04], atol=1e-7)
    s2, _ = step(s, jnp.float32(0.0))  # 0 holds
    np.testing.assert_array_equal(s2.gripper, s.gripper)


def test_set_goal_zero_rotation_keeps_goal_ori():
    m = build_panda()
    ctl = OSCController(m)
    d = init_data(m)
    dj = mjx.put_data(m, d)  # jax impl: set_goal only reads site_xpos/xmat
    pos, rot = d.site_xpos[ctl.idx.site], d.site_xmat[ctl.idx.site].reshape(3, 3)
    old = control.axisangle_to_mat(jnp.array([0.05, 0.0, 0.0])) @ jnp.asarray(rot)
    s = control.ControllerState(jnp.zeros(3), old, jnp.zeros(2), jnp.array(False))
    s1 = ctl.set_goal(s, dj, jnp.array([1.0, -0.5, 0.0, 0.0, 0.0, 0.0, 1.0]))
    np.testing.assert_allclose(s1.goal_pos, pos + [0.05, -0.025, 0.0], atol=1e-6)
    np.testing.assert_allclose(s1.goal_ori, old, atol=1e-7)  # kept, not re-anchored
    s2 = ctl.set_goal(s, dj, jnp.array([0.0, 0.0, 0.0, 0.0, 0.0, 1e-6, 0.0]))
    np.testing.assert_allclose(s2.goal_ori, rot, atol=1e-5)  # any nonzero input re-anchors
    s3 = ctl.set_goal(s, dj, jnp.array([0.0, 0.0, 5.0, 0.0, 0.0, 2.0, 0.0]))  # inputs clipped to 1
    np.testing.assert_allclose(s3.goal_pos, pos + [0, 0, 0.05], atol=1e-6)
    rz = np.asarray(control.axisangle_to_mat(jnp.array([0.0, 0.0, 0.5])))
    np.testing.assert_allclose(s3.goal_ori, rz @ rot, atol=1e-6)


# ----------------------------------------------------------------------------------------------
# MJX (warp) against the MuJoCo-C reference
# ----------------------------------------------------------------------------------------------
def _random_state(m, seed):
    rng = np.random.default_rng(seed)
    return init_data(m, arm_offset=rng.normal(size=7) * 0.15,
                     qvel=np.r_[rng.normal(size=7) * 0.4, rng.normal(size=2) * 0.02])


@pytest.mark.parametrize("mode", ["robot", "kinematics", "forward"])
def test_dynamics_and_torques_match_c(panda, mode):
    m, mx, _ = panda
    ctl = OSCController(m, OSCConfig(clip_torques=False), refresh=mode)
    refresh, torques, set_goal = jax.jit(ctl.refresh), jax.jit(ctl.arm_torques), jax.jit(ctl.set_goal)
    jac, dyn = jax.jit(ctl.jacobian), jax.jit(ctl.dynamics)
    ref = RefOSC(m)
    act = np.array([0.4, -0.7, 0.3, 0.5, -0.2, 0.8, 1.0], np.float32)
    worst = 0.0
    for seed in range(3):
        d = _random_state(m, seed)
        dx = refresh(mx, to_mjx(m, d))
        jp, jr = jac(mx, dx)
        mm, bias = dyn(dx)
        cjp, cjr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
        mujoco.mj_jacSite(m, d, cjp, cjr, ctl.idx.site)
        full = np.zeros((m.nv, m.nv))
        mujoco.mj_fullM(m, d, full)
        np.testing.assert_allclose(jp, cjp[:, :7], atol=2e-6)
        np.testing.assert_allclose(jr, cjr[:, :7], atol=2e-6)
        np.testing.assert_allclose(mm, full[:7, :7], rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(bias, d.qfrc_bias[:7], rtol=1e-5, atol=2e-5)
        ref.reset(d)
        s = ctl.controller_reset(dx)
        np.testing.assert_allclose(s.goal_pos, ref.goal_pos, atol=1e-6)
        ref.set_goal(d, act)
        s = set_goal(s, dx, jnp.asarray(act))
        np.testing.assert_allclose(s.goal_pos, ref.goal_pos, atol=1e-6)
        np.testing.assert_allclose(s.goal_ori, ref.goal_ori, atol=1e-6)
        tau, tau_ref = np.asarray(torques(mx, dx, s)), ref.torques(d, clip=False)
        np.testing.assert_allclose(tau, tau_ref, rtol=1e-4, atol=1e-4 * np.abs(tau_ref).max())
        worst = max(worst, np.abs(tau - tau_ref).max() / np.abs(tau_ref).max())
    print(f"[{mode}] max |tau - tau_C| / max|tau_C| = {worst:.2e}")


def _primitive_count(jaxpr, name: str) -> int:
    """Occurrences of primitive ``name`` in a jaxpr, sub-jaxprs (scan bodies, vmaps) included."""
    n = 0
    for e in jaxpr.eqns:
        n += e.primitive.name == name
        for p in e.params.values():
            for sub in p if isinstance(p, (list, tuple)) else [p]:
                inner = getattr(sub, "jaxpr", sub)
                if hasattr(inner, "eqns"):
                    n += _primitive_count(inner, name)
    return n


def test_robot_refresh_leaves_one_warp_call_per_substep(panda):
    """refresh 'robot' computes the robot's kinematics in JAX: the control step's only MJX-warp FFI
    calls are the substeps' mjx.step, one in each of its two substep scans (25 calls a control
    step), against 10 (79 a control step) with warp's kinematics + com_pos (the default)."""
    m, mx, _ = panda
    assert OSCConfig().refresh == "kinematics" and OSCController(m).refresh_mode == "kinematics"
    assert OSCController(m, OSCConfig(refresh="robot")).refresh_mode == "robot"
    dx = to_mjx(m, init_data(m))
    counts = {}
    for mode in ("robot", "kinematics"):
        ctl = OSCController(m, OSCConfig(refresh=mode))
        j = jax.make_jaxpr(ctl.control_step)(mx, dx, ctl.libero_reset(mx, dx), jnp.zeros(7))
        counts[mode] = _primitive_count(j.jaxpr, "ffi_call")
    assert counts == {"robot": 2, "kinematics": 10}
    with pytest.raises(ValueError, match="refresh must be one of robot, kinematics, forward"):
        OSCController(m, OSCConfig(refresh="fast"))


# Four worlds stepped together (vmap): +x and close; yaw about world z and open; a mixed action;
# zero action with a goal_ori 0.1 rad off about world x (LIBERO's kept-goal caveat).
WORLD_ACTIONS = np.array([
    [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0],
    [0.0, 0.0, 0.0, 0.0, 0.0, 1.0, -1.0],
    [0.3, -0.5, 0.2, 0.2, -0.3, 0.1, 0.0],
    [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
], np.float32)
GOAL_ORI_OFFSET = np.array([0.1, 0.0, 0.0])  # world 3


def _c_rollout(m, n_steps):
    out = []
    for w, act in enumerate(WORLD_ACTIONS):
        d = init_data(m)
        ref = RefOSC(m)
        ref.reset(d)
        if w == 3:
            r = np.asarray(control.axisangle_to_mat(jnp.asarray(GOAL_ORI_OFFSET)), np.float64)
            ref.goal_ori = r @ ref.goal_ori
        rows = []
        for _ in range(n_steps):
            obs = ref.step(d, act)
            rows.append(dict(obs_pos=obs, pos=d.site_xpos[ref.idx.site].copy(), qpos=d.qpos.copy(),
                             grip=ref.grip.copy()))
        mujoco.mj_forward(m, d)
        rows[-1]["pos"] = d.site_xpos[ref.idx.site].copy()
        rows[-1]["rot"] = d.site_xmat[ref.idx.site].reshape(3, 3).copy()
        out.append(rows)
    return out


@functools.lru_cache(maxsize=None)
def _warp_setup():
    """(m, mx, ctl, jitted vmapped control_step) shared by the MJX rollout tests (one compile)."""
    m = build_panda()
    mx = mjx.put_model(m, impl="warp")
    ctl = OSCController(m)
    return m, mx, ctl, jax.jit(jax.vmap(ctl.control_step, (None, 0, 0, 0)))


def _stack(ds):
    return jax.tree.map(lambda *x: jnp.stack(x), *ds)


@functools.lru_cache(maxsize=None)
def _mjx_rollout(n_steps):
    m, mx, ctl, step = _warp_setup()
    nw = len(WORLD_ACTIONS)
    d0 = init_data(m)
    dx = jax.vmap(lambda _: to_mjx(m, d0))(jnp.arange(nw))
    dx = jax.jit(jax.vmap(ctl.refresh, (None, 0)))(mx, dx)
    s = jax.vmap(ctl.controller_reset)(dx)
    off = np.asarray(control.axisangle_to_mat(jnp.asarray(GOAL_ORI_OFFSET)))
    s = s._replace(goal_ori=s.goal_ori.at[3].set(jnp.asarray(off) @ s.goal_ori[3]))
    init_ori = np.asarray(jax.jit(ctl.init_goal_ori)(mx, to_mjx(m, d0)))
    acts = jnp.asarray(validate_action(WORLD_ACTIONS, batch_shape=(nw,)))
    rows, goals = [], []
    for _ in range(n_steps):
        dx, s, obs = step(mx, dx, s, acts)
        rows.append(dict(obs_pos=np.asarray(obs.site_xpos[:, ctl.idx.site]), qpos=np.asarray(dx.qpos),
                         grip=np.asarray(s.gripper), ctrl=np.asarray(dx.ctrl),
                         act_force=np.asarray(dx.actuator_force)))
        goals.append(np.asarray(s.goal_ori))
    dx = jax.jit(jax.vmap(ctl.refresh, (None, 0)))(mx, dx)
    rows[-1]["pos"] = np.asarray(dx.site_xpos[:, ctl.idx.site])
    rows[-1]["rot"] = np.asarray(dx.site_xmat[:, ctl.idx.site]).reshape(nw, 3, 3)
    return rows, goals, init_ori


def _check_against_c(n_steps, tol_m):
    m = build_panda()
    rows, goals, init_ori = _mjx_rollout(n_steps)
    ref = _c_rollout(m, n_steps)
    worst = 0.0
    for w in range(len(WORLD_ACTIONS)):
        for k in range(n_steps):
            err = np.abs(rows[k]["obs_pos"][w] - ref[w][k]["obs_pos"]).max()
            worst = max(worst, err)
            np.testing.assert_allclose(rows[k]["grip"][w], ref[w][k]["grip"], atol=1e-6)
        np.testing.assert_allclose(rows[-1]["pos"][w], ref[w][-1]["pos"], atol=tol_m)
        np.testing.assert_allclose(rows[-1]["qpos"][w], ref[w][-1]["qpos"], atol=20 * tol_m)
    assert worst < tol_m, worst
    print(f"{n_steps} control steps: max |eef_obs - eef_obs_C| = {worst * 1e3:.4f} mm")
    # init_goal_ori at init_qpos equals the reset pose here (the test starts at init_qpos)
    d = init_data(m)
    np.testing.assert_allclose(init_ori, d.site_xmat[_site_id(m)].reshape(3, 3), atol=1e-6)
    return rows, goals, ref


def _site_id(m):
    return control.RobotIndex.from_model(m).site


@pytest.mark.slow  # compiles the vmapped control_step (15-60 s on this CPU)
def test_one_control_step_matches_c():
    rows, _, ref = _check_against_c(1, 1e-4)
    r = rows[0]
    # torques applied at the last substep are within ctrlrange; gripper ctrl follows the ramp
    ix = control.RobotIndex.from_model(build_panda())
    assert np.all(r["ctrl"][:, ix.arm_act] <= ix.arm_ctrl_hi + 1e-6)
    assert np.all(r["ctrl"][:, ix.arm_act] >= ix.arm_ctrl_lo - 1e-6)
    np.testing.assert_allclose(r["grip"][0], [-0.25, 0.25], atol=1e-6)
    np.testing.assert_allclose(r["grip"][1], [0.25, -0.25], atol=1e-6)
    np.testing.assert_allclose(r["ctrl"][0, ix.grip_act], [0.015, -0.015], atol=1e-7)


@pytest.mark.slow
def test_ten_control_steps_match_c_and_behave():
    rows, goals, ref = _check_against_c(10, 1e-3)
    m = build_panda()
    d0 = init_data(m)
    ix = control.RobotIndex.from_model(m)
    p0, r0 = d0.site_xpos[ix.site], d0.site_xmat[ix.site].reshape(3, 3)
    # +x: moves along world +x, little elsewhere
    dp = rows[-1]["pos"][0] - p0
    steps = np.diff([p0[0]] + [r["obs_pos"][0][0] for r in rows])
    print(f"+x for 10 steps: eef moved {dp * 1e3} mm; per-step x {steps * 1e3} mm")
    # (measured here: 103 mm in x, -17 mm in z sag; about 12 mm/step at steady state: the goal is
    # re-anchored 5 cm ahead every step and the critically damped PD never reaches it in 50 ms)
    assert 0.06 < dp[0] < 0.5 and abs(dp[1]) < 0.05 * dp[0] and abs(dp[2]) < 0.25 * dp[0]
    assert np.all(steps > 0) and np.all(steps < 0.05)
    # yaw input rotates about the world z axis, positively
    rel = rows[-1]["rot"][1] @ r0.T
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, rel.ravel())
    axis = quat[1:] / np.linalg.norm(quat[1:])
    angle = 2 * np.arctan2(np.linalg.norm(quat[1:]), quat[0])
    print(f"yaw for 10 steps: rotated {angle:.3f} rad about {axis}")
    assert axis[2] > 0.95 and angle > 0.5
    # Position is not held tightly: uncoupled OSC + a goal re-anchored at the current position
    # every step let it drift (measured 53 mm in y over 10 steps of full-speed yaw; C agrees).
    drift = rows[-1]["pos"][1] - p0
    print(f"yaw for 10 steps: eef drift {drift * 1e3} mm")
    assert np.abs(drift).max() < 0.1
    # zero rotation input keeps the (offset) goal: the hand turns about world x toward it
    off = np.asarray(control.axisangle_to_mat(jnp.asarray(GOAL_ORI_OFFSET)))
    np.testing.assert_allclose(goals[-1][3], off @ r0, atol=1e-5)
    err = 0.5 * sum(np.cross(rows[-1]["rot"][3][:, i], (off @ r0)[:, i]) for i in range(3))
    assert np.linalg.norm(err) < 0.5 * 0.1, err
    # gripper: closed/open fully after 4 steps, and the fingers moved accordingly
    for k in range(3, 10):
        np.testing.assert_allclose(rows[k]["grip"][0], [-1.0, 1.0])
        np.testing.assert_allclose(rows[k]["grip"][1], [1.0, -1.0])
    assert rows[-1]["qpos"][0][7] < 0.005 and rows[-1]["qpos"][1][7] > 0.035


# ----------------------------------------------------------------------------------------------
# against the REAL LIBERO (tools/libero_reference.py recording, spatial task 0, random rollout)
# ----------------------------------------------------------------------------------------------
LIBERO_NPZ = os.path.join(os.path.dirname(__file__), "fixtures/libero/libero_spatial/task0.npz")


def _libero_recording():
    if not os.path.exists(LIBERO_NPZ):
        pytest.skip(f"{LIBERO_NPZ} not recorded (tools/libero_reference.py)")
    z = np.load(LIBERO_NPZ)
    need = ("random_qpos", "random_qvel", "random_actions", "random_osc_goal_pos", "random_osc_goal_ori",
            "random_gripper_current_action", "random_robot0_eef_pos")
    if any(k not in z.files for k in need):
        pytest.skip("LIBERO recording lacks the random-rollout controller arrays")
    return {k[len("random_"):]: z[k] for k in need}


def _reset_config(m):
    d = mujoco.MjData(m)
    d.qpos[:7], d.qpos[7:9] = CFG.init_qpos, GRIPPER_INIT
    mujoco.mj_forward(m, d)
    return d


def _set_robot(m, d, qpos, qvel):
    d.qpos[:9], d.qvel[:9] = qpos[:9], qvel[:9]  # arm + fingers lead the LIBERO qpos/qvel layout
    mujoco.mj_forward(m, d)


def test_c_reference_replays_libero_steps():
    """Per step: put the recorded robot state in the robot-only model, run one control step, compare
    with LIBERO's next row. Controller facts (goal, gripper ramp, stale first step) hold on every step;
    the motion matches wherever the robot touches nothing (objects are not in this model)."""
    r = _libero_recording()
    m = build_panda()
    ref, d, ds = RefOSC(m), mujoco.MjData(m), _reset_config(m)
    go = r["osc_goal_ori"].reshape(-1, 3, 3)
    # goal_ori after reset + set_init_state = eef rotation at init_qpos
    np.testing.assert_allclose(go[0], ds.site_xmat[ref.idx.site].reshape(3, 3), atol=1e-7)
    np.testing.assert_allclose(r["osc_goal_pos"][0], ds.site_xpos[ref.idx.site], atol=1e-7)
    errs = []
    for i, act in enumerate(r["actions"]):
        _set_robot(m, d, r["qpos"][i], r["qvel"][i])
        ref.goal_ori, ref.grip = go[i].copy(), r["gripper_current_action"][i].copy()
        obs = ref.step(d, act, stale=ds if i == 0 else None)
        np.testing.assert_allclose(ref.goal_pos, r["osc_goal_pos"][i + 1], atol=1e-7)
        np.testing.assert_allclose(ref.goal_ori, go[i + 1], atol=1e-7)
        np.testing.assert_allclose(ref.grip, r["gripper_current_action"][i + 1], atol=1e-12)
        errs.append(np.abs(obs - r["robot0_eef_pos"][i + 1]).max())
    errs = np.asarray(errs)
    print(f"LIBERO replay, eef obs error per step (mm): {np.round(errs * 1e3, 4).tolist()}")
    assert errs[0] < 1e-5  # the stale first step (1.5 mm off without it)
    assert errs[:45].max() < 1e-5  # the 10 waits + 35 free-space steps
    assert np.mean(errs < 1e-5) > 0.7  # the rest: contact with the scene where it differs


@pytest.mark.slow
def test_mjx_replays_libero_steps():
    """One vmapped MJX control step from recorded rows 0 (stale first step), 12, 24, 36."""
    r = _libero_recording()
    m, mx, ctl, step = _warp_setup()
    rows = [0, 12, 24, 36]
    go = r["osc_goal_ori"].reshape(-1, 3, 3)
    template = to_mjx(m, init_data(m))
    qpos = np.zeros((4, m.nq), np.float32)
    qvel = np.zeros((4, m.nv), np.float32)
    qpos[:, :9], qvel[:, :9] = r["qpos"][rows, :9], r["qvel"][rows, :9]
    batch = jax.vmap(lambda q, v: template.replace(qpos=q, qvel=v))(jnp.asarray(qpos), jnp.asarray(qvel))
    states = []
    for w, i in enumerate(rows):
        dx = template.replace(qpos=jnp.asarray(qpos[w]), qvel=jnp.asarray(qvel[w]))
        if i == 0:
            st = jax.jit(ctl.libero_reset)(mx, dx)
            np.testing.assert_allclose(st.goal_ori, go[0], atol=1e-6)
        else:
            st = control.ControllerState(jnp.zeros(3, jnp.float32), jnp.asarray(go[i], jnp.float32),
                                         jnp.asarray(r["gripper_current_action"][i], jnp.float32),
                                         jnp.array(False))
        states.append(st)
    acts = jnp.asarray(validate_action(r["actions"][rows], batch_shape=(4,)))
    dx, st, obs = step(mx, batch, _stack(states), acts)
    eef = np.asarray(obs.site_xpos[:, ctl.idx.site])
    want = r["robot0_eef_pos"][np.asarray(rows) + 1]
    err = np.abs(eef - want).max(axis=1)
    print(f"MJX vs LIBERO, one control step from rows {rows}: eef obs error (mm) {np.round(err * 1e3, 5)}")
    np.testing.assert_allclose(st.goal_pos, r["osc_goal_pos"][np.asarray(rows) + 1], atol=2e-6)
    np.testing.assert_allclose(st.goal_ori, go[np.asarray(rows) + 1], atol=2e-6)
    np.testing.assert_allclose(st.gripper, r["gripper_current_action"][np.asarray(rows) + 1], atol=1e-6)
    assert not np.any(np.asarray(st.stale))
    assert err.max() < 1e-5

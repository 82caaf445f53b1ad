"""robosuite's OSC_POSE controller and PandaGripper action mapping, in JAX for MJX worlds.

Re-implements what LIBERO runs (robosuite 1.4, LIBERO.md §2 and §10) so that a 7-D action in
[-1, 1] means the same thing here:

* a[0:3] -> world-frame delta position 0.05*a (m), a[3:6] -> world-frame axis-angle 0.5*a (rad),
  goal_R = R(delta) @ R_eef. The goal is set once per control step, from the eef pose at the start of
  that step. If all three rotation inputs are exactly 0 the orientation goal is kept.
* Torque (recomputed every substep from fresh J, M, qfrc_bias):
  tau = Jp^T Lp (kp e_p - kd v) + Jr^T Lr (kp e_r - kd w) + bias + N^T M (kn (q0 - q) - dn qd),
  L* = pinv(J* M^-1 J*^T), N = I - M^-1 J^T L J, clipped to the actuator ctrlrange.
* Gripper: current_action += [-1, +1] * 0.01 * sign(a6) each substep (clipped to +-1),
  ctrl = mid + half_range * current_action (0.02 +- 0.02 for the Panda fingers).
* 25 substeps of mjx.step per control step; observations come from the data after substep 24.
* The first control step after a LIBERO reset uses robosuite's stale cached controller state
  (``OSCController.libero_reset``, ``ControllerState.stale``).

Everything here is pure and jittable; vmap over worlds with ``in_axes=(None, 0, 0, 0)``.
The controller needs *fresh* kinematics/dynamics at the current qpos/qvel (robosuite calls
``sim.forward()`` before computing torques). ``mjx.step``'s output holds quantities of the
*previous* qpos, so each substep first refreshes the data (see ``OSCController.refresh``): by
default with warp's kinematics + com_pos only, with the arm's M and qfrc_bias computed here
(``OSCConfig.refresh='robot'``: the robot's own kinematics in JAX too, so that a substep makes one
MJX-warp call, its ``mjx.step``, instead of three).

Typical use (per world; vmap for batches)::

    ctl = OSCController(mj_model)
    cs = ctl.libero_reset(mx, dx)                       # after putting the init state into dx
    a = validate_action(action)                          # Python side, outside jit
    dx, cs, obs_dx = jax.jit(ctl.control_step)(mx, dx, cs, a)
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

ARM_JOINTS = tuple(f"robot0_joint{i}" for i in range(1, 8))
ARM_ACTUATORS = tuple(f"robot0_torq_j{i}" for i in range(1, 8))
GRIPPER_ACTUATORS = ("gripper0_gripper_finger_joint1", "gripper0_gripper_finger_joint2")
GRIPPER_JOINTS = ("gripper0_finger_joint1", "gripper0_finger_joint2")
EEF_SITE = "gripper0_grip_site"
ACTION_DIM = 7
# OSCController(refresh=...): where each substep's fresh robot kinematics come from
REFRESH_MODES = ("robot", "kinematics", "forward")


@dataclasses.dataclass(frozen=True)
class OSCConfig:
    """LIBERO's OSC_POSE + PandaGripper settings (robosuite osc_pose.json, LIBERO.md §2)."""

    input_max: float = 1.0
    input_min: float = -1.0
    output_max: tuple[float, ...] = (0.05, 0.05, 0.05, 0.5, 0.5, 0.5)
    output_min: tuple[float, ...] = (-0.05, -0.05, -0.05, -0.5, -0.5, -0.5)
    kp: float = 150.0
    damping_ratio: float = 1.0
    nullspace_kp: float = 10.0
    # MountedPanda / OnTheGroundPanda init_qpos (as recorded from LIBERO by tools/libero_reference.py)
    init_qpos: tuple[float, ...] = (0.0, -0.161037389, 0.0, -2.44459747, 0.0, 2.2267522, math.pi / 4)
    gripper_init_qpos: tuple[float, ...] = (0.020833, -0.020833)  # PandaGripper.init_qpos
    substeps: int = 25
    obs_substep: int = 24  # observations are sampled after this substep (1-based)
    gripper_speed: float = 0.01
    clip_torques: bool = True
    # Reproduce robosuite's stale first substep after reset (see ``OSCController.libero_reset``).
    first_step_quirk: bool = True
    # Substeps per iteration of the scan over them (1: a rolled loop). Speed only, the result is
    # the same: a rolled loop on the GPU may wait on the host between iterations.
    substep_unroll: int = 1
    # Where each substep's fresh robot kinematics come from (REFRESH_MODES; OSCController's
    # docstring). Speed only: the modes agree to float32 rounding (tests/test_control.py). 'robot'
    # leaves one MJX-warp call a substep instead of three, but on an H100 that made libero_10's step
    # only 1.6-2% faster and its compilation 5 s longer, so it stays opt-in (bench/NOTES.md section 11).
    refresh: str = "kinematics"

    @property
    def kd(self) -> float:
        return 2.0 * math.sqrt(self.kp) * self.damping_ratio

    @property
    def nullspace_kd(self) -> float:
        return 2.0 * math.sqrt(self.nullspace_kp)


class ControllerState(NamedTuple):
    """Per-world controller state. Add a leading world axis when batched.

    goal_pos: [3] world eef goal position.  goal_ori: [3, 3] world eef goal rotation.
    gripper: [2] PandaGripper ``current_action`` (in [-1, 1]).
    stale: [] bool, True until the first control step after a LIBERO-style reset (robosuite's
    controller then still holds the robot state cached at reset; see ``libero_reset``).
    q0: [7] the robot's init_qpos (reset configuration and null-space posture target), or None
    for ``OSCConfig.init_qpos``. Per world so that LIBERO-Plus's robot-init perturbation (robot
    classes with other init_qpos) runs in one batch.
    """

    goal_pos: jax.Array
    goal_ori: jax.Array
    gripper: jax.Array
    stale: jax.Array
    q0: jax.Array | None = None


@dataclasses.dataclass(frozen=True, eq=False)
class RobotIndex:
    """Static ids of the Panda parts in one MjModel (built once, by name)."""

    arm_qpos: np.ndarray  # [7] qpos addresses of robot0_joint1..7
    arm_dof: np.ndarray  # [7] dof addresses
    arm_act: np.ndarray  # [7] actuator ids robot0_torq_j1..7
    grip_act: np.ndarray  # [2] actuator ids of the finger position actuators
    grip_qpos: np.ndarray  # [2] qpos addresses of gripper0_finger_joint1/2
    grip_dof: np.ndarray  # [2]
    site: int  # eef site id (gripper0_grip_site)
    site_body: int
    arm_ctrl_lo: np.ndarray  # [7]
    arm_ctrl_hi: np.ndarray  # [7]
    grip_ctrl_lo: np.ndarray  # [2]
    grip_ctrl_hi: np.ndarray  # [2]
    m_index: np.ndarray  # [7, 7] address into the sparse d.M (lower triangle mirrored)
    nv: int

    @classmethod
    def from_model(cls, m: mujoco.MjModel) -> "RobotIndex":
        def _id(obj, name):
            i = mujoco.mj_name2id(m, obj, name)
            if i < 0:
                raise ValueError(f"model has no {obj.name[6:].lower()} named {name!r}")
            return i

        jnt = [_id(mujoco.mjtObj.mjOBJ_JOINT, n) for n in ARM_JOINTS]
        for j, n in zip(jnt, ARM_JOINTS):
            if int(m.jnt_type[j]) != int(mujoco.mjtJoint.mjJNT_HINGE):
                raise ValueError(f"{n} is not a hinge joint")
        arm_dof = np.array([m.jnt_dofadr[j] for j in jnt], np.int32)
        act = np.array([_id(mujoco.mjtObj.mjOBJ_ACTUATOR, n) for n in ARM_ACTUATORS], np.int32)
        gact = np.array([_id(mujoco.mjtObj.mjOBJ_ACTUATOR, n) for n in GRIPPER_ACTUATORS], np.int32)
        site = _id(mujoco.mjtObj.mjOBJ_SITE, EEF_SITE)
        gjnt = [_id(mujoco.mjtObj.mjOBJ_JOINT, n) for n in GRIPPER_JOINTS]
        # Sparse layout of d.M (MuJoCo's and MJX-warp's): row i holds columns M_colind[rowadr:rowadr+nnz]
        # (ancestor dofs of i, up to the diagonal).
        m_index = np.zeros((7, 7), np.int32)
        for a, i in enumerate(arm_dof):
            for b, j in enumerate(arm_dof):
                r, c = (i, j) if j <= i else (j, i)
                cols = m.M_colind[m.M_rowadr[r] : m.M_rowadr[r] + m.M_rownnz[r]]
                hit = np.nonzero(cols == c)[0]
                if hit.size != 1:
                    raise ValueError("arm dofs are not on one kinematic chain")
                m_index[a, b] = m.M_rowadr[r] + hit[0]
        cr = m.actuator_ctrlrange
        return cls(
            arm_qpos=np.array([m.jnt_qposadr[j] for j in jnt], np.int32),
            arm_dof=arm_dof,
            arm_act=act,
            grip_act=gact,
            grip_qpos=np.array([m.jnt_qposadr[j] for j in gjnt], np.int32),
            grip_dof=np.array([m.jnt_dofadr[j] for j in gjnt], np.int32),
            site=site,
            site_body=int(m.site_bodyid[site]),
            arm_ctrl_lo=cr[act, 0].astype(np.float32),
            arm_ctrl_hi=cr[act, 1].astype(np.float32),
            grip_ctrl_lo=cr[gact, 0].astype(np.float32),
            grip_ctrl_hi=cr[gact, 1].astype(np.float32),
            m_index=m_index,
            nv=int(m.nv),
        )


# ----------------------------------------------------------------------------------------------
# small rotation helpers
# ----------------------------------------------------------------------------------------------
def _skew(v: jax.Array) -> jax.Array:
    z = jnp.zeros_like(v[0])
    return jnp.array([[z, -v[2], v[1]], [v[2], z, -v[0]], [-v[1], v[0], z]])


def axisangle_to_mat(v: jax.Array) -> jax.Array:
    """[3] axis*angle -> [3, 3] rotation (Rodrigues; identity at 0, NaN-free gradients)."""
    th2 = jnp.sum(v * v)
    safe = th2 > 1e-20
    th = jnp.sqrt(jnp.where(safe, th2, 1.0))
    k = _skew(jnp.where(safe, v / th, 0.0))
    s, c = jnp.sin(th), jnp.cos(th)
    r = jnp.eye(3, dtype=v.dtype) + s * k + (1.0 - c) * (k @ k)
    return jnp.where(safe, r, jnp.eye(3, dtype=v.dtype))


def orientation_error(desired: jax.Array, current: jax.Array) -> jax.Array:
    """robosuite's orientation_error: 0.5 * sum_i cross(current[:, i], desired[:, i]). [3,3],[3,3]->[3]"""
    return 0.5 * jnp.sum(jnp.cross(current.T, desired.T), axis=0)


# ----------------------------------------------------------------------------------------------
# controller
# ----------------------------------------------------------------------------------------------
class OSCController:
    """OSC_POSE + Panda gripper for one MjModel layout. Build once: ``OSCController(mj_model)``.

    All methods are pure functions of their array arguments (the object only holds static ids and
    the config), so they can be jitted and vmapped: ``jax.vmap(ctl.control_step, (None, 0, 0, 0))``.
    ``data`` arguments are MJX ``Data`` (warp or jax impl); ``model`` is the matching MJX ``Model``.
    """

    def __init__(self, mj_model: mujoco.MjModel, config: OSCConfig = OSCConfig(),
                 refresh: str | None = None):
        """refresh: how each substep gets fresh quantities at the current state.
        'kinematics' (``OSCConfig``'s default): mjx.kinematics + mjx.com_pos (both run under warp,
        over the whole scene), then M and qfrc_bias of the arm in JAX (CRB + RNE over the robot's
        subtree): no collision/solver pass. 'robot': the robot's own kinematics and com quantities
        in JAX too (``_RobotKinematics``, MuJoCo's algebra over the robot's ~20 bodies): no MJX-warp
        call besides the substep's ``mjx.step``. 'forward': a full mjx.forward; M and qfrc_bias are read from
        the data (about 2x the cost of 'kinematics'). None: ``config.refresh``."""
        refresh = config.refresh if refresh is None else refresh
        if refresh not in REFRESH_MODES:
            raise ValueError(f"refresh must be one of {', '.join(REFRESH_MODES)}, got {refresh!r}")
        self.config = config
        self.refresh_mode = refresh
        self.idx = RobotIndex.from_model(mj_model)
        self.tree = _RobotTree.from_model(mj_model, self.idx)
        # Only the 'robot' mode reads it (and only it needs the tree to hold hinge/slide joints alone).
        self.kin = _RobotKinematics.from_model(mj_model, self.idx) if refresh == "robot" else None
        c = config
        self._scale = (np.asarray(c.output_max) - np.asarray(c.output_min)) / (c.input_max - c.input_min)
        self._out_mid = (np.asarray(c.output_max) + np.asarray(c.output_min)) / 2.0
        self._in_mid = (c.input_max + c.input_min) / 2.0
        self._q0 = np.asarray(c.init_qpos, np.float64)
        if self._q0.shape != (7,):
            raise ValueError("init_qpos must have 7 entries")

    # -- reading the robot from (fresh) data ---------------------------------------------------
    def eef_pose(self, data) -> tuple[jax.Array, jax.Array]:
        """eef site position [3] and rotation [3, 3] (as of the data's last kinematics pass)."""
        i = self.idx.site
        return data.site_xpos[i], data.site_xmat[i].reshape(3, 3)

    def jacobian(self, model, data) -> tuple[jax.Array, jax.Array]:
        """eef site Jacobians over the arm dofs: (Jp [3, 7], Jr [3, 7]). Needs fresh cdof/subtree_com."""
        jp, jr = mjx.jac(model, data, data.site_xpos[self.idx.site], self.idx.site_body)
        d = self.idx.arm_dof
        return jp[d].T, jr[d].T

    def dynamics(self, data) -> tuple[jax.Array, jax.Array]:
        """(M [7, 7], qfrc_bias [7]) of the arm at the data's state, per ``refresh_mode``."""
        if self.refresh_mode == "forward":
            return self.mass_matrix(data), data.qfrc_bias[self.idx.arm_dof]
        return self.tree.mass_and_bias(data)

    def mass_matrix(self, data) -> jax.Array:
        """Arm block [7, 7] of the joint-space inertia (incl. armature) from the data's M."""
        mm = _impl_field(data, "M")
        if mm.ndim == 1:  # MuJoCo sparse layout (warp impl; jax impl for sparse models)
            return mm[self.idx.m_index]
        d = self.idx.arm_dof  # dense [nv, nv] (jax impl, dense models)
        return mm[d][:, d]

    # -- API ------------------------------------------------------------------------------------
    def refresh(self, model, data):
        """Fresh eef pose, cdof/subtree_com/cinert (and, in 'forward' mode, M and qfrc_bias) at the
        data's current qpos/qvel: robosuite's ``sim.forward()`` before the controller update. In
        'robot' mode only the robot's bodies, joints, dofs and eef site are refreshed; what belongs to
        the rest of the scene is left as it was (the controller does not read it)."""
        if self.refresh_mode == "forward":
            return mjx.forward(model, data)
        if self.refresh_mode == "robot":
            return self.kin.fresh(model, data)
        return mjx.com_pos(model, mjx.kinematics(model, data))

    def controller_reset(self, data, goal_ori: jax.Array | None = None, q0: jax.Array | None = None
                         ) -> ControllerState:
        """Goal = current eef pose (data must be fresh), gripper current_action = 0, not stale.
        q0: [7] per-world init_qpos (None: config.init_qpos)."""
        pos, rot = self.eef_pose(data)
        if goal_ori is not None:
            rot = jnp.asarray(goal_ori, rot.dtype)
        if q0 is not None:
            q0 = jnp.asarray(q0, pos.dtype)
        return ControllerState(goal_pos=pos, goal_ori=rot, gripper=jnp.zeros(2, pos.dtype),
                               stale=jnp.array(False), q0=q0)

    def reset_config_data(self, model, data, q0: jax.Array | None = None):
        """Refreshed copy of ``data`` with the robot as robosuite's ``reset()`` leaves it: arm at
        q0 (default config.init_qpos), fingers at gripper_init_qpos, robot velocities 0 (other
        bodies untouched; they do not enter the controller)."""
        dt = data.qpos.dtype
        q0 = jnp.asarray(self._q0 if q0 is None else q0, dt)
        qpos = data.qpos.at[self.idx.arm_qpos].set(q0)
        qpos = qpos.at[self.idx.grip_qpos].set(jnp.asarray(self.config.gripper_init_qpos, dt))
        qvel = data.qvel.at[self.idx.arm_dof].set(0.0).at[self.idx.grip_dof].set(0.0)
        return self.refresh(model, data.replace(qpos=qpos, qvel=qvel))

    def libero_reset(self, model, data, q0: jax.Array | None = None) -> ControllerState:
        """Controller state as LIBERO has it after ``env.reset(); env.set_init_state(s)``.

        robosuite builds the controller at reset (robot at init_qpos, zero velocity) and caches
        that state; set_init_state does not touch it. So (measured against LIBERO, spatial task 0):
        * goal_ori = eef rotation at init_qpos, kept by zero-rotation actions (0.056 rad away from
          the init state's hand);
        * in the FIRST control step, the goal position is set from the cached eef position at
          init_qpos (+ delta), and the first substep's torques use the cached J, M, bias, q, qd.
          (``controller.update()`` only refreshes after a ``run_controller``.) Afterwards all fresh.
        ``data`` is the state after set_init_state; only its robot-independent parts are used.
        q0: [7] the robot class's init_qpos (None: config.init_qpos)."""
        ds = self.reset_config_data(model, data, q0)
        st = self.controller_reset(ds, q0=q0)
        return st._replace(stale=jnp.array(bool(self.config.first_step_quirk)))

    def init_goal_ori(self, model, data) -> jax.Array:
        """[3, 3] eef rotation with the robot in its reset configuration."""
        return self.eef_pose(self.reset_config_data(model, data))[1]

    def scale_action(self, action: jax.Array) -> jax.Array:
        """[7] -> [6] clipped and rescaled arm action (delta pos m, delta axis-angle rad)."""
        c = self.config
        a = jnp.clip(action[:6], c.input_min, c.input_max)
        return (a - self._in_mid) * self._scale.astype(a.dtype) + self._out_mid.astype(a.dtype)

    def set_goal(self, state: ControllerState, data, action: jax.Array) -> ControllerState:
        """New goal from the eef pose in (fresh) data and action [7]. Gripper state untouched."""
        delta = self.scale_action(action)
        pos, rot = self.eef_pose(data)
        goal_pos = pos + delta[:3]
        new_ori = axisangle_to_mat(delta[3:6]) @ rot
        keep = jnp.all(delta[3:6] == 0)  # robosuite: goal_ori only updated if some rot input != 0
        goal_ori = jnp.where(keep, state.goal_ori.astype(rot.dtype), new_ori)
        return state._replace(goal_pos=goal_pos, goal_ori=goal_ori)

    def arm_torques(self, model, data, state: ControllerState) -> jax.Array:
        """OSC torques [7] for the arm actuators (clipped to ctrlrange if config.clip_torques).
        ``data`` must be fresh (after ``refresh``)."""
        c = self.config
        pos, rot = self.eef_pose(data)
        jp, jr = self.jacobian(model, data)
        mm, bias = self.dynamics(data)
        q = data.qpos[self.idx.arm_qpos]
        qd = data.qvel[self.idx.arm_dof]

        e_pos = state.goal_pos - pos
        e_ori = orientation_error(state.goal_ori, rot)
        force = c.kp * e_pos - c.kd * (jp @ qd)
        torque = c.kp * e_ori - c.kd * (jr @ qd)

        minv = jnp.linalg.inv(mm)
        jfull = jnp.concatenate([jp, jr], axis=0)  # [6, 7]
        lam_pos = jnp.linalg.pinv(jp @ minv @ jp.T)
        lam_ori = jnp.linalg.pinv(jr @ minv @ jr.T)
        lam_full = jnp.linalg.pinv(jfull @ minv @ jfull.T)
        jbar = minv @ jfull.T @ lam_full  # [7, 6]
        null = jnp.eye(7, dtype=mm.dtype) - jbar @ jfull

        tau = jp.T @ (lam_pos @ force) + jr.T @ (lam_ori @ torque) + bias
        q0 = jnp.asarray(self._q0 if state.q0 is None else state.q0, q.dtype)
        pose = mm @ (c.nullspace_kp * (q0 - q) - c.nullspace_kd * qd)
        tau = tau + null.T @ pose
        if c.clip_torques:
            tau = jnp.clip(tau, self.idx.arm_ctrl_lo, self.idx.arm_ctrl_hi)
        return tau

    def gripper_ctrl(self, state: ControllerState, a6: jax.Array) -> tuple[ControllerState, jax.Array]:
        """One substep of PandaGripper.format_action: returns (state, finger ctrl [2])."""
        sp = self.config.gripper_speed
        # Count in units of `speed` (rounded) so float32 stays on robosuite's float64 grid of 0.01s.
        units = jnp.round(state.gripper / sp) + jnp.array([-1.0, 1.0], state.gripper.dtype) * jnp.sign(a6)
        ca = jnp.clip(units * sp, -1.0, 1.0).astype(state.gripper.dtype)
        lo, hi = self.idx.grip_ctrl_lo, self.idx.grip_ctrl_hi
        ctrl = 0.5 * (hi + lo) + 0.5 * (hi - lo) * ca
        return state._replace(gripper=ca), ctrl

    def _substep(self, model, data, state, action, tau0, use_tau0):
        """One substep: refresh, OSC torques (or ``tau0`` where ``use_tau0``), gripper ramp, mjx.step."""
        d = self.refresh(model, data)
        tau = jnp.where(use_tau0, tau0, self.arm_torques(model, d, state))
        state, gctrl = self.gripper_ctrl(state, action[6])
        ctrl = d.ctrl.at[self.idx.arm_act].set(tau.astype(d.ctrl.dtype))
        ctrl = ctrl.at[self.idx.grip_act].set(gctrl.astype(d.ctrl.dtype))
        d = mjx.step(model, d.replace(ctrl=ctrl))
        return d, state

    def control_step(self, model, data, cstate: ControllerState, action: jax.Array):
        """One 20 Hz control step (config.substeps mjx.steps). action [7] (already validated).

        Returns (data after the last substep, new controller state, obs_data), where obs_data is
        the data right after substep ``config.obs_substep`` (24) — what LIBERO's observables and
        images see: qpos/qvel after 24 substeps, site/body poses of the qpos after 23 (mjx.step
        output carries the kinematics computed at the start of that step, as mj_step does)."""
        n, k = self.config.substeps, self.config.obs_substep
        if not 1 <= k <= n:
            raise ValueError("obs_substep must be in 1..substeps")
        u = self.config.substep_unroll
        if not isinstance(u, int) or u < 1:
            raise ValueError(f"substep_unroll must be a positive int, got {u!r}")
        action = jnp.asarray(action)
        # goal from the eef pose at the start of the step (or robosuite's cached reset pose)
        prev = cstate
        cstate = self.set_goal(prev, self.refresh(model, data), action)
        tau0 = jnp.zeros(7, data.qpos.dtype)
        stale = jnp.asarray(prev.stale)
        if self.config.first_step_quirk:
            ds = self.reset_config_data(model, data, prev.q0)
            goal_s = self.set_goal(prev, ds, action)
            cstate = jax.tree.map(lambda a, b: jnp.where(stale, a, b), goal_s, cstate)
            tau0 = self.arm_torques(model, ds, cstate)
        cstate = cstate._replace(stale=jnp.zeros_like(stale))

        def body(carry, i):
            d, s = carry
            return self._substep(model, d, s, action, tau0, stale & (i == 0)), None

        (data, cstate), _ = jax.lax.scan(body, (data, cstate), jnp.arange(k), unroll=min(u, k))
        obs_data = data
        if n > k:
            (data, cstate), _ = jax.lax.scan(body, (data, cstate), jnp.arange(k, n), unroll=min(u, n - k))
        return data, cstate, obs_data


# ----------------------------------------------------------------------------------------------
# arm M and qfrc_bias from com-based quantities (what mj_crb / mj_comVel / mj_rne compute)
# ----------------------------------------------------------------------------------------------
def _inert_mul(i: jax.Array, v: jax.Array) -> jax.Array:
    """cinert [10] (xx yy zz xy xz yz, m*c [3], m) times motion [6] -> force [6]."""
    return jnp.stack([
        i[0] * v[0] + i[3] * v[1] + i[4] * v[2] - i[8] * v[4] + i[7] * v[5],
        i[3] * v[0] + i[1] * v[1] + i[5] * v[2] + i[8] * v[3] - i[6] * v[5],
        i[4] * v[0] + i[5] * v[1] + i[2] * v[2] - i[7] * v[3] + i[6] * v[4],
        i[8] * v[1] - i[7] * v[2] + i[9] * v[3],
        i[6] * v[2] - i[8] * v[0] + i[9] * v[4],
        i[7] * v[0] - i[6] * v[1] + i[9] * v[5],
    ])


def _cross_motion(v: jax.Array, u: jax.Array) -> jax.Array:
    w, vl = v[:3], v[3:]
    return jnp.concatenate([jnp.cross(w, u[:3]), jnp.cross(w, u[3:]) + jnp.cross(vl, u[:3])])


def _cross_force(v: jax.Array, f: jax.Array) -> jax.Array:
    w, vl = v[:3], v[3:]
    return jnp.concatenate([jnp.cross(w, f[:3]) + jnp.cross(vl, f[3:]), jnp.cross(w, f[3:])])


@dataclasses.dataclass(frozen=True, eq=False)
class _RobotTree:
    """Static tree of the bodies below the arm's first joint (arm links + gripper), as 0/1 matrices."""

    bodies: np.ndarray  # [nb] body ids (topological order, as MuJoCo numbers them)
    dofs: np.ndarray  # [nd] dof ids of those bodies (hinge/slide), in MuJoCo order
    arm_dof: np.ndarray  # [7]
    body_anc_dof: np.ndarray  # [nb, nd] 1 if the dof sits on an ancestor-or-self of the body
    dof_pre: np.ndarray  # [nd, nd] 1 if dof i moves before dof j along the chain (strictly)
    arm_desc: np.ndarray  # [7, nb] 1 if the body is in the subtree of the arm dof's body
    armature: np.ndarray  # [7]
    gravity: np.ndarray  # [3]

    @classmethod
    def from_model(cls, m: mujoco.MjModel, idx: RobotIndex) -> "_RobotTree":
        root = int(m.dof_bodyid[idx.arm_dof[0]])
        par = m.body_parentid
        if m.body_weldid[par[root]] != 0:
            raise ValueError("the arm must hang from a static body")
        inside = [root]
        for b in range(root + 1, m.nbody):
            if int(par[b]) in inside:
                inside.append(b)
        bodies = np.asarray(inside, np.int32)

        def is_anc(a, b):  # body a is an ancestor-or-self of body b
            while b > 0 and b != a:
                b = int(par[b])
            return b == a

        dofs = [j for j in range(m.nv) if int(m.dof_bodyid[j]) in inside]
        ok = (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE))
        if any(int(m.jnt_type[m.dof_jntid[j]]) not in ok for j in dofs):
            raise ValueError("robot subtree may only hold hinge/slide joints")
        db = [int(m.dof_bodyid[j]) for j in dofs]
        nb, nd = len(bodies), len(dofs)
        body_anc_dof = np.array([[is_anc(db[j], b) for j in range(nd)] for b in bodies], np.float32)
        dof_pre = np.array([[(is_anc(db[i], db[j]) and (db[i] != db[j] or i < j)) for j in range(nd)]
                            for i in range(nd)], np.float32)
        arm_body = [int(m.dof_bodyid[j]) for j in idx.arm_dof]
        arm_desc = np.array([[is_anc(ab, b) for b in bodies] for ab in arm_body], np.float32)
        for a in range(6):  # the M assembly assumes a root -> tip chain
            if not is_anc(arm_body[a], arm_body[a + 1]) or arm_body[a] == arm_body[a + 1]:
                raise ValueError("arm joints must form one chain ordered from base to hand")
        del nb
        return cls(bodies, np.asarray(dofs, np.int32), np.asarray(idx.arm_dof, np.int32), body_anc_dof,
                   dof_pre, arm_desc, np.asarray(m.dof_armature[idx.arm_dof], np.float32),
                   np.asarray(m.opt.gravity, np.float32))

    def mass_and_bias(self, data) -> tuple[jax.Array, jax.Array]:
        """Arm (M [7, 7], qfrc_bias [7]) from cdof, cinert and qvel (needs kinematics + com_pos).
        Bodies outside the robot's subtree enter neither. Same algebra as mj_crb / mj_comVel / mj_rne."""
        dt = data.cdof.dtype
        cinert = _impl_field(data, "cinert")[self.bodies]  # [nb, 10]
        cdof = data.cdof[self.dofs]  # [nd, 6]
        qvel = data.qvel[self.dofs]  # [nd]
        arm_cdof = data.cdof[self.arm_dof]  # [7, 6]
        # M_ab = cdof_a . crb_b cdof_b for b at or below a; crb = summed cinert of the subtree.
        arm_desc = jnp.asarray(self.arm_desc, dt)
        crb = arm_desc @ cinert  # [7, 10]
        c = arm_cdof @ jax.vmap(_inert_mul)(crb, arm_cdof).T
        mm = jnp.triu(c) + jnp.triu(c, 1).T + jnp.diag(jnp.asarray(self.armature, dt))
        # RNE with qacc = 0: body velocities, cdof_dot, accelerations (gravity as base acceleration).
        u = cdof * qvel[:, None]  # [nd, 6]
        v_before = jnp.asarray(self.dof_pre, dt).T @ u  # velocity of the chain up to (excl.) each dof
        cdof_dot_qv = jax.vmap(_cross_motion)(v_before, cdof) * qvel[:, None]
        anc = jnp.asarray(self.body_anc_dof, dt)
        cvel = anc @ u  # [nb, 6]
        g_acc = jnp.concatenate([jnp.zeros(3, dt), -jnp.asarray(self.gravity, dt)])
        cacc = g_acc + anc @ cdof_dot_qv
        frc = jax.vmap(_inert_mul)(cinert, cacc) + jax.vmap(_cross_force)(
            cvel, jax.vmap(_inert_mul)(cinert, cvel))  # [nb, 6]
        bias = jnp.sum(arm_cdof * (arm_desc @ frc), axis=1)
        return mm, bias


def _quat_to_mat_tensor() -> np.ndarray:
    """[3, 3, 4, 4] constant T with R(q)_ab = sum_jk T_abjk q_j q_k for a unit (w, x, y, z) quaternion
    (mju_quat2Mat as one contraction: fewer, larger ops than component formulas under vmap)."""
    t = np.zeros((3, 3, 4, 4))
    w, x, y, z = range(4)

    def add(a, b, j, k, v):
        t[a, b, j, k] += v

    for a, (p, q) in enumerate(((y, z), (x, z), (x, y))):  # diagonal: 1 - 2(p^2 + q^2) = w2+x2+y2+z2 - 2(..)
        for j in range(4):
            add(a, a, j, j, 1.0)
        add(a, a, p, p, -2.0)
        add(a, a, q, q, -2.0)
    for (a, b, u, v, ww, sg) in ((0, 1, x, y, z, -1), (1, 0, x, y, z, 1), (0, 2, x, z, y, 1), (2, 0, x, z, y, -1),
                                 (1, 2, y, z, x, -1), (2, 1, y, z, x, 1)):
        add(a, b, u, v, 2.0)  # 2(uv -+ w ww)
        add(a, b, w, ww, 2.0 * sg)
    return t


_QUAT_TO_MAT = _quat_to_mat_tensor()


def _quat_to_mat(q: jax.Array) -> jax.Array:
    """[..., 4] unit (w, x, y, z) quaternions -> [..., 3, 3] rotations."""
    return jnp.einsum("abjk,...j,...k->...ab", jnp.asarray(_QUAT_TO_MAT, q.dtype), q, q)


def _mm(a: jax.Array, b: jax.Array) -> jax.Array:
    """[3, 3] @ [3, 3] as three elementwise products and sums: no dot and no reduction, so XLA
    fuses the robot's whole chain of them into few kernels (a dot of 3x3 matrices stays a kernel
    of its own on a GPU)."""
    return a[:, 0:1] * b[0:1, :] + a[:, 1:2] * b[1:2, :] + a[:, 2:3] * b[2:3, :]


def _mv(a: jax.Array, v: jax.Array) -> jax.Array:
    """[3, 3] @ [3] (see ``_mm``)."""
    return a[:, 0] * v[0] + a[:, 1] * v[1] + a[:, 2] * v[2]


def _skew_np(v) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


@dataclasses.dataclass(frozen=True, eq=False)
class _RobotKinematics:
    """The robot's own forward kinematics and com quantities, in JAX (refresh mode 'robot').

    The controller reads only the robot: the eef site's pose, ``cdof`` of the robot's dofs,
    ``cinert`` of its bodies and the ``subtree_com`` of its root body. All of them depend only on
    the bodies of the robot's kinematic tree (the bodies whose root is the robot's root: the
    mount, base, links, hand and fingers) and their 9 joints, so they are computed here over those
    ~20 bodies, with MuJoCo's algebra (mj_kinematics, mj_comPos), instead of running MJX-warp's
    kinematics and com_pos over the whole scene: those are two of the three FFI calls of every
    substep, and most of a control step's host time goes to such calls (bench/NOTES.md §8).
    The rest of the data is left as it was; ``mjx.step`` recomputes all of it from qpos/qvel.
    """

    bodies: tuple[int, ...]  # the root's subtree, in MuJoCo's (topological) order
    parent: tuple[int, ...]  # parent body id of each (the world, 0, for the root)
    joints: tuple[tuple[tuple[int, int, int], ...], ...]  # per body: (joint id, type, qpos adr)
    dofs: np.ndarray  # [nd] dof ids of the subtree's joints
    dof_jnt: np.ndarray  # [nd] their joint ids
    dof_slide: np.ndarray  # [nd] bool: slide (else hinge)
    root: int
    site: int
    site_body: int
    jnt_pos: np.ndarray  # [njnt, 3]
    jnt_axis: np.ndarray  # [njnt, 3]
    qpos0: np.ndarray  # [nq]
    body_ipos: np.ndarray  # [nbody, 3]
    body_iquat: np.ndarray  # [nbody, 4]
    body_mass: np.ndarray  # [nbody]
    body_inertia: np.ndarray  # [nbody, 3]
    subtree_mass: float
    site_pos: np.ndarray  # [3]
    site_quat: np.ndarray  # [4]

    @classmethod
    def from_model(cls, m: mujoco.MjModel, idx: RobotIndex) -> "_RobotKinematics":
        root = int(m.body_rootid[idx.site_body])
        if root == 0:
            raise ValueError("the eef site must be on a body below the world")
        bodies = [b for b in range(m.nbody) if int(m.body_rootid[b]) == root]
        hinge, slide = int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE)
        joints, dofs = [], []
        for b in bodies:
            if int(m.body_mocapid[b]) >= 0:
                raise ValueError(f"robot body {b} is a mocap body")
            js = []
            for j in range(int(m.body_jntadr[b]), int(m.body_jntadr[b]) + int(m.body_jntnum[b])):
                t = int(m.jnt_type[j])
                if t not in (hinge, slide):
                    raise ValueError("the robot's tree may only hold hinge and slide joints")
                js.append((j, t, int(m.jnt_qposadr[j])))
                dofs.append(int(m.jnt_dofadr[j]))
            joints.append(tuple(js))
        dofs = np.asarray(dofs, np.int32)
        dof_jnt = np.asarray(m.dof_jntid[dofs], np.int32)
        f32 = lambda a: np.asarray(a, np.float32)  # noqa: E731
        return cls(tuple(bodies), tuple(int(m.body_parentid[b]) for b in bodies), tuple(joints), dofs,
                   dof_jnt, np.asarray(m.jnt_type[dof_jnt] == slide), root, idx.site, idx.site_body,
                   f32(m.jnt_pos), f32(m.jnt_axis), f32(m.qpos0), f32(m.body_ipos), f32(m.body_iquat),
                   f32(m.body_mass), f32(m.body_inertia), float(m.body_subtreemass[root]),
                   f32(m.site_pos[idx.site]), f32(m.site_quat[idx.site]))

    def fresh(self, model, data):
        """``data`` with what the controller reads of the robot refreshed at its qpos: site_xpos /
        site_xmat of the eef site, subtree_com of the robot's root, cdof of its dofs and cinert of
        its bodies (the other fields, the robot's xpos and xmat among them, are left as they were).
        Per world (vmap for batches); ``model.body_pos`` / ``body_quat`` may be per world (the
        fixture placement). Rotations are chained as matrices (MuJoCo chains quaternions and
        normalizes them): the two agree to float32 rounding."""
        dt = data.qpos.dtype
        c = lambda a: jnp.asarray(a, dt)  # noqa: E731
        bs = np.asarray(self.bodies)
        qpos = data.qpos
        # body frames in the parent's, from the (maybe per-world) model
        local_rot = _quat_to_mat(model.body_quat[bs].astype(dt))  # [nb, 3, 3]
        local_pos = model.body_pos[bs].astype(dt)  # [nb, 3]
        eye = np.eye(3)
        pos_of, rot_of = {0: jnp.zeros(3, dt)}, {0: jnp.eye(3, dtype=dt)}
        anchor, axis = {}, {}
        for i, (b, p, js) in enumerate(zip(self.bodies, self.parent, self.joints)):
            rot = _mm(rot_of[p], local_rot[i])
            pos = pos_of[p] + _mv(rot_of[p], local_pos[i])
            for j, t, a in js:
                ax = _mv(rot, c(self.jnt_axis[j]))
                an = pos + _mv(rot, c(self.jnt_pos[j]))
                angle = qpos[a] - self.qpos0[a]
                if t == int(mujoco.mjtJoint.mjJNT_SLIDE):
                    pos = pos + ax * angle
                else:  # rotation about the joint axis through the anchor (Rodrigues, constant axis)
                    k = _skew_np(self.jnt_axis[j])
                    rot = _mm(rot, c(eye) + jnp.sin(angle) * c(k) + (1.0 - jnp.cos(angle)) * c(k @ k))
                    pos = an - _mv(rot, c(self.jnt_pos[j]))
                anchor[j], axis[j] = an, ax
            pos_of[b], rot_of[b] = pos, rot
        xpos = jnp.stack([pos_of[b] for b in self.bodies])  # [nb, 3]
        xmat = jnp.stack([rot_of[b] for b in self.bodies])  # [nb, 3, 3]
        ipos = xpos + jnp.sum(xmat * c(self.body_ipos[bs])[:, None, :], axis=2)
        imat = jnp.sum(xmat[:, :, :, None] * c(_quat_to_mat(jnp.asarray(self.body_iquat[bs])))[:, None, :, :], axis=2)
        mass = c(self.body_mass[bs])
        com = jnp.sum(ipos * mass[:, None], axis=0) / self.subtree_mass
        # cinert about the root's subtree com, in world axes (mju_inertCom)
        dif = ipos - com
        full = (jnp.einsum("bij,bj,bkj->bik", imat, c(self.body_inertia[bs]), imat)
                + mass[:, None, None] * (jnp.sum(dif * dif, axis=1)[:, None, None] * c(eye)
                                         - dif[:, :, None] * dif[:, None, :]))
        cinert = jnp.concatenate([full[:, [0, 1, 2, 0, 0, 1], [0, 1, 2, 1, 2, 2]], mass[:, None] * dif,
                                  mass[:, None]], axis=1)
        ax = jnp.stack([axis[int(j)] for j in self.dof_jnt])
        an = jnp.stack([anchor[int(j)] for j in self.dof_jnt])
        slide = jnp.asarray(self.dof_slide)[:, None]
        cdof = jnp.concatenate([jnp.where(slide, 0.0, ax), jnp.where(slide, ax, jnp.cross(ax, com - an))], axis=1)
        # the eef site (mj_local2Global)
        sb = self.site_body
        site_pos = pos_of[sb] + _mv(rot_of[sb], c(self.site_pos))
        site_mat = _mm(rot_of[sb], c(_quat_to_mat(jnp.asarray(self.site_quat))))
        impl = data._impl.replace(cinert=data._impl.cinert.at[bs].set(cinert.astype(data._impl.cinert.dtype)))
        return data.replace(
            site_xpos=data.site_xpos.at[self.site].set(site_pos),
            site_xmat=data.site_xmat.at[self.site].set(site_mat.reshape(data.site_xmat.shape[1:])),
            subtree_com=data.subtree_com.at[self.root].set(com),
            cdof=data.cdof.at[self.dofs].set(cdof), _impl=impl)


def _impl_field(data, name: str):
    impl = getattr(data, "_impl", None)
    if impl is not None and hasattr(impl, name):
        return getattr(impl, name)
    return getattr(data, name)


def validate_action(action: Any, batch_shape: Sequence[int] | None = None) -> np.ndarray:
    """Python-side check (outside jit): returns float32 array [..., 7]; raises ValueError on a wrong
    shape (last axis must be 7; leading axes must equal ``batch_shape`` if given) or non-finite values."""
    try:
        a = np.asarray(action, dtype=np.float32)
    except (TypeError, ValueError) as e:
        raise ValueError(f"action is not numeric: {e}") from None
    if a.ndim == 0 or a.shape[-1] != ACTION_DIM:
        raise ValueError(f"action must have shape [..., {ACTION_DIM}], got {a.shape}")
    if batch_shape is not None and tuple(a.shape[:-1]) != tuple(batch_shape):
        raise ValueError(f"action batch shape {a.shape[:-1]} != expected {tuple(batch_shape)}")
    if not np.all(np.isfinite(a)):
        raise ValueError("action contains NaN or inf")
    return a

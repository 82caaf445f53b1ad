"""Batched, pure LIBERO environments on MJX (``impl="warp"``).

    env = mjx_envs.make("libero_object", task=0, num_worlds=N, image_size=224, render=True)
    state, obs = env.reset(jax.random.PRNGKey(0), init_ids)      # init_ids: [N] ints in [0, 50)
    state, obs = env.step(state, actions)                         # actions: [N, 7] in [-1, 1]

``env.reset`` / ``env.step`` are thin Python wrappers (argument checks, then one jitted call).
The pure cores ``env.reset_fn(params, rng, init_ids)`` and ``env.step_fn(params, state, actions)``
(``params = env.params``) are jittable; ``jax.jit(env.step_fn)`` is what ``env.step`` runs.

Physics as in LIBERO (docs/LIBERO.md §2): dt 0.002 s, 25 ``mjx.step`` substeps per 20 Hz control
step, robosuite's OSC_POSE + Panda gripper ramp (``mjx_envs.control``), elliptic cones, Newton.

Worlds and MJX-warp buffers
    One MJX ``Data`` holds all N worlds. It is created by ``jax.vmap`` over ``Data.replace`` on a
    single-world template from ``mjx.put_data`` (stacking Data with ``jax.tree.map`` is wrong: the
    contact buffer ``_impl.contact__*`` and a few counters are shared by all worlds and are not
    vmapped; see ``mujoco.mjx.warp.types.DATA_NON_VMAP``). Merging worlds uses ``Data.where``.
    Contact buffer: ``naconmax = num_worlds * naconmax_per_world`` (MJX-warp's ``naconmax`` counts
    all worlds); constraint rows ``njmax`` are per world. Defaults 512 contacts and 2048 rows per
    world cover LIBERO's C peaks (228 contacts / 693 rows in 500 substeps, LIBERO.md §7; 260
    contacts in the interpenetrating reference states) with 2x / 3x headroom; LIBERO.md §7 verified
    that warp matches C to 5e-7 in qpos with 512/2048.
    CCD slots ``naccdmax = num_worlds * naccdmax_per_world`` (default: as many as contacts, MJX-warp's
    default): the GJK/EPA and multi-contact scratch buffers of the convex narrowphase are sized by it,
    about 11.5 KB per slot in the LIBERO scenes (35 CCD iterations, mesh polygons of up to 66
    vertices), so at 4,096 worlds x 320 they take 15 GB per CUDA graph that captures them: the
    4,096- and 2,048-world env rows ran out of the H100's memory there (2026-12-21), 1,536 did not.
    A slot is taken per candidate geom pair of a convex type (mesh, cylinder, box) in the broadphase,
    counted over all worlds; LIBERO's task-0 scenes had at most 56 candidate pairs of any type per
    world under smooth random actions (CPU, 4 worlds, 40 steps; ``Data._impl.ncollision``). Too few
    slots raise MJX-warp's CCD overflow bit, which fails the world (below), never silently.

Fixture placement per world
    MJX-warp supports per-world model fields: ``body_pos`` / ``body_quat`` are passed batched
    through ``jax.vmap`` (``mx.replace(body_pos=bp, body_quat=bq)`` inside the vmapped function).
    Caveat handled here: MJX-warp computes the poses of world-welded ("static") geoms once in
    ``put_data`` and its kinematics never updates them (``smooth._geom_local_to_global``), so a
    moved fixture's body frame follows ``body_pos`` but its geoms would stay at the default pose
    (and the drawers, which do move, would collide with the stale cabinet: 60-72 spurious contacts
    in libero_spatial). ``reset`` therefore writes those geoms' ``geom_xpos/geom_xmat`` from the
    fresh body poses and runs ``mjx.forward`` again; they then persist in the Data.
    ``reset`` samples every fixture's pose from its LIBERO region (uniform range, uniform xy, uniform
    yaw; same distribution as LIBERO's ``MultiRegionRandomSampler``, not its random stream) with
    the world's key, and keeps them in ``State.body_pos/body_quat`` [N, nbody, 3/4]. Pass
    ``fixture_poses`` to ``reset`` to use given poses instead (e.g. LIBERO's seed-0 placement).

Observations (dict of arrays, leading axis N), as LIBERO/robosuite gives them
    ``agentview_image``, ``robot0_eye_in_hand_image``: uint8 [N, H, W, 3], rendered in batch with
        ``mjx.render`` (geom groups 1 and 2, i.e. robosuite's visual geoms; BVH refit first).
        **Orientation is robosuite's** (``IMAGE_CONVENTION="opengl"``): row 0 is the BOTTOM of the
        picture, i.e. vertically flipped with respect to ``mujoco.Renderer``; ``img[:, ::-1]`` is
        upright. (openpi additionally rotates by 180 degrees: ``img[:, ::-1, ::-1]``.)
    ``robot0_eef_pos`` [N, 3]: world position of site ``gripper0_grip_site``.
    ``robot0_eef_quat`` [N, 4]: **xyzw** orientation of body ``robot0_right_hand``.
    ``robot0_gripper_qpos`` [N, 2], ``robot0_joint_pos`` [N, 7].
    ``proprio`` [N, 8]: eef pos + axis-angle(eef quat) + gripper qpos (openpi's LIBERO state).
    After ``step`` all of them are sampled after substep 24 of 25 (``control_step``'s obs data),
    like robosuite; after ``reset`` they are those of the freshly loaded init state.
    ``render=False`` leaves the two image keys out.

Episode bookkeeping in :class:`State` (all [N])
    ``goal``: the goal predicate holds after this step (evaluated on the data after substep 25,
    i.e. body poses and contacts of the qpos after substep 24, as robosuite's ``_check_success``).
    ``success``: the goal held at some step of the episode (sticky).
    ``failed``: qpos/qvel went non-finite, or MJX-warp flagged a buffer overflow (contacts,
    constraint rows, CCD; ``d._impl.overflow`` bits, sticky within a Data); the failing step is
    discarded (the world keeps its last good state and observations come from it).
    The contact buffer is shared by all worlds, so a contact overflow flags every world.
    ``done``: success or failed or ``step >= horizon`` (default horizon: the suite's max steps +
    10 wait steps, LIBERO.md §3/§12). Worlds that are done are frozen (``freeze_done=True``): their
    data, controller and step count stop changing, as if the episode had ended; their
    observations then come from the frozen end-of-step data (2 substeps later than the last
    regular observation, then constant).

Several tasks in one env
    ``make(suite, task=[...])`` puts tasks whose ported scenes are identical (``scene_signature``;
    the ten tasks of libero_spatial share one scene, as do those of libero_goal, and libero_10's
    tasks 0 and 1) into one env: one
    MJX model, one compilation, one render context, and each world runs its own task
    (``State.task_index``: its init-state rows, its goal predicates, ``env.instructions(state)``).
    A world of such an env evolves as the same world of its task's own env. Layout shifts need equal
    placement groups (libero_goal's agree; libero_spatial's differ where the bowl starts on another
    object).

Perturbations (LIBERO-Plus's axes, ``mjx_envs.perturb``)
    ``reset(..., perturb=P)`` takes a per-world :class:`~mjx_envs.perturb.Perturbation` and keeps it in
    ``State.perturb``: robot-init offsets, layout shifts and placed distractors act in ``reset_fn``
    (distractor slots that are off are pinned at their parked pose after every step); the agentview pose
    (``cam_xpos/cam_xmat``), the lights (per-world ``light_*`` model fields and ``light_xpos/xdir``)
    and the background materials (``mat_texid/mat_rgba``) act in ``render``; the sensor noise
    (``mjx_envs.corruptions``) is applied to the agentview image in ``observe`` with a key per
    world and step. A nominal perturbation (the default) reproduces the unperturbed env exactly.

Rendering: the MJX-warp ray tracer, one context for all N worlds (``nworld`` is fixed at
``make``), on a model copy whose sRGB textures are pre-decoded to linear, as MuJoCo's OpenGL
renderer effectively shows them (:func:`srgb_textures_to_linear`). No anti-aliasing, no shadows
(LIBERO's lights cast none), Phong shading per pixel. A stove's burner (a red disc LIBERO shows while
the stove is on) is drawn through a twin geom of its site, per world: the images of a step show it as
the previous step left it, as LIBERO toggles it after the substeps (:meth:`LiberoEnv.state_sites_shown`).
``env.reset``/``env.step`` run the physics and the cameras as two jitted calls (the physics one
executable whether or not a step renders, so ``step(..., render=False)`` costs no second physics
compilation); the pure ``reset_fn``/``step_fn`` give the same, fused.

Verified against the real LIBERO (tests/test_env.py, tests/test_predicates.py; CPU, 2026-12-13):
predicates 309/309 recorded states of all 40 tasks; libero_object task 0 replay of the recorded
random rollout (70 steps): eef error max 0.23 mm, scripted grasp (90 steps): 0.015 mm with the
same lift; images after the 10 waits at 128x128: PSNR 23.0 (agentview) / 21.6 (eye in hand) dB.
Other suites' task 0 (random rollout, LIBERO's seed-0 fixture poses via ``fixture_poses``):
libero_goal 0.024 mm, 20.7 / 22.5 dB; libero_10 4.9 mm, 21.6 / 18.5 dB; libero_spatial 16.5 mm
(the finger strikes the ramekin at step 47; MJX-warp's mesh contacts differ from C's there and the
runs diverge), 21.4 / 22.2 dB.

Limitations: the images differ from LIBERO's OpenGL ones by shading and texture filtering (PSNR in
tests/test_env.py).
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
from typing import Any, Callable, Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from mujoco import mjx
from mujoco.mjx._src import math as mjx_math

from mjx_envs import perturb as _perturb
from mjx_envs.control import ControllerState, OSCConfig, OSCController, validate_action
from mjx_envs.predicates import GoalPredicates, compile_goal
from mjx_envs.scene import POLICY_CAMERAS, PortSettings, build_scene, fixture_placement_arrays, task_scene
from mjx_envs.tasks import MAX_STEPS, get_task

__all__ = ["LiberoEnv", "State", "EnvParams", "make", "scene_signature", "EpisodeProtocol", "run_episode",
           "release_warp_graphs", "effective_warp_graph_mode",
           "quat2axisangle", "NACONMAX_PER_WORLD", "NJMAX_PER_WORLD", "NUM_WAIT_STEPS", "WAIT_ACTION", "srgb_textures_to_linear"]

NACONMAX_PER_WORLD = 512
# how MJX-warp runs its kernels inside a jitted step (mujoco.mjx.warp.types.GraphMode; the env's
# warp_graph_mode; None: effective_warp_graph_mode, i.e. DEFAULT_GPU_WARP_GRAPH_MODE on a GPU and
# MJX's default, JAX, on the CPU): WARP captures a CUDA graph per call site and buffer addresses and
# replays it; NONE launches every kernel on each call (slower, but
# Warp's per-kernel timing sees them: bench/step_profile.py); the STAGED modes capture once with
# staging buffers; JAX leaves the capture to XLA (MJX-warp's tests call it incompatible on a GPU).
WARP_GRAPH_MODES = ("WARP", "NONE", "WARP_STAGED", "WARP_STAGED_EX", "JAX")
# the env's mode on a GPU when none is given. WARP re-captures the graphs of the call sites whose
# buffers move between steps (9 a control step) and keeps up to 32 per callable with their scratch;
# WARP_STAGED captured 7 graphs in all and replayed them (2026-12-25, H100, libero_spatial task 0,
# 500 worlds, one run: 259 ms a step against WARP's 299 with both cameras every step, 134 against 182
# with the cameras once per 5 steps), and libero_10's env then ran after libero_spatial's in one
# process without running out of memory (bench/NOTES.md, section 6). On the CPU: MJX's default.
# Safe only while every model field a world varies is one MJX-warp stages on each call (an input it
# does not name is copied once, at capture): PER_WORLD_MODEL_FIELDS, checked against MJX-warp's
# lists by test_every_per_world_model_field_is_staged_on_each_call.
DEFAULT_GPU_WARP_GRAPH_MODE = "WARP_STAGED"
# the model fields the env gives each world its own values of (fixture placement in the physics;
# state-site twins, lights and background materials in the cameras)
PER_WORLD_MODEL_FIELDS = ("body_pos", "body_quat", "geom_rgba", "light_diffuse", "light_ambient", "light_specular",
                          "light_castshadow", "mat_texid", "mat_rgba")
NJMAX_PER_WORLD = 2048
NUM_WAIT_STEPS = 10
WAIT_ACTION = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0)
EEF_BODY = "robot0_right_hand"
# MuJoCo-warp OverflowType bits that mean dropped contacts / constraint rows: NEFC, NJMAX_NNZ,
# BROADPHASE, NARROWPHASE, CCD, HFIELD. Not failures: solver ITERATIONS / LS_ITERATIONS limits and
# EPA_HORIZON (a less precise contact, not a lost one).
_OVERFLOW_MASK = (1 << 0) | (1 << 1) | (1 << 2) | (1 << 3) | (1 << 4) | (1 << 5)


def effective_warp_graph_mode(given: str | None = None) -> str | None:
    """The MJX-warp graph mode an env made with ``warp_graph_mode=given`` runs with: ``given``, else
    :data:`DEFAULT_GPU_WARP_GRAPH_MODE` on a GPU, else None (MJX's own default, JAX on the CPU)."""
    if given is None and jax.default_backend() == "gpu":
        return DEFAULT_GPU_WARP_GRAPH_MODE
    return given


def _graph_mode(name: str):
    from mujoco.mjx.warp import types as mjxw_types

    return getattr(mjxw_types.GraphMode, name)


@struct.dataclass
class State:
    """Batched env state (a pytree; leading axis N = num_worlds on every leaf except the MJX
    Data's shared contact buffer).

    data: mjx.Data of all worlds (after the last substep).  ctrl: ControllerState [N, ...].
    body_pos [N, nbody, 3], body_quat [N, nbody, 4]: per-world model poses (fixture placement).
    step [N] int32: env steps taken.  goal, success, done, failed [N] bool (module docstring).
    init_id [N] int32: the LIBERO init-state row (of the world's task).  rng [N, 2] uint32: per-world
    PRNG keys.  perturb: the worlds' :class:`mjx_envs.perturb.Perturbation` (nominal unless given to
    reset).  task_index [N] int32: the world's task as an index into ``env.task_ids`` (0 in a
    one-task env).
    """

    data: Any
    ctrl: ControllerState
    body_pos: jax.Array
    body_quat: jax.Array
    step: jax.Array
    goal: jax.Array
    success: jax.Array
    done: jax.Array
    failed: jax.Array
    init_id: jax.Array
    rng: jax.Array
    perturb: _perturb.Perturbation
    task_index: jax.Array


@struct.dataclass
class EnvParams:
    """Device arrays the pure cores need (passed as jit arguments, not baked in as constants).

    mx: MJX model.  template: single-world mjx.Data (buffers sized for all worlds).
    init_qpos [R, nq], init_qvel [R, nv], init_time [R]: LIBERO init states of all the env's tasks,
    task after task (task k's rows start at ``env.init_offsets[k]``).
    """

    mx: Any
    template: Any
    init_qpos: jax.Array
    init_qvel: jax.Array
    init_time: jax.Array


def quat2axisangle(q: jax.Array) -> jax.Array:
    """xyzw quaternion [..., 4] -> axis-angle [..., 3] (robosuite/openpi ``quat2axisangle``:
    w clipped to [-1, 1]; zero vector when sin(angle/2) ~ 0)."""
    w = jnp.clip(q[..., 3], -1.0, 1.0)
    den = jnp.sqrt(jnp.maximum(1.0 - w * w, 0.0))
    small = den < 1e-6  # openpi: math.isclose(den, 0.0) (abs_tol 0): zeros
    scale = jnp.where(small, 0.0, 2.0 * jnp.arccos(w) / jnp.where(small, 1.0, den))
    return q[..., :3] * scale[..., None]


def srgb_textures_to_linear(m: mujoco.MjModel) -> mujoco.MjModel:
    """Copy of ``m`` whose sRGB-tagged textures (``tex_colorspace == mjCOLORSPACE_SRGB``) hold
    linear values (IEC 61966-2-1 decode), for the MJX-warp render context only.

    MuJoCo's OpenGL renderer (what robosuite/LIBERO images come from) uploads such textures as
    GL_SRGB8 (decoded to linear when sampled) and writes a non-sRGB framebuffer, so they appear
    darker; the warp ray tracer samples the stored bytes as they are. Decoding them here matches
    the reference: agentview PSNR 15.2 -> 23.0 dB (libero_object task 0, 128x128).
    Physics is unaffected (the env's MJX model is not this copy)."""
    out = copy.deepcopy(m)
    srgb = int(mujoco.mjtColorSpace.mjCOLORSPACE_SRGB)
    for i in range(out.ntex):
        if int(out.tex_colorspace[i]) != srgb:
            continue
        a = int(out.tex_adr[i])
        n = int(out.tex_width[i]) * int(out.tex_height[i]) * int(out.tex_nchannel[i])
        x = out.tex_data[a:a + n].astype(np.float64) / 255.0
        if int(out.tex_nchannel[i]) == 4:  # keep alpha linear
            rgb = x.reshape(-1, 4)[:, :3]
        else:
            rgb = x
        lin = np.where(rgb <= 0.04045, rgb / 12.92, ((rgb + 0.055) / 1.055) ** 2.4)
        if int(out.tex_nchannel[i]) == 4:
            x = x.reshape(-1, 4)
            x[:, :3] = lin
            x = x.reshape(-1)
        else:
            x = lin
        out.tex_data[a:a + n] = np.round(x * 255.0).astype(np.uint8)
    return out


def _static_fixture_geoms(m: mujoco.MjModel, roots) -> np.ndarray:
    """Ids of world-welded (static, non-mocap) geoms in the subtrees of the fixture root bodies."""
    roots = set(int(r) for r in roots)
    inside = np.zeros(m.nbody, bool)
    for b in range(1, m.nbody):
        inside[b] = b in roots or inside[m.body_parentid[b]]
    static = (m.body_weldid == 0) & (m.body_mocapid[m.body_rootid] == -1)
    return np.nonzero(inside[m.geom_bodyid] & static[m.geom_bodyid])[0].astype(np.int32)


def _state_site_geoms(m: mujoco.MjModel, infos) -> list[tuple[int, Any, tuple]]:
    """Per ``state_sites`` entry of any of an env's task infos (once; a union scene's tasks may lack
    the stove whose burner another shows): (twin geom id, the compiled joint atom that shows it,
    the site's rgba shown at alpha 1). ValueError if the model lacks a twin (a model not loaded by
    mjx_envs.scene)."""
    from mjx_envs.predicates import joint_atom
    from mjx_envs.scene import STATE_GEOM_SUFFIX

    fixtures = {o.name: o for info in infos for o in info.fixtures + info.objects}
    out = []
    for fixture, pred, site in dict.fromkeys(e for info in infos for e in info.state_sites):
        g = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, site + STATE_GEOM_SUFFIX)
        if g < 0:
            raise ValueError(f"model has no geom {site + STATE_GEOM_SUFFIX!r} (the render twin of state site "
                             f"{site!r}); load scenes with mjx_envs.scene")
        obj = fixtures[fixture]
        atom = joint_atom(m, (pred, fixture), obj.category, obj.joints)
        rgba = tuple(float(x) for x in m.geom_rgba[g, :3]) + (1.0,)
        out.append((int(g), atom, rgba))
    return out


def _quat_yaw(a: jax.Array) -> jax.Array:
    return jnp.stack([jnp.cos(a / 2), jnp.zeros_like(a), jnp.zeros_like(a), jnp.sin(a / 2)], -1)


def scene_signature(m: mujoco.MjModel, info) -> dict[str, str]:
    """{part: digest} of everything a :class:`LiberoEnv` takes from a ported scene besides the task's
    goal, init states and instruction: every array of the MjModel (geometry, masses, textures,
    names, ...), its options, and the scene facts the env reads (robot, objects and fixtures, fixture
    samplers, LIBERO state layout, state sites, distractor slots). Tasks whose signatures are equal
    can share one env (``make(suite, task=[...])``)."""
    import hashlib

    def digest(*parts) -> str:
        h = hashlib.sha256()
        for x in parts:
            if isinstance(x, np.ndarray):
                h.update(str((x.dtype.str, x.shape)).encode())
                h.update(np.ascontiguousarray(x).tobytes())
            else:
                h.update(repr(x).encode())
        return h.hexdigest()[:16]

    out = {}
    for name in sorted(dir(m)):
        if name.startswith("_"):
            continue
        try:
            v = getattr(m, name)
        except Exception:  # properties that raise for this model
            continue
        if isinstance(v, np.ndarray):
            out[f"model.{name}"] = digest(v)
    opt = m.opt
    out["model.opt"] = digest(*[getattr(opt, k) for k in sorted(dir(opt)) if not k.startswith("_")
                                and isinstance(getattr(opt, k), (int, float, np.ndarray))])
    fix = fixture_placement_arrays(m, info)
    for k in ("robot", "objects", "fixtures", "joint_names", "state_sites", "distractors", "distractor_park",
              "cameras", "policy_cameras", "parked"):
        out[f"info.{k}"] = digest(getattr(info, k))
    out["info.state_layout"] = digest(np.asarray(info.qpos_from_libero), np.asarray(info.qvel_from_libero))
    out["info.fixture_placements"] = digest(*[np.asarray(fix[k]) for k in sorted(fix)])
    return out


# Parts of a scene signature that may differ between the tasks of one env: a union scene's tasks
# (scene.build_union_scene) hold other objects and fixtures of the one model (a stove's burner
# site is then one task's), map their init states onto it their own way and park the rest; in a
# union scene of several arenas their robots stand on other mounts (the model carries one).
PER_TASK_PARTS = ("info.objects", "info.fixtures", "info.state_sites", "info.state_layout", "info.parked",
                  "info.distractors", "info.distractor_park", "info.fixture_placements", "info.robot")


def _stack_fixture_placements(m: mujoco.MjModel, infos, task_ids) -> dict:
    """The fixture samplers of an env's tasks (:func:`mjx_envs.scene.fixture_placement_arrays` per
    task, stacked): body_id [F], ranges [T, F, R, 4], n_ranges [T, F], z [T, F], yaw [T, F, 2],
    the poses of each task's own scene nominal_pos [T, F, 3] / nominal_quat [T, F, 4] (centre of the
    first range, mid yaw, as the port places them), per_task: whether the tasks' samplers differ.
    The tasks must re-place the same fixture bodies."""
    from mjx_envs.scene import fixture_nominal_pose

    r = max([len(p.ranges) for it in infos for p in it.fixture_placements] + [1])
    per = [fixture_placement_arrays(m, it, num_ranges=r) for it in infos]
    for t, f in zip(task_ids[1:], per[1:]):
        if not np.array_equal(f["body_id"], per[0]["body_id"]):
            raise ValueError(f"tasks {task_ids[0]} and {t} re-place different fixture bodies "
                             f"({per[0]['body_id'].tolist()} vs {f['body_id'].tolist()}): they cannot share an env")
    nf = len(per[0]["body_id"])
    out = {"body_id": per[0]["body_id"]}
    for k, shape in (("ranges", (nf, r, 4)), ("n_ranges", (nf,)), ("z", (nf,)), ("yaw", (nf, 2))):
        out[k] = np.stack([np.asarray(f[k]).reshape(shape) for f in per])
    poses = [[fixture_nominal_pose(p) for p in it.fixture_placements] for it in infos]
    out["nominal_pos"] = np.array([[pq[0] for pq in ps] for ps in poses]).reshape(len(per), nf, 3)
    out["nominal_quat"] = np.array([[pq[1] for pq in ps] for ps in poses]).reshape(len(per), nf, 4)
    # per-task poses where the tasks' samplers differ, or where a task's nominal poses are not the
    # model's (a union scene of several arenas: the model's are the first task's arena and robot base)
    ids = out["body_id"]
    out["per_task"] = (any(not all(np.array_equal(f[k], per[0][k]) for k in ("ranges", "n_ranges", "z", "yaw"))
                           for f in per[1:])
                       or not np.allclose(out["nominal_pos"], m.body_pos[ids][None], atol=1e-9)
                       or not np.allclose(out["nominal_quat"], m.body_quat[ids][None], atol=1e-9))
    return out


def env_slots(infos) -> tuple[tuple, tuple]:
    """(slots, parked poses) of an env's distractor slots: every slot of its tasks' infos, once, in
    order of appearance. The tasks of a union scene with slots each use DISTRACTOR_SLOTS of the
    model's (their own stand-in categories); a world keeps the slots its episode does not place parked."""
    slots, park = {}, {}
    for it in infos:
        for o, pose in zip(it.distractors, it.distractor_park):
            if o.free_joint in park and tuple(park[o.free_joint]) != tuple(pose):
                raise ValueError(f"distractor slot {o.name} has two parked poses in one env")
            slots.setdefault(o.free_joint, o)
            park.setdefault(o.free_joint, tuple(pose))
    cats = [o.category for o in slots.values()]
    if len(set(cats)) != len(cats):  # perturb.stack places a slot by its category
        raise ValueError(f"an env's distractor slots need distinct categories, got {cats}")
    return tuple(slots.values()), tuple(park.values())


def _env_targets(task_ids: Sequence[int], per_task: Sequence[_perturb.Targets]) -> _perturb.Targets:
    """The env's perturbation targets: the first task's, with the placement groups of all its tasks.
    A group is (name, fixture body, object qpos addresses); tasks of one scene whose objects start
    alike share their groups, other tasks (another start, or a union scene's other objects) add
    their own. ``group_tasks`` names each group's tasks: a world's layout shift moves only its
    task's groups (perturb.stack(..., tasks=))."""
    index: dict[tuple, int] = {}
    names, bodies, qadrs, regions, owners = [], [], [], [], []
    for task, tg in zip(task_ids, per_task):
        region = tg.group_region or ("",) * len(tg.group_names)
        for n, b, q, r in zip(tg.group_names, np.asarray(tg.group_body).tolist(), tg.group_qadr, region):
            k = (n, int(b), tuple(q))
            if k not in index:
                index[k] = len(names)
                names.append(n), bodies.append(int(b)), qadrs.append(tuple(q)), regions.append(r), owners.append([])
            owners[index[k]].append(int(task))
    extra = {}
    # a union scene of several arenas: each task's agentview pose and lights, and the background
    # materials of every arena (a world's background perturbation swaps its role's in each)
    view = ("cam_pos", "cam_quat", "light_diffuse", "light_ambient", "light_specular", "light_castshadow")
    if any(not np.array_equal(getattr(tg, f), getattr(per_task[0], f)) for tg in per_task[1:] for f in view):
        extra["task_nominal"] = {int(task): {f: np.asarray(getattr(tg, f)) for f in view}
                                 for task, tg in zip(task_ids, per_task)}
    if any(len(tg.light_ids) != len(tg.light_pos) for tg in per_task):
        extra["task_lights"] = {int(task): np.asarray(tg.light_ids) for task, tg in zip(task_ids, per_task)}
    mats = list(dict.fromkeys((int(m), r, int(c)) for tg in per_task
                              for m, r, c in zip(tg.mats, tg.mat_roles, tg.mat_col)))
    if len(mats) != len(per_task[0].mats):
        m0 = per_task[0].model
        extra.update(mats=np.array([m for m, _, _ in mats], np.int32), mat_roles=tuple(r for _, r, _ in mats),
                     mat_col=np.array([c for _, _, c in mats], np.int32),
                     mat_texid=np.array([m0.mat_texid[m, c] for m, _, c in mats], np.int32),
                     mat_rgba=np.array([m0.mat_rgba[m] for m, _, _ in mats]))
    return dataclasses.replace(per_task[0], group_names=tuple(names), group_body=np.array(bodies, np.int32),
                               group_qadr=tuple(qadrs), group_region=tuple(regions),
                               group_tasks=tuple(tuple(o) for o in owners), **extra)


class LiberoEnv:
    """One LIBERO task, or several tasks of one scene, with ``num_worlds`` parallel worlds on
    MJX-warp. Build with :func:`make`.

    ``task`` may be a sequence of task ids whose ported scenes are identical (:func:`scene_signature`:
    all ten tasks of libero_spatial, all ten of libero_goal, and libero_10's tasks 0 and 1 share
    theirs; they differ only in the goal,
    the init states and the instruction), or tasks of one union scene
    (``scene=[(model, info_k), ...]`` from :func:`mjx_envs.scene.union_scene`: one model holding
    every task's objects and fixtures, e.g. all of libero_object's, or all of libero_10's: its living
    room, its kitchen with a stove, a cabinet, a wine rack and a microwave, and its study; a world
    parks the arenas, objects and fixtures its task lacks, out of sight, for the whole episode, and
    stands its robot and looks and lights as its task's own scene does). The worlds then share one
    MJX model, one compilation and one render context, and each world runs its own task: its init
    states, its goal predicates, its instruction (:meth:`instructions`). ``reset(..., tasks=)`` assigns tasks to worlds (default:
    contiguous blocks, :attr:`world_tasks`). ``scene`` / ``init_states`` are then sequences with one
    entry per task.
    """

    def __init__(self, suite: str, task: int | Sequence[int] = 0, num_worlds: int = 1,
                 image_size: int | Sequence[int] = 224,
                 render: bool = True, *, naconmax_per_world: int = NACONMAX_PER_WORLD,
                 naccdmax_per_world: int | None = None, warp_graph_mode: str | None = None,
                 njmax: int = NJMAX_PER_WORLD, randomize_fixtures: bool = True, horizon: int | None = None,
                 freeze_done: bool = True, cameras: Sequence[str] = POLICY_CAMERAS,
                 settings: PortSettings | None = None, osc_config: OSCConfig = OSCConfig(),
                 scene: tuple | Sequence[tuple] | None = None,
                 init_states: np.ndarray | Sequence[np.ndarray] | None = None,
                 bundle: str | None = None, robot_init_joints: bool = False):
        multi = not isinstance(task, (int, np.integer))
        task_ids = tuple(task) if multi else (task,)
        if not task_ids:
            raise ValueError("task must be a task id or a non-empty sequence of task ids")
        for t in task_ids:
            if not isinstance(t, (int, np.integer)) or isinstance(t, bool):
                raise ValueError(f"task ids must be ints, got {t!r}")
        task_ids = tuple(int(t) for t in task_ids)
        if len(set(task_ids)) != len(task_ids):
            raise ValueError(f"task ids must be distinct, got {list(task_ids)}")
        self.tasks = tuple(get_task(suite, t) for t in task_ids)  # ValueError for unknown suite / task id
        self.task = self.tasks[0]
        if not isinstance(num_worlds, (int, np.integer)) or num_worlds < 1:
            raise ValueError(f"num_worlds must be a positive int, got {num_worlds!r}")
        self.suite, self.task_ids, self.num_worlds = suite, task_ids, int(num_worlds)
        self.task_id = task_ids[0]
        if isinstance(image_size, (int, np.integer)):
            self.image_hw = (int(image_size), int(image_size))
        else:
            self.image_hw = tuple(int(x) for x in image_size)
        if len(self.image_hw) != 2 or min(self.image_hw) < 1:
            raise ValueError(f"image_size must be an int or (H, W), got {image_size!r}")
        self.render_images = bool(render)
        self.cameras = tuple(cameras)
        self.randomize_fixtures = bool(randomize_fixtures)
        self.freeze_done = bool(freeze_done)
        # robot-init perturbation: False = LIBERO-Plus (joints from the init state, dq acts through
        # the controller's reset pose and null-space target); True = also start the joints at +dq.
        self.robot_init_joints = bool(robot_init_joints)
        self.language = self.task.language
        self.languages = tuple(t.language for t in self.tasks)
        self.max_steps = self.task.max_steps
        self.horizon = int(horizon) if horizon is not None else self.max_steps + NUM_WAIT_STEPS
        for name, v in (("naconmax_per_world", naconmax_per_world), ("naccdmax_per_world", naccdmax_per_world)):
            if v is not None and (not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < 1):
                raise ValueError(f"{name} must be a positive int, got {v!r}")
        if naccdmax_per_world is not None and naccdmax_per_world > naconmax_per_world:
            raise ValueError(f"naccdmax_per_world ({naccdmax_per_world}) must be <= naconmax_per_world "
                             f"({naconmax_per_world}): a CCD slot holds a contact")
        if warp_graph_mode is not None and warp_graph_mode not in WARP_GRAPH_MODES:
            raise ValueError(f"warp_graph_mode must be one of {', '.join(WARP_GRAPH_MODES)}, got {warp_graph_mode!r}")
        self.warp_graph_mode = warp_graph_mode
        self.naconmax = self.num_worlds * int(naconmax_per_world)
        self.naccdmax = self.num_worlds * int(naconmax_per_world if naccdmax_per_world is None else naccdmax_per_world)
        self.njmax = int(njmax)
        # default world -> task assignment: contiguous blocks (index into task_ids)
        self.world_tasks = (np.arange(self.num_worlds) * len(task_ids) // self.num_worlds).astype(np.int32)

        # scene / init_states: a ported scene (scene.load_scene) and its LIBERO init states; bundle: a
        # folder holding both (scene.export_bundle_task), for machines without the LIBERO sources
        # (e.g. a GPU host); by default both come from the sources.
        scenes = list(scene) if multi and scene is not None else [scene] * len(task_ids)
        inits = list(init_states) if multi and init_states is not None else [init_states] * len(task_ids)
        if multi and (len(scenes) != len(task_ids) or len(inits) != len(task_ids)):
            raise ValueError(f"with {len(task_ids)} tasks, scene= and init_states= need one entry per task, got "
                             f"{len(scenes)} and {len(inits)}")
        per_task = []
        for t, sc, rows in zip(task_ids, scenes, inits):
            if bundle is not None:
                if sc is not None:
                    raise ValueError("give either scene= or bundle=, not both")
                sc, bundle_rows = task_scene(suite, t, bundle)
                rows = bundle_rows if rows is None else rows
            sc = build_scene(suite, t, settings=settings) if sc is None else sc
            rows = np.asarray(get_task(suite, t).init_states() if rows is None else rows, np.float64)
            if rows.ndim != 2 or rows.shape[1] != sc[1].init_state_len:
                raise ValueError(f"init states of {suite} task {t} have shape {rows.shape}, expected "
                                 f"[n, {sc[1].init_state_len}]")
            per_task.append((sc, rows))
        m, info = per_task[0][0]
        if multi:
            sig0 = scene_signature(m, info)
            for t, ((mt, it), _) in zip(task_ids[1:], per_task[1:]):
                sig = scene_signature(mt, it)
                bad = [k for k in sig0 if sig0[k] != sig[k] and k not in PER_TASK_PARTS]
                if bad:
                    raise ValueError(f"{suite} tasks {task_ids[0]} and {t} have different scenes (they differ in "
                                     f"{', '.join(bad[:5])}); one env holds only tasks of one scene (e.g. the ten "
                                     f"tasks of libero_spatial, or of libero_goal)")
        slots, slot_park = env_slots([it for (_, it), _ in per_task])
        if slots != tuple(info.distractors):  # a union scene's tasks use different slots of the model
            info = dataclasses.replace(info, distractors=slots, distractor_park=slot_park)
        self.mj_model, self.info = m, info
        self.ctl = OSCController(m, osc_config)
        # every task's goal, compiled on its own (identical) model; a world's goal is its task's
        self.task_preds: tuple[GoalPredicates, ...] = tuple(compile_goal(*sc) for sc, _ in per_task)
        self.preds: GoalPredicates = self.task_preds[0]
        self._site = self.ctl.idx.site
        self._hand = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, EEF_BODY)
        if self._hand < 0:
            raise ValueError(f"model has no body {EEF_BODY!r}")
        self._fix = _stack_fixture_placements(m, [info] + [it for (_, it), _ in per_task[1:]], task_ids)
        # (the first task's with the env's slots; the other tasks' for their placement groups)
        self.targets = _env_targets(task_ids, [_perturb.Targets.from_model(m, info)]
                                    + [_perturb.Targets.from_model(*sc) for sc, _ in per_task[1:]])
        self._group_owned = np.stack([_perturb.group_owned(self.targets, t) for t in task_ids])  # [T, G]
        # distractor slots (scene.PortSettings.distractors): free-joint qpos [K, 7] / dof [K, 6] addresses
        slot_j = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, o.free_joint) for o in info.distractors]
        self._slot_qadr = np.array([m.jnt_qposadr[j] + np.arange(7) for j in slot_j], np.int32).reshape(-1, 7)
        self._slot_dadr = np.array([m.jnt_dofadr[j] + np.arange(6) for j in slot_j], np.int32).reshape(-1, 6)
        self._static_geoms = _static_fixture_geoms(m, self._fix["body_id"])
        self._state_geoms = _state_site_geoms(m, [info] + [it for (_, it), _ in per_task[1:]])

        # objects some task of a union scene lacks: parked at their pose by the worlds of that task
        park = {}
        for (_, it), _ in per_task:
            for o, pose in zip(it.parked, it.parked_pose):
                park.setdefault(o.free_joint, pose)
        park_j = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, j) for j in park]
        self._park_qadr = np.array([m.jnt_qposadr[j] + np.arange(7) for j in park_j], np.int32).reshape(-1, 7)
        self._park_dadr = np.array([m.jnt_dofadr[j] + np.arange(6) for j in park_j], np.int32).reshape(-1, 6)
        self._park_pose = np.array(list(park.values()), np.float64).reshape(-1, 7)
        lacks = [{o.free_joint for o in it.parked} for (_, it), _ in per_task]
        self._park_mask = np.array([[j in lk for j in park] for lk in lacks], bool).reshape(len(task_ids), len(park))

        # a union scene's tasks have rows of other lengths (their own objects): only time is shared
        times = np.concatenate([r[:, 0] for _, r in per_task], axis=0)
        self.init_counts = tuple(int(r.shape[0]) for _, r in per_task)
        self.init_offsets = np.concatenate([[0], np.cumsum(self.init_counts)[:-1]]).astype(np.int32)
        self.n_init = min(self.init_counts)  # init ids valid for every task (a task may have more rows)
        # rows start at qpos0, where a union scene's parked objects rest (their parked_pose)
        qpos = np.tile(m.qpos0, (len(times), 1))
        qvel = np.zeros((len(times), m.nv))
        for ((_, it), r), off in zip(per_task, self.init_offsets):
            # each task's LIBERO state layout onto the model (a union scene's tasks differ in it)
            nq_l, nv_l = len(it.qpos_from_libero), len(it.qvel_from_libero)
            sl = slice(int(off), int(off) + r.shape[0])
            qpos[sl, it.qpos_from_libero] = r[:, 1:1 + nq_l]
            qvel[sl, it.qvel_from_libero] = r[:, 1 + nq_l:1 + nq_l + nv_l]

        # single-world template at init state 0 (a known-good, finite state; buffers for all worlds)
        d = mujoco.MjData(m)
        d.qpos[:], d.qvel[:], d.time = qpos[0], qvel[0], times[0]
        mujoco.mj_forward(m, d)
        template = mjx.put_data(m, d, impl="warp", naconmax=max(self.naconmax, d.ncon), njmax=self.njmax,
                                naccdmax=min(self.naccdmax, max(self.naconmax, d.ncon)))
        graph_mode = effective_warp_graph_mode(self.warp_graph_mode)
        mx = mjx.put_model(m, impl="warp", graph_mode=None if graph_mode is None else _graph_mode(graph_mode))
        dt = template.qpos.dtype
        self.params = EnvParams(mx=mx, template=template, init_qpos=jnp.asarray(qpos, dt),
                                init_qvel=jnp.asarray(qvel, dt), init_time=jnp.asarray(times, dt))

        self._rc = None
        self._ctx = None
        if self.render_images:
            h, w = self.image_hw
            self._rc = mjx.create_render_context(srgb_textures_to_linear(m), nworld=self.num_worlds, cam_res=(w, h),
                                                 cam_active=list(self.cameras), render_depth=False,
                                                 enabled_geom_groups=[1, 2])
            self._ctx = self._rc.pytree()
        self._reset_jit = jax.jit(self.physics_reset_fn)
        # step() runs the physics as one executable whether or not the step renders, and the cameras
        # as a call of their own on the steps that read them: one physics compilation per env, not
        # two (a blind and a rendering step would each hold the whole physics)
        self._physics_jit = jax.jit(self.physics_step_fn)
        self._images_jit = jax.jit(self.frame_images) if self.render_images else None
        self._obs_jit = jax.jit(self.observe)

    # ------------------------------------------------------------------------------------------
    # pure cores
    # ------------------------------------------------------------------------------------------
    def _model(self, params: EnvParams, bp, bq):
        return params.mx.replace(body_pos=bp, body_quat=bq)

    def sample_fixture_poses(self, params: EnvParams, key: jax.Array, task: jax.Array | int = 0
                             ) -> tuple[jax.Array, jax.Array]:
        """One world's model body poses with every fixture re-placed from the regions of its task
        (``task``: index into ``task_ids``; a union scene's tasks may place a fixture from other
        regions, libero_10's stove in tasks 2 and 8; a fixture the task lacks stands at its park
        pose, :func:`mjx_envs.scene.union_fixture_park`): ([nbody, 3], [nbody, 4]). Without fixture
        randomization: the model's poses, or the task's own scene's when its regions differ."""
        bp, bq = params.mx.body_pos, params.mx.body_quat
        f = self._fix
        if len(f["body_id"]) == 0:
            return bp, bq
        ids = jnp.asarray(f["body_id"])
        if not self.randomize_fixtures:
            if not f["per_task"]:
                return bp, bq
            return (bp.at[ids].set(jnp.asarray(f["nominal_pos"], bp.dtype)[task]),
                    bq.at[ids].set(jnp.asarray(f["nominal_quat"], bq.dtype)[task]))
        nf = len(f["body_id"])
        kr, kx, ky, ka = jax.random.split(key, 4)
        r = jax.random.randint(kr, (nf,), 0, jnp.asarray(f["n_ranges"])[task])
        rng = jnp.asarray(f["ranges"], bp.dtype)[task][jnp.arange(nf), r]  # [F, 4] x_lo, y_lo, x_hi, y_hi
        x = jax.random.uniform(kx, (nf,), bp.dtype, rng[:, 0], rng[:, 2])
        y = jax.random.uniform(ky, (nf,), bp.dtype, rng[:, 1], rng[:, 3])
        yaw = jnp.asarray(np.sort(f["yaw"], axis=-1), bp.dtype)[task]
        a = jax.random.uniform(ka, (nf,), bp.dtype, yaw[:, 0], yaw[:, 1])
        pos = jnp.stack([x, y, jnp.asarray(f["z"], bp.dtype)[task]], -1)
        return bp.at[ids].set(pos), bq.at[ids].set(_quat_yaw(a).astype(bq.dtype))

    def _place_static_geoms(self, params: EnvParams, d):
        """geom_xpos/geom_xmat of the fixtures' world-welded geoms from their bodies' (fresh)
        xpos/xquat: what MuJoCo's mj_kinematics does and MJX-warp skips for static geoms."""
        g = self._static_geoms
        b = np.asarray(self.mj_model.geom_bodyid[g], np.int32)
        xq = d.xquat[b]
        pos = d.xpos[b] + jax.vmap(mjx_math.rotate)(params.mx.geom_pos[g], xq)
        mat = jax.vmap(lambda a, c: mjx_math.quat_to_mat(mjx_math.quat_mul(a, c)))(xq, params.mx.geom_quat[g])
        return d.replace(geom_xpos=d.geom_xpos.at[g].set(pos.astype(d.geom_xpos.dtype)),
                         geom_xmat=d.geom_xmat.at[g].set(mat.reshape(d.geom_xmat[g].shape).astype(d.geom_xmat.dtype)))

    def nominal_perturbation(self, task_index=None) -> _perturb.Perturbation:
        """The unperturbed :class:`~mjx_envs.perturb.Perturbation` of all worlds (task_index [N]:
        each world's task, an index into ``task_ids``; default :attr:`world_tasks`: a union scene of
        several arenas gives each world its task's agentview pose and lights)."""
        ti = np.asarray(self.world_tasks if task_index is None else task_index)
        return _perturb.nominal(self.targets, self.num_worlds, self.params.mx.body_pos.dtype,
                                tasks=[self.task_ids[int(k)] for k in ti])

    def _nominal_of(self, task_index: jax.Array) -> _perturb.Perturbation:
        """:meth:`nominal_perturbation` of traced task indices [N] (the pure cores' default)."""
        per_task = _perturb.nominal(self.targets, len(self.task_ids), self.params.mx.body_pos.dtype,
                                    tasks=self.task_ids)
        return jax.tree.map(lambda x: x[task_index], per_task)

    def _apply_layout(self, bp, qpos, shift, fixture_shift):
        """Move each placement group by its xy shift [G, 2]: fixture body pose and the free-joint
        positions of the objects that start on / in it (or the lone object); fixture_shift [G, 2]
        moves the fixture body only."""
        t = self.targets
        for g, (body, qadr) in enumerate(zip(t.group_body, t.group_qadr)):
            dxy = shift[g].astype(qpos.dtype)
            if body >= 0:
                bp = bp.at[int(body), :2].add((dxy + fixture_shift[g].astype(qpos.dtype)).astype(bp.dtype))
            for a in qadr:
                qpos = qpos.at[a:a + 2].add(dxy)
        return bp, qpos

    def reset_fn(self, params: EnvParams, rng: jax.Array, init_ids: jax.Array,
                 body_pos: jax.Array | None = None, body_quat: jax.Array | None = None,
                 perturb: _perturb.Perturbation | None = None, task_index: jax.Array | None = None):
        """Pure reset. rng: PRNG key; init_ids [N] int32 (rows of each world's task; not range-checked
        here). body_pos/body_quat [N, nbody, 3/4]: optional fixed model poses (else sampled).
        perturb: per-world :class:`~mjx_envs.perturb.Perturbation` (default nominal): the robot
        offsets and layout shifts act here; camera, light, background and noise in ``observe``.
        task_index [N] int32: each world's task, an index into ``task_ids`` (default
        :attr:`world_tasks`). Returns (State, obs)."""
        state, obs, frame = self.physics_reset_fn(params, rng, init_ids, body_pos, body_quat, perturb, task_index)
        if self.render_images:
            obs.update(self.frame_images(params, state, frame))
        return state, obs

    def physics_reset_fn(self, params: EnvParams, rng: jax.Array, init_ids: jax.Array,
                         body_pos: jax.Array | None = None, body_quat: jax.Array | None = None,
                         perturb: _perturb.Perturbation | None = None, task_index: jax.Array | None = None):
        """:meth:`reset_fn` without the cameras: (State, obs without the images, frame for
        :meth:`frame_images`), as :meth:`physics_step_fn`."""
        n = self.num_worlds
        keys = jax.random.split(rng, n)
        init_ids = jnp.asarray(init_ids, jnp.int32)
        task_index = jnp.asarray(self.world_tasks if task_index is None else task_index, jnp.int32)
        rows = jnp.asarray(self.init_offsets)[task_index] + init_ids  # [N] rows of params.init_*
        if perturb is None:
            perturb = self._nominal_of(task_index)
        q_nom = jnp.asarray(self.ctl._q0, params.template.qpos.dtype)
        arm = jnp.asarray(self.ctl.idx.arm_qpos)

        def world(key, iid, bp, bq, pt, ti):
            kf, kw = jax.random.split(key)
            if bp is None:
                bp, bq = self.sample_fixture_poses(params, kf, ti)
            t = params.template
            qpos = params.init_qpos[iid]  # iid: the world's row (task offset + init id)
            dq = pt.robot_dq.astype(qpos.dtype)
            if self.robot_init_joints:
                qpos = qpos.at[arm].add(dq)
            bp, qpos = self._apply_layout(bp, qpos, pt.shift, pt.fixture_shift)
            if len(self._slot_qadr):
                qpos = qpos.at[self._slot_qadr].set(pt.distractor_pose.astype(qpos.dtype))
            d = t.replace(qpos=qpos, qvel=params.init_qvel[iid], time=params.init_time[iid],
                          ctrl=jnp.zeros_like(t.ctrl), act=jnp.zeros_like(t.act),
                          qacc_warmstart=jnp.zeros_like(t.qacc_warmstart))
            mw = self._model(params, bp, bq)
            d = mjx.forward(mw, d)
            if len(self._static_geoms):
                # MJX-warp computes the poses of world-welded geoms once, in make/put_data, and its
                # kinematics skips them: place the moved fixtures' geoms here, then collide again.
                d = self._place_static_geoms(params, d)
                d = mjx.forward(mw, d)
            cs = self.ctl.libero_reset(mw, d, q_nom + dq)
            return d, cs, bp, bq, kw

        if body_pos is None:
            d, cs, bp, bq, kw = jax.vmap(lambda k, i, pt, ti: world(k, i, None, None, pt, ti))(keys, rows, perturb,
                                                                                              task_index)
        else:
            d, cs, bp, bq, kw = jax.vmap(world)(keys, rows, body_pos, body_quat, perturb, task_index)
        z = jnp.zeros(n, bool)
        state = State(data=d, ctrl=cs, body_pos=bp, body_quat=bq, step=jnp.zeros(n, jnp.int32), goal=z,
                      success=z, done=z, failed=z, init_id=init_ids, rng=kw, perturb=perturb, task_index=task_index)
        # LIBERO's set_init_state runs _post_process (the burner's visibility) before the first images
        return state, self.observe(params, bp, bq, d, render=False), self._frame(d, state, self.state_sites_shown(d))

    def step_fn(self, params: EnvParams, state: State, actions: jax.Array, render: bool | None = None):
        """Pure step. actions [N, 7] (finite, already validated). Returns (State, obs). ``render``
        (static): False leaves the image keys out of this step's obs (default: the env's setting);
        the state is the same either way. (:meth:`step` runs it in two calls, :meth:`physics_step_fn`
        and :meth:`frame_images`, with the same result.)"""
        new, obs, frame = self.physics_step_fn(params, state, actions)
        if self.render_images if render is None else render:
            obs.update(self.frame_images(params, new, frame))
        return new, obs

    def physics_step_fn(self, params: EnvParams, state: State, actions: jax.Array):
        """Pure step without the cameras: (State, obs without the images, frame), ``frame`` holding
        what :meth:`frame_images` needs for this step's images (the poses at the observation, the
        state sites shown, the noise keys)."""
        new, od = self._advance(params, state, actions)
        obs = self.observe(params, state.body_pos, state.body_quat, od, render=False)
        # LIBERO flips the burner's visibility in _post_process, after the substeps: this step's
        # images show it as the previous step left it
        return new, obs, self._frame(od, new, self.state_sites_shown(state.data))

    def _frame(self, od, state: State, shown: jax.Array) -> dict:
        """What the renderer reads of the data ``od`` at a step's observation (the poses; the rest
        of its buffers it takes from the State), with the state sites ``shown`` and the noise keys."""
        return {"geom_xpos": od.geom_xpos, "geom_xmat": od.geom_xmat, "cam_xpos": od.cam_xpos,
                "cam_xmat": od.cam_xmat, "light_xpos": od._impl.light_xpos, "light_xdir": od._impl.light_xdir,
                "flexvert_xpos": od._impl.flexvert_xpos, "noise_keys": self._noise_keys(state), "shown": shown}

    def frame_images(self, params: EnvParams, state: State, frame: dict) -> dict:
        """The image keys of a step's obs from the ``frame`` of :meth:`physics_step_fn` and the
        State it returned (body poses, perturbation, and the buffers the renderer reads besides the
        frame's poses)."""
        d = state.data
        impl = d._impl.replace(light_xpos=frame["light_xpos"], light_xdir=frame["light_xdir"],
                               flexvert_xpos=frame["flexvert_xpos"])
        d = d.replace(geom_xpos=frame["geom_xpos"], geom_xmat=frame["geom_xmat"], cam_xpos=frame["cam_xpos"],
                      cam_xmat=frame["cam_xmat"], _impl=impl)
        obs = self.observe(params, state.body_pos, state.body_quat, d, state.perturb, frame["noise_keys"],
                           frame["shown"], render=True)
        return {k: v for k, v in obs.items() if k.endswith("_image")}

    def _advance(self, params: EnvParams, state: State, actions: jax.Array):
        """The physics of a step: (new State, the data its observation reads)."""
        n = self.num_worlds
        actions = jnp.asarray(actions, state.data.qpos.dtype)

        def world(bp, bq, d, cs, a):
            return self.ctl.control_step(self._model(params, bp, bq), d, cs, a)

        d, cs, od = jax.vmap(world)(state.body_pos, state.body_quat, state.data, state.ctrl, actions)
        if len(self._slot_qadr):
            d = self._pin_parked(d, state.perturb)
        if len(self._park_qadr):
            d = self._pin_union_parked(d, state.task_index)
        goal = self.goal_fn(d, state.task_index)
        finite = (jnp.all(jnp.isfinite(d.qpos), axis=1) & jnp.all(jnp.isfinite(d.qvel), axis=1)
                  & jnp.all(jnp.isfinite(od.qpos), axis=1))
        overflow = (jnp.reshape(d._impl.overflow, (n,)) & _OVERFLOW_MASK) != 0
        was_frozen = state.done if self.freeze_done else state.failed
        failed = state.failed | (~was_frozen & (~finite | overflow))
        keep_old = was_frozen | failed  # discard this step for these worlds

        def merge(new, old):
            return jax.vmap(lambda f, a, b: a.where(f, b))(keep_old, new, old)

        d = merge(d, state.data)
        od = merge(od, state.data)
        cs = jax.tree.map(lambda a, b: jnp.where(keep_old.reshape((n,) + (1,) * (a.ndim - 1)), b, a),
                          cs, state.ctrl)
        goal = goal & ~keep_old
        success = state.success | goal
        step = state.step + (~keep_old).astype(jnp.int32)
        done = state.done | success | failed | (step >= self.horizon)
        new = state.replace(data=d, ctrl=cs, step=step, goal=goal, success=success, done=done, failed=failed)
        return new, od

    def goal_fn(self, data, task_index: jax.Array) -> jax.Array:
        """[N] bool: each world's task goal on batched ``data`` (every task's predicates are
        evaluated on all worlds and each world keeps its own task's: cheap next to the physics)."""
        n = self.num_worlds
        worlds = jnp.arange(n, dtype=jnp.int32)
        goals = jnp.stack([jax.vmap(p.evaluate)(data, worlds)[0] for p in self.task_preds])  # [T, N]
        return goals[task_index, worlds] if len(self.task_preds) > 1 else goals[0]

    def instructions(self, state: State) -> list[str]:
        """The language instruction of each world's task: [N] strings."""
        return [self.languages[int(k)] for k in np.asarray(state.task_index)]

    def state_sites_shown(self, data) -> jax.Array:
        """[N, S] bool: whether each of ``info.state_sites`` (a stove's burner) is shown, by LIBERO's
        rule for its predicate (TurnOn: any knob joint q >= 0.5) on batched ``data``."""
        from mjx_envs.predicates import joint_holds

        if not self._state_geoms:
            return jnp.zeros((data.qpos.shape[0], 0), bool)
        return jax.vmap(lambda q: jnp.stack([joint_holds(at, q) for _, at, _ in self._state_geoms]))(data.qpos)

    def _pin_parked(self, d, pt: _perturb.Perturbation):
        """Distractor slots that are off go back to their parked pose at rest (else they would fall
        for the whole episode and, reaching the floor, add contacts)."""
        on = pt.distractor_on
        qa, da = jnp.asarray(self._slot_qadr), jnp.asarray(self._slot_dadr)
        q = jnp.where(on[..., None], d.qpos[:, qa], pt.distractor_pose.astype(d.qpos.dtype))
        v = jnp.where(on[..., None], d.qvel[:, da], 0.0)
        return d.replace(qpos=d.qpos.at[:, qa].set(q), qvel=d.qvel.at[:, da].set(v))

    def _pin_union_parked(self, d, task_index: jax.Array):
        """The objects a world's task lacks (a union scene) back to their parked pose at rest."""
        on = jnp.asarray(self._park_mask)[task_index]  # [N, P]
        qa, da = jnp.asarray(self._park_qadr), jnp.asarray(self._park_dadr)
        q = jnp.where(on[..., None], jnp.asarray(self._park_pose, d.qpos.dtype), d.qpos[:, qa])
        v = jnp.where(on[..., None], 0.0, d.qvel[:, da])
        return d.replace(qpos=d.qpos.at[:, qa].set(q), qvel=d.qvel.at[:, da].set(v))

    @staticmethod
    def _noise_keys(state: State) -> jax.Array:
        """Per-world, per-step keys of the sensor-noise axis: [N, 2]."""
        return jax.vmap(jax.random.fold_in)(state.rng, state.step)

    def observe(self, params: EnvParams, body_pos: jax.Array, body_quat: jax.Array, data,
                perturb: _perturb.Perturbation | None = None, noise_keys: jax.Array | None = None,
                shown: jax.Array | None = None, render: bool | None = None) -> dict:
        """LIBERO observations of batched data (module docstring). Returns dict of [N, ...] arrays.
        perturb: camera / light / background act on the render, noise on the agentview image.
        shown [N, S]: state sites to show (default: :meth:`state_sites_shown` of ``data``).
        render: False leaves the images out (default: the env's ``render``)."""
        eef_pos = data.site_xpos[:, self._site]
        wxyz = data.xquat[:, self._hand]
        xyzw = jnp.concatenate([wxyz[:, 1:], wxyz[:, :1]], axis=-1)
        grip = data.qpos[:, self.ctl.idx.grip_qpos]
        obs = {
            "robot0_eef_pos": eef_pos,
            "robot0_eef_quat": xyzw,
            "robot0_gripper_qpos": grip,
            "robot0_joint_pos": data.qpos[:, self.ctl.idx.arm_qpos],
            "proprio": jnp.concatenate([eef_pos, quat2axisangle(xyzw), grip], axis=-1),
        }
        if self.render_images if render is None else render:
            if perturb is None:
                perturb = self.nominal_perturbation()
            obs.update(self.render(params, body_pos, body_quat, data, perturb, shown))
            if noise_keys is not None and "agentview" in self.cameras:
                from mjx_envs.corruptions import corrupt_batch

                img = obs["agentview_image"]
                noisy = corrupt_batch(img, perturb.noise_id, noise_keys)
                # skip the corruption kernels entirely when no world has noise
                obs["agentview_image"] = jax.lax.cond(jnp.any(perturb.noise_id > 0), lambda: noisy, lambda: img)
        return obs

    def render(self, params: EnvParams, body_pos, body_quat, data,
               perturb: _perturb.Perturbation | None = None, shown: jax.Array | None = None) -> dict:
        """{'<camera>_image': uint8 [N, H, W, 3]} in robosuite's orientation (row 0 = bottom).
        perturb: per-world agentview pose, lights and background materials (default nominal).
        shown [N, S] bool: which state sites (``info.state_sites``, a stove's burner) are drawn, through
        their twin geoms (scene._add_state_geoms); default :meth:`state_sites_shown` of ``data``."""
        if self._ctx is None:
            raise ValueError("env was made with render=False")
        ctx = self._ctx
        if perturb is None:
            perturb = self.nominal_perturbation()
        t = self.targets
        mats, cols = jnp.asarray(t.mats), jnp.asarray(t.mat_col)
        if shown is None:
            shown = self.state_sites_shown(data)
        twins = jnp.asarray([g for g, _, _ in self._state_geoms], jnp.int32)
        twin_rgba = jnp.asarray([rgba for _, _, rgba in self._state_geoms]).reshape(-1, 4)

        def world(bp, bq, d, pt, sh):
            mw = self._model(params, bp, bq)
            if len(self._state_geoms):
                # alpha 0 is skipped by the ray tracer: the twin is drawn only while shown
                rgba = twin_rgba.at[:, 3].set(sh.astype(twin_rgba.dtype)).astype(mw.geom_rgba.dtype)
                mw = mw.replace(geom_rgba=mw.geom_rgba.at[twins].set(rgba))
            mw = mw.replace(
                light_diffuse=pt.light_diffuse.astype(mw.light_diffuse.dtype),
                light_ambient=pt.light_ambient.astype(mw.light_ambient.dtype),
                light_specular=pt.light_specular.astype(mw.light_specular.dtype),
                light_castshadow=pt.light_castshadow.astype(mw.light_castshadow.dtype),
                mat_texid=mw.mat_texid.at[mats, cols].set(pt.mat_texid.astype(mw.mat_texid.dtype)),
                mat_rgba=mw.mat_rgba.at[mats].set(pt.mat_rgba.astype(mw.mat_rgba.dtype)))
            c = t.camera
            cam_mat = mjx_math.quat_to_mat(pt.cam_quat.astype(d.cam_xmat.dtype))
            impl = d._impl.replace(light_xpos=pt.light_pos.astype(d._impl.light_xpos.dtype),
                                   light_xdir=pt.light_dir.astype(d._impl.light_xdir.dtype))
            d = d.replace(cam_xpos=d.cam_xpos.at[c].set(pt.cam_pos.astype(d.cam_xpos.dtype)),
                          cam_xmat=d.cam_xmat.at[c].set(cam_mat.reshape(d.cam_xmat[c].shape)), _impl=impl)
            d = mjx.refit_bvh(mw, d, ctx)
            rgb, _, _ = mjx.render(mw, d, ctx)
            return rgb

        rgb = jax.vmap(world)(body_pos, body_quat, data, perturb, shown)
        out = {}
        for i, cam in enumerate(self.cameras):
            img = mjx.get_rgb(ctx, i, rgb)  # [N, H, W, 3] float in [0, 1], row 0 = top
            img = jnp.round(jnp.clip(img, 0.0, 1.0) * 255.0).astype(jnp.uint8)
            out[f"{cam}_image"] = img[:, ::-1]  # robosuite / OpenGL convention: row 0 = bottom
        return out

    # ------------------------------------------------------------------------------------------
    # checked Python API
    # ------------------------------------------------------------------------------------------
    def check_init_ids(self, init_ids, task_index=None) -> np.ndarray:
        """[N] init ids -> int32; each must be a row of its world's task (``task_index`` [N] into
        ``task_ids``; default :attr:`world_tasks`), whose rows may outnumber :attr:`n_init`."""
        a = np.asarray(init_ids)
        if a.shape != (self.num_worlds,):
            raise ValueError(f"init_ids must have shape ({self.num_worlds},), got {a.shape}")
        if a.size and not np.issubdtype(a.dtype, np.integer):
            if not np.all(np.equal(np.mod(a, 1), 0)):
                raise ValueError(f"init_ids must be integers, got {a}")
        a = a.astype(np.int64)
        ti = np.asarray(self.world_tasks if task_index is None else task_index)
        hi = np.asarray(self.init_counts)[ti]
        if np.any(a < 0) or np.any(a >= hi):
            lim = (f"[0, {self.n_init})" if np.all(hi == self.n_init) else
                   "[0, rows of the world's task) (" + ", ".join(f"task {t}: {c}" for t, c in
                                                         zip(self.task_ids, self.init_counts)) + ")")
            raise ValueError(f"init_ids must be in {lim}, got {a.tolist()}")
        return a.astype(np.int32)

    def check_task_index(self, tasks) -> np.ndarray:
        """[N] task ids (each one of ``task_ids``) -> [N] int32 indices into ``task_ids``."""
        a = np.asarray(tasks)
        if a.shape != (self.num_worlds,):
            raise ValueError(f"tasks must have shape ({self.num_worlds},), got {a.shape}")
        pos = {t: k for k, t in enumerate(self.task_ids)}
        bad = sorted({int(t) for t in a.tolist() if int(t) != t or int(t) not in pos})
        if bad:
            raise ValueError(f"tasks {bad} are not tasks of this env ({self.suite} tasks {list(self.task_ids)})")
        return np.array([pos[int(t)] for t in a.tolist()], np.int32)

    def check_perturbation(self, perturb, task_index=None) -> _perturb.Perturbation:
        """ValueError unless ``perturb`` is a Perturbation with this env's shapes (and, given the
        worlds' task_index [N] into ``task_ids``, moves only placement groups of each world's task)."""
        if not isinstance(perturb, _perturb.Perturbation):
            raise ValueError(f"perturb must be a mjx_envs.perturb.Perturbation, got {type(perturb).__name__}")
        ref = self.nominal_perturbation()
        for f in dataclasses.fields(ref):
            a, b = getattr(perturb, f.name), getattr(ref, f.name)
            if tuple(np.shape(a)) != tuple(b.shape):
                raise ValueError(f"perturb.{f.name} has shape {tuple(np.shape(a))}, expected {tuple(b.shape)} "
                                 f"for {self.num_worlds} worlds of {self.suite} task {self.task_id}")
        if task_index is not None and len(self.task_ids) > 1:
            # a world moves only its own task's placement groups (perturb.stack(..., tasks=) resolves them)
            t = self.targets
            owns = self._group_owned[np.asarray(task_index)]  # [N, G]
            for name in ("shift", "fixture_shift"):
                moved = np.any(np.asarray(getattr(perturb, name)) != 0, axis=-1)  # [N, G]
                bad = np.argwhere(moved & ~owns)
                if len(bad):
                    w, g = (int(x) for x in bad[0])
                    raise ValueError(f"perturb.{name} of world {w} ({self.suite} task "
                                     f"{self.task_ids[int(np.asarray(task_index)[w])]}) moves placement group "
                                     f"{g} ({t.group_names[g]!r}) of tasks {list(t.group_tasks[g])}; build it with "
                                     "perturb.stack(items, env.targets, tasks=the worlds' tasks)")
        return perturb

    def reset(self, rng, init_ids, fixture_poses: dict | None = None,
              perturb: _perturb.Perturbation | None = None, tasks=None):
        """rng: PRNG key or int seed; init_ids: [N] ints in [0, 50) (rows of each world's task).
        fixture_poses: optional {body_name: (pos[3], quat_wxyz[4])} applied to every world instead
        of sampling (e.g. LIBERO's seed-0 placement).
        perturb: optional per-world Perturbation (``mjx_envs.perturb``).
        tasks: optional [N] task ids, each one of ``task_ids`` (default :attr:`world_tasks`).
        Returns (State, obs)."""
        if isinstance(rng, (int, np.integer)):
            rng = jax.random.PRNGKey(int(rng))
        ti = np.asarray(self.world_tasks if tasks is None else self.check_task_index(tasks))
        ids = jnp.asarray(self.check_init_ids(init_ids, ti))
        if perturb is None:
            perturb = self.nominal_perturbation(ti)
        ti = jnp.asarray(ti)
        perturb = self.check_perturbation(perturb, ti)
        if fixture_poses is None:
            return self._with_images(*self._reset_jit(self.params, rng, ids, None, None, perturb, ti))
        bp = np.array(self.mj_model.body_pos, np.float64)
        bq = np.array(self.mj_model.body_quat, np.float64)
        for name, (pos, quat) in fixture_poses.items():
            b = mujoco.mj_name2id(self.mj_model, mujoco.mjtObj.mjOBJ_BODY, name)
            if b < 0:
                raise ValueError(f"unknown body {name!r} in fixture_poses")
            bp[b], bq[b] = pos, quat
        dt = self.params.mx.body_pos.dtype
        n = self.num_worlds
        bp = jnp.broadcast_to(jnp.asarray(bp, dt), (n,) + bp.shape)
        bq = jnp.broadcast_to(jnp.asarray(bq, dt), (n,) + bq.shape)
        if not hasattr(self, "_reset_fixed_jit"):
            self._reset_fixed_jit = jax.jit(self.physics_reset_fn)
        return self._with_images(*self._reset_fixed_jit(self.params, rng, ids, bp, bq, perturb, ti))

    def _with_images(self, state: State, obs: dict, frame: dict, render: bool | None = None):
        """(state, obs with the images of ``frame`` when rendering): the cameras' own call, one
        executable for every reset and step of the env."""
        if self.render_images if render is None else render:
            obs = {**obs, **self._images_jit(self.params, state, frame)}
        return state, obs

    def step(self, state: State, actions, render: bool | None = None):
        """actions [N, 7] (ValueError for a wrong shape or NaN/inf). Returns (State, obs).
        render=False: this step's obs without the images (the state is the same; a step whose images
        nobody reads skips the ray tracing). Default: the env's ``render``."""
        if not isinstance(state, State):
            raise ValueError(f"state must be a State, got {type(state).__name__}")
        if render and not self.render_images:
            raise ValueError("env was made with render=False: it has no cameras to render")
        a = validate_action(actions, batch_shape=(self.num_worlds,))
        return self._with_images(*self._physics_jit(self.params, state, jnp.asarray(a)), render=render)

    def __repr__(self):
        task = self.task_id if len(self.task_ids) == 1 else list(self.task_ids)
        return (f"LiberoEnv({self.suite!r}, task={task}, num_worlds={self.num_worlds}, "
                f"image_hw={self.image_hw}, render={self.render_images})")


def make(suite: str, task: int | Sequence[int] = 0, num_worlds: int = 1, image_size: int | Sequence[int] = 224,
         render: bool = True, **kwargs) -> LiberoEnv:
    """Build a batched LIBERO env (see :class:`LiberoEnv` and the module docstring); ``task`` may be
    several task ids of one scene. ValueError for an unknown suite or task id, or tasks whose
    scenes differ."""
    return LiberoEnv(suite, task, num_worlds, image_size, render, **kwargs)


def release_warp_graphs() -> int:
    """Drop the CUDA graphs that MJX-warp's FFI callables hold, and the device memory their captures
    reserve; returns how many were dropped. Call it once an env is done with (the evaluation does
    after each env), not between steps: a live env's next call captures its graph again.

    Why: MJX-warp registers one Warp callable per kernel entry point (kinematics, com_pos, step, the
    renderer) in a module-level registry that outlives every env. In its default graph mode (WARP) a
    callable keeps up to 32 graphs, one per set of buffer addresses it was called with, and a call
    whose inputs or outputs are the jitted step's own arguments or results sees new addresses every
    step, so it captures anew and the cache fills (2026-12-24, H100 trace: 9 captures per control
    step). Each captured mjwarp.step holds its scratch (the convex narrowphase's EPA buffers alone
    556 MB at 500 worlds), so these graphs outlive their env and the next env in the same process
    ran out of device memory. A no-op on the CPU (no captures) or with an MJX without the registry."""
    try:
        from mujoco.mjx.warp import ffi as mjxw_ffi
    except ImportError:  # MJX without its warp backend
        return 0
    registry = getattr(mjxw_ffi, "_JAX_CALLABLE_VARIADIC_TUPLE_REGISTRY", None) or {}
    lock = getattr(mjxw_ffi, "_JAX_CALLABLE_VARIADIC_TUPLE_REGISTRY_LOCK", None) or contextlib.nullcontext()
    dropped = 0
    with lock:
        for fn in list(registry.values()):
            captures = getattr(fn, "captures", None)  # WARP mode: an LRU of graphs by buffer address
            if captures:
                dropped += len(captures)
                captures.clear()
            for desc in getattr(fn, "call_descriptors", {}).values():  # the staged modes: one per call site
                if getattr(desc, "capture", None) is not None:
                    desc.capture = None
                    dropped += 1
    return dropped


# ----------------------------------------------------------------------------------------------
# evaluation protocol (openpi's LIBERO example; LIBERO.md §3 / §12)
# ----------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class EpisodeProtocol:
    """num_wait dummy steps with ``wait_action`` first (done is ignored during them), then up to
    ``max_steps`` policy steps (per suite: 220 / 280 / 300 / 520); success = the goal held after
    any policy step."""

    num_wait: int = NUM_WAIT_STEPS
    wait_action: tuple[float, ...] = WAIT_ACTION
    max_steps: dict = dataclasses.field(default_factory=lambda: dict(MAX_STEPS))

    def steps_for(self, suite: str) -> int:
        return int(self.max_steps[suite])


def run_episode(env: LiberoEnv, policy: Callable[[dict, int], Any], rng=0, init_ids=None,
                protocol: EpisodeProtocol | None = None, callback: Callable | None = None,
                fixture_poses: dict | None = None, perturb=None, policy_gets_state: bool = False,
                tasks=None, needs_images: Callable[[int], bool] | None = None,
                check_done_every: int = 1) -> dict:
    """Run one batched episode with the evaluation protocol (``perturb``: optional per-world
    :class:`mjx_envs.perturb.Perturbation`).

    policy(obs, t) -> actions [N, 7] (numpy or jax), t = policy step index from 0; with
    ``policy_gets_state`` policy(obs, t, state), the State about to be stepped (privileged policies,
    and ``state.done`` tells which worlds this step still counts for).
    init_ids: [N] (default arange(N) % 50). tasks: [N] task ids of a several-task env (default
    ``env.world_tasks``). callback(t, state, obs), optional, after every step.
    needs_images(t) -> bool, optional (an env with cameras): whether the obs that policy step t gets
    must hold the images, asked after policy step t - 1 (after the waits for t = 0); the other steps
    skip the ray tracing (a policy that replans every k steps reads the images of one step in k).
    The earlier wait steps render none then. Default: every step renders (the env's setting).
    check_done_every: the host reads the done flags, and stops once every world is done, only
    before policy steps t with t % check_done_every == 0. The tallies stay on the device and count
    only the steps a world was not yet done, so the result is the same for any value; with more
    than 1 the host need not wait for each step to finish before queueing the next (a few steps
    more may run after the last world is done).
    Returns {'success' [N] bool, 'failed' [N] bool, 'steps' [N] int (policy steps until done or the
    limit), 'state', 'obs'}.
    """
    protocol = protocol or EpisodeProtocol()
    n = env.num_worlds
    if init_ids is None:
        init_ids = np.arange(n) % env.n_init
    state, obs = env.reset(rng, init_ids, fixture_poses=fixture_poses, perturb=perturb, tasks=tasks)
    wait = np.tile(np.asarray(protocol.wait_action, np.float32), (n, 1))
    on_demand = needs_images is not None and env.render_images

    def render(t):  # whether to render the obs that policy step t reads (None: the env's setting)
        return bool(needs_images(t)) if on_demand else None

    for t in range(protocol.num_wait):
        state, obs = env.step(state, wait, render=render(0) if t == protocol.num_wait - 1 else
                              (False if on_demand else None))
        if callback is not None:
            callback(-protocol.num_wait + t, state, obs)
    # openpi ignores done during the waits; start the policy phase with clean flags
    state = state.replace(success=jnp.zeros(n, bool), done=state.failed, goal=jnp.zeros(n, bool))
    if check_done_every < 1:
        raise ValueError(f"check_done_every must be >= 1, got {check_done_every}")
    success = jnp.zeros(n, bool)
    steps = jnp.zeros(n, jnp.int32)
    for t in range(protocol.steps_for(env.suite)):
        if t % check_done_every == 0 and bool(np.asarray(state.done).all()):
            break
        done_before = state.done
        a = policy(obs, t, state) if policy_gets_state else policy(obs, t)
        state, obs = env.step(state, a, render=render(t + 1))
        steps, success = _tally(done_before, state.goal, steps, success)
        if callback is not None:
            callback(t, state, obs)
    return {"success": np.asarray(success), "failed": np.asarray(state.failed),
            "steps": np.asarray(steps).astype(np.int64), "state": state, "obs": obs}


@jax.jit
def _tally(done_before, goal, steps, success):
    """run_episode's per-world counts after a step, on the device: steps [N] int32 and success [N]
    bool count only worlds not done before the step."""
    active = ~done_before
    return steps + active.astype(steps.dtype), success | (goal & active)

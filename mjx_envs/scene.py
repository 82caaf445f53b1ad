"""Compose LIBERO task scenes for MuJoCo / MJX from the real LIBERO sources.

    model, info = build_scene("libero_spatial", 0)
    data = mujoco.MjData(model)
    load_init_state(model, data, init_states("libero_spatial", 0)[0], info)

How a scene is made (names, body order and qpos layout follow robosuite/LIBERO's composition):

1. Components are read as MJCF trees: the arena XML of the problem class, robosuite's Panda arm,
   Panda gripper and mount, and one LIBERO object XML per BDDL object/fixture. Each gets
   robosuite's treatment: one-level default classes inlined, asset paths made absolute, unnamed
   robot geoms named ``g<k>_col``/``g<k>_vis``, unnamed object geoms ``g<i>``, the object body
   renamed ``main`` plus a free joint ``joint0`` (movable objects only) and a ``default_site``,
   and every name prefixed (``robot0_``, ``gripper0_``, ``mount0_``, ``<instance>_``).
2. They are merged in LIBERO's order: arena, robot (mount under ``robot0_base``, gripper under
   ``robot0_right_hand``), objects in BDDL order, then fixtures. Region sites of the workspace
   become box sites on the table/floor body; cameras get LIBERO's per-arena poses.
3. Port step (cached): the composed model is compiled once; visual-only meshes are rewritten as
   OBJ files (vertex-clustered down to ``max_faces``), textures are downscaled to
   ``texture_px``; collision meshes are copied byte for byte. The result is stored as
   ``$FOREWAM_CACHE/scenes/<key>/scene.xml`` + ``assets/``.
4. Loading: ``mujoco.MjSpec.from_file(scene.xml)`` then per-build edits with MjSpec (physics
   options, default fixture poses, optional pedestal-collision switch, robosuite's reset-time
   site hiding). ``home_qpos`` gives the post-``reset()`` robot pose.

Union scenes (:func:`build_union_scene`) compose several tasks into one model: every task's
objects, fixtures and arenas, each world standing its task's and parking the rest out of sight.

Compare with the real LIBERO via ``reference_mismatch`` / ``reference_model_diff`` on the dumps of
``tools/libero_reference.py`` (``tests/fixtures/libero/<suite>/task<k>.json|npz``).
"""

from __future__ import annotations

import copy
import functools
import hashlib
import json
import math
import os
import shutil
import sys
import time
import xml.etree.ElementTree as ET
from collections.abc import Sequence
import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

import mujoco
import numpy as np

from mjx_envs import sources
from mjx_envs.arenas import FLOOR_STYLE, WALL_STYLE, ArenaSpec, arena_for
from mjx_envs.bddl import Problem
from mjx_envs.objects import FREE_JOINT_DAMPING, NO_FREE_JOINT, libero_free_qpos_index, object_xml
from mjx_envs.tasks import get_task

__all__ = [
    "PortSettings",
    "SceneInfo",
    "RegionInfo",
    "FixturePlacement",
    "ObjectInfo",
    "build_scene",
    "build_union_scene",
    "load_scene",
    "load_union_scene",
    "union_scene",
    "union_task_scenes",
    "union_groups",
    "union_incompatibility",
    "home_qpos",
    "compose_xml",
    "load_init_state",
    "qpos_maps_from_layout",
    "sample_fixture_poses",
    "set_fixture_poses",
    "INIT_QPOS",
    "POLICY_CAMERAS",
    "PORT_VERSION",
    "reference_paths",
    "reference_mismatch",
    "format_mismatch",
    "reference_model_diff",
    "fixture_placement_arrays",
    "fixture_nominal_pose",
]

PORT_VERSION = 5  # bump when the composition or port output changes
_MESH_VERSION = 3  # bump when the mesh rewrite/decimation changes (shared mesh cache)
# LIBERO's MountedPanda / OnTheGroundPanda init_qpos (also the OSC nullspace target).
INIT_QPOS = (0.0, -1.61037389e-01, 0.0, -2.44459747e00, 0.0, 2.22675220e00, math.pi / 4)
POLICY_CAMERAS = ("agentview", "robot0_eye_in_hand")
ARM_DAMPING = (0.1, 0.1, 0.1, 0.1, 0.1, 0.01, 0.01)
# Distractor slots (PortSettings.distractors). LIBERO-Plus adds 1..5 objects of 13 grocery
# categories (bottles, boxes, cans, a bag) whose meshes are not on PyPI; LIBERO's own objects stand
# in for them: the first DISTRACTOR_SLOTS of this list that the task does not use (groceries first),
# each resting as LIBERO's init states hold that category (``distractor_rest_quat``).
DISTRACTOR_SLOTS = 5
DISTRACTOR_POOL = (
    "ketchup", "cream_cheese", "tomato_sauce", "salad_dressing", "butter", "alphabet_soup", "bbq_sauce",
    "chocolate_pudding", "orange_juice", "milk", "cookies", "glazed_rim_porcelain_ramekin", "red_coffee_mug",
    "white_yellow_mug", "black_book", "moka_pot",
)
DISTRACTOR_PREFIX = "distractor"
# Parked slots sit 1 m apart, high above the floor and behind the agentview camera (which looks
# along -x from x ~ 0.66 m, within +-75 degrees of azimuth), where no geom, camera or shadow
# reaches them; the env pins them there (no gravity drift, no contacts).
_PARK_XYZ = (12.0, 0.0, 4.0)


def distractor_categories(problem: Problem) -> tuple[str, ...]:
    """The DISTRACTOR_SLOTS stand-in categories of a task: pool order, skipping categories the
    task's objects or fixtures use."""
    used = {c.lower() for _, c in problem.objects + problem.fixtures}
    out = tuple(c for c in DISTRACTOR_POOL if c not in used)[:DISTRACTOR_SLOTS]
    if len(out) < DISTRACTOR_SLOTS:
        raise ValueError(f"only {len(out)} distractor categories left for {problem.problem_name}")
    return out


@functools.lru_cache(maxsize=None)
def _rest_quats() -> dict[str, tuple[float, ...]]:
    """category -> the orientation (wxyz) LIBERO's init states give it (first task and state that
    has it; LIBERO's sampler puts a category at one fixed orientation, yaw included, in all of them)."""
    from mjx_envs.tasks import SUITES as _SUITES, get_suite

    out: dict[str, tuple[float, ...]] = {}
    for suite in _SUITES:
        for t in get_suite(suite):
            row = np.asarray(t.init_states())[0]
            k = 0
            for _, cat in t.problem().objects:
                if cat in NO_FREE_JOINT:
                    continue
                i = libero_free_qpos_index(k)
                out.setdefault(cat, tuple(float(x) for x in row[i + 3:i + 7]))
                k += 1
    return out


def distractor_rest_quat(category: str) -> tuple[float, ...]:
    """How a stand-in rests (wxyz): as LIBERO's init states hold that category."""
    q = _rest_quats().get(category)
    if q is None:
        raise ValueError(f"distractor category {category!r} is in no LIBERO init state (its resting pose is unknown)")
    return q


def distractor_park(slot: int, category: str) -> tuple[float, ...]:
    """Parked pose (pos + quat wxyz) of distractor slot ``slot``: at rest orientation."""
    x, y, z = _PARK_XYZ
    return (x + float(slot), y, z) + distractor_rest_quat(category)


# Objects of a union scene that a task lacks (build_union_scene) park in a second row, 3 m beside
# the distractor slots' (still behind the agentview camera and out of every view); unrotated, as
# the env pins them there.
_UNION_PARK_DY = 3.0


def union_park(slot: int) -> tuple[float, ...]:
    """Parked pose (pos + quat wxyz) of the ``slot``-th object of a union scene that some task lacks."""
    x, y, z = _PARK_XYZ
    return (x + float(slot), y + _UNION_PARK_DY, z, 1.0, 0.0, 0.0, 0.0)


# Fixtures of a union scene that a task lacks (a cabinet, a microwave) park in a third row on the
# other side, 2 m apart (they are up to ~0.6 m wide): the env stands them there as that task's
# fixture "placement", through the per-world body poses that re-place fixtures at every reset.
_FIXTURE_PARK_DY, _FIXTURE_PARK_DX = -3.0, 2.0


def union_fixture_park(slot: int) -> tuple[float, ...]:
    """Parked pose (pos + quat wxyz) of the ``slot``-th fixture of a union scene that some task lacks."""
    x, y, z = _PARK_XYZ
    return (x + _FIXTURE_PARK_DX * slot, y + _FIXTURE_PARK_DY, z, 1.0, 0.0, 0.0, 0.0)


# A union scene of tasks of several arenas (libero_10's living room, kitchen and study) holds every
# arena once. Each arena's geometry (floor, walls, table, decor) hangs from one body ``arena<k>``; a
# world stands its task's arena at the origin and drops the k-th of the others ARENA_PARK_DZ * (k + 1)
# (static geoms: they collide with nothing there, and the floor hides them from every camera). The
# first arena keeps LIBERO's names, the others' names get the prefix ``arena<k>_``; the cameras are
# the first arena's (a world's agentview pose is its task's, per world), the lights all arenas'
# (a world lights only its task's). The robot carries RethinkMount when any task's does; a world of
# an OnTheGroundPanda task drops the mount below its base.
ARENA_PARK_DZ = -50.0
MOUNT_PARK_DZ = -30.0


def arena_body(k: int) -> str:
    """The body that carries the ``k``-th arena of a cross-arena union scene."""
    return f"arena{k}"


def _arena_park_z(k: int) -> float:
    """Where the ``k``-th arena of a cross-arena union scene stands when a world parks it."""
    return ARENA_PARK_DZ * (k + 1)


def arena_prefix(k: int) -> str:
    """The name prefix of the ``k``-th arena of a cross-arena union scene ('' for the first)."""
    return "" if k == 0 else f"arena{k}_"


# robosuite MUJOCO_NAMED_ATTRIBUTES: attributes that hold names and get the prefix.
_NAMED_ATTRS = (
    "class", "childclass", "name", "objname", "material", "texture", "joint", "joint1", "joint2",
    "jointinparent", "geom", "geom1", "geom2", "mesh", "fixed", "actuator", "tendon", "tendon1",
    "tendon2", "slidesite", "cranksite", "body", "body1", "body2", "hfield", "target", "prefix", "site",
)
# robosuite base.xml (world): global compiler/option/size/visual settings of every LIBERO scene.
_BASE_XML = """<mujoco model="base">
  <compiler angle="radian" inertiagrouprange="0 0"/>
  <option timestep="0.002" impratio="20" cone="elliptic" density="1.2" viscosity="0.00002"/>
  <size njmax="5000" nconmax="5000"/>
  <asset/>
  <visual><map znear="0.001"/></visual>
  <actuator/>
  <worldbody/>
  <equality/>
</mujoco>"""


def _log(msg: str) -> None:
    print(f"[forewam.scene] {msg}", file=sys.stderr, flush=True)


# ==============================================================================================
# Settings and result records
# ==============================================================================================
@dataclass(frozen=True)
class PortSettings:
    """Port-time settings (part of the cache key except where noted).

    max_faces: visual meshes with more faces are decimated to at most this many (0: keep all).
    texture_px: textures are downscaled so that their longer side is at most this (0: keep).
    pedestal_collision: keep MountedPanda's ``mount0_pedestal_col`` cylinder colliding as in
        LIBERO. MJX ``impl='jax'`` cannot collide cylinders with meshes; set False for it
        (applied at load time, not cached).
    cache: use/write the on-disk cache.
    """

    max_faces: int = 2000
    texture_px: int = 256
    pedestal_collision: bool = True
    cache: bool = True
    # The background bank: every texture of LIBERO's ``assets/textures`` added as an (unused) 2-D
    # texture + material named ``bg_<stem>``, downscaled to ``background_px``, so that the
    # background perturbation can swap floor / wall / table textures per world
    # (``mjx_envs.perturb``) without rebuilding the model. Render-only; physics unchanged.
    background_bank: bool = True
    background_px: int = 128
    # Distractor slots for the layout perturbation (LIBERO-Plus's added objects): DISTRACTOR_SLOTS
    # extra free objects (categories from DISTRACTOR_POOL absent from the task), parked out of
    # sight; ``mjx_envs.perturb`` places them per world. Off: the task's own scene, as LIBERO.
    distractors: bool = False

    def cache_fields(self) -> dict:
        out = {"max_faces": self.max_faces, "texture_px": self.texture_px,
               "background_bank": self.background_bank, "background_px": self.background_px}
        if self.distractors:  # keys of scenes without distractor slots are unchanged
            out["distractors"] = [DISTRACTOR_SLOTS, list(DISTRACTOR_POOL)]
        return out


@dataclass(frozen=True)
class RegionInfo:
    """A BDDL region. kind 'zone': a box site LIBERO adds to the workspace body (half widths of
    the range, half height 0.007); 'site': a site of an object/fixture XML; 'absent': the BDDL
    names a target that is not in the scene (LIBERO ignores it; ``site`` is '')."""

    name: str
    target: str
    kind: str
    site: str
    ranges: tuple[tuple[float, float, float, float], ...]
    yaw_rotation: tuple[float, float]


@dataclass(frozen=True)
class FixturePlacement:
    """How LIBERO re-places a fixture at every reset (``MultiRegionRandomSampler``).

    The body ``body`` gets pos ``(x, y, z)`` with ``(x, y)`` uniform in one of ``ranges``
    (world frame, ``(x_lo, y_lo, x_hi, y_hi)``, one range picked uniformly) and quat
    ``(cos(a/2), 0, 0, sin(a/2))`` with ``a`` uniform in ``yaw``.
    """

    fixture: str
    body: str
    region: str
    ranges: tuple[tuple[float, float, float, float], ...]
    z: float
    yaw: tuple[float, float]


@dataclass(frozen=True)
class ObjectInfo:
    name: str  # BDDL instance name
    category: str
    body: str  # root body ('<name>_main')
    free_joint: str | None  # '<name>_joint0' for movable objects
    joints: tuple[str, ...]  # all joints in the object's subtree
    contact_geoms: tuple[str, ...]  # group-0 geoms (robosuite contact_geoms)
    sites: tuple[str, ...]
    is_fixture: bool


@dataclass(frozen=True, eq=False)
class SceneInfo:
    """What the env needs to know about a composed scene.

    qpos_from_libero[i] = our qpos index of LIBERO's qpos entry i (len nq); same for qvel (len nv).
    """

    suite: str
    task_id: int
    task_name: str
    language: str  # policy instruction (from the file name)
    bddl_language: str
    problem_name: str
    robot: str  # 'MountedPanda' | 'OnTheGroundPanda'
    init_qpos: tuple[float, ...]
    objects: tuple[ObjectInfo, ...]  # movable objects, BDDL order
    fixtures: tuple[ObjectInfo, ...]  # fixtures (workspace excluded), BDDL order
    regions: tuple[RegionInfo, ...]
    fixture_placements: tuple[FixturePlacement, ...]
    goal: tuple[tuple[str, ...], ...]
    init_predicates: tuple[tuple[str, ...], ...]
    obj_of_interest: tuple[str, ...]
    cameras: tuple[str, ...]
    policy_cameras: tuple[str, ...]
    joint_names: tuple[str, ...]  # model joint order
    nq: int
    nv: int
    qpos_from_libero: np.ndarray
    qvel_from_libero: np.ndarray
    scene_xml: str
    cache_key: str
    state_sites: tuple[tuple[str, str, str], ...] = ()  # (fixture, predicate, site) e.g. burner shown when 'turnon'
    port_stats: dict = field(default_factory=dict)
    # distractor slots (PortSettings.distractors): not part of LIBERO's state layout (the qpos
    # maps skip them); parked at ``distractor_park`` [K, 7] (pos + quat wxyz) unless placed
    distractors: tuple[ObjectInfo, ...] = ()
    distractor_park: tuple[tuple[float, ...], ...] = ()
    # union scenes (build_union_scene): the scene's objects this task lacks, not part of its LIBERO
    # state layout, parked at ``parked_pose`` [P, 7] (pos + quat wxyz) for the whole episode
    parked: tuple[ObjectInfo, ...] = ()
    parked_pose: tuple[tuple[float, ...], ...] = ()
    # union scenes of several arenas: the name prefix of the task's arena in the model
    # (:func:`arena_prefix`), its agentview pose (pos + quat wxyz; the model's camera is the first
    # arena's) and the other arenas' lights (dark in its worlds); empty otherwise
    arena_prefix: str = ""
    agentview: tuple[float, ...] = ()
    dark_lights: tuple[str, ...] = ()

    @property
    def init_state_len(self) -> int:
        """Length of a LIBERO init-state row: ``1 + nq + nv`` of LIBERO's model (ours less the
        distractor slots)."""
        return 1 + len(self.qpos_from_libero) + len(self.qvel_from_libero)

    def object(self, name: str) -> ObjectInfo:
        for o in self.objects + self.fixtures:
            if o.name == name:
                return o
        raise KeyError(name)

    def region(self, name: str) -> RegionInfo:
        for r in self.regions:
            if r.name == name:
                return r
        raise KeyError(name)


# ==============================================================================================
# MJCF tree helpers (robosuite semantics)
# ==============================================================================================
def _fmt(v) -> str:
    return " ".join(repr(float(x)) for x in np.atleast_1d(np.asarray(v, dtype=np.float64)))


def _child(root: ET.Element, tag: str) -> ET.Element:
    el = root.find(tag)
    if el is None:
        el = ET.SubElement(root, tag)
    return el


def _load_component(path: Path) -> ET.Element:
    """Parse an MJCF file: inline one level of default classes (dropping <default>), make asset
    file paths absolute relative to the file's folder."""
    root = ET.parse(path).getroot()
    default = root.find("default")
    classes: dict[str | None, dict[str, dict[str, str]]] = {}
    if default is not None:
        for cls in default:
            classes[cls.get("class")] = {c.tag: dict(c.attrib) for c in cls}
    for el in root.iter():
        name = el.attrib.pop("class", None)
        if name is not None:
            for k, v in classes.get(name, {}).get(el.tag, {}).items():
                el.attrib.setdefault(k, v)
    if default is not None:
        root.remove(default)
    folder = path.parent.resolve()
    for node in _child(root, "asset").findall("./*[@file]"):
        node.set("file", str(folder / node.get("file")))
    for tag in ("worldbody", "actuator", "sensor", "tendon", "equality", "contact"):
        _child(root, tag)
    return root


def _add_prefix(root: ET.Element, prefix: str) -> None:
    for el in root.iter():
        for a in _NAMED_ATTRS:
            v = el.get(a)
            if v is not None and not v.startswith(prefix):
                el.set(a, prefix + v)


def _name_model_geoms(root: ET.Element) -> None:
    """robosuite MujocoXMLModel: unnamed geoms -> g<k>_col (group 0/None) / g<k>_vis (group 1)."""
    ctr = {"col": 0, "vis": 0}
    for el in root.iter("geom"):
        if el.get("name") is None:
            kind = "vis" if el.get("group") == "1" else "col"
            el.set("name", f"g{ctr[kind]}_{kind}")
            ctr[kind] += 1


# robosuite collision-geom colours (group 0 geoms get this rgba and lose their material)
_ROBOT_COL, _GRIPPER_COL, _MOUNT_COL, _ENV_COL = (0, 0.5, 0, 1), (0, 0, 0.5, 1), (0.5, 0.5, 0, 1), (0.5, 0.5, 0, 1)


def _recolor_collision(root: ET.Element, rgba, exclude=()) -> None:
    for g in root.iter("geom"):
        if g.get("group") in (None, "0") and g.get("name") not in exclude:
            g.set("rgba", _fmt(rgba))
            g.attrib.pop("material", None)


def _merge(dst: ET.Element, src: ET.Element, into: ET.Element | None) -> None:
    """robosuite MujocoXML.merge: worldbody children (into ``into``), assets (dedup by tag+name),
    actuators, sensors, tendons, equalities, contacts."""
    if into is not None:
        for el in list(src.find("worldbody")):
            into.append(el)
    _merge_assets(dst, src)
    for tag in ("actuator", "sensor", "tendon", "equality", "contact"):
        s = src.find(tag)
        if s is not None:
            d = _child(dst, tag)
            for el in list(s):
                d.append(el)


def _merge_assets(dst: ET.Element, src: ET.Element) -> None:
    d = _child(dst, "asset")
    have = {(a.tag, a.get("name")) for a in d}
    for a in list(src.find("asset")):
        if (a.tag, a.get("name")) not in have:
            d.append(a)
            have.add((a.tag, a.get("name")))


def _find_body(root: ET.Element, name: str) -> ET.Element:
    for b in root.iter("body"):
        if b.get("name") == name:
            return b
    raise KeyError(f"body {name!r} not found")


def _vec(s: str | None, n: int = 3) -> np.ndarray:
    if s is None:
        return np.zeros(n)
    return np.array([float(x) for x in s.split()])


# ==============================================================================================
# Components
# ==============================================================================================
def _mount_xml(mounted: bool) -> ET.Element:
    rs = sources.robosuite_root()
    return _load_component(rs / ("mounts/rethink_mount.xml" if mounted else "mounts/null_mount.xml"))


def _mount_top(mounted: bool) -> np.ndarray:
    return np.array([0.0, 0.0, -0.01]) if mounted else np.zeros(3)


def robot_base_pos(arena: ArenaSpec) -> np.ndarray:
    """World position of ``robot0_base`` in ``arena``: LIBERO's base offset less the bottom offset of
    its mount (RethinkMount or NullMount), as robosuite's ``set_base_xpos`` places it. [3]"""
    mount_bottom = _vec(_mount_xml(arena.mounted).find("worldbody/body").get("pos"))
    return np.asarray(arena.robot_base) - (mount_bottom - _mount_top(arena.mounted))


def _robot(arena: ArenaSpec, mounted: bool | None = None) -> ET.Element:
    """Panda arm with mount and gripper merged, prefixes applied, base placed (robosuite order).
    ``mounted``: the mount to carry (default: the arena's; a union scene of several arenas carries
    RethinkMount if any of them does), the base stands where ``arena``'s own mount puts it."""
    mounted = arena.mounted if mounted is None else mounted
    rs = sources.robosuite_root()
    robot = _load_component(rs / "robots/panda/robot.xml")
    _name_model_geoms(robot)
    arm_joints = list(robot.find("worldbody").iter("joint"))
    _add_prefix(robot, "robot0_")
    _recolor_collision(robot.find("worldbody"), _ROBOT_COL)
    # RobotModel defaults (force=False), then the Panda classes' damping (force=True).
    for i, j in enumerate(arm_joints):
        j.attrib.setdefault("frictionloss", repr(0.1))
        j.attrib.setdefault("armature", repr(5.0 / (i + 1)))
        j.set("damping", repr(ARM_DAMPING[i]))
    base = robot.find("worldbody/body")  # robot0_base

    # Mount: RethinkMount (MountedPanda) or NullMount (OnTheGroundPanda), prefix mount0_.
    mount = _mount_xml(mounted)
    _name_model_geoms(mount)
    _add_prefix(mount, "mount0_")
    _recolor_collision(mount.find("worldbody"), _MOUNT_COL)
    mount_root = mount.find("worldbody/body")
    mount_root.set("pos", _fmt(_vec(base.get("pos")) - _mount_top(mounted)))
    _merge(robot, mount, base)

    gripper = _load_component(rs / "grippers/panda_gripper.xml")
    _name_model_geoms(gripper)
    _add_prefix(gripper, "gripper0_")
    _recolor_collision(gripper.find("worldbody"), _GRIPPER_COL)
    _merge(robot, gripper, _find_body(robot, "robot0_right_hand"))

    base.set("pos", _fmt(robot_base_pos(arena)))
    return robot


def _arena(arena: ArenaSpec, problem: Problem, k: int | None = None, zones: Sequence[str] | None = None
           ) -> ET.Element:
    """The arena MJCF with LIBERO's edits (styles, table size, cameras) and the problem's table zones
    (``zones``: only these region names). ``k``: the arena's index in a union scene of several
    arenas: its geometry hangs from body :func:`arena_body`, its names get :func:`arena_prefix`, and
    only the first arena keeps its cameras."""
    root = _load_component(sources.asset_root() / arena.scene_xml)
    _recolor_collision(root.find("worldbody"), _ENV_COL, exclude=("floor",))
    asset = root.find("asset")
    for tex_name, style, table in (("texplane", arena.floor_style, FLOOR_STYLE), ("tex-wall", arena.wall_style, WALL_STYLE)):
        tex = asset.find(f"./texture[@name='{tex_name}']")
        if tex is not None:
            tex.set("file", str(Path(tex.get("file")).parent / table[style]))
    wb = root.find("worldbody")
    if arena.table_full_size is not None:  # TableArena / KitchenTableArena.configure_location
        half = np.asarray(arena.table_full_size) / 2
        offset = np.asarray(arena.workspace_offset)
        floor = wb.find("./geom[@name='floor']")
        floor.set("pos", _fmt([0, 0, 0]))
        table = wb.find("./body[@name='table']")
        table.set("pos", _fmt(np.array([0, 0, -half[2]]) + offset))
        col = table.find("./geom[@name='table_collision']")
        col.set("size", _fmt(half))
        col.set("friction", _fmt(arena.table_friction))
        table.find("./geom[@name='table_visual']").set("size", _fmt(half))
        table.find("./site[@name='table_top']").set("pos", _fmt([0, 0, half[2]]))
        for i, (dx, dy) in enumerate(((0.1, 0.1), (-0.1, 0.1), (-0.1, -0.1), (0.1, -0.1))):
            leg = table.find(f"./geom[@name='table_leg{i + 1}_visual']")
            x = math.copysign(1, dx) * half[0] - dx if half[0] > abs(dx * 2.0) else 0.0
            y = math.copysign(1, dy) * half[1] - dy if half[1] > abs(dy * 2.0) else 0.0
            z = (offset[2] - half[2]) / 2.0
            leg.set("pos", _fmt([x, y, -z]))
            leg.set("size", _fmt([0.025, z]))
    for name, pos, quat in arena.cameras:  # Arena.set_camera: edit if present else append
        cam = next((c for c in wb.iter("camera") if c.get("name") == name), None)
        if cam is None:
            cam = ET.SubElement(wb, "camera", {"name": name})
        cam.set("pos", _fmt(pos))
        cam.set("quat", _fmt(quat))
    prefix = ""
    if k is not None:
        prefix = arena_prefix(k)
        for i, light in enumerate(wb.findall("light")):  # (named: a world darkens other arenas' lights)
            light.attrib.setdefault("name", f"light{i}")
        holder = ET.Element("body", {"pos": "0 0 0"})
        for el in list(wb):
            if el.tag == "light" or (el.tag == "camera" and k == 0):
                continue
            wb.remove(el)
            if el.tag != "camera":
                holder.append(el)
        wb.insert(0, holder)
        _add_prefix(root, prefix)  # (zone sites below keep their region names)
        holder.set("name", arena_body(k))
    # Table zones: box sites on the workspace body (LIBERO TargetZone).
    body = _find_body(root, prefix + arena.workspace_body)
    for r in problem.regions:
        if arena.workspace in r.name and (zones is None or r.name in zones):
            x0, y0, x1, y1 = r.ranges[0]
            pos = np.array([(x1 + x0) / 2, (y1 + y0) / 2, 0.02]) + np.asarray(arena.zone_offset)
            ET.SubElement(body, "site", {
                "name": r.name, "pos": _fmt(pos), "quat": _fmt([1, 0, 0, 0]), "rgba": _fmt(r.rgba),
                "size": _fmt([(x1 - x0) / 2, (y1 - y0) / 2, 0.007]), "type": "box",
            })
    return root


@dataclass
class _Obj:
    name: str
    category: str
    xml: ET.Element
    body: ET.Element
    bottom_offset: np.ndarray
    is_fixture: bool


def _object(name: str, category: str, is_fixture: bool) -> _Obj:
    """robosuite MujocoXMLObject (obj_type='all', no duplicated collision geoms)."""
    root = _load_component(sources.asset_root() / object_xml(category))
    obj = copy.deepcopy(root.find("./worldbody/body/body[@name='object']"))
    if obj is None:
        raise ValueError(f"{object_xml(category)}: no worldbody/body/body[@name='object']")
    obj.set("name", "main")
    for i, g in enumerate(g for g in obj.iter("geom")):
        if g.get("name") is None:
            g.set("name", f"g{i}")
    if not is_fixture and category not in NO_FREE_JOINT:
        ET.SubElement(obj, "joint", {"type": "free", "damping": repr(FREE_JOINT_DAMPING), "name": "joint0"})
    ET.SubElement(obj, "site", {"pos": "0 0 0", "size": "0.002 0.002 0.002", "rgba": "1 0 0 0",
                                "type": "sphere", "group": "0", "name": "default_site"})
    prefix = f"{name}_"
    _add_prefix(obj, prefix)
    _add_prefix(root, prefix)  # assets (+ the original tree)
    bottom = root.find(f"./worldbody/body/site[@name='{prefix}bottom_site']")
    return _Obj(name, category, root, obj, _vec(bottom.get("pos")) if bottom is not None else np.zeros(3), is_fixture)


def _fixture_placements(problem: Problem, arena: ArenaSpec, objs: dict[str, _Obj]) -> list[FixturePlacement]:
    regions = {r.name: r for r in problem.regions}
    out = []
    for pred in problem.init:
        if pred[0] != "on" or len(pred) != 3 or pred[2] not in regions:
            continue
        name, region = pred[1], regions[pred[2]]
        if region.target in objs or name not in objs or not objs[name].is_fixture:
            continue
        ox, oy, oz = arena.workspace_offset
        ranges = tuple((x0 + ox, y0 + oy, x1 + ox, y1 + oy) for x0, y0, x1, y1 in region.ranges)
        z = arena.fixture_z_offset + oz - float(objs[name].bottom_offset[-1])
        out.append(FixturePlacement(name, f"{name}_main", region.name, ranges, z, tuple(region.yaw_rotation)))
    return out


def _point(name: str, xyz) -> FixturePlacement:
    """A one-point 'sampler' of a body that no LIBERO region places (region ''): it stands at xyz,
    unrotated (body_pos is its parent's frame)."""
    x, y, z = (float(v) for v in xyz)
    return FixturePlacement(name, name, "", ((x, y, x, y),), z, (0.0, 0.0))


def _arena_placements(arenas: Sequence[ArenaSpec], own: int, mounted: bool) -> list[FixturePlacement]:
    """The poses a world of a task of arena ``arenas[own]`` gives a cross-arena union scene's arena
    bodies (its own at the origin, the others parked below), the robot's base (its arena's) and, if
    the model carries RethinkMount (``mounted``), the mount (parked below the base for an
    OnTheGroundPanda task)."""
    out = [_point(arena_body(k), (0.0, 0.0, 0.0 if k == own else _arena_park_z(k)))
           for k in range(len(arenas))]
    out.append(_point("robot0_base", robot_base_pos(arenas[own])))
    if mounted:
        out.append(_point("mount0_base", -_mount_top(True) if arenas[own].mounted else (0.0, 0.0, MOUNT_PARK_DZ)))
    return out


def compose_xml(problem: Problem, distractors: bool = False, parked: Sequence[str] = (),
                slot_categories: Sequence[str] | None = None,
                parked_fixtures: Sequence[str] = (),
                arena_zones: dict[str, Sequence[str]] | None = None,
                extent: float | None = None) -> tuple[str, dict]:
    """The full MJCF of a task (absolute asset paths, LIBERO's fixture XML-default poses) and
    composition facts (objects, fixtures, placements; ``distractors``: the parked distractor
    slots, appended last so that LIBERO's joints keep their qpos addresses; their categories are
    :func:`distractor_categories` unless ``slot_categories`` names them, as a union scene does).
    ``parked``: objects (of a union problem) whose bodies start at :func:`union_park` poses, in
    this order; ``parked_fixtures``: fixtures that start at :func:`union_fixture_park` poses.
    ``arena_zones``: a union scene of several arenas, {problem class: the region names whose table
    zones its arena holds}, the problem's own class first (each arena then hangs from
    :func:`arena_body`; the others start parked, :data:`ARENA_PARK_DZ`). ``extent``: the model's
    ``stat.extent`` (a union scene takes its tasks' own, not the one its parked bodies span)."""
    arena = arena_for(problem.problem_name)
    arenas = [arena] if arena_zones is None else [arena_for(n) for n in arena_zones]
    if arenas[0] != arena:
        raise ValueError(f"arena_zones must start with the problem's own class {problem.problem_name}")
    world = ET.fromstring(_BASE_XML)
    if extent is not None:
        ET.SubElement(world, "statistic", {"extent": repr(float(extent))})
    if arena_zones is None:
        arena_xmls = [_arena(arena, problem)]
    else:
        arena_xmls = [_arena(a, problem, k, zones=tuple(z))
                      for k, (a, z) in enumerate(zip(arenas, arena_zones.values()))]
        for k, x in enumerate(arena_xmls[1:], start=1):
            x.find(f"worldbody/body[@name='{arena_body(k)}']").set("pos", _fmt([0, 0, _arena_park_z(k)]))
    mounted = any(a.mounted for a in arenas)
    robot_xml = _robot(arena, mounted=mounted)
    workspaces = {a.workspace for a in arenas}
    objs: dict[str, _Obj] = {}
    for name, cat in problem.objects:
        objs[name] = _object(name, cat, is_fixture=False)
    for name, cat in problem.fixtures:
        if cat in workspaces or name in workspaces:
            continue
        objs[name] = _object(name, cat, is_fixture=True)
    for x in arena_xmls:
        _merge(world, x, world.find("worldbody"))
    _merge(world, robot_xml, world.find("worldbody"))
    ordered = [o for o in objs.values() if not o.is_fixture] + [o for o in objs.values() if o.is_fixture]
    parks = [(n, union_park(i)) for i, n in enumerate(parked)]
    parks += [(n, union_fixture_park(i)) for i, n in enumerate(parked_fixtures)]
    for name, park in parks:
        objs[name].body.set("pos", _fmt(park[:3]))
        objs[name].body.set("quat", _fmt(park[3:]))
    for o in ordered:
        _merge_assets(world, o.xml)
        world.find("worldbody").append(o.body)
    placements = _fixture_placements(problem, arena, objs)
    extra = []
    if distractors:
        cats = distractor_categories(problem) if slot_categories is None else tuple(slot_categories)
        for i, cat in enumerate(cats):
            o = _object(f"{DISTRACTOR_PREFIX}{i}", cat, is_fixture=False)
            park = distractor_park(i, cat)
            o.body.set("pos", _fmt(park[:3]))
            o.body.set("quat", _fmt(park[3:]))
            _merge_assets(world, o.xml)
            world.find("worldbody").append(o.body)
            extra.append(o)
    facts = {"arena": arena, "objects": ordered, "placements": placements, "distractors": extra,
             "arenas": tuple(arenas), "mounted": mounted,
             "arena_lights": tuple(tuple(li.get("name") for li in x.find("worldbody").findall("light"))
                                   for x in arena_xmls)}
    return ET.tostring(world, encoding="unicode"), facts


BACKGROUND_PREFIX = "bg_"


def background_textures() -> list[Path]:
    """LIBERO's scene texture set (``assets/textures/*.png``), sorted by name."""
    return sorted((sources.asset_root() / "textures").glob("*.png"))


def _add_background_bank(xml: str) -> str:
    """Append the background bank (see ``PortSettings.background_bank``) to a composed MJCF."""
    root = ET.fromstring(xml)
    asset = root.find("asset")
    for f in background_textures():
        name = BACKGROUND_PREFIX + f.stem
        ET.SubElement(asset, "texture", {"name": name, "type": "2d", "file": str(f)})
        ET.SubElement(asset, "material", {"name": name, "texture": name})
    return ET.tostring(root, encoding="unicode")


# ==============================================================================================
# Port: decimate visual meshes, downscale textures, write the cache
# ==============================================================================================
def _cluster_decimate(v: np.ndarray, f: np.ndarray, uv: np.ndarray | None, ft: np.ndarray | None,
                      max_faces: int) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Vertex-clustering decimation.

    v [V,3], f [F,3] vertex indices, uv [T,2] / ft [F,3] texcoord indices (or None).
    Positions are welded and corners split by (position, UV) (see ``_split_uv``) so UV seams
    survive; cells of a uniform grid merge corners with similar position (and similar UV, on a
    UV grid as coarse as the position grid). Returns (verts [V',3], faces [F',3],
    uvs [V',2] or None), one UV per output vertex, faces <= max_faces.
    """
    pos, faces_c, tex = _split_uv(v, f, uv, ft)
    lo, hi = pos.min(0), pos.max(0)
    diag = float(np.linalg.norm(hi - lo)) or 1.0

    def attempt(cell: float):
        k = np.floor((pos - lo) / cell).astype(np.int64).clip(0, 4095)
        key = k[:, 0] | (k[:, 1] << 12) | (k[:, 2] << 24)
        if tex is not None:  # UV grid as coarse as the position grid (at most 64 per unit)
            n_uv = int(min(64, max(2, diag / cell)))
            t = np.floor(np.mod(tex, 1.0) * n_uv).astype(np.int64).clip(0, 63)
            key = key | (t[:, 0] << 36) | (t[:, 1] << 42)
        _, ids = np.unique(key, return_inverse=True)
        ids = ids.reshape(-1)
        nf = ids[faces_c]
        nf = nf[(nf[:, 0] != nf[:, 1]) & (nf[:, 1] != nf[:, 2]) & (nf[:, 0] != nf[:, 2])]
        s = np.sort(nf, axis=1)
        _, first = np.unique(s[:, 0] * (n_ids := ids.max() + 1) ** 2 + s[:, 1] * n_ids + s[:, 2], return_index=True)
        return ids, nf[np.sort(first)]

    # Geometric search for the smallest cell that meets the face budget.
    lo_c, hi_c = diag / 4096.0, diag / 2.0
    best = attempt(hi_c)
    for _ in range(20):
        mid = math.sqrt(lo_c * hi_c)
        ids, nf = attempt(mid)
        if len(nf) <= max_faces:
            best, hi_c = (ids, nf), mid
        else:
            lo_c = mid
        if hi_c / lo_c < 1.05:
            break
    ids, nf = best
    # Representative per cluster: the member closest to the cluster mean.
    n = ids.max() + 1
    cnt = np.bincount(ids, minlength=n).astype(np.float64)
    mean = np.stack([np.bincount(ids, pos[:, k], minlength=n) for k in range(3)], 1) / np.maximum(cnt, 1)[:, None]
    d = np.linalg.norm(pos - mean[ids], axis=1)
    order = np.lexsort((d, ids))
    first = order[np.r_[0, np.flatnonzero(np.diff(ids[order])) + 1]]
    rep = np.empty(n, dtype=np.int64)
    rep[ids[first]] = first
    used = np.unique(nf)
    remap = -np.ones(n, dtype=np.int64)
    remap[used] = np.arange(len(used))
    out_v = pos[rep[used]]
    out_uv = tex[rep[used]] if tex is not None else None
    return out_v, remap[nf], out_uv


def _decimate(v, f, uv, ft, max_faces):
    """Visual-mesh decimation used by the port (vertex clustering; a quadric pass via
    fast_simplification with per-vertex UV transfer was tried and looked worse on the textured
    scans, see the report)."""
    return _cluster_decimate(v, f, uv, ft, max_faces)


def _write_obj(path: Path, v: np.ndarray, f: np.ndarray, uv: np.ndarray | None) -> None:
    lines = [f"v {a:.7g} {b:.7g} {c:.7g}" for a, b, c in v]
    if uv is not None:
        # MuJoCo flips v when reading OBJ texcoords; write (u, 1 - v) so the result round-trips.
        lines += [f"vt {a:.7g} {1.0 - b:.7g}" for a, b in uv]
        lines += [f"f {a + 1}/{a + 1} {b + 1}/{b + 1} {c + 1}/{c + 1}" for a, b, c in f]
    else:
        lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in f]
    path.write_text("\n".join(lines) + "\n")


def _mesh_arrays(m: mujoco.MjModel, i: int):
    """Vertices in the asset frame (scale applied), faces, texcoords of compiled mesh i."""
    va, vn = m.mesh_vertadr[i], m.mesh_vertnum[i]
    fa, fn = m.mesh_faceadr[i], m.mesh_facenum[i]
    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, m.mesh_quat[i])
    v = m.mesh_vert[va:va + vn].astype(np.float64) @ R.reshape(3, 3).T + m.mesh_pos[i]
    f = m.mesh_face[fa:fa + fn].astype(np.int64)
    uv = ft = None
    tn = m.mesh_texcoordnum[i]
    if tn > 0:
        ta = m.mesh_texcoordadr[i]
        uv = m.mesh_texcoord[ta:ta + tn].astype(np.float64)
        ft = m.mesh_facetexcoord[fa:fa + fn].astype(np.int64)
    return v, f, uv, ft


def _port(xml: str, out_dir: Path, settings: PortSettings) -> dict:
    """Compile the composed XML once, write scene.xml + assets/ into out_dir. Returns stats."""
    import cv2

    t0 = time.time()
    root = ET.fromstring(xml)
    m0 = mujoco.MjModel.from_xml_string(xml)
    _log(f"compiled composed model in {time.time() - t0:.1f}s: {m0.nmesh} meshes, "
         f"{int(m0.mesh_facenum.sum())} faces, {m0.ntex} textures")
    assets = out_dir / "assets"
    assets.mkdir(parents=True, exist_ok=True)
    colliding = np.zeros(m0.nmesh, dtype=bool)
    for g in range(m0.ngeom):
        if m0.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH and (m0.geom_contype[g] or m0.geom_conaffinity[g]):
            colliding[m0.geom_dataid[g]] = True
    mesh_nodes = root.find("asset").findall("mesh")
    stats = {"faces_before": int(m0.mesh_facenum.sum()), "faces_after": 0, "decimated": 0, "copied": 0}
    written: dict[tuple, str] = {}
    for node in mesh_nodes:
        i = mujoco.mj_name2id(m0, mujoco.mjtObj.mjOBJ_MESH, node.get("name"))
        src = Path(node.get("file"))
        if colliding[i] or (settings.max_faces <= 0):
            key = ("copy", str(src))
            if key not in written:
                dst = f"{len(written):03d}_{src.name}"
                shutil.copyfile(src, assets / dst)
                written[key] = dst
            node.set("file", f"assets/{written[key]}")
            stats["copied"] += 1
            stats["faces_after"] += int(m0.mesh_facenum[i])
            continue
        key = ("obj", str(src), node.get("scale", ""))
        if key not in written:
            # Shared across scenes: same source file + scale + settings -> same OBJ.
            h = hashlib.sha256(json.dumps([_MESH_VERSION, str(src), src.stat().st_size, node.get("scale", ""),
                                           settings.max_faces]).encode()).hexdigest()[:20]
            shared = sources.cache_dir() / "meshes" / f"{h}.obj"
            meta = shared.with_suffix(".json")
            if not (shared.exists() and meta.exists()):
                v, f, uv, ft = _mesh_arrays(m0, i)
                nf0 = len(f)
                if len(f) > settings.max_faces:
                    v, f, uv = _decimate(v, f, uv, ft, settings.max_faces)
                elif uv is not None:
                    v, f, uv = _split_uv(v, f, uv, ft)
                shared.parent.mkdir(parents=True, exist_ok=True)
                tmp = shared.with_suffix(f".tmp{os.getpid()}")
                _write_obj(tmp, v, f, uv)
                tmp.replace(shared)
                meta.write_text(json.dumps({"faces": len(f), "faces_before": nf0}))
            info = json.loads(meta.read_text())
            dst = f"{len(written):03d}_{src.stem}.obj"
            shutil.copyfile(shared, assets / dst)
            written[key] = dst
            written[key + ("faces",)] = info["faces"]
            stats["decimated"] += int(info["faces"] < info["faces_before"])
        node.set("file", f"assets/{written[key]}")
        node.attrib.pop("scale", None)
        stats["faces_after"] += int(written[key + ("faces",)])
    tex_written: dict[str, str] = {}
    for node in root.find("asset").findall("texture"):
        if node.get("file") is None:
            continue
        src = node.get("file")
        if src not in tex_written:
            img = cv2.imread(src, cv2.IMREAD_UNCHANGED)
            if img is None:
                raise sources.SourceError(f"cannot read texture {src}")
            h, w = img.shape[:2]
            s = settings.texture_px
            if (node.get("name") or "").startswith(BACKGROUND_PREFIX):
                s = settings.background_px
            if s > 0 and max(h, w) > s:
                k = s / max(h, w)
                img = cv2.resize(img, (max(1, round(w * k)), max(1, round(h * k))), interpolation=cv2.INTER_AREA)
            dst = f"tex{len(tex_written):03d}_{Path(src).stem}.png"
            cv2.imwrite(str(assets / dst), img)
            tex_written[src] = dst
        node.set("file", f"assets/{tex_written[src]}")
        # Keep MuJoCo's colour-space decision for the source file (cv2 drops PNG sRGB chunks).
        t = mujoco.mj_name2id(m0, mujoco.mjtObj.mjOBJ_TEXTURE, node.get("name")) if node.get("name") else -1
        if t >= 0 and node.get("colorspace") is None:
            cs = int(m0.tex_colorspace[t])
            if cs in (int(mujoco.mjtColorSpace.mjCOLORSPACE_LINEAR), int(mujoco.mjtColorSpace.mjCOLORSPACE_SRGB)):
                node.set("colorspace", "sRGB" if cs == int(mujoco.mjtColorSpace.mjCOLORSPACE_SRGB) else "linear")
    stats["textures"] = len(tex_written)
    (out_dir / "scene.xml").write_text(ET.tostring(root, encoding="unicode"))
    stats["port_seconds"] = round(time.time() - t0, 2)
    return stats


def _split_uv(v, f, uv, ft):
    """Weld duplicate positions (1e-6 of the extent) and equal UVs (1e-5), then one vertex per
    (position, UV) pair: returns (verts [C,3], faces [F,3], uvs [C,2] or None). Many LIBERO scans
    are triangle soups (3 vertices per face); welding makes them decimatable."""
    scale = float(np.ptp(v, axis=0).max()) or 1.0
    _, pid = np.unique(np.round(v / (scale * 1e-6)).astype(np.int64), axis=0, return_inverse=True)
    pid = pid.reshape(-1)
    if uv is None or ft is None:
        keys = pid[f.reshape(-1)][:, None]
    else:
        t = np.round(uv * 1e5).astype(np.int64)[ft.reshape(-1)]
        keys = np.concatenate([pid[f.reshape(-1)][:, None], t], axis=1)
    uk, first, inv = np.unique(keys, axis=0, return_index=True, return_inverse=True)
    corner_v = f.reshape(-1)[first]
    out_uv = None if (uv is None or ft is None) else uv[ft.reshape(-1)[first]]
    return v[corner_v], inv.reshape(-1, 3), out_uv


# ==============================================================================================
# Build (with cache) and helpers
# ==============================================================================================
def _cache_key(suite: str, task_id: int, bddl_text: str, settings: PortSettings) -> str:
    blob = json.dumps({
        "port": PORT_VERSION, "suite": suite, "task": task_id,
        "bddl": hashlib.sha256(bddl_text.encode()).hexdigest(),
        "sources": sources.source_fingerprint(), "settings": settings.cache_fields(),
        "mujoco": mujoco.__version__,
    }, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:20]


def _quat_yaw(a: float) -> np.ndarray:
    return np.array([math.cos(a / 2), 0.0, 0.0, math.sin(a / 2)])


def build_scene(suite: str, task_id: int, *, settings: PortSettings | None = None
                ) -> tuple[mujoco.MjModel, SceneInfo]:
    """Compose (or load from cache) task ``task_id`` of ``suite``.

    Returns the compiled model (fixtures at the centre of their regions, mid yaw; use
    :func:`sample_fixture_poses` + :func:`set_fixture_poses` per reset) and its
    :class:`SceneInfo`. Needs the LIBERO sources; a cached scene folder alone can be loaded
    with :func:`load_scene` (e.g. on a machine without the assets).
    """
    settings = settings or PortSettings()
    task = get_task(suite, task_id)
    problem = task.problem()
    key = _cache_key(suite, task_id, task.bddl_path().read_text(), settings)
    out_dir = sources.cache_dir() / "scenes" / key
    scene_xml, info_file = out_dir / "scene.xml", out_dir / "scene_info.json"
    if settings.cache and scene_xml.exists() and info_file.exists():
        return load_scene(out_dir, pedestal_collision=settings.pedestal_collision)
    xml, facts = compose_xml(problem, settings.distractors)
    if settings.background_bank:
        xml = _add_background_bank(xml)
    stats = _port_cached(xml, out_dir, settings, f"{suite} task {task_id}")
    prefixes = tuple(f"{o.name}_" for o in facts["objects"] + facts["distractors"])
    candidates = tuple(site for o in facts["objects"] if (site := _state_site(o)))
    model, xml_frames = _load_model(scene_xml, facts["placements"], prefixes, True,
                                    state_sites=tuple(name for _, _, name in candidates))
    info = _scene_info(task, problem, model, facts, str(scene_xml), key, stats)
    info_file.write_text(json.dumps(_info_to_dict(info, xml_frames), indent=1))
    if settings.pedestal_collision:
        return model, info
    return load_scene(out_dir, pedestal_collision=False)


def _port_cached(xml: str, out_dir: Path, settings: PortSettings, label: str) -> dict:
    """Port a composed MJCF into ``out_dir`` (atomically: a temporary folder renamed) unless the
    cache holds it. Returns the port stats."""
    scene_xml, stats_file = out_dir / "scene.xml", out_dir / "port_stats.json"
    if not (settings.cache and scene_xml.exists() and stats_file.exists()):
        tmp = out_dir.with_name(out_dir.name + f".tmp{os.getpid()}")
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
        _log(f"porting {label} -> {out_dir}")
        stats = _port(xml, tmp, settings)
        (tmp / "port_stats.json").write_text(json.dumps(stats, indent=1))
        shutil.rmtree(out_dir, ignore_errors=True)
        tmp.rename(out_dir)
        _log(f"ported: {stats}")
    return json.loads(stats_file.read_text())


def _scene_folder_spec(scene_dir: str | Path, pedestal_collision: bool, others: Sequence[SceneInfo] = ()):
    """(spec with the load-time edits, fixture XML frames, SceneInfo) of a ported scene folder.
    ``others``: a union scene's other tasks' infos (their objects' sites are hidden and their state
    sites get render twins too: a stove that the first task lacks)."""
    scene_dir = Path(scene_dir)
    d = json.loads((scene_dir / "scene_info.json").read_text())
    info = _info_from_dict(d, str(scene_dir / "scene.xml"))
    every = (info,) + tuple(others)
    prefixes = tuple(dict.fromkeys(f"{o.name}_" for i in every
                                   for o in i.objects + i.fixtures + i.distractors + i.parked))
    spec, frames = _load_spec(scene_dir / "scene.xml", info.fixture_placements, prefixes, pedestal_collision,
                              xml_frames=d["xml_frames"],
                              state_sites=tuple(dict.fromkeys(site for i in every for _, _, site in i.state_sites)))
    return spec, frames, info


def load_scene(scene_dir: str | Path, *, pedestal_collision: bool = True) -> tuple[mujoco.MjModel, SceneInfo]:
    """Load a ported scene folder (``scene.xml``, ``assets/``, ``scene_info.json``) without the
    LIBERO sources: the portable part of the cache (about 5 MB per task)."""
    spec, frames, info = _scene_folder_spec(scene_dir, pedestal_collision)
    return _compile(spec, frames), info


def scene_mjcf(scene_dir: str | Path, *, pedestal_collision: bool = True) -> str:
    """The MJCF of a ported scene folder as the env loads it (LIBERO's options, fixtures at their
    regions' centres, robosuite's hidden sites), written by MjSpec, for other MuJoCo builds (e.g.
    LIBERO's own MuJoCo in tools/c_replay.py). Mesh and texture files stay relative to the folder.
    Not in it: the massless fixture roots' inertial frames that loading sets after compiling
    (cosmetic; ``body_ipos/body_iquat`` of the loaded model carry them)."""
    spec, _, _ = _scene_folder_spec(scene_dir, pedestal_collision)
    return spec.to_xml()


def bundle_dir(bundle: str | Path, suite: str, task: int) -> Path:
    """A task's folder in a scene bundle: ``scene/`` (a ported scene), ``init_states.npy`` and
    ``problem.bddl`` (the task's BDDL: goal predicates and objects for the scripted expert)."""
    return Path(bundle) / f"{suite}_task{task}"


def export_bundle_task(bundle: str | Path, suite: str, task: int, distractors: bool = True) -> Path:
    """Copy a task's ported scene, its LIBERO init states and its BDDL into the bundle (for machines
    without the LIBERO sources, e.g. a GPU host); ``distractors``: also the scene with distractor
    slots (``scene_distractors/``, for the layout perturbation). Returns the task's folder."""
    _, info = build_scene(suite, task)
    t = get_task(suite, task)
    dst = bundle_dir(bundle, suite, task)
    shutil.rmtree(dst, ignore_errors=True)
    shutil.copytree(Path(info.scene_xml).parent, dst / "scene")
    if distractors:
        _, dinfo = build_scene(suite, task, settings=PortSettings(distractors=True))
        shutil.copytree(Path(dinfo.scene_xml).parent, dst / "scene_distractors")
    np.save(dst / "init_states.npy", np.asarray(t.init_states()))
    shutil.copyfile(t.bddl_path(), dst / "problem.bddl")
    return dst


def task_scene(suite: str, task: int, bundle: str | Path | None = None, *, distractors: bool = False
               ) -> tuple[tuple[mujoco.MjModel, SceneInfo], np.ndarray]:
    """((model, info), init_states [n, 1 + nq + nv]) of a task: ported from the LIBERO sources
    (cached), or read from a bundle written by :func:`export_bundle_task`. ``distractors``: the
    scene with distractor slots (``PortSettings.distractors``); same init states."""
    if bundle is None:
        return (build_scene(suite, task, settings=PortSettings(distractors=distractors)),
                np.asarray(get_task(suite, task).init_states()))
    d = bundle_dir(bundle, suite, task)
    if not d.exists():
        raise ValueError(f"bundle {bundle}: no {d.name}/ (write it with `python bench/env_throughput.py "
                         "export-bundle`)")
    sub = d / ("scene_distractors" if distractors else "scene")
    if not sub.exists():
        raise ValueError(f"bundle {bundle}: no {d.name}/{sub.name}/ (the layout perturbation's distractor slots; "
                         "re-export the bundle with `python bench/env_throughput.py export-bundle`)")
    register_bundle_bddl(bundle, suite, task)
    return load_scene(sub), np.load(d / "init_states.npy")


# ==============================================================================================
# Union scenes: tasks whose arenas, objects or fixtures differ share one model
# ==============================================================================================
def _fixture_regions(problem: Problem) -> dict[str, tuple]:
    """{fixture: (region ranges, yaw)} of the fixtures that LIBERO re-places at every reset."""
    regions = {r.name: r for r in problem.regions}
    fixtures = {n for n, _ in problem.fixtures}
    return {p[1]: (regions[p[2]].ranges, regions[p[2]].yaw_rotation) for p in problem.init
            if p[0] == "on" and len(p) == 3 and p[1] in fixtures and p[2] in regions}


def _workspaces(problems: Sequence[Problem]) -> set[str]:
    """The workspace fixtures (tables, floor) of the problems' arenas: each arena holds its own."""
    return {arena_for(p.problem_name).workspace for p in problems}


def union_incompatibility(problems: Sequence[Problem]) -> str | None:
    """Why these tasks' objects cannot share one union scene (:func:`build_union_scene`), or None.
    They need one category per object or fixture name (their arenas may differ: each world stands
    its task's arena and parks the others, :data:`ARENA_PARK_DZ`), free (parkable) objects wherever
    the object sets differ (no stove among them), and fixtures that LIBERO re-places at every reset
    wherever the fixture sets differ: each world stands its task's fixtures from the task's own
    regions (libero_10's stove in tasks 2 and 8) and parks the fixtures its task lacks
    (:func:`union_fixture_park`; libero_10's kitchen tasks 2, 3, 8, 9 hold a stove, a cabinet and a
    wine rack, or a microwave). A fixture that every task holds is re-placed in all of them or in
    none. (A goal zone whose name another task's zone of other geometry holds is renamed for its
    task: :func:`union_problem`.)"""
    workspaces = _workspaces(problems)
    cats: dict[str, tuple[str, str]] = {}
    for p in problems:
        for kind, items in (("object", p.objects), ("fixture", p.fixtures)):
            for n, c in items:
                if n in workspaces or c in workspaces:
                    continue  # an arena's table (each arena holds its own)
                if cats.setdefault(n, (kind, c)) != (kind, c):
                    return f"{n} is the {cats[n][0]} {cats[n][1]} in one task and the {kind} {c} in another"
    fixture_sets = [{n for n, c in p.fixtures if n not in workspaces and c not in workspaces} for p in problems]
    placed = [set(_fixture_regions(p)) for p in problems]
    every = set.intersection(*fixture_sets)
    for n in sorted(set.union(*fixture_sets)):
        holders = [k for k, fs in enumerate(fixture_sets) if n in fs]
        re_placed = [k for k in holders if n in placed[k]]
        if n in every and re_placed and len(re_placed) != len(holders):
            return "different fixtures are re-placed at reset"
        if n not in every and len(re_placed) != len(holders):
            return (f"fixture {n} is missing from some tasks and is not re-placed at reset in all the others "
                    "(a parked fixture's worlds of the other tasks need its pose from their own regions)")
    common = set.intersection(*[{n for n, _ in p.objects} for p in problems])
    for n, (kind, c) in cats.items():
        if kind == "object" and n not in common and (c in NO_FREE_JOINT or c in STOVE_CATEGORIES):
            return f"object {n} ({c}) is missing from some tasks and cannot be parked (stoves, with their state sites, must be fixtures of every task)"
    return None


def _rename_region(p: Problem, old: str, new: str) -> Problem:
    """``p`` with region ``old`` called ``new`` (in its regions, init and goal)."""
    def atom(a):
        return tuple(new if x == old else x for x in a)
    return dataclasses.replace(
        p, regions=tuple(dataclasses.replace(r, name=new) if r.name == old else r for r in p.regions),
        init=tuple(atom(a) for a in p.init), goal=tuple(atom(a) for a in p.goal))


def union_problem(problems: Sequence[Problem]) -> tuple[Problem, tuple[str, ...], tuple[Problem, ...]]:
    """(the union of compatible problems, the names of the objects some task lacks, each problem
    as the union scene holds it). Objects: the first task's, then the others' new ones in order of
    appearance; regions: every name once (the earliest task's geometry wins); fixtures, init and
    goal: the first task's. A task's goal zone whose name an earlier task's zone of other geometry
    holds (libero_10's plate-right zones of tasks 4 and 6) becomes ``<name>_u<k>`` for that task
    (k: its index in ``problems``), a zone of its own in the model."""
    objects = list(problems[0].objects)
    regions = {r.name: r for r in problems[0].regions}
    held = [problems[0]]
    for k, p in enumerate(problems[1:], start=1):
        objects += [o for o in p.objects if o not in objects]
        goal_args = {a for atom in p.goal for a in atom[1:]}
        for r in p.regions:
            if r.name in regions and regions[r.name] != r and r.name in goal_args:
                new = f"{r.name}_u{k}"
                p = _rename_region(p, r.name, new)
                r = dataclasses.replace(r, name=new)
            regions.setdefault(r.name, r)
        held.append(p)
    common = set.intersection(*[set(p.objects) for p in problems])
    parked = tuple(n for n, c in objects if (n, c) not in common)
    fixtures = list(problems[0].fixtures)
    for p in problems[1:]:
        fixtures += [f for f in p.fixtures if f not in fixtures]
    up = dataclasses.replace(problems[0], objects=tuple(objects), regions=tuple(regions.values()),
                             fixtures=tuple(fixtures))
    return up, parked, tuple(held)


def union_extent(problems: Sequence[Problem]) -> float:
    """The ``stat.extent`` of a union scene: the largest of its arenas' own scenes' (each composed
    for its first task; the floor and walls bound a scene). MuJoCo's own would span the parked
    bodies (tens of metres), and the renderer derives its near plane from it: with the tasks' own,
    a world's rays (and images) are the ones of its task's own scene."""
    out = 0.0
    for c in dict.fromkeys(p.problem_name for p in problems):
        xml, _ = compose_xml(next(p for p in problems if p.problem_name == c))
        out = max(out, float(mujoco.MjModel.from_xml_string(xml).stat.extent))
    return out


def union_parked_fixtures(up: Problem, problems: Sequence[Problem]) -> tuple[str, ...]:
    """The fixtures of the union problem ``up`` (:func:`union_problem`) that some of its tasks lack
    (parked in those tasks' worlds), in its fixture order."""
    workspaces = _workspaces(problems)
    return tuple(n for n, c in up.fixtures if n not in workspaces and c not in workspaces
                 and any((n, c) not in p.fixtures for p in problems))


def _union_fixture_placements(problems: Sequence[Problem], arenas: Sequence[ArenaSpec], objs: dict[str, _Obj],
                              parked_fixtures: Sequence[str]) -> list[list[FixturePlacement]]:
    """Per task (of arena ``arenas[k]``), the samplers of every fixture that some task re-places or
    lacks, in one order (the env stacks them per task): the task's own (LIBERO's regions), or a
    one-point sampler at the fixture's :func:`union_fixture_park` pose where the task lacks it
    (region "")."""
    own = [{fp.fixture: fp for fp in _fixture_placements(p, a, objs)} for p, a in zip(problems, arenas)]
    order = list(dict.fromkeys([n for o in own for n in o] + list(parked_fixtures)))
    out = []
    for o in own:
        row = []
        for n in order:
            if n in o:
                row.append(o[n])
                continue
            x, y, z = union_fixture_park(list(parked_fixtures).index(n))[:3]
            row.append(FixturePlacement(n, f"{n}_main", "", ((x, y, x, y),), z, (0.0, 0.0)))
        out.append(row)
    return out


def union_groups(suite: str, bundle: str | Path | None = None) -> tuple[tuple[int, ...], ...]:
    """The task groups of ``suite`` (two or more tasks each) that share a union scene: tasks whose
    arenas, objects or fixtures differ (:func:`union_incompatibility`; all of libero_object; all of
    libero_10, whose living room, kitchen (a stove, a cabinet and a wine rack, or a microwave) and
    study stand in one model; greedily, in task order). Suites
    whose tasks all have one scene (libero_spatial, libero_goal) have none: their tasks share the
    scene itself. ``bundle``: the union scenes the bundle holds (:func:`export_bundle_union`), for
    a machine without the LIBERO sources."""
    from mjx_envs.tasks import get_suite

    if bundle is not None:
        pre = f"{suite}_union"
        return tuple(tuple(int(x) for x in d.name[len(pre):].split("-"))
                     for d in sorted(Path(bundle).glob(pre + "*")) if (d / "scene").is_dir())
    ids = [t.task_id for t in get_suite(suite)]
    problems = {t: get_task(suite, t).problem() for t in ids}
    subs: list[list[int]] = []  # greedy: each task joins the first subgroup it is compatible with
    for t in ids:
        for sub in subs:
            if union_incompatibility([problems[u] for u in sub + [t]]) is None:
                sub.append(t)
                break
        else:
            subs.append([t])
    # tasks whose scenes differ (tasks of one scene share the scene itself)
    return tuple(tuple(sub) for sub in subs
                 if len(sub) > 1 and len({(problems[t].problem_name, tuple(sorted(problems[t].objects)),
                                           tuple(sorted(problems[t].fixtures))) for t in sub}) > 1)


def union_slot_categories(problems: Sequence[Problem]) -> tuple[str, ...]:
    """The distractor slots of a union scene: one per stand-in category of any of its tasks
    (:func:`distractor_categories`), in pool order. Each task uses its own DISTRACTOR_SLOTS of them,
    so a task's layout episodes with added objects see the stand-ins they see in its own scene."""
    used = {c for p in problems for c in distractor_categories(p)}
    return tuple(c for c in DISTRACTOR_POOL if c in used)


def _union_key(suite: str, task_ids: Sequence[int], settings: PortSettings) -> str:
    blob = json.dumps({
        # union 2: the tasks' own extent, arenas of several problem classes (2026-12-23)
        "port": PORT_VERSION, "union": 2, "suite": suite, "tasks": list(task_ids),
        "bddl": [hashlib.sha256(get_task(suite, t).bddl_path().read_text().encode()).hexdigest() for t in task_ids],
        "sources": sources.source_fingerprint(), "settings": settings.cache_fields(), "mujoco": mujoco.__version__,
    }, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:20]


def build_union_scene(suite: str, task_ids: Sequence[int], *, settings: PortSettings | None = None
                      ) -> tuple[mujoco.MjModel, tuple[SceneInfo, ...]]:
    """One model holding the objects of all ``task_ids`` (compatible tasks: :func:`union_incompatibility`)
    and one :class:`SceneInfo` per task, whose ``parked`` objects (those the task lacks) start at
    :func:`union_park` poses, out of every view; the env pins them there. A task's info maps its
    LIBERO init states onto the model by joint name, so that each world of a
    ``make(suite, task=task_ids, scene=...)`` env starts and runs as in the task's own scene.
    Ported and cached like :func:`build_scene` (needs the LIBERO sources)."""
    settings = settings or PortSettings()
    task_ids = tuple(int(t) for t in task_ids)
    if len(task_ids) < 2 or len(set(task_ids)) != len(task_ids):
        raise ValueError(f"a union scene needs two or more distinct task ids, got {list(task_ids)}")
    tasks = [get_task(suite, t) for t in task_ids]
    problems = [t.problem() for t in tasks]
    why = union_incompatibility(problems)
    if why:
        raise ValueError(f"{suite} tasks {list(task_ids)} cannot share a union scene: {why}")
    key = _union_key(suite, task_ids, settings)
    out_dir = sources.cache_dir() / "scenes" / key
    if settings.cache and (out_dir / "union_info.json").exists():
        return load_union_scene(out_dir, pedestal_collision=settings.pedestal_collision)
    own_slots = [distractor_categories(p) for p in problems] if settings.distractors else []
    slot_cats = union_slot_categories(problems) if settings.distractors else None
    up, parked, problems = union_problem(problems)
    parked_fixtures = union_parked_fixtures(up, problems)
    # tasks of several arenas: every arena once (the first task's first), each with its tasks' zones
    classes = list(dict.fromkeys(p.problem_name for p in problems))
    arena_zones = None if len(classes) == 1 else {
        c: tuple(dict.fromkeys(r.name for p in problems if p.problem_name == c for r in p.regions)) for c in classes}
    xml, facts = compose_xml(up, distractors=settings.distractors, parked=parked, slot_categories=slot_cats,
                             parked_fixtures=parked_fixtures, arena_zones=arena_zones,
                             extent=union_extent(problems))
    if settings.background_bank:
        xml = _add_background_bank(xml)
    stats = _port_cached(xml, out_dir, settings, f"{suite} tasks {list(task_ids)} (union)")
    scene_xml = out_dir / "scene.xml"
    objs = {o.name: o for o in facts["objects"]}
    prefixes = tuple(f"{n}_" for n in objs) + tuple(f"{o.name}_" for o in facts["distractors"])
    candidates = tuple(site for o in facts["objects"] if (site := _state_site(o)))
    arenas = facts["arenas"]
    task_arenas = [arena_for(p.problem_name) for p in problems]
    placements = _union_fixture_placements(problems, task_arenas, objs, parked_fixtures)
    if arena_zones is not None:  # the arena bodies, the robot's base and its mount per task
        placements = [row + _arena_placements(arenas, classes.index(p.problem_name), facts["mounted"])
                      for row, p in zip(placements, problems)]
    # the model's own poses: the first task's (its arena at the origin, the others parked)
    defaults = facts["placements"] + ([] if arena_zones is None else _arena_placements(arenas, 0, facts["mounted"]))
    model, xml_frames = _load_model(scene_xml, defaults, prefixes, True,
                                    state_sites=tuple(name for _, _, name in candidates))
    infos = []
    for k, (task, prob) in enumerate(zip(tasks, problems)):
        own = [objs[n] for n, _ in prob.objects] + [objs[n] for n, _ in prob.fixtures if n in objs]
        off = [objs[n] for n in parked if n not in {m for m, _ in prob.objects}]
        off_fixtures = [objs[n] for n in parked_fixtures if n not in {m for m, _ in prob.fixtures}]
        # a task's slots are those of its own stand-in categories, in its own order (as in its own
        # scene); the model's other slots are other tasks' (the env keeps them parked)
        slots = [slot_cats.index(c) for c in own_slots[k]] if settings.distractors else []
        # the task's own fixture regions, and park poses for the fixtures it lacks (the model's
        # default poses are the first task's)
        tf = {"arena": task_arenas[k], "objects": own, "placements": placements[k],
              "distractors": [facts["distractors"][i] for i in slots], "distractor_slots": slots,
              "all_distractors": facts["distractors"]}
        info = _scene_info(task, prob, model, tf, str(scene_xml), key, stats, parked=off,
                           parked_fixtures=off_fixtures, model_regions={r.name: r for r in up.regions})
        if arena_zones is not None:
            a = classes.index(prob.problem_name)
            dark = tuple(n for b, names in enumerate(facts["arena_lights"]) if b != a for n in names)
            view = next(tuple(pos) + tuple(quat) for name, pos, quat in task_arenas[k].cameras if name == "agentview")
            info = dataclasses.replace(info, arena_prefix=arena_prefix(a), agentview=tuple(float(x) for x in view),
                                       dark_lights=dark)
        infos.append(info)
    (out_dir / "scene_info.json").write_text(json.dumps(_info_to_dict(infos[0], xml_frames), indent=1))
    tmp = out_dir / f"union_info.json.tmp{os.getpid()}"
    tmp.write_text(json.dumps({"suite": suite, "tasks": list(task_ids),
                               "infos": [_info_to_dict(i, xml_frames) for i in infos]}, indent=1))
    os.replace(tmp, out_dir / "union_info.json")
    if settings.pedestal_collision:
        return model, tuple(infos)
    return load_union_scene(out_dir, pedestal_collision=False)


def load_union_scene(scene_dir: str | Path, *, pedestal_collision: bool = True
                     ) -> tuple[mujoco.MjModel, tuple[SceneInfo, ...]]:
    """Load a ported union scene folder (:func:`build_union_scene`): (model, one SceneInfo per task)."""
    scene_dir = Path(scene_dir)
    f = scene_dir / "union_info.json"
    if not f.exists():
        raise ValueError(f"{scene_dir}: no union_info.json (not a union scene; build it with build_union_scene)")
    d = json.loads(f.read_text())
    infos = tuple(_info_from_dict(i, str(scene_dir / "scene.xml")) for i in d["infos"])
    spec, frames, _ = _scene_folder_spec(scene_dir, pedestal_collision, others=infos)
    return _compile(spec, frames), infos


def union_dir(bundle: str | Path, suite: str, task_ids: Sequence[int]) -> Path:
    """A union scene's folder in a scene bundle."""
    return Path(bundle) / f"{suite}_union{'-'.join(str(int(t)) for t in task_ids)}"


def export_bundle_union(bundle: str | Path, suite: str, task_ids: Sequence[int], distractors: bool = True) -> Path:
    """Copy a union scene into the bundle (``<suite>_union<t0-t1-..>/scene``; ``distractors``: also
    the union scene with distractor slots, ``scene_distractors/``); the tasks' init states and BDDL
    come from their own folders (:func:`export_bundle_task`)."""
    _, infos = build_union_scene(suite, task_ids)
    dst = union_dir(bundle, suite, task_ids)
    shutil.rmtree(dst, ignore_errors=True)
    shutil.copytree(Path(infos[0].scene_xml).parent, dst / "scene")
    if distractors:
        _, dinfos = build_union_scene(suite, task_ids, settings=PortSettings(distractors=True))
        shutil.copytree(Path(dinfos[0].scene_xml).parent, dst / "scene_distractors")
    return dst


def union_has_slots(suite: str, task_ids: Sequence[int], bundle: str | Path | None = None) -> bool:
    """Whether the union scene of ``task_ids`` can be had with distractor slots: always from the
    LIBERO sources; from a bundle if it holds ``scene_distractors/`` (bundles before 2026-12-21's
    twelfth session do not: their layout episodes with added objects then run task by task)."""
    return bundle is None or (union_dir(bundle, suite, task_ids) / "scene_distractors" / "union_info.json").exists()


def union_scene(suite: str, task_ids: Sequence[int], bundle: str | Path | None = None, *, distractors: bool = False
                ) -> tuple[tuple[mujoco.MjModel, tuple[SceneInfo, ...]], list[np.ndarray]]:
    """((model, infos), [init states of each task]) of a union group (:func:`union_groups`): ported
    from the LIBERO sources (cached), or read from a bundle (:func:`export_bundle_union`).
    ``distractors``: the union scene with distractor slots (:func:`build_union_scene`)."""
    task_ids = tuple(int(t) for t in task_ids)
    if bundle is None:
        return (build_union_scene(suite, task_ids, settings=PortSettings(distractors=distractors)),
                [np.asarray(get_task(suite, t).init_states()) for t in task_ids])
    d = union_dir(bundle, suite, task_ids)
    sub = "scene_distractors" if distractors else "scene"
    if not (d / sub).exists():
        raise ValueError(f"bundle {bundle}: no {d.name}/{sub}/ (the union scene of {suite} tasks {list(task_ids)}"
                         f"{' with distractor slots' if distractors else ''}; re-export the bundle with "
                         "`python bench/env_throughput.py export-bundle --all-tasks`)")
    rows = []
    for t in task_ids:
        td = bundle_dir(bundle, suite, t)
        if not (td / "init_states.npy").exists():
            raise ValueError(f"bundle {bundle}: no {td.name}/init_states.npy")
        register_bundle_bddl(bundle, suite, t)
        rows.append(np.load(td / "init_states.npy"))
    return load_union_scene(d / sub), rows


def union_task_scenes(union, group: Sequence[int], tasks: Sequence[int]
                      ) -> list[tuple[tuple[mujoco.MjModel, SceneInfo], np.ndarray]]:
    """((model, info), init rows) of each of ``tasks`` in a union group's scene: ``union`` is
    :func:`union_scene`'s answer for ``group`` (every world of the env shares the one model; each
    task keeps its own scene facts and LIBERO init rows)."""
    (model, infos), rows = union
    missing = [t for t in tasks if t not in group]
    if missing:
        raise ValueError(f"tasks {missing} are not in the union group {list(group)}")
    return [((model, infos[list(group).index(t)]), rows[list(group).index(t)]) for t in tasks]


def register_bundle_bddl(bundle: str | Path, suite: str, task: int) -> None:
    """Plan this task from the bundle's BDDL (if it carries one) instead of the LIBERO sources."""
    path = bundle_dir(bundle, suite, task) / "problem.bddl"
    if path.exists():
        from mjx_envs.tasks import register_bundled_bddl

        register_bundled_bddl(suite, get_task(suite, task).name, path)


def apply_libero_options(opt) -> None:
    """LIBERO's MuJoCo options (LIBERO.md §2) on an MjSpec option struct."""
    opt.timestep = 0.002
    opt.integrator = mujoco.mjtIntegrator.mjINT_EULER
    opt.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    opt.impratio = 20.0
    opt.solver = mujoco.mjtSolver.mjSOL_NEWTON
    opt.iterations, opt.ls_iterations, opt.tolerance = 100, 50, 1e-8
    opt.density, opt.viscosity = 1.2, 2e-5
    opt.gravity = [0.0, 0.0, -9.81]


def _load_model(scene_xml: Path, placements, object_prefixes: tuple[str, ...],
                pedestal_collision: bool, xml_frames: dict | None = None, state_sites: tuple[str, ...] = ()):
    """Load and compile with the edits of :func:`_load_spec`. Returns (model, fixture XML frames)."""
    spec, frames = _load_spec(scene_xml, placements, object_prefixes, pedestal_collision, xml_frames, state_sites)
    return _compile(spec, frames), frames


def _load_spec(scene_xml: Path, placements, object_prefixes: tuple[str, ...],
               pedestal_collision: bool, xml_frames: dict | None = None, state_sites: tuple[str, ...] = ()):
    """MjSpec edits applied at every load: LIBERO's options, default fixture poses, robosuite's
    reset-time site hiding, optional pedestal switch, the render twins of ``state_sites``
    (:func:`_add_state_geoms`). Returns (spec, fixture XML frames)."""
    spec = mujoco.MjSpec.from_file(str(scene_xml))
    apply_libero_options(spec.option)
    frames = {}
    for p in placements:
        b = spec.body(p.body)
        frames[p.body] = ([float(x) for x in b.pos], [float(x) for x in b.quat])
        pos, quat = fixture_nominal_pose(p)
        b.pos = list(pos)
        b.quat = quat
    if xml_frames is not None:
        frames = xml_frames
    g = spec.geom("mount0_pedestal_col") if not pedestal_collision else None
    if g is not None:  # (a union scene of several arenas carries the mount when any task does)
        g.contype = 0
        g.conaffinity = 0
    _hide_sites(spec, object_prefixes)
    _add_state_geoms(spec, state_sites)
    return spec, frames


STOVE_CATEGORIES = ("flat_stove", "yellow_stove")
STATE_GEOM_SUFFIX = "_vis"  # the render twin of a state site: geom '<site>_vis'


def _state_site(obj) -> tuple[str, str, str] | None:
    """(object, predicate, site) of an object's state site, if its category has one: a stove's burner,
    shown while it is on (``SceneInfo.state_sites``)."""
    return (obj.name, "turnon", f"{obj.name}_burner") if obj.category in STOVE_CATEGORIES else None


def _add_state_geoms(spec: mujoco.MjSpec, site_names: tuple[str, ...]) -> None:
    """LIBERO shows a stove's ``burner`` site while the stove is on (it flips the site's alpha every
    step). MJX-warp renders geoms, not sites, so each such site gets a twin geom of its shape, pose
    and colour: visual group 1, no contacts, no mass, alpha 0 (the ray tracer skips it). The env
    sets its alpha per world while the stove is on (``Env.render``). Sites not in the scene are
    skipped."""
    for name in site_names:
        site = spec.site(name)
        if site is None:
            continue
        rgba = [float(site.rgba[0]), float(site.rgba[1]), float(site.rgba[2]), 0.0]
        # only the components the shape uses (a site keeps defaults in the others; MJCF drops them)
        used = {mujoco.mjtGeom.mjGEOM_SPHERE: 1, mujoco.mjtGeom.mjGEOM_CAPSULE: 2,
                mujoco.mjtGeom.mjGEOM_CYLINDER: 2}.get(site.type, 3)
        size = [float(x) if i < used else 0.0 for i, x in enumerate(site.size)]
        geom = site.parent.add_geom(name=name + STATE_GEOM_SUFFIX, type=site.type, size=size, pos=site.pos,
                                    quat=site.quat, rgba=rgba, group=1, contype=0, conaffinity=0, density=0.0)
        geom.alt = site.alt  # an euler/axis-angle orientation of the site, if it had one


def _compile(spec: mujoco.MjSpec, frames: dict) -> mujoco.MjModel:
    model = spec.compile()
    for body, (pos, quat) in frames.items():
        # Massless fixture roots: MuJoCo puts ipos/iquat at the body frame of compile time; LIBERO
        # compiles at the XML default pose and moves the body afterwards. Match that (cosmetic).
        b = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, body)
        if model.body_mass[b] == 0:
            model.body_ipos[b], model.body_iquat[b] = pos, quat
    return model


def _tuplify(x):
    return tuple(_tuplify(e) for e in x) if isinstance(x, list) else x


def _info_to_dict(info: SceneInfo, xml_frames: dict) -> dict:
    d = {f: getattr(info, f) for f in info.__dataclass_fields__}
    for f in ("objects", "fixtures", "regions", "fixture_placements", "distractors", "parked"):
        d[f] = [{k: getattr(o, k) for k in o.__dataclass_fields__} for o in d[f]]
    d["qpos_from_libero"] = info.qpos_from_libero.tolist()
    d["qvel_from_libero"] = info.qvel_from_libero.tolist()
    d["xml_frames"] = xml_frames
    d["format"] = PORT_VERSION
    return d


def _info_from_dict(d: dict, scene_xml: str) -> SceneInfo:
    kinds = {"objects": ObjectInfo, "fixtures": ObjectInfo, "regions": RegionInfo, "fixture_placements": FixturePlacement,
             "distractors": ObjectInfo, "parked": ObjectInfo}
    kw = {}
    for f in SceneInfo.__dataclass_fields__:
        if f not in d and f in ("distractors", "distractor_park", "parked", "parked_pose", "arena_prefix",
                                "agentview", "dark_lights"):
            continue  # scenes ported before distractor slots (or union scenes) existed have none
        v = d[f]
        if f in kinds:
            v = tuple(kinds[f](**{k: _tuplify(x) for k, x in o.items()}) for o in v)
        elif f in ("qpos_from_libero", "qvel_from_libero"):
            v = np.asarray(v, dtype=np.int64)
        elif f != "port_stats":
            v = _tuplify(v)
        kw[f] = v
    kw["scene_xml"] = scene_xml
    return SceneInfo(**kw)


def _hide_sites(spec: mujoco.MjSpec, object_prefixes: tuple[str, ...]) -> None:
    """robosuite's reset calls ``visualize(False)``: every site of the robot, gripper and task
    objects with alpha > 0 gets its alpha negated (hidden). LIBERO then shows a stove's
    ``burner`` site while it is on (``SceneInfo.state_sites``; the env's job)."""
    prefixes = ("robot0_", "gripper0_", "mount0_") + tuple(object_prefixes)
    for site in spec.sites:
        if site.name.startswith(prefixes) and site.rgba[3] > 0:
            rgba = np.array(site.rgba)
            rgba[3] = -rgba[3]
            site.rgba = rgba


GRIPPER_INIT_QPOS = (0.020833, -0.020833)


def home_qpos(model: mujoco.MjModel) -> np.ndarray:
    """qpos after LIBERO's ``reset()`` before ``set_init_state``: arm at INIT_QPOS, fingers at
    the PandaGripper init (±0.020833), everything else at qpos0. [nq]"""
    q = model.qpos0.copy()
    for k, v in enumerate(INIT_QPOS):
        q[model.jnt_qposadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, f"robot0_joint{k + 1}")]] = v
    for k, v in enumerate(GRIPPER_INIT_QPOS):
        q[model.jnt_qposadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, f"gripper0_finger_joint{k + 1}")]] = v
    return q


def _subtree_bodies(model: mujoco.MjModel, root: int) -> list[int]:
    out = [root]
    for b in range(root + 1, model.nbody):
        p = model.body_parentid[b]
        if p in out:
            out.append(b)
    return out


def _scene_info(task, problem: Problem, model, facts, scene_xml: str, key: str, stats: dict,
                parked: Sequence[_Obj] = (), model_regions: dict | None = None,
                parked_fixtures: Sequence[_Obj] = ()) -> SceneInfo:
    """The SceneInfo of ``task`` in ``model``. ``facts["objects"]``: the task's objects then fixtures,
    in LIBERO's order. Union scenes (:func:`build_union_scene`): ``parked`` = the model's objects
    the task lacks, ``parked_fixtures`` its fixtures the task lacks (their joints are not in the
    task's LIBERO state layout); ``model_regions`` = {name: Region} of the zones the model holds (a
    task's zone that another task's same-named zone displaced is 'absent' for it)."""
    def name(obj, i):
        return mujoco.mj_id2name(model, obj, i) or ""

    def info_for(o: _Obj) -> ObjectInfo:
        bid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, f"{o.name}_main")
        bodies = set(_subtree_bodies(model, bid))
        joints = tuple(name(mujoco.mjtObj.mjOBJ_JOINT, j) for j in range(model.njnt) if model.jnt_bodyid[j] in bodies)
        free = f"{o.name}_joint0" if f"{o.name}_joint0" in joints else None
        geoms = tuple(name(mujoco.mjtObj.mjOBJ_GEOM, g) for g in range(model.ngeom)
                      if model.geom_bodyid[g] in bodies and model.geom_group[g] == 0)
        sites = tuple(name(mujoco.mjtObj.mjOBJ_SITE, s) for s in range(model.nsite) if model.site_bodyid[s] in bodies)
        return ObjectInfo(o.name, o.category, f"{o.name}_main", free, joints, geoms, sites, o.is_fixture)

    objs = [info_for(o) for o in facts["objects"]]
    arena = facts["arena"]
    regions = []
    site_names = {name(mujoco.mjtObj.mjOBJ_SITE, s) for s in range(model.nsite)}
    for r in problem.regions:
        kind = "zone" if arena.workspace in r.name else "site"
        displaced = model_regions is not None and kind == "zone" and model_regions.get(r.name) != r
        if r.name not in site_names or displaced:  # BDDL leftovers (target not in the scene): LIBERO ignores them
            if any(r.name in atom[1:] for atom in problem.goal):
                raise ValueError(f"goal region {r.name} has no site in the composed model")
            kind = "absent"
        regions.append(RegionInfo(r.name, r.target, kind, r.name if kind != "absent" else "", r.ranges,
                                  r.yaw_rotation))
    joint_names = tuple(name(mujoco.mjtObj.mjOBJ_JOINT, j) for j in range(model.njnt))
    extra = [info_for(o) for o in facts.get("distractors", ())]
    slot_ids = facts.get("distractor_slots", range(len(extra)))  # each slot's index in the model (its park row)
    off = [info_for(o) for o in parked]
    off_fixtures = [info_for(o) for o in parked_fixtures]
    every_slot = [info_for(o) for o in facts.get("all_distractors", ())] or extra
    slot_joints = {j for o in every_slot + off + off_fixtures for j in o.joints}
    if off or off_fixtures:  # a union scene: LIBERO's layout of this task is its own objects' order, not the model's
        layout = _task_layout(model, objs, slot_joints)
    else:
        layout = [e for e in _own_layout(model) if e[0] not in slot_joints]
    qmap, vmap = qpos_maps_from_layout(model, layout)
    return SceneInfo(
        suite=task.suite, task_id=task.task_id, task_name=task.name, language=task.language,
        bddl_language=problem.language, problem_name=problem.problem_name, robot=arena.robot_class,
        init_qpos=INIT_QPOS, objects=tuple(o for o in objs if not o.is_fixture),
        fixtures=tuple(o for o in objs if o.is_fixture), regions=tuple(regions),
        fixture_placements=tuple(facts["placements"]), goal=problem.goal,
        init_predicates=problem.init, obj_of_interest=problem.obj_of_interest,
        cameras=tuple(name(mujoco.mjtObj.mjOBJ_CAMERA, c) for c in range(model.ncam)),
        policy_cameras=POLICY_CAMERAS, joint_names=joint_names, nq=model.nq, nv=model.nv,
        qpos_from_libero=qmap, qvel_from_libero=vmap, scene_xml=scene_xml, cache_key=key,
        state_sites=tuple(site for o in objs if (site := _state_site(o)) and site[2] in o.sites),
        port_stats=stats, distractors=tuple(extra),
        distractor_park=tuple(distractor_park(i, o.category) for i, o in zip(slot_ids, extra)),
        parked=tuple(off), parked_pose=tuple(_parked_pose(model, o) for o in off),
    )


def _parked_pose(model, o: ObjectInfo) -> tuple[float, ...]:
    """The pose (pos + quat wxyz) a parked object's free joint holds in ``model`` (qpos0)."""
    j = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, o.free_joint)
    a = model.jnt_qposadr[j]
    return tuple(float(x) for x in model.qpos0[a:a + 7])


def _task_layout(model, objs: Sequence[ObjectInfo], skip: set[str]) -> list[tuple[str, int, int]]:
    """LIBERO's joint layout [(joint name, qposadr, dofadr)] of a task composed of ``objs`` (its
    objects then fixtures, LIBERO's order) from ``model``, whose bodies may come in another order
    or include other objects (joints in ``skip``): the joints of no object first (the robot), in
    model order, then each object's joints; LIBERO's addresses by accumulating the joint sizes."""
    owned = {j for o in objs for j in o.joints} | set(skip)
    names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j) for j in range(model.njnt)]
    order = [n for n in names if n not in owned] + [j for o in objs for j in o.joints]
    out, qa, da = [], 0, 0
    for n in order:
        t = mujoco.mjtJoint(model.jnt_type[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, n)])
        out.append((n, qa, da))
        qa, da = qa + _JNT_NQ[t], da + _JNT_NV[t]
    return out


_JNT_NQ = {mujoco.mjtJoint.mjJNT_FREE: 7, mujoco.mjtJoint.mjJNT_BALL: 4,
           mujoco.mjtJoint.mjJNT_SLIDE: 1, mujoco.mjtJoint.mjJNT_HINGE: 1}
_JNT_NV = {mujoco.mjtJoint.mjJNT_FREE: 6, mujoco.mjtJoint.mjJNT_BALL: 3,
           mujoco.mjtJoint.mjJNT_SLIDE: 1, mujoco.mjtJoint.mjJNT_HINGE: 1}


def _own_layout(model) -> list[tuple[str, int, int]]:
    """[(joint name, qposadr, dofadr)] of a model (LIBERO's layout is the same by construction)."""
    return [(mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j), int(model.jnt_qposadr[j]),
             int(model.jnt_dofadr[j])) for j in range(model.njnt)]


def qpos_maps_from_layout(model, libero_layout) -> tuple[np.ndarray, np.ndarray]:
    """Index maps from a LIBERO joint layout ``[(joint_name, qposadr, dofadr), ...]`` (as the
    reference dump records it) to ``model``. Returns (qpos_map [nq_libero], qvel_map
    [nv_libero]) with ``ours[qpos_map[i]] = libero[i]``. Raises if a joint is missing."""
    qmap, vmap = {}, {}
    for jname, qadr, dadr in libero_layout:
        j = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, jname)
        if j < 0:
            raise KeyError(f"LIBERO joint {jname!r} not in our model")
        t = mujoco.mjtJoint(model.jnt_type[j])
        for k in range(_JNT_NQ[t]):
            qmap[qadr + k] = model.jnt_qposadr[j] + k
        for k in range(_JNT_NV[t]):
            vmap[dadr + k] = model.jnt_dofadr[j] + k
    q = np.array([qmap[i] for i in range(len(qmap))], dtype=np.int64)
    v = np.array([vmap[i] for i in range(len(vmap))], dtype=np.int64)
    return q, v


def load_init_state(model: mujoco.MjModel, data: mujoco.MjData, row: np.ndarray,
                    info: SceneInfo | None = None) -> None:
    """Load one LIBERO init-state row ``[time, qpos(nq), qvel(nv)]`` (by joint name via
    ``info``'s maps) and run ``mj_forward``. Like robosuite's ``set_state_from_flattened``,
    act/ctrl/mocap are untouched."""
    row = np.asarray(row, dtype=np.float64)
    nq = len(info.qpos_from_libero) if info is not None else model.nq
    nv = len(info.qvel_from_libero) if info is not None else model.nv
    if row.shape != (1 + nq + nv,):
        raise ValueError(f"init-state row has length {row.shape}, expected 1+{nq}+{nv}={1 + nq + nv}")
    data.time = row[0]
    if info is None:
        data.qpos[:] = row[1:1 + nq]
        data.qvel[:] = row[1 + nq:]
    else:
        data.qpos[info.qpos_from_libero] = row[1:1 + nq]
        data.qvel[info.qvel_from_libero] = row[1 + nq:]
    mujoco.mj_forward(model, data)


def sample_fixture_poses(info: SceneInfo, rng: np.random.Generator) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """One fixture layout as LIBERO samples it per reset: ``{body: (pos[3], quat_wxyz[4])}``.
    (Same distribution; not LIBERO's random stream.)"""
    out = {}
    for p in info.fixture_placements:
        x0, y0, x1, y1 = p.ranges[int(rng.integers(len(p.ranges)))]
        x, y = rng.uniform(x0, x1), rng.uniform(y0, y1)
        a = rng.uniform(min(p.yaw), max(p.yaw))
        out[p.body] = (np.array([x, y, p.z]), _quat_yaw(a))
    return out


def set_fixture_poses(model: mujoco.MjModel, poses: dict[str, tuple[np.ndarray, np.ndarray]]) -> None:
    """Write fixture body poses into ``model.body_pos/body_quat`` (as LIBERO's reset does)."""
    for body, (pos, quat) in poses.items():
        b = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, body)
        if b < 0:
            raise KeyError(body)
        model.body_pos[b] = pos
        model.body_quat[b] = quat


# ==============================================================================================
# Comparison with the reference dump of the real LIBERO (tools/libero_reference.py)
# ==============================================================================================
def reference_paths(suite: str, task_id: int, root: str | Path | None = None) -> tuple[Path, Path]:
    """``tests/fixtures/libero/<suite>/task<k>.json`` / ``.npz`` (root defaults to the repo's)."""
    root = Path(root) if root is not None else Path(__file__).resolve().parents[1] / "tests" / "fixtures" / "libero"
    return root / suite / f"task{task_id}.json", root / suite / f"task{task_id}.npz"


def reference_mismatch(model: mujoco.MjModel, info: SceneInfo, ref: dict, arrays, init_index: int = 0) -> dict:
    """Compare our scene with the real LIBERO one after init state ``init_index``.

    Uses the reference's fixture poses (``fixture_poses_seed0``) and qpos layout, loads the init
    state by joint name and compares body world positions / orientations and masses by body name.
    Returns {'missing_bodies', 'extra_bodies', 'body_pos_err' {name: m}, 'body_rot_err' {name: rad},
    'mass_err' {name: kg}, 'max_pos_err', 'max_rot_err', 'counts' {field: (ours, theirs)}}.
    Restores the model's fixture poses afterwards.
    """
    mref = ref["model"]
    ref_bodies = [b["name"] for b in sorted(mref["bodies"], key=lambda b: b["id"])]
    ours = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, b) or "world" for b in range(model.nbody)]
    ref_set = set(ref_bodies)
    out = {"missing_bodies": [b for b in ref_bodies if b not in set(ours) and b != "world"],
           "extra_bodies": [b for b in ours if b not in ref_set and b != "world"]}
    out["counts"] = {k: (int(getattr(model, k)), int(mref[k])) for k in
                     ("nq", "nv", "nu", "nbody", "njnt", "ngeom", "nsite", "ncam", "nlight", "nmesh") if k in mref}
    layout = [(n, v["qpos"][0], v["qvel"][0]) for n, v in mref["qpos_layout"].items()]
    qmap, vmap = qpos_maps_from_layout(model, layout)
    saved = model.body_pos.copy(), model.body_quat.copy()
    try:
        for name, fp in ref.get("fixture_poses_seed0", {}).items():
            b = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, fp["root_body"])
            model.body_pos[b] = fp["pos"]
            model.body_quat[b] = fp["quat_wxyz"]
        d = mujoco.MjData(model)
        row = np.asarray(arrays[f"init{init_index}_state"])
        nq = len(qmap)
        d.qpos[qmap] = row[1:1 + nq]
        d.qvel[vmap] = row[1 + nq:]
        mujoco.mj_forward(model, d)
        xpos, xquat = np.asarray(arrays[f"init{init_index}_xpos"]), np.asarray(arrays[f"init{init_index}_xquat"])
        pos_err, rot_err, mass_err = {}, {}, {}
        mass = {b["name"]: b["mass"] for b in mref["bodies"]}
        for i, name in enumerate(ref_bodies):
            b = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name) if name != "world" else 0
            if b < 0:
                continue
            pos_err[name] = float(np.linalg.norm(d.xpos[b] - xpos[i]))
            rel = np.zeros(4)
            neg = np.zeros(4)
            mujoco.mju_negQuat(neg, xquat[i])
            mujoco.mju_mulQuat(rel, neg, d.xquat[b])
            rot_err[name] = float(2 * math.atan2(np.linalg.norm(rel[1:]), abs(rel[0])))
            mass_err[name] = float(model.body_mass[b] - mass[name])
        out.update(body_pos_err=pos_err, body_rot_err=rot_err, mass_err=mass_err,
                   max_pos_err=max(pos_err.values()), max_rot_err=max(rot_err.values()))
    finally:
        model.body_pos[:], model.body_quat[:] = saved
    return out


def format_mismatch(res: dict, top: int = 12) -> str:
    """Human-readable table of :func:`reference_mismatch` output (worst bodies first)."""
    lines = [f"counts (ours, LIBERO): {res['counts']}",
             f"missing bodies: {res['missing_bodies']}  extra bodies: {res['extra_bodies']}",
             f"max body pos err {res['max_pos_err']:.3g} m, max rot err {res['max_rot_err']:.3g} rad",
             f"{'body':48s} {'pos err [m]':>12s} {'rot err':>10s} {'dmass [kg]':>11s}"]
    for name in sorted(res["body_pos_err"], key=lambda n: -res["body_pos_err"][n])[:top]:
        lines.append(f"{name:48s} {res['body_pos_err'][name]:12.3g} {res['body_rot_err'][name]:10.3g} "
                     f"{res['mass_err'][name]:11.3g}")
    return "\n".join(lines)


def reference_model_diff(model: mujoco.MjModel, ref: dict, arrays, tol: float = 1e-6) -> list[tuple]:
    """Field-by-field comparison of model constants with the reference dump, by name.

    Returns rows ``(kind, name, field, max_abs_err)`` with error > tol. Visual-only mesh geoms
    are compared without pos/quat/size (our port decimates them, which moves MuJoCo's mesh
    frame). Fixture root body poses are taken from the reference's seed-0 placement.
    """
    O = mujoco.mjtObj
    rows: list[tuple] = []

    def cmp(kind, name, fld, ours, theirs):
        a, b = np.asarray(ours, dtype=np.float64).ravel(), np.asarray(theirs, dtype=np.float64).ravel()
        err = float(np.abs(a - b).max()) if a.shape == b.shape else float("inf")
        if err > tol:
            rows.append((kind, name, fld, err))

    mref = ref["model"]
    fixture_roots = {fp["root_body"] for fp in ref.get("fixture_poses_seed0", {}).values()}
    for b in mref["bodies"]:
        i = mujoco.mj_name2id(model, O.mjOBJ_BODY, b["name"]) if b["name"] != "world" else 0
        if i < 0:
            rows.append(("body", b["name"], "missing", float("inf")))
            continue
        cmp("body", b["name"], "parent", [model.body_parentid[i] >= 0], [True])
        for fld in ("mass", "ipos", "iquat", "inertia") + (() if b["name"] in fixture_roots else ("pos", "quat")):
            cmp("body", b["name"], fld, getattr(model, f"body_{fld}")[i], b[fld])
    for j in mref["joints"]:
        i = mujoco.mj_name2id(model, O.mjOBJ_JOINT, j["name"])
        if i < 0:
            rows.append(("joint", j["name"], "missing", float("inf")))
            continue
        da, nv = model.jnt_dofadr[i], j["nv"]
        cmp("joint", j["name"], "qposadr", model.jnt_qposadr[i], j["qposadr"])
        for fld in ("range", "pos", "axis", "stiffness"):
            cmp("joint", j["name"], fld, getattr(model, f"jnt_{fld}")[i], j[fld])
        for fld in ("damping", "armature", "frictionloss"):
            cmp("joint", j["name"], fld, getattr(model, f"dof_{fld}")[da:da + nv], j[fld])
        cmp("joint", j["name"], "qpos0", model.qpos0[model.jnt_qposadr[i]:model.jnt_qposadr[i] + j["nq"]], j["qpos0"])
    for a in mref["actuators"]:
        i = mujoco.mj_name2id(model, O.mjOBJ_ACTUATOR, a["name"])
        if i < 0:
            rows.append(("actuator", a["name"], "missing", float("inf")))
            continue
        for fld in ("gear", "ctrlrange", "forcerange"):
            cmp("actuator", a["name"], fld, getattr(model, f"actuator_{fld}")[i], a[fld])
        cmp("actuator", a["name"], "gainprm", model.actuator_gainprm[i, :3], a["gainprm"])
        cmp("actuator", a["name"], "biasprm", model.actuator_biasprm[i, :3], a["biasprm"])
    for c in mref["cameras"]:
        i = mujoco.mj_name2id(model, O.mjOBJ_CAMERA, c["name"])
        if i < 0:
            rows.append(("camera", c["name"], "missing", float("inf")))
            continue
        for fld in ("pos", "quat", "fovy"):
            cmp("camera", c["name"], fld, getattr(model, f"cam_{fld}")[i], c[fld])
    for k, li in enumerate(mref["lights"]):
        for fld in ("pos", "dir", "diffuse", "ambient", "specular", "attenuation", "cutoff", "exponent"):
            cmp("light", li["name"], fld, getattr(model, f"light_{fld}")[k], li[fld])
    for s in mref["sites"]:
        i = mujoco.mj_name2id(model, O.mjOBJ_SITE, s["name"])
        if i < 0:
            rows.append(("site", s["name"], "missing", float("inf")))
            continue
        for fld in ("pos", "quat", "size"):
            cmp("site", s["name"], fld, getattr(model, f"site_{fld}")[i], s[fld])
    # geoms, keyed by name or '<body>#<k>'
    keys = [str(k) for k in arrays["geom_key"]]
    ours = {}
    per_body: dict[int, int] = {}
    for g in range(model.ngeom):
        b = model.geom_bodyid[g]
        k = per_body.get(b, 0)
        per_body[b] = k + 1
        nm = mujoco.mj_id2name(model, O.mjOBJ_GEOM, g)
        ours[nm if nm else f"{mujoco.mj_id2name(model, O.mjOBJ_BODY, b) or 'world'}#{k}"] = g
    for r, key in enumerate(keys):
        g = ours.get(key)
        if g is None:
            rows.append(("geom", key, "missing", float("inf")))
            continue
        visual_mesh = arrays["geom_type"][r] == mujoco.mjtGeom.mjGEOM_MESH and not (
            arrays["geom_contype"][r] or arrays["geom_conaffinity"][r])
        flds = ("type", "friction", "solref", "solimp", "margin", "gap", "solmix", "rgba", "contype",
                "conaffinity", "group", "condim", "priority")
        if not visual_mesh:
            flds += ("size", "pos", "quat")
        for fld in flds:
            cmp("geom", key, fld, getattr(model, f"geom_{fld}")[g], arrays[f"geom_{fld}"][r])
    return rows


def fixture_nominal_pose(p: FixturePlacement) -> tuple[np.ndarray, np.ndarray]:
    """Where the port stands a fixture (the model's default pose): the centre of its first range
    at height z, the middle of its yaw range. (pos [3], quat_wxyz [4])."""
    x0, y0, x1, y1 = p.ranges[0]
    return np.array([(x0 + x1) / 2, (y0 + y1) / 2, p.z]), _quat_yaw(sum(p.yaw) / 2)


def fixture_placement_arrays(model: mujoco.MjModel, info: SceneInfo, num_ranges: int = 1) -> dict[str, np.ndarray]:
    """The fixture samplers as arrays, for per-world sampling in JAX.

    Returns body_id [F] int32, ranges [F, R, 4] (x_lo, y_lo, x_hi, y_hi; world frame; R = the
    largest range count, at least ``num_ranges``; rows past a fixture's own count repeat its last
    range, n_ranges [F] says how many are real), z [F], yaw [F, 2] (lo, hi). Pose: pos = (U(x),
    U(y), z), quat = (cos(a/2), 0, 0, sin(a/2)).
    """
    ps = info.fixture_placements
    r = max([len(p.ranges) for p in ps] + [num_ranges])
    ranges = np.zeros((len(ps), r, 4))
    for i, p in enumerate(ps):
        rr = list(p.ranges) + [p.ranges[-1]] * (r - len(p.ranges))
        ranges[i] = rr
    return {
        "body_id": np.array([mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, p.body) for p in ps], np.int32),
        "ranges": ranges,
        "n_ranges": np.array([len(p.ranges) for p in ps], np.int32),
        "z": np.array([p.z for p in ps]),
        "yaw": np.array([p.yaw for p in ps], dtype=np.float64).reshape(len(ps), 2),
    }


if __name__ == "__main__":  # python -m mjx_envs.scene [suite ...]: port scenes into the cache
    from mjx_envs.tasks import SUITES as _SUITES

    for _suite in sys.argv[1:] or _SUITES:
        for _k in range(10):
            _m, _info = build_scene(_suite, _k)
            print(f"{_suite} task {_k}: nq={_m.nq} nv={_m.nv} faces={int(_m.mesh_facenum.sum())} -> {_info.scene_xml}")

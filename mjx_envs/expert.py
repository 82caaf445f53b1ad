"""Scripted privileged-state expert for the LIBERO tasks of the MJX port (batched, jittable).

    expert = ScriptedExpert(env, noise=1.0)
    es = expert.init(state, jax.random.PRNGKey(seed))       # per-world expert state [N, ...]
    actions, es = jax.jit(expert.act)(es, state)             # actions [N, 7] in [-1, 1]

It reads the env's privileged :class:`mjx_envs.env.State` (``state.data``: body/site poses, joint
positions) and emits LIBERO's 7-D OSC_POSE actions (world-frame delta position * 0.05 m, delta
axis-angle * 0.5 rad, gripper -1 open / +1 close). :func:`expert_policy` wraps it as a
``run_episode`` policy.

Primitives (one per-world stage machine; every stage has a timeout)
    pick-place of object A onto/into a target:
    0 APPROACH  hover above the grasp point (gripper open), yaw the hand to the grasp yaw
    1 DESCEND   to the grasp point
    2 CLOSE     close the gripper for a few steps (it ramps over ~8 control steps)
    3 LIFT      raise until A's bottom clears the target's top; if A did not rise with the hand
                (missed grasp) -> 8 RETRY
    4 TRANSPORT move so that A's root-body origin is over the target point (A's live pose is used,
                so grasp offsets are compensated); A dropped -> 8 RETRY
    5 LOWER     until A's bottom is at the release height above the target surface
    6 RELEASE   open the gripper
    7 RETREAT   move up, then the next plan step (or 9 DONE: hold still, gripper open); after the
                last plan step, if the env's goal flag (``state.success``) is still off, the object
                is placed again from where it lies (a retry)
    8 RETRY     open, rise to the hover height, back to APPROACH (the grasp noise is resampled)
    knob turn (stove 'turnon' / 'turnoff'): APPROACH, DESCEND, CLOSE on the knob body (generic grasp
    of the knob's own collision geoms), 10 TURN: hold the position and ramp the hand yaw about world
    z (the knob's hinge axis, sign from the joint axis) by up to 1.3 rad until the joint passes its
    goal (0.75 rad for turnon, LIBERO needs >= 0.5), then RELEASE, RETREAT; if the knob did not
    reach its goal the world re-approaches (counts as a retry).
    drawer push ('close' a drawer region): APPROACH / DESCEND with the gripper closed to a point 4 cm
    in front of the handle (the drawer's collision geom reaching farthest along its open direction
    u), at the handle's height, the fingers leaning 0.5 rad into the cabinet so that the hand clears
    the drawer above (upright, the hand meets the upper drawer's handle with the drawer ~5 cm open);
    11 PUSH: drive the contact point to where the handle would be 1.2 cm past the close threshold,
    until the joint passes it; RETREAT: back off 6 cm along u and up 3 cm, then rise. A drawer that
    is not closed after the retreat is pushed again (counts as a retry).
    drawer pull ('open' a drawer region, or 'in' a drawer that is closed at the start): the hand
    turns a quarter turn so that the fingers point into the cabinet (along -u) and close along world
    z; APPROACH to 7 cm in front of the handle at its height, half open (5 cm), DESCEND (straight
    along -u) until the fingertips are in the gap behind the handle (the grip site 1 mm in front of
    the handle's back face), CLOSE: the pads pinch the handle's top and bottom faces over its whole
    depth; 12 PULL: drive the grip to where it would be with the joint at its goal, until the joint
    passes its threshold (the handle leaving the fingers by 3 cm ends the pull early); RELEASE;
    RETREAT 6 cm along u and 8 cm up. A drawer not open after the retreat is pulled again (a retry).
    sideways insertion ('in' the inside region of a fixture with a hinged door, a microwave, whose
    door the BDDL init declares open): the object is grasped from above at the part of it nearest
    the robot's side of the opening (its points within 1.2 cm of its extreme along -u_in, u_in the
    fixture's horizontal into direction through the door: a mug's handle, which points away from
    the microwave in libero_10 9), pinched across u_in 5 mm in from that extreme, 1.5 cm below that
    part's top. LIFT until its bottom is in the middle of the band between the inside's floor and
    its ceiling less its height (the cavity of libero_10 9 is 14.4 cm tall, the mug 10.3 cm);
    TRANSPORT the grip to a waypoint 18 cm in front of the grip's target until in line with it,
    then straight in to the target: as deep along u_in as the hand's body (measured on the model:
    +-3.2 cm along u_in, +-10 cm across) stays 4 mm in front of the fixture's collision points above
    the region's centre height (its top's front edge, its front panel), at the lateral offset
    (within 4 cm of the region's centre) that lets it go deepest. A door open less than 90 degrees
    leans its free end into that path (the hand's side meets the panel's free end, and the door
    swings shut): while the door's nearest point is within 3 cm of the hand's footprint along u_in
    and less than 1.5 cm beyond its side across u_in, the hand moves 1.5 cm clear of the door
    across u_in, holding its place along u_in until it is clear, and then goes on. The
    object then stands inside, ahead of the hand (the mug's origin about 2 cm inside the region's
    front bound); RELEASE at the carry height (a drop of ~2 cm to the floor), RETREAT up.
    door push ('close' a fixture with a hinged door, vertical hinge): APPROACH with the gripper
    closed above a point 4 cm outside the door's outer face at 3/4 of its length, clearing the
    door's top (the hand rises straight up first: it may start inside the door's swept sector),
    DESCEND to 3.5 cm below the door's top (the hand above clears the fixture's top), 11 PUSH: the
    target runs 0.35 rad ahead of the door along its arc (capped 0.05 rad past LIBERO's close
    threshold, the door stopping at its joint limit), the fingers closing along the panel and the
    hand's yaw turning with it, until the door passes the threshold; RETREAT 6 cm off its face and
    3 cm up. A door not closed after the retreat is pushed again (a retry).
    table push ('on' a plate onto a zone of the table itself; a rim pinch of a flat plate slips on
    the lift): the goal for the plate's origin is, of the zone's centre and 8 points 1.5 cm inside
    its bounds, the one where the plate's footprint (a disc) is farthest from every other body's
    collision points in its height band (libero_goal 5: clear of the cream cheese). APPROACH /
    DESCEND with the fingers closed to 1.2 cm behind the point just behind the footprint's rear
    along the push direction, 1.4 cm above the plate's bottom, the fingers' 5.4 cm side across
    the push; 11 PUSH: the hand runs 3 cm ahead of that contact, re-aimed every step, the push
    direction steered back to the line from where the plate was at DESCEND to its goal (pure
    pursuit, 5 cm ahead: a disc pushed at one point drifts sideways). The hand's body leans
    forward only as far as fixture points inside its box behind the grip need (a cabinet's
    drawer handles behind the plate; not a movable object beside the path, which the hand
    shoves); a leaning finger presses the rim's overhang down and tips the plate.
    The push ends at the goal (1 cm), when the fingers lose the plate (3 cm off the line or past
    its rear) or after 150 steps; RETREAT up; a plate not inside the zone (5 mm in from its
    bounds) is pushed again (a retry). The hover is moved forward along the push until the
    upright hand's body clears what stands behind (the drawer handles held it back there); the
    hand leans only from the descent on, which may start 1.2 cm from its end.
    put aside (before a table push, for a movable object standing on the same surface whose
    points reach deeper than half the pushed disc's radius into its straight path in any of the
    task's init states: libero_goal 5's cream cheese; a shallower graze shoves the object aside):
    a pick-place onto a free spot of the table, chosen live while approaching and latched at
    DESCEND: of rings 8-20 cm about the object, the spot whose footprint keeps farthest (capped
    at 3 cm) from the path and from the other objects, a little cost per metre carried, none
    farther from the robot's base than the object, the pushed object or the zone (the arm's
    reach). Carried low (4-5.5 cm up), released, a 5 cm retreat; a world whose object is off the
    path skips the step.
    For an 'open' atom the threshold is LIBERO's (q < -0.14) and the goal 1.2 cm past it; a drawer
    opened only to put something in is opened just far enough that its exposed part (between the face above and its front wall) is
    the widest object's width + 2 cm. The next step turns the hand back down while it travels,
    without descending until it has turned, and keeps its height until it is over its hover point.
    Position control is a saturated P-controller: a[0:3] = err / 0.05 * gain, scaled to a per-world
    maximum speed. Orientation: the hand is kept pointing straight down (robosuite's initial
    orientation, with its ~3 degree tilt removed) with a yaw about world z; a[3:6] is the axis-angle
    error to that target / 0.5.

Grasp geometry (from the model, once, at ``__init__``)
    Each object's collision geoms (group 0) are turned into a point cloud in its root-body frame
    (mesh vertices; boxes: a grid on each face, 1.5 cm apart; cylinder/sphere/capsule surface
    points). Live, in world: bottom/top z, the horizontal width along 18 candidate closing directions. Generic objects are grasped across the
    narrowest horizontal direction (the Panda closes along the hand's y axis; with a small penalty
    for yawing far, so cylinders are grasped without rotation), at the centre of the cloud's
    footprint, ``depth`` (~3 cm) below the top but at least 1 cm above the bottom. Bowls and plates
    (category contains 'bowl' / 'plate'; wider than the 8 cm gripper) are pinched at the rim wall,
    fingers closing radially, ~1.8 cm below the rim, approached with the fingers half open (5 cm).
    The side (of 8 radial directions, with the closing axis radial or turned 0.35 rad from radial:
    the fingers still straddle the wall, and the turned hand's ends swing 3.5 cm sideways) is the one
    farthest from every other body's collision points
    (per-body farthest-point clouds, posed live; ties prefer the +y side, i.e. no hand yaw), measured
    against two zones about the grasp point: the fingers (+-3.7 x +-1.2 cm, from just below the
    grip site to the hand's underside 4.5 cm above it) and the hand (+-10.5 x +-3.5 cm, above that).
    A drawer wall at the rim's height then blocks only a side where a finger would land on it, and
    the hand stays out from under the cabinet top and away from neighbouring ramekins / boxes.
    Mugs (category 'mug' / 'cup', 10-11 cm across with the handle) are rim-pinched the same way at
    their wall: the wall's circle is a least-squares fit to the cloud's upper half without the
    points more than 1 cm off it (the handle; the footprint's centre would lie towards it), and the
    handle's points count as an obstacle column at the fingers' height, so no finger lands on it.
    A sideways insertion (the microwave) keeps its own handle grasp.

Plans from goal predicates (``env.info.goal``)
    ('in', A, R)  R a region site (basket, drawer, caddy...): A's origin over the site centre,
                  release with A's bottom ~1.5 cm above the region's floor; carry height clears the
                  region's top. In an open cabinet drawer the drawer's rear part lies under the face
                  above it (the next drawer's front and handle), so along the open direction A's
                  extent is centred between that face and the drawer's front wall instead.
    ('on', A, B)  B an object (plate, bowl): A's origin over B's origin, release with A's bottom
                  ~1 cm above B's top.
    ('on', A, R)  R a region site (stove cook region, cabinet top, rack, table zone): A's origin over
                  the site, bottom ~1 cm above the site's top face. n objects on one site stand
                  side by side: the i-th offset by (i - (n-1)/2) x (its width + 1.5 cm) along the
                  first object's narrow horizontal direction as it stood upright at init (a pair's
                  second: that far from where the first settled), origins kept 1 cm inside the site.
    ('turnon' | 'turnoff', stove)  knob turn.
    ('close', R)  R a drawer region of a wooden/white/yellow cabinet: drawer push.
    ('open', R)   R a drawer region: drawer pull.
    ('in', A, R)  R the inside of a microwave whose door is open at the start: sideways insertion.
    ('close', X)  X a microwave: door push.
    ('on', A, R)  A a plate, R a zone of the table itself (the workspace): table push (the
                  expert's constructor puts a put-aside step before it for each object deep in
                  its path, decided from the scene's geometry).
    A goal of several atoms becomes a sequence of these steps in goal order, with drawer pulls first
    (what goes into a drawer needs it open) and drawer / door closes last (they close after what
    goes into them). Every task of the four suites has a plan. No plan (:func:`supported` is False,
    the constructor raises ValueError naming the task and the atom): ('open', X) of a hinged door,
    ('in', A, R) into a microwave that is closed at the start, and 'in' other door-closed fixtures
    (cabinets with doors, fridges).

Noise model (per world, from the ``init`` key; ``noise`` scales all of it, 0 = deterministic plan)
    grasp offset along the object's long horizontal axis (+-6 mm) and across (+-2 mm), grasp depth
    (+-5 mm), hover height (6-10 cm), carry clearance (3-7 cm), release height (0.5-2 cm), maximum
    speed (0.7-1.0 of full action), P gain (0.8-1.2), yaw offset (+-0.08 rad), and a Gaussian action
    noise on the position/rotation channels (sigma 0.05 * noise per step, keyed per world and step).
    A retry resamples the grasp offset/depth. Same key -> same actions (the expert is pure).

Caveats: pick-place, knob turn, drawer push and pull, sideways insertion, door push, table push
and put aside (no door opening); the table push has no path planning: it pushes straight to its
goal, after putting aside what stands deep in the way (L-shaped paths around such an object were
tried: the far side of the plate is out of the arm's reach at the push height, and the hand
leaning past the cabinet tipped the plate); the sideways insertion grasps the object's part nearest the opening's robot side, which is
a mug's handle only while the handle points away from the fixture (it does in all 50 init states of
libero_10 9: the mugs' yaw is fixed), and the closing door may push a mug that stands near the
opening deeper in (it did in CPU runs; a mug reaching out of the opening would block it); an opened drawer
reaches over the table in front of its cabinet, so an object standing under it can be hard to grasp
(the rim-side scoring sees the drawer, but every pose may be blocked); no path planning beyond
the carry height (objects are carried at max(target top, own start + 6 cm) + clearance; the move to
the hover point rises before it travels); generic grasps ignore neighbouring objects; tall bottles
are grasped ~3 cm below their top (the cap/neck), so a long bottle can swing while carried; the
release is a short drop (0.5-2 cm), so objects can tip on uneven targets.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct

from mjx_envs.predicates import ARTICULATION
from mjx_envs.scene import _subtree_bodies
from mjx_envs.tasks import get_task

__all__ = ["ScriptedExpert", "ExpertState", "supported", "expert_policy", "plan_for_goal", "STAGES"]

STAGES = ("approach", "descend", "close", "lift", "transport", "lower", "release", "retreat", "retry", "done", "turn",
          "push", "pull")
APPROACH, DESCEND, CLOSE, LIFT, TRANSPORT, LOWER, RELEASE, RETREAT, RETRY, DONE, TURN, PUSH, PULL = range(13)

PLACE_IN_SITE, PLACE_ON_OBJECT, PLACE_ON_SITE, PLACE_IN_SIDE = 0, 1, 2, 3
# a movable object on a table push's straight path, picked up and put down on a free spot of the
# table first (its target: the push's zone, whose top is the table's)
PLACE_ASIDE = 4
GRASP_GENERIC, GRASP_BOWL_RIM = 0, 1
_N_YAW = 18
_MAX_POINTS = 160
_OBST_POINTS = 192
_FINGER_LEN = 0.045  # grip site to the hand's underside (m)
_CUP_CATEGORIES = ("mug", "cup")  # rim-pinched at their wall, handle kept clear
_RIM_OPEN = 0.25  # gripper current_action for a rim pinch's approach: 2.5 cm per finger
_N_RIM = 8
_RIM_TURN = 0.35  # rad a rim pinch's closing axis may turn from radial
_BOX_STEP = 0.015  # spacing of the points sampled on box faces (m)


@dataclasses.dataclass(frozen=True)
class PickPlace:
    obj: str  # BDDL name of the object to move (TURN: the fixture)
    target: str  # object name (PLACE_ON_OBJECT) or region site name (TURN: the knob joint)
    mode: int  # PLACE_* or TURN_ON / TURN_OFF


TURN_ON, TURN_OFF = 10, 11
PUSH_CLOSE = 12
PULL_OPEN = 13
DOOR_CLOSE = 14
TABLE_PUSH = 15
PLAN_MODE_NAMES = {PLACE_IN_SITE: "in", PLACE_ON_OBJECT: "on", PLACE_ON_SITE: "on", PLACE_IN_SIDE: "in (sideways)",
                   PLACE_ASIDE: "put aside", TURN_ON: "turn on", TURN_OFF: "turn off", PUSH_CLOSE: "push closed",
                   PULL_OPEN: "pull open", DOOR_CLOSE: "close the door", TABLE_PUSH: "push"}
# a table push (a flat object slid over the table into a table zone; a rim pinch of a plate slips
# on the lift): the closed fingers (5.4 cm across the push, 2.2 cm along it) behind the object's
# footprint, the hand leaning forward over the object (its body clears what stands behind)
_PUSHED_CATEGORIES = ("plate",)
_TPUSH_GAP = 0.015  # grip site behind the footprint's rear point (1.1 cm finger half-thickness + 4 mm)
_TPUSH_LIFT = 0.014  # grip site above the object's bottom (the fingertips reach 1 cm below it)
_TPUSH_LEAD = 0.045  # the push's target runs this far ahead of the contact
_TPUSH_LEAN_MAX = 0.6  # rad the hand may lean forward (only as far as what stands behind it needs: a
# leaning finger presses the rim's overhang down and tips a plate)
_TPUSH_AHEAD = 0.05  # the push steers to the point this far ahead on its segment (pure pursuit)
_TPUSH_TOL = 0.01  # the push ends with the origin this close to its goal
_TPUSH_MARGIN = 0.015  # goal candidates lie this far inside the zone's bounds
_ASIDE_DEPTH = 0.5  # an object reaching into a table push's path (the pushed object's footprint disc,
# of radius r, swept from its start to the zone's centre) deeper than this * r is put aside first: the
# disc's front meets it head on and rides up onto it or shoves it along (libero_goal 5's cream cheese,
# 6.4-7.3 cm into a 7.3 cm disc's path); a shallower side-swipe shoves it aside (the bowl there, <= 3.1 cm)
_ASIDE_RADII = (0.08, 0.12, 0.16, 0.20)  # put-aside spots: rings about the object's origin (m) ...
_ASIDE_ANGLES = 16  # ... of this many directions
_ASIDE_ZONE = 0.02  # extra clearance from the path (the push's goal lies up to 2.5 cm off the zone's centre)
# fixtures with a hinged door (vertical hinge) in front of their inside region: 'in' is a sideways
# insertion through the open door, 'close' a push of the door's outer face along its arc
_HINGED_CATEGORIES = ("microwave",)
_SIDE_PRE = 0.18  # the insertion's waypoint: the grip this far in front of its target, along u_in
# the Panda hand's body about the grip site (hand frame, measured on the model): +-3.2 cm along x,
# +-10 cm along y (the closing axis), from 3.1 to 12.3 cm behind the grip site
_HAND_HALF_X, _HAND_HALF_Y = 0.032, 0.10
# a generic grasp turns from its narrowest closing direction only where the hand or fingers would
# overlap another body by more than this
_GRASP_CLEAR = 0.0
# the insertion's door rule (ScriptedExpert.act): the band along u_in beyond the hand's footprint in
# which the door counts, and the hand's clearance from the door across u_in
_DOOR_BAND, _DOOR_KEEP = 0.03, 0.015
_DOOR_LEAD = 0.35  # rad the door push's target runs ahead of the door along its arc
_DOOR_OVER = 0.05  # rad past the close threshold the door push aims (the door stops at its limit)
_KNOB_CATEGORIES = ("flat_stove", "yellow_stove")
# fixtures whose regions are drawers on slide joints (pushed closed at their handle)
_DRAWER_CATEGORIES = ("wooden_cabinet", "white_cabinet", "yellow_cabinet")
_PUSH_PITCH = 0.5  # rad the fingers lean into the cabinet while pushing, so the hand clears the drawer above
_PUSH_OVERSHOOT = 0.012  # push the handle to where it would be this far past the close threshold
_PULL_OVERSHOOT = 0.012  # pull the handle to where it would be this far past the open threshold
_PULL_PRE = 0.07  # the pull's pre-grasp point: this far in front of the grip point, along u
_PULL_ROOM = 0.02  # a drawer opened to put something in: exposed length = the object's width + this
# fixtures whose regions are inside a door/drawer: 'in' there is planned for a drawer (pulled open
# first if the BDDL init does not declare it open) and for a _HINGED_CATEGORIES fixture whose door is
# open at the start (a sideways insertion)
_CONTAINER_CATEGORIES = ("wooden_cabinet", "white_cabinet", "yellow_cabinet", "microwave", "short_cabinet",
                         "short_fridge")


def plan_for_goal(goal, movable: set[str], regions: dict[str, str | None], categories: dict[str, str],
                  open_at_start: set[str] = frozenset()) -> list[PickPlace]:
    """Goal atoms -> plan steps: drawer opens first (what goes into a drawer needs it open), then
    pick-places and knob turns in goal order, then drawer closes (a drawer is closed after
    everything that goes into it).

    movable: movable object names; regions: region name -> target (object/fixture or None);
    categories: object/fixture name -> category; open_at_start: regions / fixtures the BDDL init
    declares ``(open X)``. ValueError naming the atom if it has no primitive."""
    opens, steps, closes = [], [], []

    def drawer(region):
        return categories.get(regions.get(region)) in _DRAWER_CATEGORIES

    def pull(region):
        if all(s.target != region for s in opens):
            opens.append(PickPlace(regions[region], region, PULL_OPEN))

    def hinged(name):
        return categories.get(name) in _HINGED_CATEGORIES

    def workspace(region):  # a zone of the table (or floor) itself; the scene's categories omit it
        cat = categories.get(regions.get(region))
        return regions.get(region) not in movable and (cat is None or cat.endswith("table") or cat == "floor")

    for atom in goal:
        pred = atom[0].lower()
        if pred in ("turnon", "turnoff") and categories.get(atom[1]) in _KNOB_CATEGORIES:
            steps.append(PickPlace(atom[1], atom[1], TURN_ON if pred == "turnon" else TURN_OFF))
            continue
        if pred == "close" and len(atom) == 2 and drawer(atom[1]):
            closes.append(PickPlace(regions[atom[1]], atom[1], PUSH_CLOSE))
            continue
        if pred == "open" and len(atom) == 2 and drawer(atom[1]):
            pull(atom[1])
            continue
        if pred == "close" and len(atom) == 2 and hinged(atom[1]):
            closes.append(PickPlace(atom[1], atom[1], DOOR_CLOSE))
            continue
        if pred in ("open", "close"):
            raise ValueError(f"goal atom {atom}: {pred} of a hinged door has no scripted primitive yet")
        if pred not in ("in", "on") or len(atom) != 3 or atom[1] not in movable:
            raise ValueError(f"no scripted primitive for goal atom {atom}")
        if (pred == "on" and atom[2] in regions and workspace(atom[2])
                and any(c in categories.get(atom[1], "") for c in _PUSHED_CATEGORIES)):
            steps.append(PickPlace(atom[1], atom[2], TABLE_PUSH))
            continue
        if atom[2] in movable and pred == "on":
            steps.append(PickPlace(atom[1], atom[2], PLACE_ON_OBJECT))
        elif atom[2] in regions:
            tgt = regions[atom[2]]
            cat = categories.get(tgt)
            if pred == "in" and cat in _CONTAINER_CATEGORIES and not atom[2].endswith("_top_side"):
                if cat in _HINGED_CATEGORIES:
                    if tgt not in open_at_start and atom[2] not in open_at_start:
                        raise ValueError(f"goal atom {atom}: the {cat}'s door is closed at the start (opening "
                                         "a hinged door has no scripted primitive yet)")
                    steps.append(PickPlace(atom[1], atom[2], PLACE_IN_SIDE))
                    continue
                if cat not in _DRAWER_CATEGORIES:
                    raise ValueError(f"goal atom {atom}: putting things inside a {cat} needs a sideways "
                                     "insertion through its door (not implemented)")
                if atom[2] not in open_at_start:
                    pull(atom[2])
            steps.append(PickPlace(atom[1], atom[2], PLACE_IN_SITE if pred == "in" else PLACE_ON_SITE))
        else:
            raise ValueError(f"no scripted primitive for goal atom {atom}")
    return opens + steps + closes


def _opened(init) -> set[str]:
    return {a[1] for a in init if a[0].lower() == "open" and len(a) == 2}


def supported(suite: str, task: int, bundle=None) -> bool:
    """Whether the scripted expert has a plan for this task (decided from the BDDL problem alone;
    with ``bundle``, the bundle's BDDL, so a machine without the LIBERO sources never asks them)."""
    if bundle is not None:
        from mjx_envs.scene import register_bundle_bddl

        register_bundle_bddl(bundle, suite, task)
    prob = get_task(suite, task).problem()
    cats = dict(prob.objects) | dict(prob.fixtures)
    try:
        plan_for_goal(prob.goal, {n for n, _ in prob.objects}, {r.name: r.target for r in prob.regions}, cats,
                      _opened(prob.init))
    except ValueError:
        return False
    return True


@struct.dataclass
class ExpertState:
    """Per-world expert state (all leaves [N, ...])."""

    plan_step: jax.Array  # [N] int32 index into the plan
    stage: jax.Array  # [N] int32 (STAGES)
    timer: jax.Array  # [N] int32 steps in the current stage
    t: jax.Array  # [N] int32 total expert steps
    retries: jax.Array  # [N] int32
    key: jax.Array  # [N, 2] uint32
    grasp_off: jax.Array  # [N, 2] (across, along) the closing direction, m
    depth: jax.Array  # [N]
    hover: jax.Array  # [N]
    carry: jax.Array  # [N]
    release: jax.Array  # [N]
    speed: jax.Array  # [N]
    gain: jax.Array  # [N]
    yaw_noise: jax.Array  # [N]
    yaw: jax.Array  # [N] hand yaw target (latched at CLOSE)
    ref_bottom: jax.Array  # [N] object bottom z when the grasp closed
    ref_eef_z: jax.Array  # [N] eef z when the grasp closed
    hold: jax.Array  # [N, 3] eef position to hold (release/retreat/done)
    push_goal: jax.Array  # [N, 2] a table push's goal / a put-aside spot for the object's origin (latched at DESCEND)
    push_from: jax.Array  # [N, 2] the object's origin at that DESCEND (the pushed segment's start)
    slot_u: jax.Array  # [N, K, 2] objects sharing one 'on' site stand side by side along this (set at init)
    slot_w: jax.Array  # [N, K] each plan step's object's upright width along slot_u (0 outside a group)


def _geom_points(m: mujoco.MjModel, d: mujoco.MjData, g: int) -> np.ndarray:
    """World-frame surface points of geom g."""
    t = int(m.geom_type[g])
    s = m.geom_size[g]
    T = mujoco.mjtGeom
    if t == T.mjGEOM_MESH:
        mid = int(m.geom_dataid[g])
        a, n = int(m.mesh_vertadr[mid]), int(m.mesh_vertnum[mid])
        loc = m.mesh_vert[a:a + n].astype(np.float64)
    elif t == T.mjGEOM_BOX or t == T.mjGEOM_ELLIPSOID:
        # a grid on each face, about 1.5 cm apart (corners alone miss the middle of a panel)
        ax = [np.linspace(-1.0, 1.0, max(2, int(np.ceil(2 * s[i] / _BOX_STEP)) + 1)) for i in range(3)]
        faces = []
        for i in range(3):
            a, b = [ax[j] for j in range(3) if j != i]
            g2 = np.stack(np.meshgrid(a, b, indexing="ij"), -1).reshape(-1, 2)
            for side in (-1.0, 1.0):
                f = np.empty((len(g2), 3))
                f[:, i] = side
                f[:, [j for j in range(3) if j != i]] = g2
                faces.append(f)
        loc = np.unique(np.concatenate(faces), axis=0) * s
    elif t in (T.mjGEOM_CYLINDER, T.mjGEOM_CAPSULE):
        ang = np.linspace(0, 2 * np.pi, 16, endpoint=False)
        hz = s[1] + (s[0] if t == T.mjGEOM_CAPSULE else 0.0)
        ring = np.stack([s[0] * np.cos(ang), s[0] * np.sin(ang)], -1)
        loc = np.concatenate([np.c_[ring, np.full(16, -hz)], np.c_[ring, np.full(16, hz)]])
    elif t == T.mjGEOM_SPHERE:
        loc = np.concatenate([np.eye(3), -np.eye(3)]) * s[0]
    else:
        return np.zeros((0, 3))
    return d.geom_xpos[g] + loc @ d.geom_xmat[g].reshape(3, 3).T


def _object_cloud(m, d, geoms, body: int, rng: np.random.Generator, max_points: int = 0) -> np.ndarray:
    """Points of the given geoms in the frame of ``body``, subsampled to max_points (default
    _MAX_POINTS; extremes kept)."""
    P = max_points or _MAX_POINTS
    pts = np.concatenate([_geom_points(m, d, g) for g in geoms] or [np.zeros((0, 3))])
    if len(pts) == 0:
        pts = d.xpos[body][None]
    R = d.xmat[body].reshape(3, 3)
    loc = (pts - d.xpos[body]) @ R  # R^T (p - x)
    if max_points and len(loc) > P:  # farthest-point sampling (even coverage of large fixtures)
        sel = [int(np.argmax(loc[:, 2]))]
        dist = np.linalg.norm(loc - loc[sel[0]], axis=1)
        for _ in range(P - 1):
            sel.append(int(np.argmax(dist)))
            dist = np.minimum(dist, np.linalg.norm(loc - loc[sel[-1]], axis=1))
        loc = loc[np.array(sel)]
    elif len(loc) > P:
        keep = set()
        for ax in range(3):
            keep |= {int(np.argmin(loc[:, ax])), int(np.argmax(loc[:, ax]))}
        rest = rng.choice(len(loc), P - len(keep), replace=False)
        loc = loc[np.array(sorted(keep | set(int(i) for i in rest)))][:P]
    out = np.zeros((P, 3))
    out[:len(loc)] = loc
    out[len(loc):] = loc[0]  # pad with a duplicate point
    return out


def _seg_dist(pts, a, b):
    """Distance of points pts [..., 2] to the segment a -> b ([2] or broadcastable); numpy or jax."""
    xp = jnp if isinstance(pts, jax.Array) else np
    ab = b - a
    w = xp.clip(((pts - a) * ab).sum(-1) / xp.maximum((ab * ab).sum(-1), 1e-12), 0.0, 1.0)
    return xp.linalg.norm(pts - (a + w[..., None] * ab), axis=-1)


def _footprint_radius(pts, origin):
    """Horizontal reach [N] of points pts [N, P, 3] from origin [N, 2] (the radius of the footprint disc)."""
    return jnp.linalg.norm(pts[..., :2] - origin[:, None], axis=-1).max(-1)


def _cup_circle(pts: np.ndarray) -> tuple[np.ndarray, float, np.ndarray]:
    """A mug's wall from its cloud pts [P, 3] (root-body frame): centre xy [2], outer radius, and
    the mask [P] of the points outside the wall (the handle). Least-squares circle through the
    points of the upper half, refitted without the points more than 1 cm off it (the handle)."""
    up = pts[pts[:, 2] > (pts[:, 2].min() + pts[:, 2].max()) / 2, :2]
    keep = np.ones(len(up), bool)
    for _ in range(4):
        x, y = up[keep, 0], up[keep, 1]
        sol = np.linalg.lstsq(np.stack([2 * x, 2 * y, np.ones_like(x)], 1), x * x + y * y, rcond=None)[0]
        c, rad = sol[:2], float(np.sqrt(sol[2] + sol[0] ** 2 + sol[1] ** 2))
        keep = np.abs(np.linalg.norm(up - c, axis=1) - rad) < 0.01
    r_out = float(np.percentile(np.linalg.norm(up[keep] - c, axis=1), 95))  # the wall's outer face
    return c, r_out, np.linalg.norm(pts[:, :2] - c, axis=1) > r_out + 0.004


def _hand_clearance(ob, mask, cand, axis, z, finger_along):
    """Clearance [N, C] of the open hand at C candidate grasps from the obstacle points ob [N, Q, 3]
    (those with mask [N, Q]), seen from above: the smallest distance of a point outside its zone's
    rectangle (negative inside). cand [N, C, 2]: grip xy; axis [C, 2]: closing axes; z [N]: grip
    height. Zones: the fingers (+-finger_along along the axis by +-1.2 cm) from just below the grip
    to the hand's underside (_FINGER_LEN up), the hand (+-10.5 cm by +-3.5 cm) from there 20 cm up."""
    rel = ob[:, None, :, :2] - cand[:, :, None]  # [N, C, Q, 2]
    along = jnp.abs(jnp.einsum("ncqj,cj->ncq", rel, axis))
    across = jnp.abs(jnp.einsum("ncqj,cj->ncq", rel, jnp.stack([-axis[:, 1], axis[:, 0]], -1)))
    dz = (ob[..., 2] - z[:, None])[:, None]  # [N, 1, Q]
    d = jnp.where((dz > -0.005) & (dz < _FINGER_LEN), jnp.maximum(along - finger_along, across - 0.012),
                  jnp.where((dz >= _FINGER_LEN) & (dz < 0.2), jnp.maximum(along - 0.105, across - 0.035), 1.0))
    return jnp.min(jnp.where(mask[:, None], d, 1.0), -1)


def _quat_mul(a, b):
    aw, ax, ay, az = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    bw, bx, by, bz = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    return jnp.stack([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                      aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw], -1)


def _quat_to_mat(q):
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return jnp.stack([
        jnp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        jnp.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        jnp.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1)], -2)


def _rotvec_err(q_target, q_cur):
    """Axis-angle (world frame) of q_target * conj(q_cur), [..., 3]."""
    conj = q_cur * jnp.array([1.0, -1.0, -1.0, -1.0], q_cur.dtype)
    e = _quat_mul(q_target, conj)
    e = jnp.where(e[..., :1] < 0, -e, e)
    v = e[..., 1:]
    n = jnp.linalg.norm(v, axis=-1, keepdims=True)
    ang = 2.0 * jnp.arctan2(n, e[..., :1])
    return jnp.where(n > 1e-9, v / jnp.maximum(n, 1e-9) * ang, 0.0)


def _lean_quat(u, angle):
    """wxyz [N, 4]: the rotation by ``angle`` (rad, scalar or [N]) about the horizontal axis z x u
    (u [N, 3]); applied to a hand pointing down, it tilts the hand's body towards u and its
    fingertips away from it."""
    ax = jnp.cross(jnp.broadcast_to(jnp.array([0.0, 0.0, 1.0]), u.shape), u)
    ax = ax / jnp.maximum(jnp.linalg.norm(ax, axis=-1, keepdims=True), 1e-9)
    half = jnp.broadcast_to(jnp.asarray(angle, jnp.float32), u.shape[:1])[:, None] / 2
    return jnp.concatenate([jnp.cos(half), jnp.sin(half) * ax], -1)


def _wrap_half(a):
    """Wrap to [-pi/2, pi/2) (the gripper is symmetric under a half turn)."""
    return jnp.mod(a + jnp.pi / 2, jnp.pi) - jnp.pi / 2


class ScriptedExpert:
    """Privileged-state scripted expert (module docstring). Build once per env; ``act`` is pure."""

    def __init__(self, env, noise: float = 1.0, *, max_retries: int = 3):
        if len(getattr(env, "task_ids", (0,))) > 1:
            raise ValueError(f"ScriptedExpert plans for one task; env {env!r} holds several (make one env per task)")
        m, info = env.mj_model, env.info
        self.env, self.noise, self.max_retries = env, float(noise), int(max_retries)
        objs = {o.name: o for o in info.objects}
        allobj = {o.name: o for o in info.objects + info.fixtures}
        zone_sites = {r.name: r for r in info.regions}
        try:
            self.plan = plan_for_goal(info.goal, set(objs), {r.name: r.target for r in info.regions},
                                      {o.name: o.category for o in info.objects + info.fixtures},
                                      _opened(info.init_predicates))
        except ValueError as e:
            raise ValueError(f"ScriptedExpert: task {env.suite} {env.task_id} ({env.language!r}) is not "
                             f"supported: {e}") from None
        self.site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "gripper0_grip_site")
        self.hand = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "robot0_right_hand")

        # geometry at init state 0
        d = mujoco.MjData(m)
        d.qpos[:] = np.asarray(env.params.init_qpos[0])
        mujoco.mj_forward(m, d)
        rng = np.random.default_rng(0)

        def body_of(name):
            b = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, allobj[name].body)
            assert b >= 0, name
            return b

        def cloud(name):
            o = allobj[name]
            gs = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, g) for g in o.contact_geoms]
            return _object_cloud(m, d, [g for g in gs if g >= 0], body_of(name), rng)

        def knob(name):  # (body id, qpos address, sign: +1 if a +z hand yaw increases q)
            j = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, allobj[name].joints[0])
            b = int(m.jnt_bodyid[j])
            az = float((d.xmat[b].reshape(3, 3) @ m.jnt_axis[j])[2])
            return b, int(m.jnt_qposadr[j]), 1.0 if az >= 0 else -1.0

        def knob_cloud(name):
            b = knob(name)[0]
            gs = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, g) for g in allobj[name].contact_geoms]
            return _object_cloud(m, d, [g for g in gs if g >= 0 and m.geom_bodyid[g] == b], b, rng)

        def collides(g):
            return bool(m.geom_contype[g] or m.geom_conaffinity[g])

        def open_direction(j, category):
            """(world axis of slide joint j, the direction its drawer opens by LIBERO's open test)."""
            ax = d.xmat[int(m.jnt_bodyid[j])].reshape(3, 3) @ m.jnt_axis[j]
            return ax, (-ax if ARTICULATION[category]["open"][0] == "lt" else ax)

        def drawer(region, test):
            """(drawer body, qpos address, handle front centre [3], open direction u [3], joint axis [3]
            and the pull's grip point [3], all in the drawer body's frame; LIBERO's `test` ('open' /
            'close') as sign and threshold). The drawer is the body holding the region's site, the
            handle its collision geom reaching farthest along u. The grip point is the handle's centre,
            moved along u to 1 mm in front of the handle's back face: a sideways pinch there puts the
            fingertips in the gap behind the handle and the pads over the handle's whole depth."""
            site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, zone_sites[region].site)
            b = int(m.site_bodyid[site])
            j = next(j for j in range(m.njnt) if int(m.jnt_bodyid[j]) == b and m.jnt_type[j] == mujoco.mjtJoint.mjJNT_SLIDE)
            cat = allobj[zone_sites[region].target].category
            R = d.xmat[b].reshape(3, 3)
            ax, u = open_direction(j, cat)
            gs = [g for g in range(m.ngeom) if int(m.geom_bodyid[g]) == b and collides(g)]
            bar = max(gs, key=lambda g: float((_geom_points(m, d, g) @ u).max()))
            bp = _geom_points(m, d, bar)
            front = bp.mean(0) + u * ((bp @ u).max() - bp.mean(0) @ u)
            mid = (bp.min(0) + bp.max(0)) / 2
            grip = mid + u * ((bp @ u).min() + 0.001 - mid @ u)
            cmp, thr = ARTICULATION[cat][test]
            sign = 1.0 if cmp in ("gt", "ge") else -1.0
            return (b, int(m.jnt_qposadr[j]), R.T @ (front - d.xpos[b]), R.T @ u, R.T @ ax, sign, thr,
                    R.T @ (grip - d.xpos[b]))

        def drawer_face(site, cat):
            """(cabinet root body, a point on the face above the drawer and the drawer's horizontal open
            direction u, both in the root body's frame) for the drawer holding region `site`. The face
            is the largest u reached by the cabinet's other collision geoms above the drawer's top,
            within the region's lateral extent."""
            b = int(m.site_bodyid[site])
            root = int(m.body_rootid[b])
            js = [j for j in range(m.njnt) if int(m.jnt_bodyid[j]) == b and m.jnt_type[j] == mujoco.mjtJoint.mjJNT_SLIDE]
            if not js:
                return None
            _, u = open_direction(js[0], cat)
            u = np.array([u[0], u[1], 0.0]) / max(np.linalg.norm(u[:2]), 1e-9)
            lat = np.array([-u[1], u[0], 0.0])
            own = np.concatenate([_geom_points(m, d, g) for g in range(m.ngeom)
                                  if int(m.geom_bodyid[g]) == b and collides(g)])
            half = np.abs(d.site_xmat[site].reshape(3, 3) @ m.site_size[site])
            c, w = d.site_xpos[site] @ lat, half @ np.abs(lat)
            pts = [_geom_points(m, d, g) for g in range(m.ngeom)
                   if int(m.geom_bodyid[g]) != b and int(m.body_rootid[m.geom_bodyid[g]]) == root and collides(g)]
            pts = np.concatenate(pts) if pts else np.zeros((0, 3))
            pts = pts[(pts[:, 2] > own[:, 2].max() - 0.005) & (np.abs(pts @ lat - c) < w)]
            if not len(pts):
                return None
            face = pts[np.argmax(pts @ u)]
            Rr = d.xmat[root].reshape(3, 3)
            return root, Rr.T @ (face - d.xpos[root]), Rr.T @ u

        def hinged_door(fixture, inside_site):
            """The door of a hinged fixture, computed with the door closed. In the door body's frame
            (constant while it swings): body, qadr, hinge (point [3]), e (the panel's direction from
            the hinge [3]), n (its outer face normal [3]); r (the push's contact radius), face (the
            outer face's offset along n at r), top (the door's top z above the hinge), length (the
            panel's), az (the hinge axis's world z sign), thr (LIBERO's close threshold), sign (of
            the q change that closes the door), yaw_c (the centre of the push's yaw branch); and u_in
            [3], the fixture's horizontal into direction through the opening, in its root body's
            frame."""
            root = int(m.body_rootid[body_of(fixture)])
            js = [j for j in range(m.njnt) if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE
                  and int(m.body_rootid[m.jnt_bodyid[j]]) == root]
            if len(js) != 1:
                raise ValueError(f"ScriptedExpert: {fixture} has {len(js)} hinge joints (a door push needs one)")
            j = js[0]
            db, qa = int(m.jnt_bodyid[j]), int(m.jnt_qposadr[j])
            cmp, thr = ARTICULATION[allobj[fixture].category]["close"]
            d2 = mujoco.MjData(m)
            d2.qpos[:] = d.qpos
            d2.qpos[qa] = m.jnt_range[j][1] if cmp in ("gt", "ge") else m.jnt_range[j][0]
            mujoco.mj_forward(m, d2)
            R = d2.xmat[db].reshape(3, 3)
            hinge = d2.xpos[db] + R @ m.jnt_pos[j]
            axis = R @ m.jnt_axis[j]
            if abs(axis[2]) < 0.99:
                raise ValueError(f"ScriptedExpert: {fixture}'s door hinge is not vertical (axis {axis})")
            sub = set(_subtree_bodies(m, db))
            door = [g for g in range(m.ngeom) if int(m.geom_bodyid[g]) in sub and collides(g)]
            pts = np.concatenate([_geom_points(m, d2, g) for g in door])
            rel = (pts - hinge)[:, :2]
            # the panel's direction: the longest horizontal axis of the door's largest geom (a
            # handle would skew the principal axis of all the door's points), towards the points
            big = max(door, key=lambda g: float(np.ptp(_geom_points(m, d2, g)[:, :2], axis=0).max()))
            bp = _geom_points(m, d2, big)[:, :2]
            _, v = np.linalg.eigh(np.cov(bp.T))
            e = v[:, -1] * np.sign(v[:, -1] @ rel.mean(0))
            nrm = np.array([-e[1], e[0]])
            inside = d2.site_xpos[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, inside_site)][:2] - hinge[:2]
            nrm = nrm * (-1.0 if nrm @ inside > 0 else 1.0)  # the outer face looks away from the inside
            length = float((rel @ e).max())
            r = 0.75 * length
            near = np.abs(rel @ e - r) < 0.02  # the panel at r, not the handle farther out
            face = float((rel[near] @ nrm).max())
            e3, n3 = np.r_[e, 0.0], np.r_[nrm, 0.0]
            Rr = d2.xmat[root].reshape(3, 3)
            # the push's hand yaws (closing along the panel) over the door's whole range lie in one
            # branch of the gripper's half-turn symmetry, [yaw_c - pi/2, yaw_c + pi/2): yaw_c is the
            # middle of that sweep, of its equivalents the nearest the home yaw 0 (the other branch
            # drives the wrist joint into its limit)
            sign = 1.0 if cmp in ("gt", "ge") else -1.0
            y_closed = float(np.arctan2(e[1], e[0])) - np.pi / 2
            y_open = y_closed - sign * float(np.sign(axis[2])) * float(m.jnt_range[j][1] - m.jnt_range[j][0])
            c0 = (y_closed + y_open) / 2
            yaw_c = min((c0 + k * np.pi for k in range(-3, 4)), key=abs)
            return dict(body=db, qadr=qa, hinge=R.T @ (hinge - d2.xpos[db]), e=R.T @ e3, n=R.T @ n3, r=r, face=face,
                        top=float(pts[:, 2].max() - hinge[2]), length=length, az=float(np.sign(axis[2])), thr=thr,
                        sign=sign, yaw_c=yaw_c, u_in=Rr.T @ -n3)

        def cavity(fixture, site):
            """(floor, ceiling) z of the fixture's inside about region `site`'s centre, relative to
            it: of the fixture's own collision points within 3 cm (horizontally) of the centre, door
            excluded, the highest below the centre and the lowest above it."""
            root = int(m.body_rootid[body_of(fixture)])
            sid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, site)
            c, half = d.site_xpos[sid], np.abs(d.site_xmat[sid].reshape(3, 3) @ m.site_size[sid])
            gs = [g for g in range(m.ngeom) if int(m.geom_bodyid[g]) == root and collides(g)]
            pts = np.concatenate([_geom_points(m, d, g) for g in gs])
            over = np.linalg.norm(pts[:, :2] - c[:2], axis=1) < 0.03
            below, above = pts[over & (pts[:, 2] < c[2]), 2], pts[over & (pts[:, 2] > c[2]), 2]
            return (float(below.max() - c[2]) if len(below) else -float(half[2]),
                    float(above.min() - c[2]) if len(above) else float(half[2]))

        def side_point(fixture, site, u_root):
            """The insertion's grip target (the handle grasp's grip site), in the fixture root body's
            frame: as deep along u_in as the hand's body (+-_HAND_HALF_X along u_in, +-_HAND_HALF_Y
            across it) stays 4 mm in front of the fixture's collision points above the region's
            centre height (its top and the front panels), at the lateral offset (within 4 cm of the
            region's centre) that lets it go deepest, the nearest the centre among those."""
            root = int(m.body_rootid[body_of(fixture)])
            Rr = d.xmat[root].reshape(3, 3)
            u = Rr @ u_root
            lat = np.array([-u[1], u[0], 0.0])
            sid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, site)
            c = d.site_xpos[sid]
            pts = np.concatenate([_geom_points(m, d, g) for g in range(m.ngeom)
                                  if int(m.geom_bodyid[g]) == root and collides(g)])
            pts = pts[pts[:, 2] > c[2]]
            pu, pl = pts @ u, pts @ lat
            best = None
            for off in np.round(np.arange(-0.04, 0.0401, 0.004), 3):
                cl = c @ lat + off
                inside = np.abs(pl - cl) < _HAND_HALF_Y + 0.004
                umax = float(pu[inside].min()) - _HAND_HALF_X - 0.004 if inside.any() else float(c @ u)
                key = (round(min(umax, float(c @ u)), 3), -abs(off))
                if best is None or key > best[0]:
                    best = (key, umax, cl)
            _, umax, cl = best
            p = u * min(umax, float(c @ u)) + lat * cl
            return Rr.T @ (np.array([p[0], p[1], 0.0]) - np.array([*d.xpos[root][:2], 0.0]))

        # a table push whose straight path crosses a movable object (in any of the task's init states):
        # that object is put aside first (a pick-place onto a free spot of the table; a world where
        # it is off the path skips the step)
        rob = int(m.body_rootid[self.hand])
        self.base_xy = np.asarray(d.xpos[rob][:2], np.float32)
        if any(s.mode == TABLE_PUSH for s in self.plan):
            self.plan = self._with_asides(m, env, objs, body_of, cloud, zone_sites)
        K = len(self.plan)
        self.K = K
        ang = np.arange(_N_YAW) * np.pi / _N_YAW
        self.dirs = np.stack([np.cos(ang), np.sin(ang)], -1).astype(np.float32)  # closing directions
        turn = [s.mode in (TURN_ON, TURN_OFF) for s in self.plan]
        push = [s.mode == PUSH_CLOSE for s in self.plan]
        pull = [s.mode == PULL_OPEN for s in self.plan]
        # a push or pull step's "object" is its drawer (arrays named push_* serve both)
        dr = [drawer(s.target, "close") if ps else drawer(s.target, "open") if pl else None
              for s, ps, pl in zip(self.plan, push, pull)]
        self.is_push = np.array(push, bool)
        self.is_pull = np.array(pull, bool)
        self.pull_grip = np.array([x[7] if x else np.zeros(3) for x in dr], np.float32)
        self.push_qadr = np.array([x[1] if x else 0 for x in dr], np.int32)
        self.push_front = np.array([x[2] if x else np.zeros(3) for x in dr], np.float32)
        self.push_u = np.array([x[3] if x else np.array([1.0, 0, 0]) for x in dr], np.float32)
        self.push_axis = np.array([x[4] if x else np.zeros(3) for x in dr], np.float32)
        self.push_sign = np.array([x[5] if x else 1.0 for x in dr], np.float32)
        self.push_thr = np.array([x[6] if x else 0.0 for x in dr], np.float32)
        # hinged doors: a door step's "object" is its door body; an insertion step keeps its object
        # and reads the door of its fixture (u_in, the cavity's floor and ceiling)
        side = [s.mode == PLACE_IN_SIDE for s in self.plan]
        door = [s.mode == DOOR_CLOSE for s in self.plan]
        inside_of = {r.target: r.site for r in info.regions if r.target in allobj
                     and allobj[r.target].category in _HINGED_CATEGORIES and not r.name.endswith("_top_side")}
        hd = [hinged_door(s.obj, inside_of[s.obj]) if dc else
              hinged_door(zone_sites[s.target].target, zone_sites[s.target].site) if sd else None
              for s, sd, dc in zip(self.plan, side, door)]
        cav = [cavity(zone_sites[s.target].target, zone_sites[s.target].site) if sd else (0.0, 0.0)
               for s, sd in zip(self.plan, side)]
        self.is_side = np.array(side, bool)
        self.is_door = np.array(door, bool)
        self.has_door = bool(self.is_side.any() or self.is_door.any())
        self.side_root = np.array([int(m.body_rootid[body_of(zone_sites[s.target].target)]) if sd else 0
                                   for s, sd in zip(self.plan, side)], np.int32)
        self.side_u = np.array([x["u_in"] if sd else np.array([1.0, 0, 0]) for x, sd in zip(hd, side)], np.float32)
        self.side_pt = np.array([side_point(zone_sites[s.target].target, zone_sites[s.target].site, x["u_in"])
                                 if sd else np.zeros(3) for s, sd, x in zip(self.plan, side, hd)], np.float32)
        self.cav_floor = np.array([c[0] for c in cav], np.float32)
        self.cav_ceil = np.array([c[1] for c in cav], np.float32)
        # door_<key>: hinged_door's values for the steps with a door (a push reads all of them, an
        # insertion keeps the door off the hand's sides while carrying); placeholders elsewhere

        def col(key, default, dtype=np.float32):
            return np.array([x[key] if x else default for x in hd], dtype)

        self.door_body, self.door_qadr = col("body", 0, np.int32), col("qadr", 0, np.int32)
        self.door_hinge, self.door_e, self.door_n = col("hinge", np.zeros(3)), col("e", [1.0, 0, 0]), col("n", [0.0, 1, 0])
        self.door_r, self.door_face = col("r", 0.0), col("face", 0.0)
        self.door_top, self.door_length = col("top", 0.0), col("length", 0.0)
        self.door_az, self.door_thr, self.door_sign = col("az", 1.0), col("thr", 0.0), col("sign", 1.0)
        self.door_yaw_c = col("yaw_c", 0.0)
        self.obj_body = np.array([knob(s.obj)[0] if tr else x[0] if x else h["body"] if dc else body_of(s.obj)
                                  for s, tr, x, h, dc in zip(self.plan, turn, dr, hd, door)], np.int32)
        self.obj_pts = np.stack([knob_cloud(s.obj) if tr else np.zeros((_MAX_POINTS, 3)) + x[2] if x
                                 else np.zeros((_MAX_POINTS, 3)) if dc else cloud(s.obj)
                                 for s, tr, x, dc in zip(self.plan, turn, dr, door)]).astype(np.float32)
        # mugs (10-11 cm across, wider than the 8 cm gripper) are rim-pinched like bowls, except in a
        # sideways insertion (its own handle grasp)
        is_mug = [not sd and any(c in allobj[s.obj].category for c in _CUP_CATEGORIES)
                  for s, sd in zip(self.plan, side)]
        self.grasp_mode = np.array([GRASP_BOWL_RIM if mug or any(c in allobj[s.obj].category for c in ("bowl", "plate"))
                                    else GRASP_GENERIC
                                    for s, mug in zip(self.plan, is_mug)], np.int32)
        self.has_rim = bool((self.grasp_mode == GRASP_BOWL_RIM).any())
        # a mug's cup: the circle of its wall (root-body frame) and the handle's points outside it,
        # which the rim side must keep the fingers and hand off like another body's
        cups = [_cup_circle(self.obj_pts[k]) if mug else (np.zeros(2), 0.0, np.zeros(_MAX_POINTS, bool))
                for k, mug in enumerate(is_mug)]
        self.is_cup = np.array(is_mug, bool)
        self.cup_c = np.array([c[0] for c in cups], np.float32)
        self.cup_r = np.array([c[1] for c in cups], np.float32)
        self.cup_handle = np.stack([c[2] for c in cups])
        self.place_mode = np.array([s.mode for s in self.plan], np.int32)
        self.is_turn = np.array(turn, bool)
        self.is_tpush = np.array([s.mode == TABLE_PUSH for s in self.plan], bool)
        self.has_tpush = bool(self.is_tpush.any())
        self.knob_qadr = np.array([knob(s.obj)[1] if tr else 0 for s, tr in zip(self.plan, turn)], np.int32)
        # signed joint value to reach: turnon q >= 0.5 (go to 0.75), turnoff q < 0 (go to -0.05... from above)
        self.knob_sign = np.array([knob(s.obj)[2] * (1.0 if s.mode == TURN_ON else -1.0) if tr else 0.0
                                   for s, tr in zip(self.plan, turn)], np.float32)
        self.knob_goal = np.array([(0.75 if s.mode == TURN_ON else -0.05) if tr else 0.0
                                   for s, tr in zip(self.plan, turn)], np.float32)
        # a put-aside step's "target object" is the object its table push moves (the path to keep clear)
        pushed = [next(s2.obj for s2 in self.plan[k:] if s2.mode == TABLE_PUSH) if s.mode == PLACE_ASIDE
                  else s.target if s.mode == PLACE_ON_OBJECT else None for k, s in enumerate(self.plan)]
        self.tgt_body = np.array([body_of(t) if t else 0 for t in pushed], np.int32)
        self.tgt_pts = np.stack([cloud(t) if t else np.zeros((_MAX_POINTS, 3)) for t in pushed]).astype(np.float32)
        self.is_aside = np.array([s.mode == PLACE_ASIDE for s in self.plan], bool)
        # steps after which the next approach keeps its height until over its hover point (the put
        # aside's low 5 cm retreat is followed by the table push's own approach)
        self.keep_height_after = self.is_pull | np.isin(self.place_mode, (PLACE_IN_SITE, PLACE_ON_OBJECT, PLACE_ON_SITE))
        self.has_aside = bool(self.is_aside.any())
        # several objects 'on' one region site (libero_10 8: both moka pots on the cook region): the
        # i-th of n gets slot i - (n - 1) / 2 (not all on the site's centre, where the second stood
        # on the first). The slots' axis is the first object's narrow direction *upright on the
        # table* (ExpertState slot_u, taken at init; the hand keeps its yaw while carrying): the
        # live direction of a pot hanging tilted in the hand flipped between x and y, and the pots
        # met in the middle. Of a pair, the second goes beside where the first actually stands.
        self.site_slot = np.zeros(K, np.float32)
        self.slot_first = np.zeros(K, np.int32)  # plan step of the group's first object
        self.slot_prev = np.full(K, -1, np.int32)  # a pair's second: the first's plan step
        for k, s in enumerate(self.plan):
            if s.mode == PLACE_ON_SITE:
                same = [j for j, t in enumerate(self.plan) if t.mode == PLACE_ON_SITE and t.target == s.target]
                self.site_slot[k] = same.index(k) - (len(same) - 1) / 2
                self.slot_first[k] = same[0]
                if len(same) == 2 and k == same[1]:
                    self.slot_prev[k] = same[0]
        self.has_slots = bool((self.site_slot != 0).any())
        self.tgt_site = np.array([mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, zone_sites[s.target].site)
                                  if s.mode in (PLACE_IN_SITE, PLACE_ON_SITE, PLACE_IN_SIDE, TABLE_PUSH, PLACE_ASIDE)
                                  else 0
                                  for s in self.plan], np.int32)
        self.tgt_site_size = np.stack([m.site_size[i] for i in self.tgt_site]).astype(np.float32)
        # 'in' an open drawer: the cabinet's face above the drawer (the next drawer's front) overhangs
        # the drawer's rear part, so the object is centred on the exposed part of the drawer, between
        # that face and the drawer's front wall, not on the region's centre
        fixture_cat = [allobj[zone_sites[s.target].target].category if s.mode == PLACE_IN_SITE
                       and zone_sites[s.target].target in allobj else None for s in self.plan]
        dp = [drawer_face(int(self.tgt_site[k]), c) if c in _DRAWER_CATEGORIES else None
              for k, c in enumerate(fixture_cat)]
        self.in_drawer = np.array([x is not None for x in dp], bool)
        self.face_root = np.array([x[0] if x else 0 for x in dp], np.int32)
        self.face_pt = np.array([x[1] if x else np.zeros(3) for x in dp], np.float32)
        self.face_u = np.array([x[2] if x else np.array([1.0, 0, 0]) for x in dp], np.float32)
        # a pull that only makes room for what goes in (no 'open' atom in the goal) opens the drawer
        # just far enough: the exposed part (between the face above and the front wall) as long as
        # the widest object put in plus _PULL_ROOM. Fully open, the drawer reaches over the table
        # next to the cabinet, where it blocks the hand's way down to objects standing there.
        goal_atoms = {tuple(a) for a in info.goal}
        self.pull_over = np.full(K, _PULL_OVERSHOOT, np.float32)
        for kp, sp in enumerate(self.plan):
            if sp.mode != PULL_OPEN or ("open", sp.target) in goal_atoms:
                continue
            ins = [k for k, s in enumerate(self.plan) if s.mode == PLACE_IN_SITE and s.target == sp.target and dp[k]]
            if not ins:
                continue
            site = int(self.tgt_site[ins[0]])
            root, face_pt, fu = dp[ins[0]]
            Rr = d.xmat[root].reshape(3, 3)
            fu_w = Rr @ fu
            face = (Rr @ face_pt + d.xpos[root]) @ fu_w
            far = d.site_xpos[site] @ fu_w + np.abs(d.site_xmat[site].reshape(3, 3) @ m.site_size[site]) @ np.abs(fu_w)
            width = max(float(np.ptp(self.obj_pts[k][:, :2] @ self.dirs.T, axis=0).max()) for k in ins)
            disp = width + _PULL_ROOM - (far - face)  # how far the front wall must move out
            j = int(np.flatnonzero(m.jnt_qposadr == self.push_qadr[kp])[0])
            q0 = float(d.qpos[self.push_qadr[kp]])
            lo, hi = m.jnt_range[j]
            q_need = q0 + self.push_sign[kp] * disp
            self.push_thr[kp] = float(np.clip(q_need, lo + 0.004, hi - 0.004))
            self.pull_over[kp] = 0.004
        # obstacle clouds (every non-robot body with collision geoms), for choosing the rim-grasp side
        robot_root = int(m.body_rootid[self.hand])
        by_body: dict[int, list[int]] = {}
        for gi in range(m.ngeom):
            b = int(m.geom_bodyid[gi])
            if b == 0 or int(m.body_rootid[b]) == robot_root or (m.geom_contype[gi] == 0 and m.geom_conaffinity[gi] == 0):
                continue
            by_body.setdefault(b, []).append(gi)
        ob_ids = sorted(by_body)
        self.obst_body = np.array(ob_ids, np.int32)
        self.obst_root = np.array([int(m.body_rootid[b]) for b in ob_ids], np.int32)
        self.obst_pts = np.stack([_object_cloud(m, d, by_body[b], b, rng, _OBST_POINTS) for b in ob_ids]).astype(np.float32)
        self.obj_root = np.array([int(m.body_rootid[b]) for b in self.obj_body], np.int32)
        # obstacle points [B * P] of bodies that cannot be shoved (no free joint at their root: fixtures
        # and their parts), in the order of _geometry's flattened 'obst'
        free_roots = {int(m.jnt_bodyid[j]) for j in range(m.njnt) if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE}
        self.obst_fixed = np.repeat([r not in free_roots for r in self.obst_root], _OBST_POINTS)
        # hand "down" orientation: 180 deg about x (fingers close along world y), wxyz
        self.q_down = np.array([0.0, 1.0, 0.0, 0.0], np.float32)

    def _with_asides(self, m, env, objs, body_of, cloud, zone_sites):
        """The plan with a PLACE_ASIDE step before each table push for every movable object whose
        points reach deeper than _ASIDE_DEPTH * r into the push's path (the pushed object's footprint
        disc, radius r, swept from its origin to the zone's centre) in at least one of the task's init
        states, and that stands on the same surface (its bottom within 5 cm of the pushed object's)."""
        dd = mujoco.MjData(m)
        inits = np.asarray(env.params.init_qpos)
        plan = []
        for s in self.plan:
            if s.mode == TABLE_PUSH:
                pb, sid = body_of(s.obj), mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, zone_sites[s.target].site)
                others = {o: (body_of(o), cloud(o)) for o in objs if o != s.obj}
                ppts = cloud(s.obj)
                block = set()
                for q in inits:
                    dd.qpos[:] = q
                    mujoco.mj_kinematics(m, dd)
                    pw = ppts @ dd.xmat[pb].reshape(3, 3).T + dd.xpos[pb]
                    p0, p1 = dd.xpos[pb][:2], dd.site_xpos[sid][:2]
                    reach = float(np.linalg.norm(pw[:, :2] - p0, axis=1).max())
                    for o, (b, pts) in others.items():
                        ow = pts @ dd.xmat[b].reshape(3, 3).T + dd.xpos[b]
                        if abs(ow[:, 2].min() - pw[:, 2].min()) > 0.05:
                            continue
                        if float(_seg_dist(ow[:, :2], p0, p1).min()) < (1.0 - _ASIDE_DEPTH) * reach:
                            block.add(o)
                plan += [PickPlace(o, s.target, PLACE_ASIDE) for o in objs if o in block]
            plan.append(s)
        return plan

    # ------------------------------------------------------------------------------------------
    def _sample(self, key, n):
        ks = jax.random.split(key, 9)
        z = self.noise
        u = lambda k, lo, hi, shape=(n,): jax.random.uniform(k, shape, jnp.float32, -1.0, 1.0) * z * (hi - lo) / 2 + (lo + hi) / 2  # noqa: E731
        return dict(
            grasp_off=jax.random.uniform(ks[0], (n, 2), jnp.float32, -1.0, 1.0) * z * jnp.array([0.002, 0.006]),
            depth=u(ks[1], 0.025, 0.035), hover=u(ks[2], 0.06, 0.10), carry=u(ks[3], 0.03, 0.07),
            release=u(ks[4], 0.005, 0.02), speed=u(ks[5], 0.7, 1.0), gain=u(ks[6], 0.8, 1.2),
            yaw_noise=jax.random.uniform(ks[7], (n,), jnp.float32, -1.0, 1.0) * z * 0.08)

    def init(self, state, rng) -> ExpertState:
        n = state.data.qpos.shape[0]
        if isinstance(rng, (int, np.integer)):
            rng = jax.random.PRNGKey(int(rng))
        keys = jax.random.split(rng, n + 1)
        s = jax.vmap(lambda k: self._sample(k, 1))(keys[1:])
        s = {k: v[:, 0] for k, v in s.items()}
        zi = jnp.zeros(n, jnp.int32)
        zf = jnp.zeros(n, jnp.float32)
        eef = state.data.site_xpos[:, self.site].astype(jnp.float32)
        slot_u, slot_w = self._slot_axes(state.data)
        return ExpertState(plan_step=zi, stage=zi, timer=zi, t=zi, retries=zi, key=keys[1:], yaw=zf,
                           ref_bottom=zf, ref_eef_z=zf, hold=eef, push_goal=jnp.zeros((n, 2), jnp.float32),
                           push_from=jnp.zeros((n, 2), jnp.float32), slot_u=slot_u, slot_w=slot_w, **s)

    def _slot_axes(self, d):
        """slot_u [N, K, 2]: the narrow horizontal direction of each shared site's first object as it
        stands now (at init: upright), sign towards +y so the group agrees; slot_w [N, K]: every
        plan step's object's extent along it (0 for steps outside a group)."""
        n = d.qpos.shape[0]
        if not self.has_slots:
            return jnp.zeros((n, self.K, 2), jnp.float32), jnp.zeros((n, self.K), jnp.float32)
        ob = jnp.asarray(self.obj_body)
        pts = jnp.einsum("nkij,kpj->nkpi", _quat_to_mat(d.xquat[:, ob].astype(jnp.float32)),
                         jnp.asarray(self.obj_pts)) + d.xpos[:, ob].astype(jnp.float32)[:, :, None]  # [N, K, P, 3]
        proj = jnp.einsum("nkpj,yj->nkyp", pts[..., :2], jnp.asarray(self.dirs))
        u = jnp.asarray(self.dirs)[jnp.argmin(proj.max(-1) - proj.min(-1), -1)]  # [N, K, 2] each own
        u = u[:, jnp.asarray(self.slot_first)]  # ... then each group's first object's
        u = jnp.where(((u[..., 1] < 0) | ((u[..., 1] == 0) & (u[..., 0] < 0)))[..., None], -u, u)
        along = jnp.einsum("nkpj,nkj->nkp", pts[..., :2], u)
        w = jnp.where(jnp.asarray(self.site_slot != 0)[None], along.max(-1) - along.min(-1), 0.0)
        return u, w

    # ------------------------------------------------------------------------------------------
    def _geometry(self, es, d):
        """Live per-world geometry of the current plan step's object and target."""
        n = es.stage.shape[0]
        k = jnp.clip(es.plan_step, 0, self.K - 1)
        ar = jnp.arange(n)
        ob = jnp.asarray(self.obj_body)[k]
        opos = d.xpos[ar, ob].astype(jnp.float32)
        oR = _quat_to_mat(d.xquat[ar, ob].astype(jnp.float32))
        pts = jnp.einsum("nij,npj->npi", oR, jnp.asarray(self.obj_pts)[k]) + opos[:, None]  # [N, P, 3]
        bottom, top = pts[..., 2].min(-1), pts[..., 2].max(-1)
        # A's extent along each candidate closing direction (the grasp's choice)
        proj = jnp.einsum("npj,yj->nyp", pts[..., :2], jnp.asarray(self.dirs))  # [N, Y, P]
        lo, hi = proj.min(-1), proj.max(-1)  # [N, Y]

        # target point (xy for A's origin) and surface z (where A's bottom goes) and clearance top
        tb = jnp.asarray(self.tgt_body)[k]
        tpos = d.xpos[ar, tb].astype(jnp.float32)
        tR = _quat_to_mat(d.xquat[ar, tb].astype(jnp.float32))
        tpts = jnp.einsum("nij,npj->npi", tR, jnp.asarray(self.tgt_pts)[k]) + tpos[:, None]
        ts = jnp.asarray(self.tgt_site)[k]
        spos = d.site_xpos[ar, ts].astype(jnp.float32)
        sR = d.site_xmat[ar, ts].reshape(n, 3, 3).astype(jnp.float32)
        h = jnp.abs(jnp.einsum("nij,nj->ni", sR, jnp.asarray(self.tgt_site_size)[k]))
        mode = jnp.asarray(self.place_mode)[k]
        on_obj = mode == PLACE_ON_OBJECT
        in_site = mode == PLACE_IN_SITE
        txy = jnp.where(on_obj[:, None], tpos[:, :2], spos[:, :2])
        # in an open drawer: along u, the object's extent centred between the face above the drawer
        # and the region's far end (the drawer's front wall); traced only for plans that have one
        if self.in_drawer.any():
            txy = self._drawer_place_xy(k, d, spos, h, pts, opos, txy)
        if self.has_slots:
            # slot i of n at (i - (n - 1) / 2) * (upright width along slot_u + 1.5 cm) from the site's
            # centre; a pair's second instead stands that far from the first's live origin, on
            # whichever side leaves it nearer the centre (the first may have settled off its slot).
            # Origins stay 1 cm inside the region (LIBERO's test is on the origin).
            u, w = es.slot_u[ar, k], es.slot_w[ar, k]
            s_u = jnp.asarray(self.site_slot)[k] * (w + 0.015)
            prev = jnp.asarray(self.slot_prev)[k]
            pj = jnp.maximum(prev, 0)
            a_u = jnp.einsum("ni,ni->n", d.xpos[ar, jnp.asarray(self.obj_body)[pj], :2].astype(jnp.float32) - txy, u)
            need = 0.5 * (es.slot_w[ar, pj] + w) + 0.015
            beside = jnp.where(jnp.abs(a_u + need) <= jnp.abs(a_u - need), a_u + need, a_u - need)
            s_u = jnp.where(prev >= 0, beside, s_u)
            lim = jnp.maximum(h[:, :2] - 0.01, 0.0)
            txy = txy + jnp.clip(u * s_u[:, None], -lim, lim)
        obj_top = tpts[..., 2].max(-1)
        surface = jnp.where(on_obj, obj_top, jnp.where(in_site, spos[:, 2] - h[:, 2] + 0.005, spos[:, 2] + h[:, 2]))
        clear = jnp.where(on_obj, obj_top, jnp.where(in_site, spos[:, 2] + h[:, 2], spos[:, 2] + h[:, 2]))
        out = dict(k=k, opos=opos, oR=oR, pts=pts, bottom=bottom, top=top, txy=txy, surface=surface, clear=clear,
                   grasp_mode=jnp.asarray(self.grasp_mode)[k], lo=lo, hi=hi)
        if self.has_door:  # a sideways insertion: the fixture's into direction and its inside's floor / ceiling
            side = jnp.asarray(self.is_side)[k]
            sr = jnp.asarray(self.side_root)[k]
            rR = _quat_to_mat(d.xquat[ar, sr].astype(jnp.float32))
            u_in = jnp.einsum("nij,nj->ni", rR, jnp.asarray(self.side_u)[k])
            u_in = u_in.at[:, 2].set(0.0)
            u_in = u_in / jnp.maximum(jnp.linalg.norm(u_in, axis=-1, keepdims=True), 1e-9)
            floor = spos[:, 2] + jnp.asarray(self.cav_floor)[k]
            grip_in = d.xpos[ar, sr].astype(jnp.float32) + jnp.einsum("nij,nj->ni", rR, jnp.asarray(self.side_pt)[k])
            out |= dict(u_in=u_in, ceil=spos[:, 2] + jnp.asarray(self.cav_ceil)[k], grip_in=grip_in[:, :2],
                        surface=jnp.where(side, floor, surface), clear=jnp.where(side, floor, clear))
        # the obstacle clouds (every other body) serve the grasp-yaw, rim-side and push-goal choices
        op = jnp.einsum("nbij,bpj->nbpi", _quat_to_mat(d.xquat[:, self.obst_body].astype(jnp.float32)),
                        jnp.asarray(self.obst_pts)) + d.xpos[:, self.obst_body].astype(jnp.float32)[:, :, None]
        omask = jnp.asarray(self.obst_root)[None, :] != jnp.asarray(self.obj_root)[k][:, None]  # [N, B]
        omask = jnp.broadcast_to(omask[:, :, None], op.shape[:3]).reshape(n, -1)
        out |= dict(obst=op.reshape(n, -1, 3), obst_mask=omask)
        if self.has_aside:  # put aside: the spot is chosen live while approaching, then latched
            aside = jnp.asarray(self.is_aside)[k]
            live = (es.stage == APPROACH)[:, None]
            # (the spot search, [N, 64 spots, all obstacle points], only while a world needs it)
            a_xy, a_block = jax.lax.cond(jnp.any(aside & live[:, 0]), lambda: self._aside_target(out, tpos, tpts, spos),
                                         lambda: (es.push_goal, jnp.ones(n, bool)))
            out |= dict(txy=jnp.where(aside[:, None], jnp.where(live, a_xy, es.push_goal), out["txy"]),
                        aside_xy=a_xy, aside_block=a_block)
        return out

    def _aside_target(self, g, tpos, tpts, spos):
        """Put-aside spot [N, 2] for the object's origin and whether the object blocks the push [N]
        (traced only for plans with a put-aside step). The path: the pushed object's footprint disc
        (tpts about tpos) swept from where it stands to the zone's centre (spos). Candidates: rings
        about the object's origin; each scored by its footprint's clearance (capped at 3 cm) from the
        path (less _ASIDE_ZONE) and from every other body's points standing on the table, less a
        small cost for the distance carried; spots farther from the robot's base than the object,
        the pushed object and the zone are all excluded (the arm's reach)."""
        n = tpos.shape[0]
        o, pts = g["opos"][:, :2], g["pts"]
        r_o = _footprint_radius(pts, o)
        p, c = tpos[:, :2], spos[:, :2]
        r_p = _footprint_radius(tpts, p)
        block = _seg_dist(pts[..., :2], p[:, None], c[:, None]).min(-1) < (1.0 - _ASIDE_DEPTH) * r_p
        ang = np.tile(np.arange(_ASIDE_ANGLES) * 2 * np.pi / _ASIDE_ANGLES, len(_ASIDE_RADII))
        rad = np.repeat(np.asarray(_ASIDE_RADII), _ASIDE_ANGLES)
        ring = jnp.asarray(np.stack([np.cos(ang), np.sin(ang)], -1) * rad[:, None], jnp.float32)
        cand = o[:, None] + ring[None]  # [N, C, 2]
        d_path = _seg_dist(cand, p[:, None], c[:, None]) - (r_p + r_o)[:, None] - _ASIDE_ZONE
        ob, omask = g["obst"], g["obst_mask"]
        band = omask & (ob[..., 2] > g["surface"][:, None] + 0.005) & (ob[..., 2] < g["surface"][:, None] + 0.3)
        dist = jnp.linalg.norm(ob[:, None, :, :2] - cand[:, :, None], axis=-1)  # [N, C, Q]
        d_obs = jnp.min(jnp.where(band[:, None], dist, 1.0), -1) - r_o[:, None]
        base = jnp.asarray(self.base_xy)
        reach = jnp.maximum(jnp.maximum(jnp.linalg.norm(p - base, axis=-1), jnp.linalg.norm(c - base, axis=-1)),
                            jnp.linalg.norm(o - base, axis=-1))
        ok = jnp.linalg.norm(cand - base, axis=-1) <= reach[:, None]
        score = jnp.minimum(jnp.minimum(d_obs, d_path), 0.03) - 0.05 * jnp.asarray(rad, jnp.float32) - jnp.where(ok, 0.0, 1.0)
        return cand[jnp.arange(n), jnp.argmax(score, -1)], block

    def _drawer_place_xy(self, k, d, spos, h, pts, opos, txy):
        """Target xy [N, 2] for plan steps into an open drawer (others keep txy): along the drawer's
        open direction u, the object's extent (live points pts [N, P, 3] about opos) centred between
        the face above the drawer and the region's far end. spos/h: region centre / half extents."""
        ar = jnp.arange(k.shape[0])
        fr = jnp.asarray(self.face_root)[k]
        fR = _quat_to_mat(d.xquat[ar, fr].astype(jnp.float32))
        fu = jnp.einsum("nij,nj->ni", fR, jnp.asarray(self.face_u)[k])
        face = jnp.einsum("ni,ni->n", d.xpos[ar, fr].astype(jnp.float32)
                          + jnp.einsum("nij,nj->ni", fR, jnp.asarray(self.face_pt)[k]), fu)
        s_u = jnp.einsum("ni,ni->n", spos, fu)
        s_half = jnp.einsum("ni,ni->n", h, jnp.abs(fu))
        rel_u = jnp.einsum("npi,ni->np", pts - opos[:, None], fu)
        centre_u = (jnp.maximum(face, s_u - s_half) + s_u + s_half) / 2 - (rel_u.min(-1) + rel_u.max(-1)) / 2
        shifted = spos[:, :2] + fu[:, :2] * (centre_u - s_u)[:, None]
        return jnp.where(jnp.asarray(self.in_drawer)[k][:, None], shifted, txy)

    def _grasp(self, es, g):
        """Grasp point [N, 3] and hand yaw [N] from the object's live point cloud."""
        pts = g["pts"]
        dirs = jnp.asarray(self.dirs)  # [Y, 2]
        lo, hi = g["lo"], g["hi"]  # [N, Y]: extent along each direction (_geometry)
        width = hi - lo
        ang = jnp.arange(_N_YAW) * jnp.pi / _N_YAW
        psi = _wrap_half(ang - jnp.pi / 2)  # hand yaw that closes along this direction
        z = jnp.maximum(g["top"] - es.depth, g["bottom"] + 0.01)
        # the hand's clearance from every other body at each closing direction (_hand_clearance, as
        # the rim pinch scores its sides; the open fingers reach +-5 cm along the closing axis). A
        # direction whose hand would stand on a neighbour (libero_10 1: the milk carton 5 cm beside
        # the cream cheese, under the hand's end) gives way to the one,
        # among those the fingers span (width <= 7 cm), that overlaps least (4 per metre of
        # overlap against the width); with the narrowest one clear, the choice is as before.
        vdirs = jnp.stack([-dirs[:, 1], dirs[:, 0]], -1)
        pv_all = jnp.einsum("npj,yj->nyp", pts[..., :2], vdirs)
        c_all = (dirs[None] * ((lo + hi) / 2)[..., None]
                 + vdirs[None] * ((pv_all.min(-1) + pv_all.max(-1)) / 2)[..., None])  # [N, Y, 2]
        clear = _hand_clearance(g["obst"], g["obst_mask"], c_all, dirs, z, 0.05)  # [N, Y]
        score = (width + 0.015 * jnp.abs(psi)[None] + 4.0 * jnp.maximum(_GRASP_CLEAR - clear, 0.0)
                 + jnp.where(width > 0.07, 1.0, 0.0))
        j = jnp.argmin(score, -1)
        ar = jnp.arange(pts.shape[0])
        u = dirs[j]  # closing direction [N, 2]
        v = vdirs[j]
        cu = (lo[ar, j] + hi[ar, j]) / 2
        pv = pv_all[ar, j]
        cv = (pv.min(-1) + pv.max(-1)) / 2
        xy = u * (cu + es.grasp_off[:, 0])[:, None] + v * (cv + es.grasp_off[:, 1])[:, None]
        yaw = psi[j] + es.yaw_noise
        if not self.has_rim:
            return jnp.concatenate([xy, z[:, None]], -1), yaw
        bxy, bz, byaw = self._rim_grasp(es, g)
        bowl = g["grasp_mode"] == GRASP_BOWL_RIM
        xy = jnp.where(bowl[:, None], bxy, xy)
        z = jnp.where(bowl, bz, z)
        yaw = jnp.where(bowl, byaw, yaw)
        return jnp.concatenate([xy, z[:, None]], -1), yaw

    def _side_grasp(self, es, g):
        """Handle grasp for a sideways insertion, from above: grip point [N, 3] and hand yaw [N]. The
        part of A nearest the robot's side of the opening (A's points within 1.2 cm of its extreme
        along -u_in: a mug's handle when it points away from the fixture) is pinched across u_in,
        5 mm in from that extreme, at that part's lateral centre, 1.5 cm below its top; the hand
        then stays outside the opening while A goes in ahead of it."""
        pts, u = g["pts"], g["u_in"]
        lat = jnp.stack([-u[:, 1], u[:, 0], jnp.zeros_like(u[:, 0])], -1)
        pu = jnp.einsum("npi,ni->np", pts, u)
        pl = jnp.einsum("npi,ni->np", pts, lat)
        near = pu < pu.min(-1, keepdims=True) + 0.012
        cnt = jnp.maximum(near.sum(-1), 1)
        cl = jnp.where(near, pl, 0.0).sum(-1) / cnt + es.grasp_off[:, 0]
        cz = jnp.where(near, pts[..., 2], -jnp.inf).max(-1) - 0.015 - (es.depth - 0.03) * 0.5
        cu = pu.min(-1) + 0.005 + es.grasp_off[:, 1] * 0.3
        yaw = _wrap_half(jnp.arctan2(u[:, 1], u[:, 0])) + es.yaw_noise
        return u * cu[:, None] + lat * cl[:, None] + jnp.stack([jnp.zeros_like(cz)] * 2 + [cz], -1), yaw

    def _door_push(self, es, g, d, st):
        """Hinged door push (door steps): (pre-push point [N, 3], the push target [N, 3], its hover
        point [N, 3], the closing axis's direction along the panel [N, 3], the door closed by
        LIBERO's test [N], the outer face normal [N, 3]). The contact is the fingers on the outer face at 3/4 of the panel's
        length, 3.5 cm below the door's top (the hand above it clears the fixture's top); the target
        runs _DOOR_LEAD ahead of the door along its arc, capped _DOOR_OVER past the threshold."""
        k = g["k"]
        ar = jnp.arange(k.shape[0])
        dR, dpos = g["oR"], g["opos"]
        hinge = dpos + jnp.einsum("nij,nj->ni", dR, jnp.asarray(self.door_hinge)[k])
        e = jnp.einsum("nij,nj->ni", dR, jnp.asarray(self.door_e)[k])
        nn = jnp.einsum("nij,nj->ni", dR, jnp.asarray(self.door_n)[k])
        q = d.qpos[ar, jnp.asarray(self.door_qadr)[k]].astype(jnp.float32)
        sign, thr = jnp.asarray(self.door_sign)[k], jnp.asarray(self.door_thr)[k]
        ahead = jnp.clip(sign * (thr - q) + _DOOR_OVER, 0.0, _DOOR_LEAD)
        a = ahead * sign * jnp.asarray(self.door_az)[k]  # angle about world +z

        def rot(v):
            c, s_ = jnp.cos(a), jnp.sin(a)
            return jnp.stack([c * v[:, 0] - s_ * v[:, 1], s_ * v[:, 0] + c * v[:, 1], jnp.zeros_like(a)], -1)

        r, off = jnp.asarray(self.door_r)[k], jnp.asarray(self.door_face)[k] + 0.012
        top = hinge[:, 2] + jnp.asarray(self.door_top)[k]
        z = jnp.stack([jnp.zeros_like(top)] * 2 + [top - 0.035], -1)
        flat = hinge.at[:, 2].set(0.0)
        pre = flat + r[:, None] * e + (off + 0.04)[:, None] * nn + z
        et = rot(e)
        push = flat + r[:, None] * et + off[:, None] * rot(nn) + z
        hover = pre.at[:, 2].set(top + es.hover)
        closed = sign * (q - thr) > 0.0005
        return pre, push, hover, jnp.where((st == PUSH)[:, None], et, e), closed, nn

    def _table_push(self, es, g, d, st, eef):
        """Table push (traced only for plans with one). The object's footprint is a disc about its
        origin (its reach); "clearance" is the disc's distance to every other body's collision
        points in the object's height band.

        * Goal for the origin: of the zone's centre and 8 points _TPUSH_MARGIN inside its bounds,
          the one with the most clearance (capped at 1.5 cm; ties: nearest the centre); chosen
          live during APPROACH, latched at DESCEND with the origin's position then (the start).
        * Steering: pure pursuit of the segment start -> goal (the push direction d points at the
          point _TPUSH_AHEAD beyond the origin's projection on it): a disc pushed at one point
          drifts sideways.
        * Hand: the closed fingers behind the footprint's rear point along d, _TPUSH_LIFT above the
          object's bottom, their 5.4 cm side across d (a turned paddle pushes a disc off
          sideways); PUSH drives them _TPUSH_LEAD ahead of that contact, re-aimed every step. The
          hand's body leans forward only as far as fixture points inside its box behind the grip
          need (a cabinet's drawer handles behind the object); a leaning finger presses a plate's
          overhanging rim down and tips it.
        Returns dict(pre, hover, push [N, 3], d [N, 2], yaw, lean [N], goal [N, 2] (live),
        there, in_zone, lost [N] bool)."""
        k = g["k"]
        n = k.shape[0]
        ar = jnp.arange(n)
        o, pts = g["opos"][:, :2], g["pts"]
        reach = _footprint_radius(pts, o)
        ts = jnp.asarray(self.tgt_site)[k]
        spos = d.site_xpos[ar, ts].astype(jnp.float32)
        sR = d.site_xmat[ar, ts].reshape(n, 3, 3).astype(jnp.float32)
        ob, omask = g["obst"], g["obst_mask"]
        band = (ob[..., 2] > g["bottom"][:, None] + 0.003) & (ob[..., 2] < g["top"][:, None] + 0.01) & omask
        half = jnp.maximum(jnp.asarray(self.tgt_site_size)[k][:, :2] - _TPUSH_MARGIN, 0.0)
        grid = jnp.array([[i, j] for i in (-1.0, 0.0, 1.0) for j in (-1.0, 0.0, 1.0)], jnp.float32)
        loc = grid[None] * half[:, None]  # [N, C, 2] in the zone's frame
        # (LIBERO's zone test reads delta = R @ (p - p_zone), so a point at delta = loc is p_zone + R^T loc)
        cand = spos[:, None, :2] + jnp.einsum("nji,ncj->nci", sR[:, :2, :2], loc)
        dist = jnp.linalg.norm(ob[:, None, :, :2] - cand[:, :, None], axis=-1) - reach[:, None, None]
        clear = jnp.min(jnp.where(band[:, None], dist, 1.0), -1)  # [N, C]
        goal_live = cand[ar, jnp.argmax(jnp.minimum(clear, 0.015) - 0.05 * jnp.linalg.norm(loc, axis=-1), -1)]
        approaching = (st == APPROACH)[:, None]
        goal = jnp.where(approaching, goal_live, es.push_goal)
        start = jnp.where(approaching, o, es.push_from)
        seg = goal - start
        seg_len = jnp.maximum(jnp.linalg.norm(seg, axis=-1), 1e-6)
        u_seg = seg / seg_len[:, None]
        along_seg = jnp.einsum("ni,ni->n", o - start, u_seg)
        chase = start + u_seg * jnp.clip(along_seg + _TPUSH_AHEAD, 0.0, seg_len)[:, None]
        dist_goal = jnp.linalg.norm(goal - o, axis=-1)
        chase = jnp.where((jnp.linalg.norm(chase - o, axis=-1) < 0.5 * _TPUSH_TOL)[:, None], goal, chase)
        va = chase - o
        dd = va / jnp.maximum(jnp.linalg.norm(va, axis=-1), 1e-6)[:, None]
        behind = jnp.einsum("npj,nj->np", o[:, None] - pts[..., :2], dd).max(-1)
        z = g["bottom"] + _TPUSH_LIFT
        contact = o - dd * (behind + _TPUSH_GAP)[:, None]
        # (the descent ends 1.2 cm farther back: a finger landing on the rim would shove it away)
        pre = jnp.concatenate([contact - 0.012 * dd, z[:, None]], -1)
        push = jnp.concatenate([contact + dd * jnp.minimum(_TPUSH_LEAD, dist_goal)[:, None], z[:, None]], -1)
        # lean: the hand's body (+-_HAND_HALF_X along d, +-_HAND_HALF_Y across, 3.1-13 cm above the
        # grip) tilts forward about the grip just enough that its back clears, with 6 mm to spare,
        # the fixture points inside that box behind the grip. (Not for points ahead, which a forward
        # lean cannot clear, nor for movable objects, which the hand shoves: libero_goal 5's bowl
        # beside the path entered the box mid-push, the hand leaned 0.6 rad at once, rose off the
        # plate and tipped it with the leaning finger.)
        rel = ob[..., :2] - contact[:, None]
        s_d = jnp.einsum("nqj,nj->nq", rel, dd)
        s_c = jnp.abs(rel[..., 0] * -dd[:, 1:2] + rel[..., 1] * dd[:, 0:1])
        h = ob[..., 2] - z[:, None]
        in_box = omask & (s_c < _HAND_HALF_Y) & (jnp.abs(s_d) < _HAND_HALF_X + 0.006)  # the box's plan view
        inside = in_box & (h > 0.031) & (h < 0.13) & jnp.asarray(self.obst_fixed)[None] & (s_d < 0)
        need = jnp.arcsin(jnp.clip((s_d + _HAND_HALF_X + 0.006) / jnp.maximum(h, 0.031), 0.0, 1.0))
        lean = jnp.minimum(jnp.max(jnp.where(inside, need, 0.0), -1), _TPUSH_LEAN_MAX)
        # the hover: above the descent's end, moved forward along d until the upright hand's body
        # clears, with 6 mm to spare, the obstacle points inside its box there (the drawer handles
        # beside the cabinet of libero_goal 5, which held the hand back 3 cm short of its hover);
        # the descent then runs down and back to its end, leaning
        h_hov = ob[..., 2] - (z + es.hover)[:, None]
        in_hov = in_box & (h_hov > 0.031) & (h_hov < 0.13)
        shift = jnp.minimum(jnp.max(jnp.where(in_hov, s_d + _HAND_HALF_X + 0.006, 0.0), -1), 0.06)
        hover = pre.at[:, 2].add(es.hover).at[:, :2].add(dd * shift[:, None])
        # the fingers off the push line or past the footprint's rear: the object slid away sideways
        rel_e = eef[:, :2] - o
        lateral = jnp.abs(rel_e[:, 0] * -dd[:, 1] + rel_e[:, 1] * dd[:, 0])
        lost = (lateral > 0.03) | (jnp.einsum("ni,ni->n", rel_e, dd) > -behind)
        dl = jnp.einsum("nij,nj->ni", sR[:, :2, :2], o - spos[:, :2])
        in_zone = jnp.all(jnp.abs(dl) < jnp.asarray(self.tgt_site_size)[k][:, :2] - 0.005, -1)
        return dict(pre=pre, hover=hover, push=push, d=dd,
                    yaw=_wrap_half(jnp.arctan2(dd[:, 1], dd[:, 0])), lean=lean, goal=goal_live,
                    there=dist_goal < _TPUSH_TOL, in_zone=in_zone, lost=lost)

    def _rim_grasp(self, es, g):
        """Rim pinch of a bowl or plate: grasp xy [N, 2], z [N] and hand yaw [N] (traced only for
        plans that have one)."""
        pts = g["pts"]
        c = (pts[..., :2].min(1) + pts[..., :2].max(1)) / 2
        r = jnp.max(jnp.linalg.norm(pts[..., :2] - c[:, None], axis=-1), -1)
        k = g["k"]
        cup = jnp.asarray(self.is_cup)[k]
        obst, omask = g["obst"], g["obst_mask"]
        if self.is_cup.any():  # a mug: its wall's circle, not the footprint's (the handle sticks out)
            cc = jnp.asarray(self.cup_c)[k]
            c_cup = g["opos"][:, :2] + jnp.einsum("nij,nj->ni", g["oR"][:, :2, :2], cc)
            c = jnp.where(cup[:, None], c_cup, c)
            r = jnp.where(cup, jnp.asarray(self.cup_r)[k], r)
        bz = jnp.maximum(g["top"] - 0.018 - (es.depth - 0.03) * 0.5, g["bottom"] + 0.009)
        if self.is_cup.any():
            # the handle as a column at the fingers' height: its top reaches the rim's, and the cloud's
            # sparse samples of it may all lie lower
            obst = jnp.concatenate([obst, pts.at[..., 2].set(jnp.maximum(pts[..., 2], bz[:, None]))], 1)
            omask = jnp.concatenate([omask, jnp.asarray(self.cup_handle)[k] & cup[:, None]], 1)
        # rim side: of 8 radial directions, the one whose fingers and hand are farthest from every
        # other body's collision points. Seen from above, a rim pinch is two zones about the grasp
        # point, long along the closing (radial) direction: the half-open fingers (+-3.7 cm by
        # +-1.2 cm) from just above the fingertips to the hand's underside, and the hand itself
        # (+-10.5 cm by +-3.5 cm) above that. Clearance: the smallest distance of a point outside its
        # zone's rectangle (negative inside).
        # candidates: 8 rim points x the hand's closing axis radial or turned +-_RIM_TURN from radial
        # (the pinch still straddles the wall; the turned hand's ends swing 3.5 cm sideways, which
        # can clear a drawer or a neighbour that blocks every radial pose)
        th = jnp.repeat(jnp.arange(_N_RIM) * (2 * jnp.pi / _N_RIM) + jnp.pi / 2, 3)
        off = jnp.tile(jnp.array([0.0, _RIM_TURN, -_RIM_TURN]), _N_RIM)
        rd = jnp.stack([jnp.cos(th), jnp.sin(th)], -1)  # [R, 2] radial directions
        ha = jnp.stack([jnp.cos(th + off), jnp.sin(th + off)], -1)  # [R, 2] closing axes
        cand = c[:, None] + rd[None] * (r - 0.009)[:, None, None]  # [N, R, 2]
        clear = _hand_clearance(obst, omask, cand, ha, bz, 0.037)  # [N, R]
        # ties: prefer a radial axis (a turned one must gain 5 mm), then +y (no hand yaw)
        score = jnp.minimum(clear, 0.04) + 0.004 * rd[None, :, 1] - 0.005 * (off != 0)[None]
        ri = jnp.argmax(score, -1)
        rdir = rd[ri]  # [N, 2]
        perp = jnp.stack([-rdir[:, 1], rdir[:, 0]], -1)
        bxy = c + rdir * (r - 0.009 + es.grasp_off[:, 0])[:, None] + perp * es.grasp_off[:, 1:2]
        byaw = _wrap_half(jnp.arctan2(rdir[:, 1], rdir[:, 0]) + off[ri] - jnp.pi / 2) + es.yaw_noise
        return bxy, bz, byaw

    def act(self, es: ExpertState, state):
        """One expert step. Returns (actions [N, 7] float32 in [-1, 1], new ExpertState)."""
        d = state.data
        n = es.stage.shape[0]
        eef = d.site_xpos[:, self.site].astype(jnp.float32)
        qh = d.xquat[:, self.hand].astype(jnp.float32)
        g = self._geometry(es, d)
        gpt, gyaw = self._grasp(es, g)
        st, tm = es.stage, es.timer
        bottom = g["bottom"]
        # eef offset above the object's bottom while held; carry / release eef heights follow A live
        carry_bottom = jnp.maximum(g["clear"], es.ref_bottom + 0.06) + es.carry
        is_aside = jnp.asarray(self.is_aside)[g["k"]]
        # put aside: a low carry (4-5.5 cm up; nothing to clear but the table's other objects, and
        # the episode's limit leaves little time for the push after it)
        carry_bottom = jnp.where(is_aside, es.ref_bottom + 0.04 + 0.3 * es.carry, carry_bottom)
        carry_z = eef[:, 2] + (carry_bottom - bottom)
        place_xy = eef[:, :2] + (g["txy"] - g["opos"][:, :2])
        release_z = eef[:, 2] + (g["surface"] + es.release - bottom)
        lifted = bottom - es.ref_bottom
        held_far = jnp.linalg.norm(g["opos"] - eef, axis=-1) > 0.25

        # drawer push: the handle's live front centre, the open direction u, and where the handle
        # front would be once the joint is past its close threshold
        k = g["k"]
        ar = jnp.arange(n)
        is_push = jnp.asarray(self.is_push)[k]
        is_pull = jnp.asarray(self.is_pull)[k]
        dR = g["oR"]  # the drawer body's rotation (a push or pull step's object is its drawer)
        p_front = g["opos"] + jnp.einsum("nij,nj->ni", dR, jnp.asarray(self.push_front)[k])
        p_u = jnp.einsum("nij,nj->ni", dR, jnp.asarray(self.push_u)[k])
        p_ax = jnp.einsum("nij,nj->ni", dR, jnp.asarray(self.push_axis)[k])
        p_q = d.qpos[ar, jnp.asarray(self.push_qadr)[k]].astype(jnp.float32)
        p_sign, p_thr = jnp.asarray(self.push_sign)[k], jnp.asarray(self.push_thr)[k]
        p_goal = p_thr + p_sign * jnp.where(is_pull, jnp.asarray(self.pull_over)[k], _PUSH_OVERSHOOT)
        p_contact = p_front + jnp.array([0.0, 0.0, 0.009])  # grip site ~ fingertips at the handle's height
        p_pre = p_contact + 0.04 * p_u
        p_push = p_contact + p_ax * (p_goal - p_q)[:, None]
        art_ok = p_sign * (p_q - p_thr) > 0.0005  # the drawer passes LIBERO's close (push) / open (pull) test
        gpt = jnp.where(is_push[:, None], p_pre, gpt)  # a push approaches and descends to p_pre
        hover_pt = gpt + jnp.stack([jnp.zeros(n), jnp.zeros(n), es.hover], -1)
        # drawer pull: a sideways pinch of the handle (fingers pointing into the cabinet, closing
        # vertically), approached straight along u from _PULL_PRE in front; then the grip is driven to
        # where it would be with the joint past its open threshold. Noise: +-2 mm in z, +-6 mm along
        # the handle.
        lat = jnp.stack([-p_u[:, 1], p_u[:, 0], jnp.zeros(n)], -1)
        lat = lat / jnp.maximum(jnp.linalg.norm(lat, axis=-1, keepdims=True), 1e-9)
        p_grip = (g["opos"] + jnp.einsum("nij,nj->ni", dR, jnp.asarray(self.pull_grip)[k]) + lat * es.grasp_off[:, 1:2]
                  + jnp.array([0.0, 0.0, 1.0]) * es.grasp_off[:, 0:1])
        p_pull = p_grip + p_ax * (p_goal - p_q)[:, None]
        slipped = jnp.linalg.norm(p_grip - eef, axis=-1) > 0.03
        gpt = jnp.where(is_pull[:, None], p_grip, gpt)
        hover_pt = jnp.where(is_pull[:, None], p_grip + _PULL_PRE * p_u, hover_pt)
        is_side = jnp.asarray(self.is_side)[k]
        is_door = jnp.asarray(self.is_door)[k]
        if self.has_door:
            # sideways insertion: the handle grasp from above (hover, then straight down); A carried
            # with its bottom in the middle of the band between the inside's floor and its ceiling
            # less A's height
            u_in = g["u_in"]
            s_grip, s_yaw = self._side_grasp(es, g)
            gpt = jnp.where(is_side[:, None], s_grip, gpt)
            gyaw = jnp.where(is_side, s_yaw, gyaw)
            hover_pt = jnp.where(is_side[:, None], s_grip.at[:, 2].add(es.hover), hover_pt)
            lo_b = g["surface"] + 0.006
            hi_b = g["ceil"] - (g["top"] - bottom) - 0.006
            side_bottom = jnp.where(hi_b > lo_b, (lo_b + hi_b) / 2, lo_b)
            carry_z = jnp.where(is_side, eef[:, 2] + side_bottom - bottom, carry_z)
            # the grip goes to grip_in (as deep as the hand may go, module docstring), first to a
            # waypoint _SIDE_PRE in front of it until it is in line with it
            rel = g["grip_in"] - eef[:, :2]
            off_line = jnp.abs(rel[:, 0] * -u_in[:, 1] + rel[:, 1] * u_in[:, 0]) > 0.008
            to_pre = is_side & off_line & (jnp.einsum("ni,ni->n", rel, u_in[:, :2]) > _SIDE_PRE - 0.01)
            place_xy = jnp.where(is_side[:, None], jnp.where(to_pre[:, None], g["grip_in"] - _SIDE_PRE * u_in[:, :2],
                                                             g["grip_in"]), place_xy)
            side_there = jnp.linalg.norm(rel, axis=-1) < 0.008
            # the open door beside the way in (less open than 90 degrees, its free end leans into
            # the hand's path): while the door's nearest point is within _DOOR_BAND of the hand's
            # footprint along u_in and less than _DOOR_KEEP beyond its side across u_in (the hand
            # must stay off the door, which swings shut when touched), the hand is held _DOOR_KEEP
            # off it across u_in; along u_in it holds its place until it is clear of the door's
            # side, then goes on towards grip_in (going on at once, it ran into the free end before
            # it had moved aside)
            lat_in = jnp.stack([-u_in[:, 1], u_in[:, 0]], -1)
            sd = jnp.asarray(self.door_body)[k]
            sR = _quat_to_mat(d.xquat[ar, sd].astype(jnp.float32))
            h0 = (d.xpos[ar, sd].astype(jnp.float32) + jnp.einsum("nij,nj->ni", sR, jnp.asarray(self.door_hinge)[k]))[:, :2]
            h1 = h0 + jnp.asarray(self.door_length)[k][:, None] * jnp.einsum("nij,nj->ni", sR, jnp.asarray(self.door_e)[k])[:, :2]
            seg = h1 - h0
            w = jnp.clip(jnp.einsum("ni,ni->n", eef[:, :2] - h0, seg) / jnp.maximum(jnp.einsum("ni,ni->n", seg, seg), 1e-9), 0, 1)
            near_d = h0 + w[:, None] * seg - eef[:, :2]
            a_d = jnp.einsum("ni,ni->n", near_d, lat_in)
            b_d = jnp.einsum("ni,ni->n", near_d, u_in[:, :2])
            # (the door is on its hinge's side of the way in: s = +-1 across u_in)
            gin = g["grip_in"]
            s_door = jnp.where(jnp.einsum("ni,ni->n", h0 - gin, lat_in) >= 0, 1.0, -1.0)
            blocked = (is_side & (st == TRANSPORT) & (jnp.abs(b_d) < _HAND_HALF_X + _DOOR_BAND)
                       & (s_door * a_d < _HAND_HALF_Y + _DOOR_KEEP))
            keep = jnp.einsum("ni,ni->n", eef[:, :2] + near_d, lat_in) - s_door * (_HAND_HALF_Y + _DOOR_KEEP)
            aside = s_door * a_d > _HAND_HALF_Y + _DOOR_KEEP - 0.006
            # (towards grip_in itself, not the waypoint: the waypoint waits for the lateral alignment)
            along = jnp.where(aside, jnp.einsum("ni,ni->n", gin, u_in[:, :2]), jnp.einsum("ni,ni->n", eef[:, :2], u_in[:, :2]))
            held_off = u_in[:, :2] * along[:, None] + lat_in * keep[:, None]
            place_xy = jnp.where(blocked[:, None], held_off, place_xy)
            # A stays at its carry height inside (no lowering below it)
            release_z = jnp.where(is_side, jnp.minimum(release_z, carry_z), release_z)
            d_pre, d_push, d_hover, d_e, d_closed, d_n = self._door_push(es, g, d, st)
            gpt = jnp.where(is_door[:, None], d_pre, gpt)
            hover_pt = jnp.where(is_door[:, None], d_hover, hover_pt)
        is_tp = jnp.asarray(self.is_tpush)[k]
        if self.has_tpush:  # table push: approach and descend to behind the object's footprint
            tp = self._table_push(es, g, d, st, eef)
            gpt = jnp.where(is_tp[:, None], tp["pre"], gpt)
            hover_pt = jnp.where(is_tp[:, None], tp["hover"], hover_pt)
        tgt = jnp.select(
            [(st == c)[:, None] for c in (APPROACH, DESCEND, CLOSE, LIFT, TRANSPORT, LOWER, RETRY)],
            [hover_pt, gpt, gpt,
             jnp.concatenate([eef[:, :2], carry_z[:, None]], -1),
             jnp.concatenate([place_xy, carry_z[:, None]], -1),
             jnp.concatenate([place_xy, release_z[:, None]], -1),
             jnp.concatenate([eef[:, :2], hover_pt[:, 2:]], -1)],
            es.hold)
        tgt = jnp.where((st == RETREAT)[:, None], es.hold + jnp.array([0.0, 0.0, 0.10]), tgt)
        tgt = jnp.where(((st == RETREAT) & is_aside)[:, None], es.hold + jnp.array([0.0, 0.0, 0.05]), tgt)
        tgt = jnp.where((st == PUSH)[:, None], p_push, tgt)
        tgt = jnp.where((st == PULL)[:, None], p_pull, tgt)
        # after a push, back off along u before rising (the drawer above overhangs the handle); after
        # a pull, also up 8 cm: the sideways hand reaches 10 cm below the grip, and turning it back
        # down swings that end out to the side
        tgt = jnp.where(((st == RETREAT) & is_push)[:, None], es.hold + 0.06 * p_u + jnp.array([0.0, 0.0, 0.03]), tgt)
        tgt = jnp.where(((st == RETREAT) & is_pull)[:, None], es.hold + 0.06 * p_u + jnp.array([0.0, 0.0, 0.08]), tgt)
        if self.has_door:
            # after a door push, off its face and up
            tgt = jnp.where(((st == PUSH) & is_door)[:, None], d_push, tgt)
            tgt = jnp.where(((st == RETREAT) & is_door)[:, None], es.hold + 0.06 * d_n + jnp.array([0.0, 0.0, 0.03]), tgt)
        if self.has_tpush:
            tgt = jnp.where(((st == PUSH) & is_tp)[:, None], tp["push"], tgt)
        # on the way to the hover point, do not cut low through the scene: rise first
        far_xy = jnp.linalg.norm(tgt[:, :2] - eef[:, :2], axis=-1)
        low = (st == APPROACH) & (eef[:, 2] < hover_pt[:, 2] - 0.03) & (far_xy > 0.03)
        # (to a door push: straight up until the fingers clear the door's top, the hand may start
        # inside the door's swept sector)
        step_in = jnp.full(n, 0.3)
        if self.has_door:
            step_in = jnp.where(is_door & (eef[:, 2] < d_hover[:, 2] - es.hover + 0.03), 0.0, step_in)
        tgt = jnp.where(low[:, None], jnp.concatenate([eef[:, :2] + step_in[:, None] * (tgt[:, :2] - eef[:, :2]),
                                                        tgt[:, 2:]], -1), tgt)
        # after a pull the hand starts above the open drawer, after a pick-place above what it placed
        # on or in: keep its height until over the hover point (a straight line down to it would
        # sweep the hand across the drawer's walls, or hook the open fingers on a basket's rim and
        # drag the basket along, with what is already in it: libero_10 1)
        after_high = (k > 0) & jnp.asarray(self.keep_height_after)[jnp.maximum(k - 1, 0)]
        high = (st == APPROACH) & after_high & (far_xy > 0.02) & (eef[:, 2] > tgt[:, 2])
        tgt = jnp.where(high[:, None], jnp.concatenate([tgt[:, :2], eef[:, 2:]], -1), tgt)
        err = tgt - eef
        is_turn = jnp.asarray(self.is_turn)[k]
        kq = d.qpos[ar, jnp.asarray(self.knob_qadr)[k]].astype(jnp.float32)
        ksign = jnp.asarray(self.knob_sign)[k]
        knob_ok = ksign * (kq - jnp.asarray(self.knob_goal)[k]) >= 0
        yaw_t = jnp.where(st <= DESCEND, gyaw, es.yaw)
        yaw_t = jnp.where(st == TURN, es.yaw + ksign * jnp.minimum(0.15 * tm + 0.15, 1.3), yaw_t)
        # push: fingers closing across u (their narrow side leads), leaning into the cabinet
        yaw_t = jnp.where(is_push, _wrap_half(jnp.arctan2(p_u[:, 1], p_u[:, 0])) + es.yaw_noise, yaw_t)
        if self.has_tpush:  # table push: the fingers' 5.4 cm side across the push direction
            # (of the gripper's two equivalent yaws, the one nearest the hand's: pushing along +-y
            # crosses the branch cut of _wrap_half, and a half-turn flip would fling the plate)
            hand_x = _quat_to_mat(qh)[:, :, 0]
            cur_yaw = jnp.arctan2(hand_x[:, 1], hand_x[:, 0])
            yaw_tp = cur_yaw + _wrap_half(tp["yaw"] + es.yaw_noise - cur_yaw)
            yaw_t = jnp.where(is_tp, yaw_tp, yaw_t)
        if self.has_door:
            # door push: fingers closing along the panel, the yaw turning with the door (~100
            # degrees), in the one branch of the half-turn symmetry that holds the door's sweep
            yaw_c = jnp.asarray(self.door_yaw_c)[k]
            yaw_d = jnp.arctan2(d_e[:, 1], d_e[:, 0]) - jnp.pi / 2
            yaw_t = jnp.where(is_door, yaw_c + _wrap_half(yaw_d - yaw_c) + 0.5 * es.yaw_noise, yaw_t)
        grip = jnp.where(((st >= CLOSE) & (st <= LOWER)) | (st == TURN), 1.0, -1.0)
        grip = jnp.where((is_push | is_door) & ((st <= DESCEND) | (st == PUSH)), 1.0, grip)
        grip = jnp.where(is_pull & (st == PULL), 1.0, grip)
        # a rim pinch approaches with the fingers half open (5 cm, not 8): the outer finger then stays
        # clear of the walls of a drawer or basket that rise to the rim's height. robosuite's gripper
        # ramps by sign(a6) only, so 0 holds the opening.
        g_open = state.ctrl.gripper[:, 0].astype(jnp.float32)  # +1 open .. -1 closed
        narrow = ((g["grasp_mode"] == GRASP_BOWL_RIM) | is_pull) & ((st == APPROACH) | (st == DESCEND))
        grip = jnp.where(narrow, jnp.where(g_open > _RIM_OPEN + 0.01, 1.0,
                                           jnp.where(g_open < _RIM_OPEN - 0.01, -1.0, 0.0)), grip)
        grip = jnp.where(is_tp & (st != DONE), 1.0, grip)  # a table push keeps the fingers closed

        # ---- transitions
        exy = jnp.linalg.norm(err[:, :2], axis=-1)
        enorm = jnp.linalg.norm(err, axis=-1)
        q_t = _quat_mul(jnp.stack([jnp.cos(yaw_t / 2), jnp.zeros(n), jnp.zeros(n), jnp.sin(yaw_t / 2)], -1),
                        jnp.broadcast_to(jnp.asarray(self.q_down), (n, 4)))
        q_t = jnp.where(is_push[:, None], _quat_mul(_lean_quat(p_u, _PUSH_PITCH), q_t), q_t)
        if self.has_tpush:  # the hand's body leans forward along the push, over the object
            d3 = jnp.concatenate([tp["d"], jnp.zeros((n, 1))], -1)
            # (not while approaching: far out, as beside the cabinet of libero_goal 5, the arm could
            # not reach the lean at the hover height, and the hand waited there to turn)
            lean = jnp.where(st == APPROACH, 0.0, tp["lean"])
            q_t = jnp.where(is_tp[:, None], _quat_mul(_lean_quat(d3, lean), q_t), q_t)
        # pull: the hand turned 90 deg about the horizontal axis across u, fingers pointing along -u
        # and closing along world z (yaw psi about z of a quarter turn about x)
        psi = jnp.arctan2(p_u[:, 1], p_u[:, 0]) - jnp.pi / 2 + 0.5 * es.yaw_noise
        q_side = _quat_mul(jnp.stack([jnp.cos(psi / 2), jnp.zeros(n), jnp.zeros(n), jnp.sin(psi / 2)], -1),
                           jnp.broadcast_to(jnp.array([np.cos(np.pi / 4), np.sin(np.pi / 4), 0.0, 0.0]), (n, 4)))
        q_t = jnp.where(is_pull[:, None], q_side, q_t)
        rerr = _rotvec_err(q_t, qh)
        rnorm = jnp.linalg.norm(rerr, axis=-1)
        # the hand far from its target tilt (after a pull it points sideways, its lower end 10 cm
        # below the grip): no descent until it has turned. (It travels while turning: turning in
        # place beside the drawer drives the Panda's elbow straight, into its joint limit.)
        tilt = jnp.arccos(jnp.clip(jnp.einsum("ni,ni->n", _quat_to_mat(qh)[:, :, 2], _quat_to_mat(q_t)[:, :, 2]), -1.0, 1.0))
        turning = (st == APPROACH) & (tilt > 0.35) & ~is_pull
        err = jnp.where(turning[:, None], jnp.concatenate([err[:, :2], jnp.maximum(err[:, 2:], 0.0)], -1), err)
        t1 = tm + 1
        nxt = st
        nxt = jnp.where((st == APPROACH) & (((exy < 0.01) & (jnp.abs(err[:, 2]) < 0.02) & (rnorm < 0.08)) | (t1 > 80)), DESCEND, nxt)
        if self.has_door:
            art_ok = jnp.where(is_door, d_closed, art_ok)
        # (a table push starts within 1.2 cm of its descent's end: the push re-aims from wherever the
        # fingers are, and the episode's limit leaves little time)
        nxt = jnp.where((st == DESCEND) & ((enorm < jnp.where(is_tp, 0.012, 0.006)) | (t1 > 35)),
                        jnp.where(is_push | is_door | is_tp, PUSH, CLOSE), nxt)
        push_end = (art_ok & (t1 > 3)) | (t1 > 80)
        if self.has_tpush:  # at its goal, lost (slid off sideways) or timed out; done if in the zone
            push_end = jnp.where(is_tp, (tp["there"] | tp["lost"]) & (t1 > 3) | (t1 > 150), push_end)
            art_ok = jnp.where(is_tp, tp["in_zone"], art_ok)
        nxt = jnp.where((st == PUSH) & push_end, RETREAT, nxt)
        nxt = jnp.where((st == CLOSE) & (t1 >= 9), jnp.where(is_turn, TURN, jnp.where(is_pull, PULL, LIFT)), nxt)
        # the pull ends open, or when the handle left the fingers (slipped), or at its timeout
        nxt = jnp.where((st == PULL) & ((art_ok & (t1 > 3)) | (slipped & (t1 > 3)) | (t1 > 60)), RELEASE, nxt)
        nxt = jnp.where((st == TURN) & (knob_ok | (t1 > 30)), RELEASE, nxt)
        lift_fail = (st == LIFT) & (eef[:, 2] > es.ref_eef_z + 0.05) & (lifted < 0.02)
        nxt = jnp.where((st == LIFT) & ((jnp.abs(err[:, 2]) < 0.02) | (t1 > 60)), TRANSPORT, nxt)
        nxt = jnp.where(lift_fail, RETRY, nxt)
        obj_xy_err = jnp.linalg.norm(g["txy"] - g["opos"][:, :2], axis=-1)
        there = jnp.where(is_side, side_there, obj_xy_err < 0.008) if self.has_door else obj_xy_err < 0.008
        nxt = jnp.where((st == TRANSPORT) & ((there & (jnp.abs(err[:, 2]) < 0.03)) | (t1 > 100)), LOWER, nxt)
        dropped = ((st == TRANSPORT) | (st == LOWER)) & ((lifted < 0.01) & (t1 > 3) & (st == TRANSPORT) | held_far)
        nxt = jnp.where(dropped, RETRY, nxt)
        nxt = jnp.where((st == LOWER) & ((jnp.abs(err[:, 2]) < 0.006) | (t1 > 40)), RELEASE, nxt)
        nxt = jnp.where((st == RELEASE) & (t1 >= 7), RETREAT, nxt)
        retreat_done = (st == RETREAT) & ((enorm < 0.02) | (t1 > jnp.where(is_pull, 20, 15)))
        nxt = jnp.where((st == RETRY) & ((jnp.abs(err[:, 2]) < 0.02) | (t1 > 15)) & (t1 >= 6), APPROACH, nxt)
        out_of_retries = (nxt == RETRY) & (st != RETRY) & (es.retries >= self.max_retries)
        last = es.plan_step >= self.K - 1
        # a knob short of its goal or a drawer not yet closed / open: the same step again (a retry)
        redo = retreat_done & ((is_turn & ~knob_ok) | ((is_push | is_pull | is_door | is_tp) & ~art_ok))
        success = getattr(state, "success", None)  # the env's goal flag (absent in hand-made states)
        if success is not None:
            # the last object placed, yet the goal not reached (it slid or swung off a small target while
            # lowered): place it again from where it lies
            redo = redo | (retreat_done & last & ~(is_turn | is_push | is_pull | is_door | is_tp) & ~success)
        redo = redo & (es.retries < self.max_retries)
        plan_step = es.plan_step + (retreat_done & ~last & ~redo).astype(jnp.int32)
        nxt = jnp.where(retreat_done, jnp.where(last & ~redo, DONE, APPROACH), nxt)
        nxt = jnp.where(out_of_retries, DONE, nxt)  # give up: hold still with the gripper open
        changed = nxt != st
        if self.has_aside:  # an object off the push's path in this world: no need to put it aside
            skip = (st == APPROACH) & is_aside & ~g["aside_block"]
            plan_step = plan_step + skip.astype(jnp.int32)
            nxt = jnp.where(skip, APPROACH, nxt)
            changed = changed | skip
        timer = jnp.where(changed, 0, t1)

        # latch values on entry to stages
        enter = lambda s: changed & (nxt == s)  # noqa: E731
        yaw = jnp.where(enter(CLOSE), gyaw, es.yaw)
        ref_bottom = jnp.where(enter(LIFT), bottom, es.ref_bottom)
        ref_eef_z = jnp.where(enter(LIFT), eef[:, 2], es.ref_eef_z)
        push_goal, push_from = es.push_goal, es.push_from
        if self.has_tpush:
            latch = (enter(DESCEND) & is_tp)[:, None]
            push_goal = jnp.where(latch, tp["goal"], push_goal)
            push_from = jnp.where(latch, g["opos"][:, :2], push_from)
        if self.has_aside:  # the put-aside spot, latched as the descent starts
            push_goal = jnp.where((enter(DESCEND) & is_aside)[:, None], g["aside_xy"], push_goal)
        hold = jnp.where((enter(RELEASE) | enter(RETREAT) | enter(DONE) | enter(TURN))[:, None], eef, es.hold)
        # noise: resample the grasp on a retry
        key, k_act, k_re = jax.vmap(lambda k: tuple(jax.random.split(k, 3)))(es.key)
        re = jax.vmap(lambda k: self._sample(k, 1))(k_re)
        retry_now = enter(RETRY)
        grasp_off = jnp.where(retry_now[:, None], re["grasp_off"][:, 0], es.grasp_off)
        depth = jnp.where(retry_now, re["depth"][:, 0], es.depth)
        retries = es.retries + (retry_now | out_of_retries).astype(jnp.int32) + redo.astype(jnp.int32)

        # ---- actions
        a_pos = err / 0.05 * es.gain[:, None]
        nrm = jnp.linalg.norm(a_pos, axis=-1, keepdims=True)
        a_pos = a_pos * jnp.minimum(1.0, es.speed[:, None] / jnp.maximum(nrm, 1e-9))
        still = (st == RELEASE) | (st == DONE) | (st == CLOSE) | (st == TURN)
        a_rot = jnp.clip(rerr / 0.5, -1.0, 1.0)
        a_noise = jax.vmap(lambda k: jax.random.normal(k, (6,), jnp.float32))(k_act) * 0.05 * self.noise
        a_noise = jnp.where(still[:, None], 0.0, a_noise)
        a_pos = jnp.where(((st == RELEASE) | (st == DONE) | (st == TURN))[:, None], err / 0.05 * 0.5, a_pos)
        act = jnp.concatenate([a_pos, a_rot], -1) + a_noise
        act = jnp.clip(jnp.concatenate([act, grip[:, None]], -1), -1.0, 1.0)
        new = es.replace(plan_step=plan_step, stage=nxt, timer=timer, t=es.t + 1, retries=retries, key=key,
                         grasp_off=grasp_off, depth=depth, yaw=yaw, ref_bottom=ref_bottom, ref_eef_z=ref_eef_z,
                         hold=hold, push_goal=push_goal, push_from=push_from)
        return act.astype(jnp.float32), new


def expert_policy(expert: ScriptedExpert, seed=0):
    """(policy, callback) for :func:`mjx_envs.env.run_episode`: the callback keeps the latest env
    State (run_episode passes it after every step, waits included); the policy initialises the expert
    state on its first call and then runs the jitted ``act``. ``policy.expert_state`` holds the last
    ExpertState (for inspection)."""
    act = jax.jit(expert.act)
    box = {"state": None, "es": None}

    def callback(t, state, obs):
        box["state"] = state

    def policy(obs, t):
        if box["es"] is None or t == 0:
            box["es"] = expert.init(box["state"], jax.random.PRNGKey(seed) if isinstance(seed, int) else seed)
        a, box["es"] = act(box["es"], box["state"])
        policy.expert_state = box["es"]
        return a

    policy.expert_state = None
    return policy, callback

"""Scripted expert (mjx_envs/expert.py).

Fast tests drive the jitted ``act`` with a light fake env State built from MuJoCo C kinematics at
the init state (no MJX compile): shapes, action range, stage transitions, determinism, diversity,
unsupported tasks. The ``slow`` tests run the full LIBERO protocol in MJX (minutes on the CPU).
"""

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from flax import struct

import mjx_envs
from mjx_envs.expert import (APPROACH, CLOSE, DESCEND, DOOR_CLOSE, GRASP_BOWL_RIM, GRASP_GENERIC, LIFT, PLACE_ASIDE, PLACE_IN_SIDE, PLACE_IN_SITE,
                             PLACE_ON_SITE, PULL, PULL_OPEN, PUSH, PUSH_CLOSE, RELEASE, RETREAT, RETRY, TABLE_PUSH, PickPlace,
                             ScriptedExpert, _geom_points, _quat_to_mat, expert_policy, plan_for_goal, supported)


@struct.dataclass
class _Data:
    xpos: jax.Array
    xquat: jax.Array
    site_xpos: jax.Array
    site_xmat: jax.Array
    qpos: jax.Array


@struct.dataclass
class _Ctrl:
    gripper: jax.Array  # [N, 2] PandaGripper current_action (+1 open .. -1 closed in column 0)


@struct.dataclass
class _State:
    data: _Data
    ctrl: _Ctrl


def _fake_state(env, n, init_id=0):
    m = env.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = np.asarray(env.params.init_qpos[init_id])
    mujoco.mj_forward(m, d)
    return _state_of(d, n)


def _state_of(d, n):
    """n worlds of MjData d's kinematics (after mj_forward) as a fake env State."""
    t = lambda x: jnp.asarray(np.broadcast_to(x, (n,) + x.shape).copy(), jnp.float32)  # noqa: E731
    return _State(_Data(t(d.xpos), t(d.xquat), t(d.site_xpos), t(d.site_xmat), t(d.qpos)),
                  _Ctrl(jnp.zeros((n, 2), jnp.float32)))


def _with_eef(ex, state, pos, quat):
    d = state.data
    return state.replace(data=d.replace(site_xpos=d.site_xpos.at[:, ex.site].set(pos), xquat=d.xquat.at[:, ex.hand].set(quat)))


@pytest.fixture(scope="module")
def object_env():
    return mjx_envs.make("libero_object", 0, num_worlds=2, render=False)


def test_act_shapes_range_and_transitions(object_env):
    ex = ScriptedExpert(object_env, noise=0.0)
    assert len(ex.plan) == 1 and ex.plan[0].obj == "alphabet_soup_1"
    state = _fake_state(object_env, 2)
    es = ex.init(state, jax.random.PRNGKey(0))
    act = jax.jit(ex.act)
    a, es1 = act(es, state)
    assert a.shape == (2, 7) and a.dtype == jnp.float32
    assert bool(jnp.all(jnp.abs(a) <= 1.0)) and bool(jnp.all(a[:, 6] == -1.0))
    assert es1.stage.tolist() == [APPROACH, APPROACH]  # far from the object
    # put the hand on the hover point with the target orientation -> DESCEND
    g = ex._geometry(es, state.data)
    gpt, yaw = ex._grasp(es, g)
    q_t = jnp.stack([jnp.cos(yaw / 2), 0 * yaw, 0 * yaw, jnp.sin(yaw / 2)], -1)
    q_t = jax.vmap(lambda a_: jnp.asarray(_qmul(a_, ex.q_down)))(q_t)
    hover = gpt + jnp.stack([0 * yaw, 0 * yaw, es.hover], -1)
    _, es2 = act(es1, _with_eef(ex, state, hover, q_t))
    assert es2.stage.tolist() == [DESCEND, DESCEND]
    at_grasp = _with_eef(ex, state, gpt, q_t)
    _, es3 = act(es2, at_grasp)
    assert es3.stage.tolist() == [CLOSE, CLOSE]
    a, es4 = act(es3, at_grasp)
    assert bool(jnp.all(a[:, 6] == 1.0))
    for _ in range(8):
        _, es4 = act(es4, at_grasp)
    assert es4.stage.tolist() == [LIFT, LIFT]
    # the hand rises but the object stays on the floor: missed grasp -> RETRY
    _, es5 = act(es4, _with_eef(ex, state, gpt + jnp.array([0.0, 0.0, 0.08]), q_t))
    assert es5.stage.tolist() == [RETRY, RETRY] and es5.retries.tolist() == [1, 1]


@struct.dataclass
class _StateWithGoal:
    data: _Data
    ctrl: _Ctrl
    success: jax.Array  # [N] bool, the env's goal flag


def test_last_placement_missing_the_goal_is_placed_again(object_env):
    """At the end of the last step's retreat: a world whose goal holds is done; one whose object
    missed it (the env's success flag is off) goes back to APPROACH with a retry counted, while
    retries remain."""
    from mjx_envs.expert import DONE

    ex = ScriptedExpert(object_env, noise=0.0)
    st = _fake_state(object_env, 3)
    state = _StateWithGoal(st.data, st.ctrl, jnp.array([True, False, False]))
    es = ex.init(st, jax.random.PRNGKey(0))
    es = es.replace(stage=jnp.full(3, RETREAT, jnp.int32), timer=jnp.full(3, 40, jnp.int32),
                    retries=jnp.array([0, 0, ex.max_retries], jnp.int32))
    _, es1 = jax.jit(ex.act)(es, state)
    assert es1.stage.tolist() == [DONE, APPROACH, DONE]
    assert es1.retries.tolist() == [0, 1, ex.max_retries] and es1.plan_step.tolist() == [0, 0, 0]
    # without a success flag (a hand-made state) the retreat ends the plan as before
    _, es2 = jax.jit(ex.act)(es, st)
    assert es2.stage.tolist() == [DONE, DONE, DONE]


def _qmul(a, b):
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return jnp.stack([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                      aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw])


def test_determinism_and_diversity(object_env):
    ex = ScriptedExpert(object_env, noise=1.0)
    state = _fake_state(object_env, 2)
    act = jax.jit(ex.act)

    def rollout(seed, k=3):
        es = ex.init(state, jax.random.PRNGKey(seed))
        out = []
        for _ in range(k):
            a, es = act(es, state)
            out.append(np.asarray(a))
        return np.stack(out)

    a0, a0b, a1 = rollout(0), rollout(0), rollout(1)
    np.testing.assert_array_equal(a0, a0b)  # same seed -> same actions
    assert np.abs(a0 - a1).max() > 1e-3  # another seed -> other actions
    assert np.abs(a0[:, 0] - a0[:, 1]).max() > 1e-3  # worlds differ within one seed
    # noise=0: all worlds of the same state act alike
    ex0 = ScriptedExpert(object_env, noise=0.0)
    a, _ = jax.jit(ex0.act)(ex0.init(state, jax.random.PRNGKey(0)), state)
    np.testing.assert_allclose(np.asarray(a[0]), np.asarray(a[1]), atol=1e-6)


def test_rim_pinch_approaches_half_open_and_other_grasps_fully_open(object_env):
    """A bowl's rim pinch drives the gripper to current_action 0.25 (5 cm) and holds it there with
    a6 = 0 (robosuite ramps by sign only); a generic grasp approaches fully open."""
    env = mjx_envs.make("libero_spatial", 0, num_worlds=3, render=False)
    ex = ScriptedExpert(env, noise=0.0)
    state = _fake_state(env, 3)
    state = state.replace(ctrl=_Ctrl(jnp.array([[1.0, -1.0], [0.25, -0.25], [-1.0, 1.0]], jnp.float32)))
    es = ex.init(state, jax.random.PRNGKey(0))
    a, es1 = jax.jit(ex.act)(es, state)
    assert es1.stage.tolist() == [APPROACH] * 3
    assert a[:, 6].tolist() == [1.0, 0.0, -1.0]  # fully open: close a little; at 0.25: hold; closed: open
    generic = ScriptedExpert(object_env, noise=0.0)
    st1 = _fake_state(object_env, 1).replace(ctrl=_Ctrl(jnp.array([[1.0, -1.0]], jnp.float32)))
    a_obj, _ = jax.jit(generic.act)(generic.init(st1, jax.random.PRNGKey(0)), st1)
    assert float(a_obj[0, 6]) == -1.0  # already fully open: keeps opening


def test_plan_closes_a_drawer_after_filling_it():
    region = "white_cabinet_1_bottom_region"
    goal = (("close", region), ("in", "akita_black_bowl_1", region))  # libero_10 task 3, in BDDL order
    args = ({"akita_black_bowl_1"}, {region: "white_cabinet_1"}, {"white_cabinet_1": "white_cabinet"})
    assert plan_for_goal(goal, *args, open_at_start={region}) == [
        PickPlace("akita_black_bowl_1", region, PLACE_IN_SITE), PickPlace("white_cabinet_1", region, PUSH_CLOSE)]
    # closed at the start: pulled open first, then filled, then closed
    assert plan_for_goal(goal, *args) == [
        PickPlace("white_cabinet_1", region, PULL_OPEN), PickPlace("akita_black_bowl_1", region, PLACE_IN_SITE),
        PickPlace("white_cabinet_1", region, PUSH_CLOSE)]
    # an explicit open and an 'in' of the same drawer pull it once, before the pick-place
    assert plan_for_goal((("in", "akita_black_bowl_1", region), ("open", region)), *args) == [
        PickPlace("white_cabinet_1", region, PULL_OPEN), PickPlace("akita_black_bowl_1", region, PLACE_IN_SITE)]
    # a microwave open at the start (libero_10 9): the sideways insertion, then the door push
    mw = ({"mug"}, {"microwave_1_heating_region": "microwave_1"}, {"microwave_1": "microwave"})
    heat = "microwave_1_heating_region"
    assert plan_for_goal((("close", "microwave_1"), ("in", "mug", heat)), *mw, open_at_start={"microwave_1"}) == [
        PickPlace("mug", heat, PLACE_IN_SIDE), PickPlace("microwave_1", "microwave_1", DOOR_CLOSE)]
    with pytest.raises(ValueError, match="closed at the start"):
        plan_for_goal((("in", "mug", heat),), *mw)
    with pytest.raises(ValueError, match="hinged door"):
        plan_for_goal((("open", "microwave_1"),), *mw)
    cab = ({"mug"}, {"short_cabinet_1_region": "short_cabinet_1"}, {"short_cabinet_1": "short_cabinet"})
    with pytest.raises(ValueError, match="sideways insertion"):
        plan_for_goal((("in", "mug", "short_cabinet_1_region"),), *cab, open_at_start={"short_cabinet_1"})


def test_plan_pushes_a_plate_onto_a_table_zone():
    """A plate onto a zone of the table itself is pushed (libero_goal 5); a bowl there, or a plate
    onto a fixture's region, stays a pick-place. The scene's categories omit the workspace; the
    BDDL problem's name it 'table': both count."""
    zone = "main_table_stove_front_region"
    regions = {zone: "main_table", "flat_stove_1_cook_region": "flat_stove_1"}
    cats = {"plate_1": "plate", "akita_black_bowl_1": "akita_black_bowl", "flat_stove_1": "flat_stove"}
    movable = {"plate_1", "akita_black_bowl_1"}
    for c in (cats, cats | {"main_table": "table"}):
        assert plan_for_goal((("on", "plate_1", zone),), movable, regions, c) == [PickPlace("plate_1", zone, TABLE_PUSH)]
        assert plan_for_goal((("on", "akita_black_bowl_1", zone),), movable, regions, c)[0].mode == PLACE_ON_SITE
    assert plan_for_goal((("on", "plate_1", "flat_stove_1_cook_region"),), movable, regions, cats)[0].mode == PLACE_ON_SITE


@pytest.fixture(scope="module")
def goal5():
    env = mjx_envs.make("libero_goal", 5, num_worlds=2, render=False)
    return env, ScriptedExpert(env, noise=0.0)


def _settled_state(env, n, seconds=0.6):
    """Like _fake_state, after the objects settled onto the table in MuJoCo C (the robot held at its
    init pose): LIBERO's init states place objects above their supports."""
    from mjx_envs.objects import LIBERO_ROBOT_NQ

    m = env.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = np.asarray(env.params.init_qpos[0])
    robot = d.qpos[:LIBERO_ROBOT_NQ].copy()
    for _ in range(int(seconds / m.opt.timestep)):
        mujoco.mj_step(m, d)
        d.qpos[:LIBERO_ROBOT_NQ], d.qvel[:LIBERO_ROBOT_NQ] = robot, 0.0
    mujoco.mj_forward(m, d)
    return _state_of(d, n)


def _moved(state, body, xy):
    """The state with body's position set to xy (its z and orientation kept)."""
    d = state.data
    return state.replace(data=d.replace(xpos=d.xpos.at[:, body, :2].set(jnp.asarray(xy, jnp.float32))))


def test_table_push_stages(goal5):
    """libero_goal 5 (push the plate to the front of the stove): the closed fingers go down behind
    the plate's rim, the goal is latched inside the zone where the plate clears the cream cheese,
    the push drives the hand towards it, RETREAT at the goal, a push again when it ends outside."""
    env, ex = goal5
    assert [s.mode for s in ex.plan] == [PLACE_ASIDE, TABLE_PUSH]
    state = _settled_state(env, 2)
    es = ex.init(state, jax.random.PRNGKey(0)).replace(plan_step=jnp.ones(2, jnp.int32))  # the push step
    act = jax.jit(ex.act)
    a, _ = act(es, state)
    assert bool(jnp.all(a[:, 6] == 1.0))  # fingers closed from the start
    g = ex._geometry(es, state.data)
    eef = state.data.site_xpos[:, ex.site]
    tp = ex._table_push(es, g, state.data, es.stage, eef)
    o = np.asarray(g["opos"][0, :2])
    reach = float(np.linalg.norm(np.asarray(g["pts"][0, :, :2]) - o, axis=1).max())
    d = np.asarray(tp["d"][0])
    # the descent ends behind the footprint's rear point, at the rim's height
    assert float((np.asarray(tp["pre"][0, :2]) - o) @ d) < -reach
    assert float(g["bottom"][0]) < float(tp["pre"][0, 2]) < float(g["top"][0])
    # the goal: inside the zone by the margin, the plate's disc there clear of the cream cheese
    goal = np.asarray(tp["goal"][0])
    zone = env.info.region("main_table_stove_front_region")
    sid = mujoco.mj_name2id(env.mj_model, mujoco.mjtObj.mjOBJ_SITE, zone.site)
    centre, half = np.asarray(state.data.site_xpos[0, sid, :2]), env.mj_model.site_size[sid][:2]
    assert np.all(np.abs(goal - centre) <= half - 0.015 + 1e-6)
    cheese = mujoco.mj_name2id(env.mj_model, mujoco.mjtObj.mjOBJ_BODY, env.info.object("cream_cheese_1").body)
    cheese_pts = np.asarray(ex.obst_pts[list(ex.obst_body).index(cheese)])[:, :2] + np.asarray(state.data.xpos[0, cheese, :2])
    assert float(np.linalg.norm(cheese_pts - goal, axis=1).min()) > reach
    # DESCEND latches the goal and the segment's start; PUSH moves the hand towards the goal
    descending = es.replace(stage=jnp.full(2, APPROACH, jnp.int32), timer=jnp.full(2, 90, jnp.int32))
    _, es1 = act(descending, state)
    assert es1.stage.tolist() == [DESCEND, DESCEND]
    np.testing.assert_allclose(np.asarray(es1.push_goal[0]), goal, atol=1e-6)
    np.testing.assert_allclose(np.asarray(es1.push_from[0]), o, atol=1e-6)
    pushing = es1.replace(stage=jnp.full(2, PUSH, jnp.int32), timer=jnp.full(2, 5, jnp.int32))
    at_rear = _with_eef(ex, state, jnp.asarray(tp["pre"]), state.data.xquat[:, ex.hand])
    a, es2 = act(pushing, at_rear)
    assert es2.stage.tolist() == [PUSH, PUSH]
    assert float(np.asarray(a[0, :2]) @ (goal - o)) > 0.0
    # the plate at its goal: RETREAT; the retreat over with the plate outside the zone: pushed again
    plate = int(ex.obj_body[1])
    there = _moved(at_rear, plate, np.asarray(es1.push_goal))
    _, es3 = act(pushing, there)
    assert es3.stage.tolist() == [RETREAT, RETREAT]
    retreated = es3.replace(timer=jnp.full(2, 30, jnp.int32))
    _, es4 = act(retreated, at_rear)
    assert es4.stage.tolist() == [APPROACH, APPROACH] and es4.retries.tolist() == [1, 1]


def test_table_push_leans_only_for_fixtures_behind_the_grip(goal5):
    """The push's lean clears the cabinet's drawer handles behind the plate at the start; a movable
    object inside the hand's box (libero_goal 5's bowl beside the path) does not make it lean: such
    a lean came on mid-push at full tilt, lifted the fingers off the plate and tipped it."""
    env, ex = goal5
    state = _settled_state(env, 2)
    es = ex.init(state, jax.random.PRNGKey(0)).replace(plan_step=jnp.ones(2, jnp.int32))  # APPROACH: live goal

    def push_geometry(st):
        g = ex._geometry(es, st.data)
        return g, ex._table_push(es, g, st.data, es.stage, st.data.site_xpos[:, ex.site])

    g, tp = push_geometry(state)
    assert float(tp["lean"][0]) > 0.1  # the drawer handles behind the plate's start
    # the plate halfway to its goal, away from the cabinet; the bowl beside the hand's contact point
    plate = int(ex.obj_body[1])
    o, goal = np.asarray(g["opos"][:, :2]), np.asarray(tp["goal"])
    half = _moved(state, plate, o + 0.5 * (goal - o))
    g, tp = push_geometry(half)
    d = np.asarray(tp["d"])
    contact = np.asarray(tp["pre"][:, :2]) + 0.012 * d
    across = np.stack([-d[:, 1], d[:, 0]], -1)
    bowl = mujoco.mj_name2id(env.mj_model, mujoco.mjtObj.mjOBJ_BODY, env.info.object("akita_black_bowl_1").body)
    beside = _moved(half, bowl, contact + 0.08 * across)
    g, tp_b = push_geometry(beside)
    # (the bowl's points do reach into the hand's box, at its height, behind the grip as well)
    pts = np.asarray(ex.obst_pts[list(ex.obst_body).index(bowl)])
    R = np.asarray(_quat_to_mat(beside.data.xquat[0, bowl][None]))[0]
    wp = pts @ R.T + np.asarray(beside.data.xpos[0, bowl])
    rel = wp[:, :2] - contact[0]
    s_d, s_c, h = rel @ d[0], np.abs(rel @ across[0]), wp[:, 2] - float(tp_b["pre"][0, 2])
    in_box = (s_c < 0.10) & (np.abs(s_d) < 0.038) & (h > 0.031) & (h < 0.13)
    assert in_box.sum() > 0 and (in_box & (s_d < 0)).sum() > 0
    np.testing.assert_allclose(np.asarray(tp_b["lean"]), np.asarray(tp["lean"]), atol=1e-6)
    assert float(tp_b["lean"][0]) < 0.05


def test_put_aside_clears_the_table_push_path(goal5):
    """libero_goal 5: the cream cheese stands on the plate's straight path to the front of the stove,
    so it is put aside first (the bowl beside the plate's start, which the plate only grazes, is
    not). The spot: the cheese's footprint clear of the path, of the other objects and within the
    arm's reach; latched at DESCEND; a world whose cheese is already off the path skips the step."""
    from mjx_envs.expert import _seg_dist

    env, ex = goal5
    assert [(s.obj, s.mode) for s in ex.plan] == [("cream_cheese_1", PLACE_ASIDE), ("plate_1", TABLE_PUSH)]
    state = _settled_state(env, 2)
    es = ex.init(state, jax.random.PRNGKey(0))
    g = ex._geometry(es, state.data)
    assert bool(jnp.all(g["aside_block"]))  # the cheese blocks at the start
    spot = np.asarray(g["aside_xy"][0])
    m, d = env.mj_model, state.data

    def body(name):
        return mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, env.info.object(name).body)

    cheese, plate, bowl = body("cream_cheese_1"), body("plate_1"), body("akita_black_bowl_1")
    zone = env.info.region("main_table_stove_front_region")
    centre = np.asarray(d.site_xpos[0, mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, zone.site), :2])
    c_pts = np.asarray(g["pts"][0, :, :2]) - np.asarray(g["opos"][0, :2]) + spot  # the cheese moved there
    p0 = np.asarray(d.xpos[0, plate, :2])
    reach = float(np.linalg.norm(np.asarray(ex.tgt_pts[0][:, :2]), axis=1).max())
    assert float(_seg_dist(c_pts, p0, centre).min()) > reach + 0.01
    ob = list(ex.obst_body)
    bowl_pts = np.asarray(ex.obst_pts[ob.index(bowl)])[:, :2] + np.asarray(d.xpos[0, bowl, :2])
    assert float(np.linalg.norm(c_pts[:, None] - bowl_pts[None], axis=-1).min()) > 0.01
    assert np.linalg.norm(spot - ex.base_xy) <= np.linalg.norm(p0 - ex.base_xy) + 1e-6
    act = jax.jit(ex.act)
    # the descent latches the spot; the transport carries the cheese to it
    descending = es.replace(stage=jnp.full(2, APPROACH, jnp.int32), timer=jnp.full(2, 90, jnp.int32))
    _, es1 = act(descending, state)
    assert es1.stage.tolist() == [DESCEND, DESCEND]
    np.testing.assert_allclose(np.asarray(es1.push_goal[0]), spot, atol=1e-6)
    # the cheese already off the path (at the spot): straight on to the push
    aside = _moved(state, cheese, spot)
    _, es2 = act(es, aside)
    assert es2.plan_step.tolist() == [1, 1] and es2.stage.tolist() == [APPROACH, APPROACH]
    _, es3 = act(es, state)
    assert es3.plan_step.tolist() == [0, 0]


def test_approach_after_a_placement_keeps_its_height_until_over_the_next_object():
    """libero_10 1 puts two objects in one basket. After the first, the hand leaves the basket at
    its retreat height and descends only once over the second object's hover point: cutting down
    on the way out, its open fingers hooked the basket's 14 cm rim and dragged the basket (with the
    first object in it) towards the second (8 of 10 worlds failed). The first step's approach, from
    the robot's start, still descends on its way."""
    from mjx_envs.expert import APPROACH

    env = mjx_envs.make("libero_10", 1, num_worlds=1, render=False)
    ex = ScriptedExpert(env, noise=0.0)
    assert [s.obj for s in ex.plan] == ["cream_cheese_1", "butter_1"] and list(ex.keep_height_after) == [True, True]
    st = _settled_state(env, 1)
    m = env.mj_model
    basket = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, env.info.object("basket_1").body)
    butter = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, env.info.object("butter_1").body)
    bxy, target = np.asarray(st.data.xpos[0, basket, :2]), np.asarray(st.data.xpos[0, butter, :2])
    es = ex.init(st, jax.random.PRNGKey(0)).replace(stage=jnp.full(1, APPROACH, jnp.int32))
    act = jax.jit(ex.act)
    quat = st.data.xquat[:, ex.hand]
    high = np.r_[bxy, 0.66]  # over the basket, 8 cm above its rim
    a1, _ = act(es.replace(plan_step=jnp.ones(1, jnp.int32)), _with_eef(ex, st, high, quat))
    a0, _ = act(es, _with_eef(ex, st, high, quat))
    over = np.r_[target, 0.66]  # over the butter
    a_over, _ = act(es.replace(plan_step=jnp.ones(1, jnp.int32)), _with_eef(ex, st, over, quat))
    a1, a0, a_over = np.asarray(a1[0]), np.asarray(a0[0]), np.asarray(a_over[0])
    towards = (target - bxy) / np.linalg.norm(target - bxy)
    assert a1[:2] @ towards > 0.3 and abs(a1[2]) < 0.05  # out of the basket at its height
    assert a0[2] < -0.1  # the first approach descends while it travels
    assert a_over[2] < -0.3  # over the second object: down


def test_generic_grasp_moves_its_hand_off_a_neighbour():
    """libero_10 1, init 0: closing across the cream cheese's narrow side (yaw 0, the choice
    without neighbours) puts the hand's end on the milk carton beside it (the descent stalled 4 cm
    up, four times). The grasp turns to the closing direction the fingers still span whose hand
    overlaps the carton least; the butter, with no neighbour under the hand, keeps its narrowest
    direction."""
    env = mjx_envs.make("libero_10", 1, num_worlds=1, render=False)
    ex = ScriptedExpert(env, noise=0.0)
    st = _settled_state(env, 1)
    m = env.mj_model
    milk = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, env.info.object("milk_1").body)
    es = ex.init(st, jax.random.PRNGKey(0))
    g = ex._geometry(es, st.data)
    gp, yaw = ex._grasp(es, g)
    gp, yaw = np.asarray(gp[0]), float(yaw[0])
    pts = np.asarray(g["pts"][0])
    centre = (pts[:, :2].min(0) + pts[:, :2].max(0)) / 2
    ob = np.asarray(g["obst"][0])
    on_milk = np.asarray(ex.obst_body)[np.arange(ob.shape[0]) // ex.obst_pts.shape[1]] == milk
    milk_pts = ob[on_milk & (ob[:, 2] > gp[2] + 0.045)]  # the carton at the hand's height

    def hand_overlap(psi, at):  # carton points inside the hand's footprint at hand yaw psi
        u = np.array([-np.sin(psi), np.cos(psi)])  # closing axis (yaw 0 closes along world y)
        rel = milk_pts[:, :2] - at
        return int(((np.abs(rel @ u) < 0.105) & (np.abs(rel @ np.array([-u[1], u[0]])) < 0.035)).sum())

    default = hand_overlap(0.0, centre)
    assert default > 20  # the neighbour-blind pose stands on the carton
    assert hand_overlap(yaw, gp[:2]) < default / 2
    assert abs(yaw) > 0.2  # turned
    es_b = es.replace(plan_step=jnp.ones(1, jnp.int32))
    g_b = ex._geometry(es_b, st.data)
    gp_b, yaw_b = ex._grasp(es_b, g_b)
    pts_b = np.asarray(g_b["pts"][0])
    assert abs(float(yaw_b[0])) < 0.2
    np.testing.assert_allclose(np.asarray(gp_b[0, :2]), (pts_b[:, :2].min(0) + pts_b[:, :2].max(0)) / 2, atol=0.01)


def test_mug_is_pinched_at_its_wall_away_from_its_handle():
    """libero_10 4, init 0: the mugs are 10-11 cm across, wider than the gripper; a grasp across the
    body slipped or tipped them (0/10 worlds on the CPU). They are rim-pinched like bowls: the grip
    lies on the wall's circle (not on the footprint's, which the handle widens), and the fingers and
    hand keep off the handle. The microwave insertion (libero_10 9) keeps its handle grasp."""
    env = mjx_envs.make("libero_10", 4, num_worlds=1, render=False)
    ex = ScriptedExpert(env, noise=0.0)
    assert list(ex.grasp_mode) == [GRASP_BOWL_RIM, GRASP_BOWL_RIM] and ex.is_cup.all()
    st = _settled_state(env, 1)
    es = ex.init(st, jax.random.PRNGKey(0))
    for k in range(2):
        es_k = es.replace(plan_step=jnp.full(1, k, jnp.int32))
        g = ex._geometry(es_k, st.data)
        gp, _ = ex._grasp(es_k, g)
        gp = np.asarray(gp[0])
        pts = np.asarray(g["pts"][0])
        handle = pts[np.asarray(ex.cup_handle[k])]
        body = pts[~np.asarray(ex.cup_handle[k])]
        assert len(handle) >= 5  # the handle was found, outside the wall
        c = np.asarray(g["opos"][0, :2]) + np.asarray(g["oR"][0, :2, :2]) @ ex.cup_c[k]
        wall = np.linalg.norm(body[:, :2] - c, axis=1)
        rad = np.linalg.norm(gp[:2] - c)
        assert np.percentile(wall, 60) - 0.015 < rad < wall.max()  # on the wall, not at the handle's reach
        # the grip is not on the handle's side (at least 80 degrees from it round the wall)
        h_dir, g_dir = handle[:, :2].mean(0) - c, gp[:2] - c
        assert np.dot(g_dir, h_dir) / np.linalg.norm(g_dir) / np.linalg.norm(h_dir) < np.cos(np.radians(80))
        assert gp[2] > pts[:, 2].max() - 0.03  # just below the rim
    mw = ScriptedExpert(mjx_envs.make("libero_10", 9, num_worlds=1, render=False), noise=0.0)
    assert mw.is_side[0] and mw.grasp_mode[0] == GRASP_GENERIC and not mw.is_cup[0]


def test_two_objects_on_one_region_stand_side_by_side():
    """libero_10 8 ("put both moka pots on the stove"): both pots go 'on' the 15 cm cook region. The
    plan sent both to its centre, where the first already stood (3/10 worlds on the CPU, most
    'done' with the goal unmet). They now get slots side by side along the first pot's narrow
    direction as it stands upright at init (a pot hanging tilted in the hand flipped the live
    direction, and the pots met in the middle), and the second goes beside wherever the first
    actually stands, origins inside the region."""
    env = mjx_envs.make("libero_10", 8, num_worlds=1, render=False)
    ex = ScriptedExpert(env, noise=0.0)
    assert list(ex.site_slot[:2]) == [-0.5, 0.5] and ex.site_slot[2] == 0
    assert list(ex.slot_prev[:2]) == [-1, 0]
    st = _settled_state(env, 1)
    es = ex.init(st, jax.random.PRNGKey(0))
    site = int(ex.tgt_site[0])
    centre = np.asarray(st.data.site_xpos[0, site, :2])
    half = np.abs(np.asarray(st.data.site_xmat[0, site]).reshape(3, 3) @ env.mj_model.site_size[site])[:2]
    u, w = np.asarray(es.slot_u[0, 0]), np.asarray(es.slot_w[0])
    np.testing.assert_allclose(np.asarray(es.slot_u[0, 1]), u)  # one axis for the pair
    narrow = float(np.ptp(ex.obj_pts[0][:, :2] @ ex.dirs.T, axis=0).min())
    assert abs(w[0] - narrow) < 0.01 and abs(w[1] - narrow) < 0.01 and w[2] == 0  # upright widths

    def target(k, data):
        g = ex._geometry(es.replace(plan_step=jnp.full(1, k, jnp.int32)), data)
        return np.asarray(g["txy"][0])

    t0 = target(0, st.data)
    np.testing.assert_allclose(t0, centre - u * (w[0] + 0.015) / 2, atol=1e-5)
    # the first pot tilted 60 degrees in the hand: its slot does not move
    b0 = int(ex.obj_body[0])
    tilt = jnp.asarray([np.cos(np.pi / 6), np.sin(np.pi / 6), 0.0, 0.0], jnp.float32)
    np.testing.assert_allclose(target(0, st.data.replace(xquat=st.data.xquat.at[0, b0].set(tilt))), t0, atol=1e-6)
    need = (w[0] + w[1]) / 2 + 0.015
    for a_u, side in ((-(w[0] + 0.015) / 2, 1.0), (0.03, -1.0)):  # first pot on its slot / settled off it
        p = st.data.xpos.at[0, b0, :2].set(jnp.asarray(centre + a_u * u, jnp.float32))
        t1 = target(1, st.data.replace(xpos=p))
        assert np.all(np.abs(t1 - centre) <= half - 0.0099)  # the origin inside the region
        assert np.sign((t1 - centre) @ u) == side  # on the side with room
        np.testing.assert_allclose(abs((t1 - centre) @ u - a_u), need, atol=1e-5)  # a pot's width apart


def test_box_points_cover_the_faces():
    """A box geom's points lie on its faces about 1.5 cm apart, not only at its 8 corners (a
    drawer's 22 cm front panel seen as corners alone hides its middle from the rim-side scoring)."""
    m = mujoco.MjModel.from_xml_string(
        '<mujoco><worldbody><geom type="box" size="0.11 0.0025 0.035" pos="0.1 0.2 0.3"/></worldbody></mujoco>')
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    p = _geom_points(m, d, 0) - np.array([0.1, 0.2, 0.3])
    np.testing.assert_allclose(np.abs(p).max(0), [0.11, 0.0025, 0.035], atol=1e-9)
    on_face = np.isclose(np.abs(p), [0.11, 0.0025, 0.035]).any(1)
    assert on_face.all()
    front = p[np.isclose(p[:, 1], 0.0025)]  # the large face: a grid, at most 1.5 cm apart
    assert np.diff(np.unique(np.round(front[:, 0], 6))).max() <= 0.015 + 1e-9
    assert np.abs(front[:, 0]).min() < 0.008  # a point near the middle of the panel


def test_drawer_pull_stages():
    """libero_goal 0 (open the middle drawer): the hand turns to point into the cabinet with the
    fingers closing vertically, approaches the handle from the front, pinches it, pulls along the
    open direction, and releases once the joint passes LIBERO's open threshold (q < -0.14)."""
    env = mjx_envs.make("libero_goal", 0, num_worlds=2, render=False)
    ex = ScriptedExpert(env, noise=0.0)
    assert [s.mode for s in ex.plan] == [PULL_OPEN] and abs(float(ex.push_thr[0]) + 0.14) < 1e-6
    state = _fake_state(env, 2)
    act = jax.jit(ex.act)
    es = ex.init(state, jax.random.PRNGKey(0))
    a, es1 = act(es, state)
    assert es1.stage.tolist() == [APPROACH, APPROACH]
    g = ex._geometry(es, state.data)
    u = np.asarray(g["oR"][0]) @ np.asarray(ex.push_u[0])  # the open direction, in world
    assert float(u @ np.array([0.0, 1.0, 0.0])) > 0.99  # this cabinet opens along +y
    # from pointing down, the hand turns a quarter turn about world x (fingers toward -y)
    assert float(a[0, 3]) < -0.9 and abs(float(a[0, 4])) < 0.3
    # pointing into the cabinet (hand quat: a quarter turn about x), no rotation is left to do
    side = jnp.broadcast_to(jnp.asarray([np.cos(np.pi / 4), np.sin(np.pi / 4), 0.0, 0.0], jnp.float32), (2, 4))
    a_side, _ = act(es, _with_eef(ex, state, state.data.site_xpos[:, ex.site], side))
    assert float(jnp.abs(a_side[:, 3:6]).max()) < 0.2
    qadr = int(ex.push_qadr[0])
    closing = es.replace(stage=jnp.full(2, CLOSE, jnp.int32), timer=jnp.full(2, 8, jnp.int32))
    a, es2 = act(closing, state)
    assert es2.stage.tolist() == [PULL, PULL] and bool(jnp.all(a[:, 6] == 1.0))
    # pulling: the action drives the hand out along u, gripper closed; the grip point (on the
    # handle) is where the eef is, so nothing slipped
    g = ex._geometry(es2, state.data)
    grip = g["opos"] + jnp.einsum("nij,nj->ni", g["oR"], jnp.asarray(ex.pull_grip)[g["k"]])
    at_grip = _with_eef(ex, state, grip, side)
    a, es3 = act(es2, at_grip)
    assert es3.stage.tolist() == [PULL, PULL] and float(np.asarray(a[0, :3]) @ u) > 0.5 and bool(jnp.all(a[:, 6] == 1.0))
    opened = at_grip.replace(data=at_grip.data.replace(qpos=at_grip.data.qpos.at[:, qadr].set(-0.15)))
    _, es4 = act(es3.replace(timer=jnp.full(2, 5, jnp.int32)), opened)
    assert es4.stage.tolist() == [RELEASE, RELEASE]
    # the handle left the fingers (eef 5 cm away from the grip point): release and pull again
    away = _with_eef(ex, state, grip + 0.05 * jnp.asarray(u), at_grip.data.xquat[:, ex.hand])
    _, es5 = act(es3.replace(timer=jnp.full(2, 5, jnp.int32)), away)
    assert es5.stage.tolist() == [RELEASE, RELEASE]


def test_pull_before_an_in_opens_the_drawer_just_far_enough():
    """libero_goal 3 (open the top drawer and put the bowl inside, no 'open' atom): the pull's
    threshold leaves the bowl's width plus 2 cm exposed, within the joint's range."""
    env = mjx_envs.make("libero_goal", 3, num_worlds=1, render=False)
    ex = ScriptedExpert(env, noise=0.0)
    assert [s.mode for s in ex.plan] == [PULL_OPEN, PLACE_IN_SITE] and ex.in_drawer.tolist() == [False, True]
    m = env.mj_model
    j = int(np.flatnonzero(m.jnt_qposadr == ex.push_qadr[0])[0])
    assert m.jnt_range[j][0] < float(ex.push_thr[0]) < -0.10  # opens by more than 10 cm, less than fully
    assert float(ex.pull_over[0]) < 0.01


def test_drawer_push_stages():
    """libero_10 task 3's second plan step: closed gripper leaning into the cabinet, a push toward
    the closed position, and RETREAT once the slide joint passes LIBERO's close threshold."""
    env = mjx_envs.make("libero_10", 3, num_worlds=2, render=False)
    ex = ScriptedExpert(env, noise=0.0)
    assert [s.mode for s in ex.plan] == [PLACE_IN_SITE, PUSH_CLOSE]
    state = _fake_state(env, 2)
    qadr = int(ex.push_qadr[1])
    assert float(state.data.qpos[0, qadr]) < -0.14  # the bottom drawer starts open
    es = ex.init(state, jax.random.PRNGKey(0)).replace(plan_step=jnp.ones(2, jnp.int32))
    act = jax.jit(ex.act)
    a, es1 = act(es, state)
    assert es1.stage.tolist() == [APPROACH, APPROACH] and bool(jnp.all(a[:, 6] == 1.0))  # fingers closed
    pushing = es.replace(stage=jnp.full(2, PUSH, jnp.int32))
    a, es2 = act(pushing, state)
    u = np.asarray(ex.push_u[1])  # open direction (this cabinet: -y); the push goes against it
    assert es2.stage.tolist() == [PUSH, PUSH] and float(np.asarray(a[0, :3]) @ u) < -0.3
    closed = state.replace(data=state.data.replace(qpos=state.data.qpos.at[:, qadr].set(0.002)))
    es3 = pushing.replace(timer=jnp.full(2, 5, jnp.int32))
    _, es4 = act(es3, closed)
    assert es4.stage.tolist() == [RETREAT, RETREAT]


def test_supported_and_unsupported_error():
    assert supported("libero_object", 0) and supported("libero_spatial", 0)
    assert supported("libero_10", 0)  # two pick-places into the basket
    assert supported("libero_10", 3)  # bowl into the open drawer, then push it closed
    assert supported("libero_goal", 0) and supported("libero_goal", 3)  # drawer pulls
    assert all(supported(s, t) for s in ("libero_spatial", "libero_object", "libero_goal", "libero_10")
               for t in range(10))  # libero_10 9 (the microwave) since 2026-12-18
    env = mjx_envs.make("libero_10", 9, num_worlds=1, render=False)
    # the same scene with its door closed at the start: opening a hinged door has no primitive
    env.info = dataclasses.replace(env.info, init_predicates=tuple(
        a for a in env.info.init_predicates if a[0].lower() != "open"))
    with pytest.raises(ValueError, match=r"libero_10 9 .*microwave.*not supported.*closed at the start"):
        ScriptedExpert(env)


def _success(suite, task, n=2, seed=0):
    env = mjx_envs.make(suite, task, num_worlds=n, render=False)
    policy, callback = expert_policy(ScriptedExpert(env), seed=seed)
    r = mjx_envs.env.run_episode(env, policy, rng=seed, init_ids=np.arange(n), callback=callback)
    assert not r["failed"].any()
    return r["success"].mean()


@pytest.mark.slow
def test_expert_solves_libero_object_task0():
    assert _success("libero_object", 0) >= 0.5


@pytest.mark.slow
def test_expert_solves_libero_spatial_task0():
    assert _success("libero_spatial", 0) >= 0.5


@pytest.mark.slow
def test_expert_pushes_the_drawer_closed_libero_10_task3():
    """The push step alone (plan step 1) in MJX: the open bottom drawer ends closed."""
    env = mjx_envs.make("libero_10", 3, num_worlds=2, render=False)
    ex = ScriptedExpert(env)
    act = jax.jit(ex.act)
    state, _ = env.reset(0, np.arange(2))
    es = ex.init(state, jax.random.PRNGKey(0)).replace(plan_step=jnp.ones(2, jnp.int32))
    for _ in range(120):
        a, es = act(es, state)
        state, _ = env.step(state, a)
    assert bool(jnp.all(state.data.qpos[:, int(ex.push_qadr[1])] > 0.0))


@pytest.mark.slow
def test_expert_puts_the_bowl_in_the_drawer_and_closes_it_libero_10_task3():
    """The whole task: the bowl centred in the open drawer clear of the face above it, then the push."""
    assert _success("libero_10", 3) >= 0.5


@pytest.mark.slow
def test_expert_turns_on_the_stove_libero_goal_task7():
    assert _success("libero_goal", 7) >= 0.5


@pytest.mark.slow
def test_expert_pushes_the_plate_to_the_front_of_the_stove_libero_goal_task5():
    assert _success("libero_goal", 5, n=4) >= 0.5


@pytest.mark.slow
def test_expert_opens_the_middle_drawer_libero_goal_task0():
    """The drawer pull past LIBERO's open threshold, with the plate in front of the cabinet."""
    assert _success("libero_goal", 0) >= 0.5


def test_rim_pinch_is_radial_or_turned_by_the_allowed_angle():
    """libero_goal 3, init 0, the bowl settled on the table, the top drawer closed and open: the rim
    pinch grasps 9 mm inside the rim, with the closing axis radial or turned by exactly _RIM_TURN."""
    from mjx_envs.expert import _RIM_TURN, _wrap_half

    env = mjx_envs.make("libero_goal", 3, num_worlds=1, render=False)
    ex = ScriptedExpert(env, noise=0.0)
    m = env.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = np.asarray(env.params.init_qpos[0])
    bowl = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "akita_black_bowl_1_main")
    d.qpos[m.jnt_qposadr[m.body_jntadr[bowl]] + 2] -= 0.0716  # the init states float objects ~7 cm up
    for q in (0.0, -0.15):
        d.qpos[ex.push_qadr[0]] = q
        mujoco.mj_forward(m, d)
        st = _state_of(d, 1)
        es = ex.init(st, jax.random.PRNGKey(0)).replace(plan_step=jnp.ones(1, jnp.int32))
        g = ex._geometry(es, st.data)
        gpt, yaw = ex._grasp(es, g)
        pts = np.asarray(g["pts"][0, :, :2])
        c = (pts.min(0) + pts.max(0)) / 2
        r = np.linalg.norm(pts - c, axis=1).max()
        v = np.asarray(gpt[0, :2]) - c
        assert abs(np.linalg.norm(v) - (r - 0.009)) < 1e-4
        off = float(_wrap_half(float(yaw[0]) - float(_wrap_half(np.arctan2(v[1], v[0]) - np.pi / 2))))
        assert min(abs(off), abs(abs(off) - _RIM_TURN)) < 1e-3


def _collides(m, g):
    return bool(m.geom_contype[g] or m.geom_conaffinity[g])


@pytest.fixture(scope="module")
def microwave():
    """libero_10 9 at init 0, the mugs settled on the table (the init states float them ~7 cm up):
    (env, noise-free expert, MjData)."""
    env = mjx_envs.make("libero_10", 9, num_worlds=1, render=False)
    ex = ScriptedExpert(env, noise=0.0)
    m = env.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = np.asarray(env.params.init_qpos[0])
    for mug in ("white_yellow_mug_1_main", "porcelain_mug_1_main"):
        b = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, mug)
        d.qpos[m.jnt_qposadr[m.body_jntadr[b]] + 2] -= 0.07
    mujoco.mj_forward(m, d)
    return env, ex, d


def test_microwave_insertion_grasps_the_handle_and_keeps_the_hand_out(microwave):
    """The sideways insertion (plan step 0): the grasp pinches the mug's handle across the into
    direction from above; the grip's target keeps the hand's body 4 mm in front of the microwave's
    top and front panel, as deep as that allows, and the mug held there stands inside LIBERO's
    heating region."""
    from mjx_envs.expert import _HAND_HALF_X, _HAND_HALF_Y

    env, ex, d = microwave
    m = env.mj_model
    assert [s.mode for s in ex.plan] == [PLACE_IN_SIDE, DOOR_CLOSE]
    st = _state_of(d, 1)
    es = ex.init(st, jax.random.PRNGKey(0))
    g = ex._geometry(es, st.data)
    u = np.asarray(g["u_in"][0])
    np.testing.assert_allclose(u, [0.0, 1.0, 0.0], atol=1e-3)  # the opening faces -y in this scene
    grip, yaw = (np.asarray(x[0]) for x in ex._side_grasp(es, g))
    mug = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "white_yellow_mug_1_main")
    handle = [gi for gi in range(m.ngeom) if m.geom_bodyid[gi] == mug and _collides(m, gi)]
    pts = np.concatenate([_geom_points(m, d, gi) for gi in handle])
    assert np.linalg.norm(pts - grip, axis=1).min() < 0.006  # on the mug's surface
    assert grip @ u < pts[:, :2].mean(0) @ u[:2] - 0.06  # the handle's side, away from the microwave
    closing = np.array([np.cos(yaw + np.pi / 2), np.sin(yaw + np.pi / 2), 0.0])
    assert abs(closing @ u) < 1e-3  # pinched across u_in
    # the grip's target: the hand's box in front of the microwave's upper parts, touching the margin
    gi = np.r_[np.asarray(g["grip_in"][0]), grip[2]]
    root = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "microwave_1_main")
    mp = np.concatenate([_geom_points(m, d, k) for k in range(m.ngeom) if m.geom_bodyid[k] == root
                         and _collides(m, k)])
    site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "microwave_1_heating_region")
    lat = np.array([-u[1], u[0], 0.0])
    span = (mp[:, 2] > d.site_xpos[site][2]) & (np.abs((mp - gi) @ lat) < _HAND_HALF_Y + 0.004)
    gap = (mp[span] - gi) @ u - _HAND_HALF_X
    assert gap.min() == pytest.approx(0.004, abs=1e-4)
    # the mug held by that grip: its origin inside the region, 1 cm or more past its front bound
    held = d.xpos[mug] + (gi - grip)
    lo = d.site_xpos[site] - np.abs(d.site_xmat[site].reshape(3, 3) @ m.site_size[site])
    assert held @ u > lo @ u + 0.01


def test_door_push_runs_ahead_of_the_door_along_its_arc(microwave):
    """The door push (plan step 1): the pre-push point is 4 cm outside the door's outer face; the
    target runs _DOOR_LEAD ahead of the door about the hinge, capped _DOOR_OVER past LIBERO's close
    threshold (-0.005 rad); the door counts as closed only past it."""
    from mjx_envs.expert import _DOOR_LEAD, _DOOR_OVER, PUSH

    env, ex, d0 = microwave
    m = env.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = d0.qpos
    qa = int(ex.door_qadr[1])
    for q, ahead, closed in ((-1.58, _DOOR_LEAD, False), (-0.02, 0.015 + _DOOR_OVER, False),
                             (0.0, _DOOR_OVER - 0.005, True)):
        d.qpos[qa] = q
        mujoco.mj_forward(m, d)
        st = _state_of(d, 1)
        es = ex.init(st, jax.random.PRNGKey(0)).replace(plan_step=jnp.ones(1, jnp.int32),
                                                        stage=jnp.full(1, PUSH, jnp.int32))
        g = ex._geometry(es, st.data)
        pre, push, hover, _, is_closed, n_out = (np.asarray(x[0]) for x in ex._door_push(es, g, st.data, es.stage))
        door = int(ex.obj_body[1])
        R = d.xmat[door].reshape(3, 3)
        hinge = d.xpos[door] + R @ ex.door_hinge[1]
        panel = [k for k in range(m.ngeom) if m.geom_bodyid[k] == door and _collides(m, k)]
        dp = np.concatenate([_geom_points(m, d, k) for k in panel])
        r = float(ex.door_r[1])
        at_r = np.abs((dp - hinge)[:, :2] @ (R @ ex.door_e[1])[:2] - r) < 0.02
        face = ((dp[at_r] - hinge) @ n_out).max()
        assert (pre - hinge) @ n_out - face == pytest.approx(0.052, abs=1e-3)  # 4 cm + the fingers' 1.2 cm
        contact = (pre - 0.04 * n_out - hinge)[:2]  # the fingers on the face, at the door's q
        a0, a1 = np.arctan2(contact[1], contact[0]), np.arctan2(*(push - hinge)[1::-1])
        # the door closes towards q = 0, a rotation about +z here (the hinge axis points up)
        assert float(np.mod(a1 - a0 + np.pi, 2 * np.pi) - np.pi) == pytest.approx(ahead, abs=2e-3)
        assert np.linalg.norm((push - hinge)[:2]) == pytest.approx(np.hypot(r, face + 0.012), abs=1e-3)
        assert hover[2] > dp[:, 2].max() + 0.05 and bool(is_closed) == closed


def test_microwave_insertion_moves_aside_of_a_leaning_door_before_going_on(microwave):
    """Carrying towards the opening with the door open only 76 degrees (the least of the 50 init
    states), its free end ahead of the hand: the hand first moves away from the door across the
    into direction without advancing; once _DOOR_KEEP clear of the door's side, it goes on."""
    from mjx_envs.expert import _DOOR_KEEP, _HAND_HALF_Y, TRANSPORT

    env, ex, d0 = microwave
    m = env.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = d0.qpos
    d.qpos[int(ex.door_qadr[0])] = -1.33
    mujoco.mj_forward(m, d)
    st = _state_of(d, 1)
    es = ex.init(st, jax.random.PRNGKey(0)).replace(stage=jnp.full(1, TRANSPORT, jnp.int32))
    u = np.asarray(ex._geometry(es, st.data)["u_in"][0])[:2]
    lat = np.array([-u[1], u[0]])
    door = int(ex.door_body[0])
    R = d.xmat[door].reshape(3, 3)
    h0 = (d.xpos[door] + R @ ex.door_hinge[0])[:2]
    tip = h0 + ex.door_length[0] * (R @ ex.door_e[0])[:2]
    root = int(ex.side_root[0])
    grip_in = (d.xpos[root] + d.xmat[root].reshape(3, 3) @ ex.side_pt[0])[:2]
    side = np.sign((h0 - grip_in) @ lat)  # the door's side of the way in
    eef0 = np.asarray(st.data.site_xpos[0, ex.site])
    act = jax.jit(ex.act)
    moves = {}
    for name, off in (("in its way", _HAND_HALF_Y - 0.01), ("aside", _HAND_HALF_Y + _DOOR_KEEP + 0.003)):
        eef = np.r_[tip - side * off * lat - 0.05 * u, eef0[2]]
        a, _ = act(es, _with_eef(ex, st, eef, st.data.xquat[:, ex.hand]))
        moves[name] = np.asarray(a[0, :2])
    v = moves["in its way"]
    assert -side * (v @ lat) > 0.1 and abs(v @ u) < 0.2 * abs(v @ lat)  # aside first, no advance
    assert moves["aside"] @ u > 0.1  # then on towards the opening


@pytest.mark.slow
def test_expert_puts_the_mug_in_the_microwave_and_closes_it_libero_10_task9():
    """The sideways insertion through the open door, then the door push, in MJX."""
    assert _success("libero_10", 9) >= 0.5

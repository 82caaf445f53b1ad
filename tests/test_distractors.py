"""Layout axis, added objects: distractor slots in the scene, placed per world (CPU, 32x32)."""

import numpy as np
import pytest

pytest.importorskip("mujoco")

from mjx_envs import sources  # noqa: E402

pytestmark = pytest.mark.skipif(not (sources.sources_available() and sources.libero_plus_available()),
                                reason="LIBERO sources not fetched (python -m mjx_envs.sources)")

from mjx_envs import libero_plus  # noqa: E402
from mjx_envs import perturb as P  # noqa: E402
from mjx_envs.scene import DISTRACTOR_SLOTS, PortSettings, build_scene  # noqa: E402

SUITE, TASK, N = "libero_spatial", 0, 3


@pytest.fixture(scope="module")
def scenes():
    return build_scene(SUITE, TASK), build_scene(SUITE, TASK, settings=PortSettings(distractors=True))


@pytest.fixture(scope="module")
def plus_task():
    """The first _add_ task of the base task that adds 3 objects, with its own state split."""
    p = next(p for p in libero_plus.load_tasks(SUITE, "layout") if p.base_task == TASK and len(p.added_objects) == 3)
    return p


@pytest.fixture(scope="module")
def env(scenes, plus_task):
    import mjx_envs
    from mjx_envs.tasks import get_task

    base = np.asarray(get_task(SUITE, TASK).init_states())
    row, _ = libero_plus.split_added_objects(plus_task, libero_plus.plus_init_states(plus_task)[0], base.shape[1])
    return mjx_envs.make(SUITE, TASK, num_worlds=N, image_size=32, scene=scenes[1],
                         init_states=np.concatenate([base, row[None]]))


def test_distractor_scene_keeps_libero_state_layout(scenes):
    (m0, i0), (m, info) = scenes
    assert np.array_equal(i0.qpos_from_libero, info.qpos_from_libero)
    assert np.array_equal(i0.qvel_from_libero, info.qvel_from_libero)
    assert info.init_state_len == i0.init_state_len
    assert len(info.distractors) == DISTRACTOR_SLOTS and m.nq == m0.nq + 7 * DISTRACTOR_SLOTS
    used = {o.category for o in info.objects + info.fixtures}
    cats = [o.category for o in info.distractors]
    assert len(set(cats)) == DISTRACTOR_SLOTS and not used & set(cats)
    # LIBERO's joints keep their qpos addresses: the slots come last
    assert info.qpos_from_libero.max() < m0.nq
    assert min(m.joint(o.free_joint).qposadr[0] for o in info.distractors) == m0.nq


def test_sampled_distractors_are_levelled_distinct_and_deterministic(scenes):
    t = P.Targets.from_model(*scenes[1])
    places = libero_plus.add_regions(SUITE, TASK)
    for level in P.LEVELS:
        a = P.sample(t, "layout", level, np.random.default_rng(level), suite=SUITE, task=TASK, layout="add")
        b = P.sample(t, "layout", level, np.random.default_rng(level), suite=SUITE, task=TASK, layout="add")
        assert a["values"] == b["values"]
        placed = a["values"]["distractors"]
        assert len(placed) == level and len({e["slot"] for e in placed}) == level
        for e in placed:
            assert np.min(np.hypot(places[:, 0] - e["x"], places[:, 1] - e["y"])) < 1e-9
        for i, e in enumerate(placed):
            for f in placed[:i]:
                assert np.hypot(e["x"] - f["x"], e["y"] - f["y"]) >= t.distractor_radius[e["slot"]] + \
                    t.distractor_radius[f["slot"]]
        on = a["arrays"]["distractor_on"]
        assert on.sum() == level
        np.testing.assert_array_equal(a["arrays"]["distractor_pose"][~on], t.distractor_park[~on])
        # placed upright at the table top (0.90 m here) less the stand-in's own bottom offset
        z = a["arrays"]["distractor_pose"][on, 2]
        np.testing.assert_allclose(z + t.distractor_bottom[on] - P.DROP_CLEARANCE, 0.90, atol=2e-3)
    kinds = {P.sample(t, "layout", 2, np.random.default_rng(s), suite=SUITE, task=TASK)["values"]["kind"]
             for s in range(12)}
    assert kinds == {"add", "shift"}  # mixed: both of LIBERO-Plus's layout kinds


def test_added_objects_rest_where_placed_and_change_only_that_world(env):
    import jax

    t = env.targets
    placed = P.sample(t, "layout", 3, np.random.default_rng(3), suite=SUITE, task=TASK, layout="add")
    pert = P.stack([{}, placed, {}], t)
    a = np.tile([0, 0, 0, 0, 0, 0, -1.0], (N, 1))
    runs = []
    for p in (env.nominal_perturbation(), pert):  # same key: same fixture poses per world
        s, o = env.reset(jax.random.PRNGKey(0), np.zeros(N, int), perturb=p)
        for _ in range(10):  # LIBERO's wait steps
            s, o = env.step(s, a)
        runs.append((np.asarray(s.data.qpos), np.asarray(s.data.qvel), np.asarray(o["agentview_image"]).astype(int)))
    (q0, _, img0), (q, v, img) = runs
    qa, on = env._slot_qadr, placed["arrays"]["distractor_on"]
    goal = placed["arrays"]["distractor_pose"]
    # the placed ones settle where they were put (a few mm of drop), the others stay parked
    np.testing.assert_allclose(q[1, qa[on, 0]], goal[on, 0], atol=5e-3)
    np.testing.assert_allclose(q[1, qa[on, 1]], goal[on, 1], atol=5e-3)
    np.testing.assert_allclose(q[1, qa[on, 2]], goal[on, 2] - P.DROP_CLEARANCE, atol=4e-3)
    # at rest: slow (linear velocity) and no drift over 10 more steps. (Not the angular velocity:
    # one lying on its side chatters about its line contact at up to ~0.1 rad/s either way, yet
    # its pose holds to 1e-4 over a second.)
    assert np.abs(v[1, env._slot_dadr[on]][:, :3]).max() < 0.05
    for _ in range(10):
        s, _ = env.step(s, a)
    np.testing.assert_allclose(np.asarray(s.data.qpos)[1, qa[on]], q[1, qa[on]], atol=1e-3)
    for w in (0, 2):
        np.testing.assert_allclose(q[w][qa], t.distractor_park, atol=2e-2)  # pinned after each step
    np.testing.assert_allclose(q[1, qa[~on]], t.distractor_park[~on], atol=2e-2)
    # the task's own objects and the robot do not notice them; the agentview of that world does
    libero = env.info.qpos_from_libero
    np.testing.assert_allclose(q[:, libero], q0[:, libero], atol=1e-4)
    assert np.abs(img[1] - img0[1]).mean() > 1.0
    np.testing.assert_array_equal(img[[0, 2]], img0[[0, 2]])


def test_plus_add_task_places_stand_ins_at_its_objects(env, plus_task):
    import jax

    t = env.targets
    row = libero_plus.plus_init_states(plus_task)[0]
    base_row, added = libero_plus.split_added_objects(plus_task, row, t.init_state_len)
    np.testing.assert_array_equal(np.asarray(env.params.init_qpos[env.n_init - 1])[env.info.qpos_from_libero],
                                  base_row[1:1 + len(env.info.qpos_from_libero)].astype(np.float32))
    spec = P.from_plus_task(t, plus_task, np.random.default_rng(0), added)
    placed = spec["values"]["distractors"]
    assert [e["upstream_category"] for e in placed] == [c for _, c, _ in plus_task.added_objects]
    np.testing.assert_allclose([[e["x"], e["y"]] for e in placed], added[:, :2])
    pert = P.stack([spec] * N, t)
    s, _ = env.reset(jax.random.PRNGKey(0), np.full(N, env.n_init - 1), perturb=pert)
    q = np.asarray(s.data.qpos)
    np.testing.assert_allclose(q[0, env._slot_qadr[:3, :2]], added[:, :2], atol=1e-6)
    with pytest.raises(ValueError, match="pass their poses"):
        P.from_plus_task(t, plus_task, np.random.default_rng(0))
    with pytest.raises(ValueError, match="init state of length"):
        libero_plus.split_added_objects(plus_task, row[:-1], t.init_state_len)


def test_plus_layout_tasks_of_one_scene_share_an_env(scenes, plus_task):
    """LIBERO-Plus layout episodes of two tasks of one scene in one env: each world loads its own
    task's appended init row; the fixture shifts (planned by fixture name in the task's own scene)
    and the added objects act per world as in the task's own env."""
    import mjx_envs
    from mjx_envs.tasks import get_task

    lvl = next(p for p in libero_plus.load_tasks(SUITE, "layout") if p.base_task == 1 and p.region_shift
               and not p.added_objects)
    d1 = build_scene(SUITE, 1, settings=PortSettings(distractors=True))
    base = [np.asarray(get_task(SUITE, k).init_states()) for k in (TASK, 1)]
    row0, added = libero_plus.split_added_objects(plus_task, libero_plus.plus_init_states(plus_task)[0],
                                                  base[0].shape[1])
    row1 = libero_plus.plus_init_states(lvl)[0]
    kw = dict(image_size=32, randomize_fixtures=False)
    both = mjx_envs.make(SUITE, [TASK, 1], num_worlds=2, scene=[scenes[1], d1],
                         init_states=[np.concatenate([base[0], row0[None]]), base[1]], **kw)
    own = mjx_envs.make(SUITE, 1, num_worlds=1, scene=d1, init_states=np.concatenate([base[1], row1[None]]), **kw)
    assert both.init_counts == (51, 50) and both.n_init == 50
    # task 1's appended row is not there in `both`: its init ids end at 50, task 0's at 51
    with pytest.raises(ValueError, match="task 0: 51, task 1: 50"):
        both.reset(0, [50, 50])
    both = mjx_envs.make(SUITE, [TASK, 1], num_worlds=2, scene=[scenes[1], d1],
                         init_states=[np.concatenate([base[0], row0[None]]), np.concatenate([base[1], row1[None]])],
                         **kw)
    spec0 = P.from_plus_task(P.Targets.from_model(*scenes[1]), plus_task, np.random.default_rng(0), added)
    spec1 = P.from_plus_task(own.targets, lvl, np.random.default_rng(0))
    assert spec1["values"]["fixture_shifts"] and not spec0["values"].get("fixture_shifts")
    s, o = both.reset(0, [50, 50], perturb=P.stack([spec0, spec1], both.targets))
    s1, o1 = own.reset(0, [50], perturb=P.stack([spec1], own.targets))
    q, q1 = np.asarray(s.data.qpos), np.asarray(s1.data.qpos)
    np.testing.assert_allclose(q[1], q1[0], atol=1e-6)  # task 1's own row, slots parked
    fix = [both.targets.group_body[i] for i, n in enumerate(both.targets.group_names)
           if n in spec1["values"]["fixture_shifts"]]
    np.testing.assert_allclose(np.asarray(s.data.xpos)[1][fix], np.asarray(s1.data.xpos)[0][fix], atol=1e-6)
    nominal, _ = own.reset(0, [50])
    assert np.abs(np.asarray(s1.data.xpos)[0][fix] - np.asarray(nominal.data.xpos)[0][fix]).max() > 1e-3
    # world 0: task 0's own row with the stand-ins where the upstream task adds its objects
    np.testing.assert_allclose(q[0, both._slot_qadr[:len(added), :2]], added[:, :2], atol=1e-6)
    for cam in ("agentview_image", "robot0_eye_in_hand_image"):
        assert np.abs(o[cam][1].astype(int) - o1[cam][0].astype(int)).max() <= 2, cam
    a = np.tile([0.3, -0.2, 0.1, 0, 0, 0, -1.0], (1, 1))
    for _ in range(3):
        s, _ = both.step(s, np.concatenate([a, a]))
        s1, _ = own.step(s1, a)
    np.testing.assert_allclose(np.asarray(s.data.qpos)[1], np.asarray(s1.data.qpos)[0], atol=1e-5)


def test_union_scene_with_slots_places_each_tasks_own_stand_ins():
    """A union scene with distractor slots (libero_object tasks 0 and 5): each task's LIBERO-Plus
    ``_add_`` episode, planned in its own scene with slots, places that scene's stand-ins at the
    same poses in the union env and runs as there; the slots a world does not place stay parked,
    and an episode that adds nothing runs as in the task's own scene without slots."""
    import jax

    import mjx_envs
    from mjx_envs.scene import DISTRACTOR_POOL, build_union_scene, distractor_categories
    from mjx_envs.tasks import get_task

    suite, tasks = "libero_object", (0, 5)
    m, infos = build_union_scene(suite, tasks, settings=PortSettings(distractors=True))
    cats = [distractor_categories(get_task(suite, t).problem()) for t in tasks]
    assert [tuple(o.category for o in i.distractors) for i in infos] == cats and cats[0] != cats[1]
    plus = [next(p for p in libero_plus.load_tasks(suite, "layout") if p.base_task == t and len(p.added_objects) >= 2)
            for t in tasks]
    base = [np.asarray(get_task(suite, t).init_states()) for t in tasks]
    kw = dict(image_size=32, randomize_fixtures=False)
    rows, specs, own = [], [], []
    for t, p, b in zip(tasks, plus, base):
        sc = build_scene(suite, t, settings=PortSettings(distractors=True))
        row, added = libero_plus.split_added_objects(p, libero_plus.plus_init_states(p)[0], b.shape[1])
        rows.append(np.concatenate([b, row[None]]))
        specs.append(P.from_plus_task(P.Targets.from_model(*sc), p, np.random.default_rng(0), added))
        own.append(mjx_envs.make(suite, t, num_worlds=1, scene=sc, init_states=rows[-1], **kw))
    env = mjx_envs.make(suite, list(tasks), num_worlds=3, scene=[(m, i) for i in infos], init_states=rows, **kw)
    # the env's slots: every stand-in category of its tasks once (task 0's, then task 5's others)
    assert [o.category for o in env.info.distractors] == list(cats[0]) + [c for c in cats[1] if c not in cats[0]]
    assert {o.category for o in infos[0].distractors + infos[1].distractors} < set(DISTRACTOR_POOL)
    plain = mjx_envs.make(suite, 0, num_worlds=1, **kw)  # task 0's own scene, no slots
    key, a = jax.random.PRNGKey(0), np.tile([0.3, -0.2, 0.1, 0, 0, 0, -1.0], (1, 1))
    s, o = env.reset(key, [50, 50, 0], perturb=P.stack(specs + [{}], env.targets), tasks=[0, 5, 0])
    ref = [e.reset(key, [50], perturb=P.stack([sp], e.targets)) for e, sp in zip(own, specs)]
    ref.append(plain.reset(key, [0]))
    env_cats = [x.category for x in env.info.distractors]
    for _ in range(3):
        s, o = env.step(s, np.concatenate([a, a, a]))
        ref = [e.step(st, a) for e, (st, _) in zip(own + [plain], ref)]
    q = np.asarray(s.data.qpos)
    for w, ((st, ob), e) in enumerate(zip(ref, own + [plain])):
        qr = np.asarray(st.data.qpos)[0]
        lib = e.info.qpos_from_libero  # the task's LIBERO state (robot, its objects) in either model
        np.testing.assert_allclose(q[w, infos[(0, 1, 0)[w]].qpos_from_libero], qr[lib], atol=1e-5)
        for i, o_ in enumerate(e.info.distractors[:len(plus[w].added_objects)] if w < 2 else ()):
            k = env_cats.index(o_.category)  # each placed stand-in where its own scene has it
            np.testing.assert_allclose(q[w, env._slot_qadr[k]], qr[e._slot_qadr[i]], atol=1e-5)
        for cam in ("agentview_image", "robot0_eye_in_hand_image"):
            assert np.abs(np.asarray(o[cam][w], int) - np.asarray(ob[cam][0], int)).max() <= 2, (w, cam)
    # slots a world does not place stay parked: world 2 places none, world 0 only its own
    park = np.asarray(env.targets.distractor_park)
    np.testing.assert_allclose(q[2, env._slot_qadr], park, atol=2e-2)
    mine = [env_cats.index(c) for c in cats[0][:len(plus[0].added_objects)]]
    others = [k for k in range(len(env_cats)) if k not in mine]
    np.testing.assert_allclose(q[0, env._slot_qadr[others]], park[others], atol=2e-2)

"""LIBERO-Plus perturbation axes: each changes what it should and nothing else (CPU, 32x32)."""

import numpy as np
import pytest

pytest.importorskip("mujoco")

from mjx_envs import sources  # noqa: E402

pytestmark = pytest.mark.skipif(not (sources.sources_available() and sources.libero_plus_available()),
                                reason="LIBERO sources not fetched (python -m mjx_envs.sources)")

from mjx_envs import perturb as P  # noqa: E402

N = 3


@pytest.fixture(scope="module")
def env():
    import mjx_envs

    return mjx_envs.make("libero_object", 0, num_worlds=N, image_size=32, render=True)


@pytest.fixture(scope="module")
def clean(env):
    s, o = env.reset(0, np.zeros(N, int))
    return s, {k: np.asarray(v) for k, v in o.items()}


def _reset(env, axis, values, level=3):
    t = env.targets
    items = [{}, P.params_for(t, axis, dict(values), level, np.random.default_rng(0)), {}]
    s, o = env.reset(0, np.zeros(N, int), perturb=P.stack(items, t))
    return s, {k: np.asarray(v) for k, v in o.items()}


def _diff(a, b):
    return np.abs(a.astype(np.int32) - b.astype(np.int32)).mean(axis=(1, 2, 3))


def test_nominal_is_identity(env, clean):
    s, o = env.reset(0, np.zeros(N, int), perturb=env.nominal_perturbation())
    for k in o:
        np.testing.assert_array_equal(np.asarray(o[k]), clean[1][k], err_msg=k)


@pytest.mark.parametrize("axis,values", [
    ("camera", dict(azimuth_deg=-30.0, elevation_deg=15.0, distance_scale=1.2, yaw_deg=0.0, pitch_deg=4.0)),
    ("noise", dict(noise_id=14)),
])
def test_agentview_only_axes(env, clean, axis, values):
    s, o = _reset(env, axis, values)
    d = _diff(o["agentview_image"], clean[1]["agentview_image"])
    assert d[1] > 2.0 and d[0] == 0 and d[2] == 0, d
    np.testing.assert_array_equal(o["robot0_eye_in_hand_image"], clean[1]["robot0_eye_in_hand_image"])
    np.testing.assert_array_equal(np.asarray(s.data.qpos), np.asarray(clean[0].data.qpos))
    np.testing.assert_array_equal(o["proprio"], clean[1]["proprio"])


@pytest.mark.parametrize("axis,values", [("light", dict(light_seed=3)), ("background", dict(background_seed=5))])
def test_render_only_axes(env, clean, axis, values):
    s, o = _reset(env, axis, values, level=5)
    for cam in ("agentview_image", "robot0_eye_in_hand_image"):
        d = _diff(o[cam], clean[1][cam])
        assert d[1] > 1.0 and d[0] == 0 and d[2] == 0, (cam, d)
    np.testing.assert_array_equal(np.asarray(s.data.qpos), np.asarray(clean[0].data.qpos))


def test_background_uses_bank_textures(env):
    t = env.targets
    assert len(t.bank) == 35 and set(t.mat_roles) >= {"floor", "wall"}
    p = P.params_for(t, "background", {"background_seed": 1}, 5, np.random.default_rng(0))
    assert set(p["values"]["textures"]) == set(t.mat_roles)  # level 5: every role swapped
    assert all(int(i) in t.bank.values() for i in p["arrays"]["mat_texid"])


def test_robot_init_acts_through_controller(env, clean):
    dq = np.array([0.2, -0.2, 0.1, 0.15, -0.1, 0.1, 0.05])
    s, o = _reset(env, "robot", dict(dq=dq.tolist()))
    # LIBERO-Plus: the init state's joints are restored, the robot class's init_qpos drives the controller
    np.testing.assert_array_equal(np.asarray(s.data.qpos), np.asarray(clean[0].data.qpos))
    q0 = np.asarray(s.ctrl.q0)
    np.testing.assert_allclose(q0[1] - q0[0], dq, atol=1e-6)
    np.testing.assert_allclose(q0[0], q0[2])
    s1, _ = env.step(s, np.zeros((N, 7)))
    c1, _ = env.step(clean[0], np.zeros((N, 7)))
    arm = env.ctl.idx.arm_qpos
    moved = np.abs(np.asarray(s1.data.qpos)[:, arm] - np.asarray(c1.data.qpos)[:, arm]).max(axis=1)
    assert moved[1] > 1e-3 and moved[0] == 0 and moved[2] == 0, moved


def test_layout_shifts_groups(env, clean):
    t = env.targets
    g = len(t.group_names)
    s, o = _reset(env, "layout", dict(shift_m=[0.02] * g, shift_angle=[0.3] * g), level=2)
    q, q0 = np.asarray(s.data.qpos), np.asarray(clean[0].data.qpos)
    for qadr in t.group_qadr:
        for a in qadr:
            np.testing.assert_allclose(q[1, a:a + 2] - q0[1, a:a + 2], 0.02 * np.array([np.cos(0.3), np.sin(0.3)]),
                                       atol=1e-6)
    np.testing.assert_array_equal(q[0], q0[0])


def test_sampling_deterministic_and_levelled(env):
    t = env.targets
    for axis in P.AXES:  # (this env has no distractor slots: the layout axis may only shift)
        a = P.sample(t, axis, 2, P.episode_rng(1, axis, "libero_object", 0, 4), suite="libero_object", task=0,
                     layout="shift")
        b = P.sample(t, axis, 2, P.episode_rng(1, axis, "libero_object", 0, 4), suite="libero_object", task=0,
                     layout="shift")
        assert a["values"] == b["values"], axis
    vals = [P.sample(t, "camera", 1, P.episode_rng(s, "camera", "libero_object", 0, 0), suite="libero_object",
                     task=0)["values"] for s in range(8)]
    assert len({v["plus_task"] for v in vals}) > 1  # seeds differ
    mags = {}
    for lvl in P.LEVELS:
        vs = [P.sample(t, "camera", lvl, P.episode_rng(s, "camera", "x", 0, 0), suite="libero_object", task=0)
              for s in range(12)]
        mags[lvl] = np.mean([np.hypot.reduce([v["values"][k] for k in ("azimuth_deg", "elevation_deg", "yaw_deg",
                                                                         "pitch_deg")])
                             + 60 * abs(v["values"]["distance_scale"] - 1) for v in vs])
    assert mags[1] < mags[3] < mags[5], mags
    for lvl in P.LEVELS:
        r = P.sample(t, "robot", lvl, np.random.default_rng(lvl), suite="libero_object", task=0)
        assert abs(np.linalg.norm(r["values"]["dq"]) - 0.1 * lvl) < 1e-6
        nz = P.sample(t, "noise", lvl, np.random.default_rng(lvl), suite="libero_object", task=0)
        assert (nz["values"]["severity"] + 1) // 2 == lvl
    lang = P.sample(t, "language", 3, np.random.default_rng(0), suite="libero_object", task=0)
    assert lang["values"]["instruction"] and lang["values"]["instruction"] != env.language


def test_camera_pose_geometry(env):
    t = env.targets
    p, q = P.camera_pose(t.cam_pos, t.cam_quat, azimuth_deg=90.0)
    np.testing.assert_allclose(p, [-t.cam_pos[1], t.cam_pos[0], t.cam_pos[2]], atol=1e-12)
    p, _ = P.camera_pose(t.cam_pos, t.cam_quat, distance_scale=1.5)
    np.testing.assert_allclose(np.linalg.norm(p - P.CAMERA_PIVOT), 1.5 * np.linalg.norm(t.cam_pos - P.CAMERA_PIVOT))
    p, _ = P.camera_pose(t.cam_pos, t.cam_quat, elevation_deg=15.0)
    assert p[2] > t.cam_pos[2]
    np.testing.assert_allclose(np.linalg.norm(p - P.CAMERA_PIVOT), np.linalg.norm(t.cam_pos - P.CAMERA_PIVOT))
    p, q = P.camera_pose(t.cam_pos, t.cam_quat, yaw_deg=6.0, pitch_deg=-4.0)
    np.testing.assert_allclose(p, t.cam_pos)
    assert np.abs(q - t.cam_quat).max() > 1e-3


def test_bad_inputs(env):
    t = env.targets
    with pytest.raises(ValueError, match="axis"):
        P.sample(t, "weather", 1, np.random.default_rng(0), suite="libero_object", task=0)
    with pytest.raises(ValueError, match="level"):
        P.sample(t, "camera", 6, np.random.default_rng(0), suite="libero_object", task=0)
    for kind in ("mixed", "add"):  # added objects need a scene with distractor slots
        with pytest.raises(ValueError, match="distractor slots"):
            P.sample(t, "layout", 2, np.random.default_rng(0), suite="libero_object", task=0, layout=kind)
    with pytest.raises(ValueError, match="layout must be one of"):
        P.sample(t, "layout", 2, np.random.default_rng(0), suite="libero_object", task=0, layout="swap")
    bad = P.nominal(t, N + 1)
    with pytest.raises(ValueError, match="shape"):
        env.reset(0, np.zeros(N, int), perturb=bad)
    with pytest.raises(KeyError, match="unknown perturbation field"):
        P.stack([{"arrays": {"fog": 1}}], t)


def test_camera_pose_matches_libero_plus_construction():
    """Independent reference with scipy, following LIBERO-Plus's _setup_camera (kitchen agentview):
    elevation about the y-parallel axis through (0, 0, 0.8) by -V, azimuth about world z, distance
    scale from the pivot, then in-place world-z (R) and world-y (-P) rotations of the orientation;
    LIBERO-Plus rounds every stage to 4 decimals (hence the tolerance)."""
    from scipy.spatial.transform import Rotation as R

    pos0 = np.array([0.6586131746834771, 0.0, 1.6103500240372423])
    quat0 = np.array([0.6380177736282349, 0.3048497438430786, 0.30484986305236816, 0.6380177736282349])
    piv = np.array([0.0, 0.0, 0.8])

    def ref(h, v, s, r, p):
        rot = R.from_quat(quat0[[1, 2, 3, 0]])
        pos = pos0.copy()
        if v:
            ry = R.from_rotvec(np.radians(-v) * np.array([0, 1, 0]))
            pos, rot = ry.apply(pos - piv) + piv, ry * rot
        rz = R.from_euler("z", h, degrees=True)
        pos, rot = rz.apply(pos), rz * rot
        pos = piv + (pos - piv) * s
        if r:
            rot = R.from_euler("z", r, degrees=True) * rot
        if p:
            rot = R.from_rotvec(np.radians(-p) * np.array([0, 1, 0])) * rot
        q = rot.as_quat()
        return pos, np.array([q[3], q[0], q[1], q[2]])

    for h, v, s, r, p in [(-59, 15, 1.0, 0, 0), (30, 0, 1.0, 0, 0), (0, 0, 1.6, 0, 0), (0, 0, 1.0, 6, -4),
                          (45, 15, 1.2, -2, 8)]:
        pe, qe = ref(h, v, s, r, p)
        po, qo = P.camera_pose(pos0, quat0, azimuth_deg=h, elevation_deg=v, distance_scale=s, yaw_deg=r, pitch_deg=p)
        np.testing.assert_allclose(po, pe, atol=1e-9)
        assert min(np.abs(qo - qe).max(), np.abs(qo + qe).max()) < 1e-9

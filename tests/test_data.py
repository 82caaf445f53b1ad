"""forewam_jax.data: LIBERO-layout HDF5 files, clips, statistics, caches, loader (CPU, tiny preset)."""

import json
import shutil

import h5py
import numpy as np
import pytest

from forewam_jax.config import get_config
from forewam_jax.data import (ClipSpec, DemoLoader, build_latent_cache, build_text_cache, clip_indices,
                              compute_stats, extract_clip, load_stats, load_text_cache, normalize,
                              open_latent_cache, read_dataset, save_stats, unnormalize, valid_starts, write_demos)

CFG = get_config("tiny")  # 32x32 views, horizon 8, VAE temporal ratio 4, 9 video frames


def make_demo(T: int, size: int = 32, offset: int = 0, proprio: bool = True) -> dict:
    """Every array encodes its time index t (+ offset) so alignment can be checked."""
    t = np.arange(T, dtype=np.float64) + offset
    img = np.broadcast_to(((t + np.arange(T) * 0) % 251).astype(np.uint8)[:, None, None, None], (T, size, size, 3)).copy()
    img[:, 0, 0, 0] = np.arange(T) % 256  # exact time marker even when offset wraps
    obs = {
        "agentview_rgb": img,
        "eye_in_hand_rgb": (255 - img).astype(np.uint8),
        "ee_pos": np.stack([t, t + 0.1, t + 0.2], 1),
        "ee_ori": np.stack([t + 0.3, t + 0.4, t + 0.5], 1),
        "gripper_states": np.stack([t + 0.6, t + 0.7], 1),
        "joint_states": np.tile(t[:, None], (1, 7)),
    }
    obs["ee_states"] = np.concatenate([obs["ee_pos"], obs["ee_ori"]], 1)
    if proprio:
        obs["proprio"] = np.concatenate([obs["ee_pos"], obs["ee_ori"], obs["gripper_states"]], 1).astype(np.float32)
    actions = t[:, None] + np.arange(7)[None] / 10.0
    return {"actions": actions, "obs": obs, "states": np.tile(t[:, None], (1, 5)),
            "robot_states": np.tile(t[:, None], (1, 9)), "attrs": {"init_id": offset, "seed": 3, "meta": {"a": [1, 2]}}}


def write_task(path, lengths, language="pick up the thing", size=32):
    demos = [make_demo(T, size, offset=100 * i) for i, T in enumerate(lengths)]
    write_demos(path, demos, language=language, problem_info={"problem_name": "libero_tabletop_manipulation"},
                env_args={"env_name": "x"}, bddl_file=f"{language.replace(' ', '_')}.bddl",
                attrs={"suite": "libero_object", "task_id": 0})
    return demos


# ------------------------------------------------------------------------------------------------ hdf5


def test_hdf5_round_trip_exact(tmp_path):
    p = tmp_path / "t_demo.hdf5"
    demos = write_task(p, [7, 12])
    assert not list(tmp_path.glob("*.tmp-*"))
    ds = read_dataset(p)
    assert len(ds) == 2 and ds.lengths.tolist() == [7, 12]
    assert ds.language == "pick up the thing"
    assert ds.problem_info["problem_name"] == "libero_tabletop_manipulation"
    assert ds.env_args == {"env_name": "x"} and ds.bddl_file == "pick_up_the_thing.bddl"
    assert ds.attrs["suite"] == "libero_object" and ds.attrs["task_id"] == 0 and ds.attrs["num_demos"] == 2
    for d, ref in zip(ds, demos):
        a = d.actions()
        assert a.dtype == ref["actions"].dtype and np.array_equal(a, ref["actions"])
        assert np.array_equal(d.states(), ref["states"]) and np.array_equal(d.obs("joint_states"), ref["obs"]["joint_states"])
        for k, v in ref["obs"].items():
            got = d.obs(k)
            assert got.dtype == v.dtype and np.array_equal(got, v), k
        assert d.attrs["init_id"] == ref["attrs"]["init_id"] and d.attrs["meta"] == {"a": [1, 2]}
        assert d.attrs["num_samples"] == len(a)
        assert d.dones()[-1] == 1 and d.dones()[:-1].sum() == 0
        idx = [3, 0, 3, 6]
        assert np.array_equal(d.obs("agentview_rgb", idx), ref["obs"]["agentview_rgb"][idx])
    ds.close()


def test_real_libero_layout_loads(tmp_path):
    """A file as LIBERO ships it: JSON attrs, no proprio, 128x128 images, float64 actions."""
    p = tmp_path / "pick_up_the_alphabet_soup_and_place_it_in_the_basket_demo.hdf5"
    T = 6
    rng = np.random.default_rng(0)
    with h5py.File(p, "w") as f:
        g = f.create_group("data")
        g.attrs["env_args"] = json.dumps({"type": 1, "env_name": "Libero_Tabletop_Manipulation"})
        g.attrs["problem_info"] = json.dumps({"problem_name": "libero_tabletop_manipulation", "domain_name": "robosuite",
                                              "language_instruction": "pick up the alphabet soup and place it in the basket"})
        g.attrs["bddl_file_name"] = "libero/bddl_files/libero_object/pick_up_the_alphabet_soup_and_place_it_in_the_basket.bddl"
        g.attrs["macros_image_convention"] = "opengl"
        for i in range(2):
            dg = g.create_group(f"demo_{i}")
            dg.attrs["num_samples"] = T
            dg.attrs["init_state"] = rng.normal(size=10)
            dg.create_dataset("actions", data=rng.uniform(-1, 1, (T, 7)))
            dg.create_dataset("states", data=rng.normal(size=(T, 10)))
            dg.create_dataset("robot_states", data=rng.normal(size=(T, 9)))
            dg.create_dataset("rewards", data=np.eye(T, dtype=np.uint8)[-1])
            dg.create_dataset("dones", data=np.eye(T, dtype=np.uint8)[-1])
            og = dg.create_group("obs")
            for k in ("agentview_rgb", "eye_in_hand_rgb"):
                og.create_dataset(k, data=rng.integers(0, 256, (T, 128, 128, 3), dtype=np.uint8))
            ee = rng.normal(size=(T, 6))
            og.create_dataset("ee_pos", data=ee[:, :3])
            og.create_dataset("ee_ori", data=ee[:, 3:])
            og.create_dataset("ee_states", data=ee)
            og.create_dataset("gripper_states", data=rng.normal(size=(T, 2)))
            og.create_dataset("joint_states", data=rng.normal(size=(T, 7)))
    ds = read_dataset(p)
    assert ds.language == "pick up the alphabet soup and place it in the basket"
    with h5py.File(p, "r") as f:
        o = f["data/demo_1/obs"]
        want = np.concatenate([o["ee_pos"][()], o["ee_ori"][()], o["gripper_states"][()]], 1).astype(np.float32)
        img = o["agentview_rgb"][()]
    assert np.array_equal(ds[1].proprio(), want) and ds[1].proprio().shape == (T, 8)
    assert ds[1].images([2]).shape == (1, 2, 128, 128, 3) and np.array_equal(ds[1].images([2])[0, 0], img[2])
    ds.close()
    # instruction falls back to the file name when problem_info lacks it (LIBERO's filename rule)
    with h5py.File(p, "a") as f:
        f["data"].attrs["problem_info"] = json.dumps({"problem_name": "x"})
    assert read_dataset(p).language == "pick up the alphabet soup and place it in the basket"


def test_corrupt_truncated_missing_key_errors(tmp_path):
    p = tmp_path / "good_demo.hdf5"
    write_task(p, [9, 9], size=16)
    data = p.read_bytes()
    trunc = tmp_path / "trunc_demo.hdf5"
    trunc.write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match="trunc_demo.hdf5"):
        ds = read_dataset(trunc)
        for d in ds:  # if the header survived, reading the data must fail with the path
            d.obs("agentview_rgb")
    junk = tmp_path / "junk_demo.hdf5"
    junk.write_bytes(b"not an hdf5 file at all" * 10)
    with pytest.raises(ValueError, match="junk_demo.hdf5"):
        read_dataset(junk)
    bad = tmp_path / "noact_demo.hdf5"
    shutil.copy(p, bad)
    with h5py.File(bad, "a") as f:
        del f["data/demo_1/actions"]
    with pytest.raises(ValueError, match=r"noact_demo.hdf5.*demo_1.*'actions'"):
        read_dataset(bad)
    shp = tmp_path / "shape_demo.hdf5"
    shutil.copy(p, shp)
    with h5py.File(shp, "a") as f:
        del f["data/demo_0/obs/gripper_states"]
        f["data/demo_0/obs"].create_dataset("gripper_states", data=np.zeros((4, 2)))
    with pytest.raises(ValueError, match=r"shape_demo.hdf5.*obs/gripper_states"):
        read_dataset(shp)
    with pytest.raises(ValueError, match="missing_demo.hdf5"):
        read_dataset(tmp_path / "missing_demo.hdf5")


# ------------------------------------------------------------------------------------------------ clips


def test_clip_alignment(tmp_path):
    p = tmp_path / "a_demo.hdf5"
    T = 40
    write_task(p, [T])
    d = read_dataset(p)[0]
    spec = ClipSpec.from_config(CFG)
    assert (spec.horizon, spec.stride, spec.num_frames, spec.span) == (CFG.horizon, 4, 9, 32)
    assert valid_starts(T, spec).tolist() == list(range(T))
    assert valid_starts(T, spec, min_remaining=spec.horizon, start_stride=3).max() <= T - spec.horizon
    for t in (0, 5, T - 33, T - 10, T - 1):
        c = extract_clip(d, t, spec)
        want_a = np.minimum(t + np.arange(spec.horizon), T - 1)
        assert np.array_equal(c["actions"][:, 0], want_a) and np.allclose(c["actions"][:, 3] - want_a, 0.3)
        assert np.array_equal(c["action_pad"], t + np.arange(spec.horizon) > T - 1)
        assert np.allclose(c["proprio"], [t, t + .1, t + .2, t + .3, t + .4, t + .5, t + .6, t + .7])
        want_f = np.minimum(t + 4 * np.arange(9), T - 1)
        assert c["frames"].shape == (9, 2, 32, 32, 3)
        assert np.array_equal(c["frames"][:, 0, 0, 0, 0], want_f)  # agentview time marker
        assert np.array_equal(c["frames"][:, 1, 5, 5, 0], 255 - want_f)  # eye-in-hand is view 1
        assert c["frame_t32"][0, 0, 0, 0] == min(t + 32, T - 1)
    ai, pad, fi, t32 = clip_indices(T, 2, spec)
    assert fi[0] == 2 and fi[-1] == 34 and t32 == 34 and not pad.any()


def test_normalisation_round_trip(tmp_path):
    write_task(tmp_path / "a_demo.hdf5", [10, 20])
    write_task(tmp_path / "b_demo.hdf5", [15], language="open the drawer")
    path = save_stats(tmp_path)
    assert path.name == "norm_stats.json"
    st = load_stats(tmp_path)
    assert st["num_steps"] == 45 and st["num_demos"] == 3 and st == compute_stats(tmp_path)
    acts = np.concatenate([d.actions() for f in sorted(tmp_path.glob("*.hdf5")) for d in read_dataset(f)])
    for mode in ("mean_std", "quantile"):
        n = normalize(acts, st, "actions", mode)
        assert np.allclose(unnormalize(n, st, "actions", mode), acts, atol=1e-4)
    n = normalize(acts, st, "actions")
    assert np.allclose(n.mean(0), 0, atol=1e-5) and np.allclose(n.std(0), 1, atol=1e-4)
    q = normalize(acts, st, "actions", "quantile")
    assert np.allclose(np.quantile(q, [0.01, 0.99], axis=0), [[-1] * 7, [1] * 7], atol=1e-4)


# ------------------------------------------------------------------------------------------------ caches + loader


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    import jax

    from forewam_jax.text import TextEncoder
    from forewam_jax.vae import init_vae_params

    root = tmp_path_factory.mktemp("data")
    write_task(root / "task_a_demo.hdf5", [10, 14], language="put the bowl on the plate")
    write_task(root / "task_b_demo.hdf5", [12], language="open the top drawer", size=64)  # resized to 32
    save_stats(root)
    vae = init_vae_params(CFG.vae, jax.random.key(0))
    cache = build_latent_cache(root, root / "cache", CFG, vae, start_stride=2, dtype="float32", batch_size=4,
                               progress=False)
    text = build_text_cache(root, root / "text.safetensors", TextEncoder.fallback(CFG.video.text_dim))
    return {"root": root, "vae": vae, "cache": cache, "text": text}


def test_latent_cache_equals_recompute(built):
    from forewam_jax.data.cache import make_clip_encoder, resize_views

    cache, root = built["cache"], built["root"]
    lh, lw = CFG.latent_hw
    spec = ClipSpec.from_config(CFG)
    enc = make_clip_encoder(CFG, built["vae"], batch_size=4)  # same compiled program as the build
    for name, di in (("task_a_demo", 1), ("task_b_demo", 0)):
        d = read_dataset(root / f"{name}.hdf5")[di]
        n = len(valid_starts(d.length, spec, start_stride=2))
        rows = [0, n - 1]
        z, z32 = cache.read(name, di, rows)
        assert z.shape == (2, CFG.num_latent_frames, lh, lw, 16) and z32.shape == (2, lh, lw, 16)
        clips = [extract_clip(d, r * 2, spec) for r in rows]
        fr = resize_views(np.stack([c["frames"] for c in clips]), CFG.image_size)
        t32 = resize_views(np.stack([c["frame_t32"] for c in clips]), CFG.image_size)
        rz, rz32 = enc(fr, t32)
        np.testing.assert_allclose(z, rz, atol=1e-5, rtol=1e-5)
        np.testing.assert_allclose(z32, rz32, atol=1e-5, rtol=1e-5)
    # a rebuild with the same key reuses everything (resumable) and gives the same arrays
    again = build_latent_cache(root, root / "cache", CFG, built["vae"], start_stride=2, dtype="float32",
                               progress=False)
    assert np.array_equal(again.read("task_a_demo", 0, [1])[0], cache.read("task_a_demo", 0, [1])[0])


def test_latent_cache_rejects_other_preset_and_vae(built):
    import jax

    from forewam_jax.vae import init_vae_params

    d = built["root"] / "cache"
    open_latent_cache(d, CFG, built["vae"])  # fine
    with pytest.raises(ValueError, match=r"preset 'tiny'.*'small'"):
        open_latent_cache(d, get_config("small"))
    with pytest.raises(ValueError, match="horizon|image_size"):
        open_latent_cache(d, CFG.replace(image_size=(64, 64)))
    with pytest.raises(ValueError, match="other VAE weights"):
        open_latent_cache(d, CFG, init_vae_params(CFG.vae, jax.random.key(1)))
    with pytest.raises(ValueError, match="text_dim|needs"):
        load_text_cache(built["text"], get_config("small"))


def _loader(built, **kw):
    kw.setdefault("batch_size", 3)
    return DemoLoader(CFG, built["root"], latent_cache=built["root"] / "cache", text_cache=built["text"], **kw)


def test_loader_batches_match_sources(built):
    ld = _loader(built, seed=0)
    # starts: ceil(10/2) + ceil(14/2) + ceil(12/2) = 5 + 7 + 6
    assert ld.num_examples == 18 and ld.steps_per_epoch == 6
    b = next(ld)
    lh, lw = CFG.latent_hw
    assert b["z"].shape == (3, 3, lh, lw, 16) and b["z_t32"].shape == (3, lh, lw, 16)
    assert b["actions"].shape == (3, CFG.horizon, 7) and b["proprio"].shape == (3, 8)
    assert b["text_context"].shape[0] == 3 and b["text_context"].shape[2] == CFG.video.text_dim
    ctx = load_text_cache(built["text"])
    st = load_stats(built["root"])
    for i, eid in enumerate(b["example_id"]):
        fi, di, r = ld.table[eid]
        ds = ld.datasets[fi]
        c = extract_clip(ds[di], int(r) * 2, ClipSpec.from_config(CFG), images=False)
        assert np.allclose(b["actions"][i], normalize(c["actions"], st, "actions"), atol=1e-5)
        assert np.allclose(b["proprio"][i], normalize(c["proprio"], st, "proprio"), atol=1e-5)
        assert np.array_equal(b["action_pad"][i], c["action_pad"])
        c_ctx = ctx[ds.language][: CFG.video.text_len]  # cut to the preset's text_len
        assert np.allclose(b["text_context"][i, : len(c_ctx)], c_ctx) and not b["text_context"][i, len(c_ctx):].any()
        z, z32 = built["cache"].read(ds.path.stem, di, [r])
        assert np.array_equal(b["z"][i], z[0]) and np.array_equal(b["z_t32"][i], z32[0])
    ld.close()


def test_loader_deterministic_shuffled_resumable(built):
    a, a2, c = _loader(built, seed=0), _loader(built, seed=0), _loader(built, seed=1)
    ids = [next(a)["example_id"] for _ in range(14)]  # > 2 epochs
    ids2 = [next(a2)["example_id"] for _ in range(14)]
    idsc = [next(c)["example_id"] for _ in range(6)]
    assert all(np.array_equal(x, y) for x, y in zip(ids, ids2))
    assert not all(np.array_equal(x, y) for x, y in zip(ids[:6], idsc))
    ep0, ep1 = np.concatenate(ids[:6]), np.concatenate(ids[6:12])
    assert sorted(ep0.tolist()) == list(range(18)) and not np.array_equal(ep0, ep1)  # per-epoch permutation
    # resume mid-epoch and across the epoch boundary
    for k in (4, 6, 7):
        r = _loader(built, seed=0)
        next(r)  # the prefetch thread is running ahead; restore must discard it
        r.restore(json.loads(json.dumps({**a.state(), "index": k})))
        got = [next(r)["example_id"] for _ in range(3)]
        assert all(np.array_equal(x, y) for x, y in zip(got, ids[k:k + 3])), k
        r.close()
    st = a.state()
    assert st["index"] == 14 and st["epoch"] == 2 and st["step_in_epoch"] == 2
    with pytest.raises(ValueError, match="seed"):
        c.restore(st)
    for x in (a, a2, c):
        x.close()


def test_loader_process_shards_disjoint_and_cover(built):
    for count in (2, 3):
        shards = [_loader(built, seed=5, batch_size=3, process_index=p, process_count=count) for p in range(count)]
        for epoch in range(2):
            per = [np.concatenate([next(s)["example_id"] for _ in range(s.steps_per_epoch)]) for s in shards]
            allids = np.concatenate(per)
            assert len(set(allids.tolist())) == len(allids)  # disjoint
            assert len(allids) == 18 - 18 % (count * 3) and set(allids.tolist()) <= set(range(18))
            if 18 % (count * 3) == 0:
                assert sorted(allids.tolist()) == list(range(18))  # cover the epoch
        for s in shards:
            s.close()


@pytest.mark.slow  # ~75 s on a CPU: compiles the tiny train step
def test_loader_feeds_training_loop(built):
    """Two train steps of the tiny model on loader batches (the loop's data_iter contract)."""
    from forewam_jax.train.loop import train
    from forewam_jax.train.losses import train_preset

    ld = _loader(built, seed=0, batch_size=2)
    tc = train_preset("fkv_only")  # lambda_la = 0: no teacher needed
    state, hist = train(CFG, ld, 1, None, train_config=tc, log_every=0, print_fn=lambda *a: None,
                        batch_keys=("z", "text_context", "proprio", "actions"))
    assert len(hist) == 1 and np.isfinite(hist[0]["loss"]) and ld.state()["index"] == 1
    ld.close()


def test_lerobot_folder_converts(tmp_path):
    pa = pytest.importorskip("pyarrow")
    import cv2
    import pyarrow.parquet as pq

    from forewam_jax.data.lerobot import convert_lerobot

    root = tmp_path / "lr"
    (root / "meta").mkdir(parents=True)
    feats = {"image": {"dtype": "image", "shape": [16, 16, 3]}, "wrist_image": {"dtype": "image", "shape": [16, 16, 3]},
             "state": {"dtype": "float32", "shape": [8]}, "actions": {"dtype": "float32", "shape": [7]}}
    (root / "meta" / "info.json").write_text(json.dumps({
        "codebase_version": "v2.0", "fps": 10, "chunks_size": 1000, "features": feats,
        "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"}))
    (root / "meta" / "tasks.jsonl").write_text('{"task_index": 0, "task": "put the bowl on the plate"}\n'
                                               '{"task_index": 1, "task": "open the drawer"}\n')
    (root / "meta" / "episodes.jsonl").write_text("".join(json.dumps({"episode_index": e, "length": 5}) + "\n"
                                                          for e in range(3)))
    rng = np.random.default_rng(0)
    ref = {}
    for e in range(3):
        T = 5
        imgs = rng.integers(0, 256, (2, T, 16, 16, 3), dtype=np.uint8)
        enc = [[{"bytes": cv2.imencode(".png", im[..., ::-1])[1].tobytes(), "path": None} for im in v] for v in imgs]
        st, ac = rng.normal(size=(T, 8)).astype(np.float32), rng.uniform(-1, 1, (T, 7)).astype(np.float32)
        ref[e] = (imgs, st, ac)
        p = root / "data" / "chunk-000" / f"episode_{e:06d}.parquet"
        p.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.table({"image": enc[0], "wrist_image": enc[1], "state": list(st), "actions": list(ac),
                                 "task_index": [e % 2] * T, "episode_index": [e] * T}), p)
    files = convert_lerobot(root, tmp_path / "out")
    assert sorted(f.name for f in files) == ["open_the_drawer_demo.hdf5", "put_the_bowl_on_the_plate_demo.hdf5"]
    ds = read_dataset(tmp_path / "out" / "put_the_bowl_on_the_plate_demo.hdf5")
    assert ds.language == "put the bowl on the plate" and len(ds) == 2
    imgs, st, ac = ref[2]
    d = ds[1]
    assert np.array_equal(d.proprio(), st) and np.array_equal(d.actions(), ac)
    assert np.array_equal(d.obs("agentview_rgb"), imgs[0][:, ::-1, ::-1])  # back to robosuite orientation
    assert np.array_equal(d.obs("eye_in_hand_rgb"), imgs[1][:, ::-1, ::-1])


def _lerobot_v3(root, *, lengths=(4, 3, 5), tasks=("open the drawer", "close the drawer", "open the drawer")):
    """A LeRobot v3.0 folder in LeRobot's LIBERO naming: agentview 'observation.images.image' as PNG in the
    parquet, wrist 'observation.images.image2' as one mp4 holding every episode; episodes 0 and 1 in data
    file 0 (rows shuffled), episode 2 in data file 1. Returns per episode (agentview, wrist level, state, action)."""
    pa = pytest.importorskip("pyarrow")
    import cv2
    import pyarrow.parquet as pq

    (root / "meta" / "episodes" / "chunk-000").mkdir(parents=True)
    feats = {"observation.images.image": {"dtype": "image", "shape": [3, 16, 16]},
             "observation.images.image2": {"dtype": "video", "shape": [16, 16, 3]},
             "observation.state": {"dtype": "float32", "shape": [8]}, "action": {"dtype": "float32", "shape": [7]}}
    (root / "meta" / "info.json").write_text(json.dumps({
        "codebase_version": "v3.0", "fps": 10, "chunks_size": 1000, "features": feats,
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"}))
    names = sorted(set(tasks))
    pq.write_table(pa.table({"task_index": list(range(len(names))), "task": names}), root / "meta" / "tasks.parquet")
    rng = np.random.default_rng(1)
    vid = root / "videos" / "observation.images.image2" / "chunk-000" / "file-000.mp4"
    vid.parent.mkdir(parents=True)
    w = cv2.VideoWriter(str(vid), cv2.VideoWriter_fourcc(*"mp4v"), 10, (16, 16))
    ref, rows, frame, meta = {}, {0: [], 1: []}, 0, []
    for e, (n, task) in enumerate(zip(lengths, tasks)):
        agent = rng.integers(0, 256, (n, 16, 16, 3), dtype=np.uint8)
        st, ac = rng.normal(size=(n, 8)).astype(np.float32), rng.uniform(-1, 1, (n, 7)).astype(np.float32)
        level = 20 * (frame + np.arange(n))  # one grey level per video frame: alignment survives mp4 compression
        for v in level:
            w.write(np.full((16, 16, 3), v, np.uint8))
        ref[e] = (agent, level, st, ac)
        f = 0 if e < 2 else 1
        rows[f] += [{"observation.images.image": {"bytes": cv2.imencode(".png", agent[j][..., ::-1])[1].tobytes(),
                                                  "path": None},
                     "observation.state": st[j], "action": ac[j], "episode_index": e, "frame_index": j,
                     "task_index": names.index(task)} for j in range(n)]
        meta.append({"episode_index": e, "tasks": [task], "length": n, "data/chunk_index": 0, "data/file_index": f,
                     "videos/observation.images.image2/chunk_index": 0,
                     "videos/observation.images.image2/file_index": 0,
                     "videos/observation.images.image2/from_timestamp": frame / 10,
                     "videos/observation.images.image2/to_timestamp": (frame + n) / 10,
                     "stats/action/mean": list(ac.mean(0))})
        frame += n
    w.release()
    for f, r in rows.items():
        r = [r[i] for i in rng.permutation(len(r))]  # frame_index, not row order, orders an episode
        p = root / "data" / "chunk-000" / f"file-{f:03d}.parquet"
        p.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.table({k: [x[k] for x in r] for k in r[0]}), p)
    pq.write_table(pa.table({k: [m[k] for m in meta] for k in meta[0]}),
                   root / "meta" / "episodes" / "chunk-000" / "file-000.parquet")
    return ref


def test_lerobot_v3_packed_episodes_convert(tmp_path):
    from forewam_jax.data.__main__ import main
    from forewam_jax.data.lerobot import LeRobotFolder

    ref = _lerobot_v3(tmp_path / "lr")
    folder = LeRobotFolder(tmp_path / "lr")
    assert folder.layout == "v3" and folder.agentview_key == "observation.images.image"
    assert folder.wrist_key == "observation.images.image2" and [e.index for e in folder.episodes] == [0, 1, 2]
    assert main(["convert-lerobot", str(tmp_path / "lr"), "--out", str(tmp_path / "out")]) == 0
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["close_the_drawer_demo.hdf5",
                                                                     "open_the_drawer_demo.hdf5"]
    ds = read_dataset(tmp_path / "out" / "open_the_drawer_demo.hdf5")
    assert ds.language == "open the drawer" and [d.attrs["episode_index"] for d in ds] == [0, 2]
    for d, e in zip(ds, (0, 2)):
        agent, level, st, ac = ref[e]
        assert np.array_equal(d.actions(), ac) and np.array_equal(d.proprio(), st)
        assert np.array_equal(d.obs("agentview_rgb"), agent[:, ::-1, ::-1])
        wrist = d.obs("eye_in_hand_rgb").reshape(len(level), -1).mean(1)
        assert np.all(np.abs(wrist - level) < 8), (e, wrist, level)  # the episode's own frames of the shared mp4
    assert len(read_dataset(tmp_path / "out" / "close_the_drawer_demo.hdf5")) == 1


def test_lerobot_convert_resumes_and_loses_nothing(tmp_path):
    from forewam_jax.data.lerobot import convert_lerobot

    _lerobot_v3(tmp_path / "lr")
    bad = tmp_path / "lr" / "data" / "chunk-000" / "file-001.parquet"  # episode 2: the last of "open the drawer"
    good = bad.read_bytes()
    bad.write_bytes(good[: len(good) // 2])
    with pytest.raises(ValueError, match="file-001.parquet"):
        convert_lerobot(tmp_path / "lr", tmp_path / "out")
    # the task finished before the error is written; the one in flight leaves nothing behind
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["close_the_drawer_demo.hdf5"]
    before = (tmp_path / "out" / "close_the_drawer_demo.hdf5").stat().st_mtime_ns
    bad.write_bytes(good)
    files = convert_lerobot(tmp_path / "lr", tmp_path / "out")
    assert sorted(p.name for p in files) == ["close_the_drawer_demo.hdf5", "open_the_drawer_demo.hdf5"]
    assert (tmp_path / "out" / "close_the_drawer_demo.hdf5").stat().st_mtime_ns == before  # skipped, not redone
    assert len(read_dataset(tmp_path / "out" / "open_the_drawer_demo.hdf5")) == 2


def test_lerobot_view_and_metadata_errors(tmp_path):
    from forewam_jax.data.lerobot import LeRobotFolder

    _lerobot_v3(tmp_path / "lr")
    with pytest.raises(ValueError, match="wrist_key 'cam' is not an image/video feature"):
        LeRobotFolder(tmp_path / "lr", wrist_key="cam")
    f = LeRobotFolder(tmp_path / "lr", agentview_key="observation.images.image2", wrist_key="observation.images.image")
    assert (f.agentview_key, f.wrist_key) == ("observation.images.image2", "observation.images.image")
    info = json.loads((tmp_path / "lr" / "meta" / "info.json").read_text())
    info["features"]["observation.images.cam"] = info["features"].pop("observation.images.image2")
    (tmp_path / "lr" / "meta" / "info.json").write_text(json.dumps(info))
    with pytest.raises(ValueError, match="--wrist-key"):
        LeRobotFolder(tmp_path / "lr")
    with pytest.raises(ValueError, match="not a LeRobot dataset folder"):
        LeRobotFolder(tmp_path)


# ------------------------------------------------------------------------------------------------ generate


@pytest.mark.slow
def test_generate_cli_libero_object_task0(tmp_path):
    from mjx_envs.expert import supported

    if not supported("libero_object", 0):
        pytest.skip("scripted expert does not support libero_object task 0")
    from forewam_jax.data.__main__ import main

    rc = main(["generate", "--suite", "libero_object", "--tasks", "0", "--episodes-per-task", "2", "--num-worlds", "2",
               "--image-size", "32", "--out", str(tmp_path), "--no-progress"])
    files = list((tmp_path / "libero_object").glob("*_demo.hdf5"))
    assert rc == 0 and len(files) == 1
    ds = read_dataset(files[0])
    assert len(ds) == 2 and ds.language and ds.attrs["suite"] == "libero_object"
    for d in ds:
        assert d.obs("agentview_rgb").shape == (d.length, 32, 32, 3) and d.proprio().shape == (d.length, 8)
        assert np.abs(d.actions()).max() <= 1 and d.dones()[-1] == 1 and d.attrs["num_wait_steps"] == 10
    # resumable: a second run skips the existing file
    assert main(["generate", "--suite", "libero_object", "--tasks", "0", "--episodes-per-task", "2", "--num-worlds",
                 "2", "--image-size", "32", "--out", str(tmp_path), "--no-progress"]) == 0

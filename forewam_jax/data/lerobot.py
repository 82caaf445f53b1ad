"""LeRobot-format LIBERO datasets (parquet + images/videos) -> our LIBERO-layout HDF5 files.

    convert_lerobot("libero_lerobot/", "data/libero_lerobot/")    # one <task>_demo.hdf5 per task

Then everything downstream (clips, caches, DemoLoader) is the same as for the LIBERO HDF5 files.

What is supported (decision and reasons)
    * LeRobot dataset format v2.x folders: ``meta/info.json`` (``features``, ``data_path`` /
      ``video_path`` templates, ``chunks_size``, ``fps``), ``meta/episodes.jsonl``, ``meta/tasks.jsonl``,
      one parquet file per episode. The parquet part needs ``pyarrow`` (on PyPI, not a dependency of
      this project: ``pip install pyarrow``; a clear ImportError otherwise).
    * Image features stored in the parquet (dtype ``image``: PNG/JPEG bytes, as in the openpi-converted
      LIBERO set with ``image`` / ``wrist_image`` / ``state`` / ``actions``) are decoded with OpenCV.
    * Video features (dtype ``video``, mp4) are decoded with ``cv2.VideoCapture``. LeRobot encodes its
      videos with AV1 (libsvtav1) by default, and the ffmpeg inside the PyPI opencv wheels has no
      software AV1 decoder (no libdav1d/libaom; only the hardware-accelerated ``av1`` decoder, which
      fails with "Your platform doesn't support hardware accelerated AV1 decoding"; opencv issues
      #22304, #24430, opencv-python #908). So AV1 videos give a ValueError naming the file that says
      so; H.264/MPEG-4 videos decode. (PyAV or torchcodec would decode AV1; neither is used here.)
    * LeRobot v3.0 (several episodes per file, ``meta/episodes/*.parquet``) is rejected with a message.
    * The datasets cannot be fetched from the hub here (no network to it from these machines); the
      code is tested on a small folder written in the test.

Mapping: ``observation.state`` / ``state`` [8] = eef pos | axis-angle | gripper qpos (our proprio;
also split into ee_pos, ee_ori, gripper_states), ``action`` / ``actions`` [7]; the view whose name
contains "wrist" is the eye-in-hand view, the other the agentview. Images: the LIBERO LeRobot sets
(openpi's regenerated data) are rotated by 180 degrees relative to robosuite's orientation (openpi
feeds ``img[::-1, ::-1]`` at evaluation); ``rotate180=True`` (default) undoes that so the HDF5 holds
robosuite's orientation like the LIBERO files and our env. 256x256 images are kept at 256x256 (the
caches resize to the preset's view size).
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np

from forewam_jax.data.hdf5 import write_demos

__all__ = ["convert_lerobot", "read_lerobot_episodes"]


def _pq():
    try:
        import pyarrow.parquet as pq
    except ImportError as e:
        raise ImportError("reading LeRobot datasets needs pyarrow (pip install pyarrow)") from e
    return pq


def _jsonl(p: Path) -> list[dict]:
    return [json.loads(line) for line in p.read_text().splitlines() if line.strip()]


def _decode_image(v, where: str) -> np.ndarray:
    import cv2

    b = v.get("bytes") if isinstance(v, dict) else v
    if b is None and isinstance(v, dict) and v.get("path"):
        b = Path(v["path"]).read_bytes()
    img = cv2.imdecode(np.frombuffer(b, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError(f"{where}: cannot decode an image")
    return img[..., ::-1]  # BGR -> RGB


def _decode_video(path: Path, n: int) -> np.ndarray:
    import cv2

    cap = cv2.VideoCapture(str(path))
    frames = []
    while len(frames) < n:
        ok, f = cap.read()
        if not ok:
            break
        frames.append(f[..., ::-1])
    cap.release()
    if len(frames) < n:
        raise ValueError(f"{path}: decoded {len(frames)} of {n} frames with OpenCV; LeRobot's default AV1 "
                         "videos cannot be decoded by the ffmpeg in the PyPI opencv wheels (no software AV1 "
                         "decoder): re-encode them to H.264 or decode with PyAV")
    return np.stack(frames)


def _pick(features: dict, names) -> str | None:
    return next((n for n in names if n in features), None)


def read_lerobot_episodes(root):
    """Yield (task, episode_index, {"actions", "state", "agentview_rgb", "eye_in_hand_rgb"}) per episode
    of a LeRobot v2.x folder (images as stored, RGB)."""
    pq = _pq()
    root = Path(root)
    info_p = root / "meta" / "info.json"
    if not info_p.exists():
        raise ValueError(f"{root}: no meta/info.json (not a LeRobot dataset folder)")
    info = json.loads(info_p.read_text())
    ver = str(info.get("codebase_version", "v2.0"))
    if not re.match(r"v?2\.", ver):
        raise ValueError(f"{root}: LeRobot format {ver} is not supported (v2.x only)")
    feats = info["features"]
    state_k = _pick(feats, ("observation.state", "state"))
    act_k = _pick(feats, ("action", "actions"))
    views = [k for k, f in feats.items() if f.get("dtype") in ("image", "video")]
    if state_k is None or act_k is None or len(views) < 2:
        raise ValueError(f"{root}: need a state, an action and two image features; features are {sorted(feats)}")
    wrist = [k for k in views if "wrist" in k]
    if not wrist:
        raise ValueError(f"{root}: no image feature with 'wrist' in its name among {views}")
    agent = [k for k in views if k not in wrist][0]
    tasks = {t["task_index"]: t["task"] for t in _jsonl(root / "meta" / "tasks.jsonl")}
    chunks = int(info.get("chunks_size", 1000))
    for ep in _jsonl(root / "meta" / "episodes.jsonl"):
        e = int(ep["episode_index"])
        fmt = {"episode_chunk": e // chunks, "episode_index": e}
        p = root / info["data_path"].format(**fmt)
        table = pq.read_table(p).to_pydict()
        n = len(table[act_k])
        imgs = {}
        for k in (agent, wrist[0]):
            if feats[k]["dtype"] == "image":
                imgs[k] = np.stack([_decode_image(v, f"{p}:{k}") for v in table[k]])
            else:
                imgs[k] = _decode_video(root / info["video_path"].format(video_key=k, **fmt), n)
        state = np.asarray(table[state_k], np.float32)
        task = tasks.get(int(table["task_index"][0]), ep.get("tasks", [""])[0]) if "task_index" in table else ep["tasks"][0]
        yield task, e, {"actions": np.asarray(table[act_k], np.float32), "state": state,
                        "agentview_rgb": imgs[agent], "eye_in_hand_rgb": imgs[wrist[0]]}


def convert_lerobot(root, out_dir, *, rotate180: bool = True) -> list[Path]:
    """Write one ``<task words>_demo.hdf5`` per task (LIBERO layout + obs/proprio) under ``out_dir``."""
    by_task: dict[str, list] = {}
    for task, e, ep in read_lerobot_episodes(root):
        o = {}
        for k in ("agentview_rgb", "eye_in_hand_rgb"):
            x = ep[k][:, ::-1, ::-1] if rotate180 else ep[k]
            o[k] = np.ascontiguousarray(x, np.uint8)
        s = ep["state"]
        o.update(proprio=s, ee_pos=s[:, :3], ee_ori=s[:, 3:6], ee_states=s[:, :6], gripper_states=s[:, 6:8])
        by_task.setdefault(task, []).append({"actions": ep["actions"], "obs": o, "attrs": {"episode_index": e}})
    out = []
    for task, demos in by_task.items():
        name = re.sub(r"[^a-z0-9]+", "_", task.lower()).strip("_") or "task"
        out.append(write_demos(Path(out_dir) / f"{name}_demo.hdf5", demos, language=task,
                               attrs={"source": f"lerobot:{Path(root).name}", "rotate180": rotate180}))
    return out

"""LeRobot-format LIBERO datasets (parquet + images/videos) -> our LIBERO-layout HDF5 files.

    convert_lerobot("libero_lerobot/", "data/libero_lerobot/")    # one <task>_demo.hdf5 per task
    python -m forewam_jax.data convert-lerobot libero_lerobot/ --out data/libero_lerobot/

Then everything downstream (clips, caches, DemoLoader) is the same as for the LIBERO HDF5 files.

What is supported (decision and reasons)
    * Both LeRobot folder layouts, told apart by their metadata files (not by ``codebase_version``,
      which some converted sets get wrong):
        - v2.x: ``meta/episodes.jsonl`` + ``meta/tasks.jsonl``, one parquet file (and one mp4 per view)
          per episode; paths from ``info.json``'s ``data_path`` / ``video_path`` templates
          (``{episode_chunk}``, ``{episode_index}``, ``{video_key}``) and ``chunks_size``;
        - v3.0: ``meta/episodes/chunk-*/file-*.parquet`` + ``meta/tasks.parquet``; many episodes per
          data file and per video file. An episode's rows are those of its ``episode_index`` in the data
          file named by its ``data/chunk_index`` / ``data/file_index``; its frames of view K start at
          ``videos/K/from_timestamp`` x fps in the video named by ``videos/K/chunk_index`` / ``file_index``.
      The parquet part needs ``pyarrow`` (PyPI; the ``lerobot`` extra, ``pip install -e .[lerobot]``;
      a clear ImportError otherwise).
    * Image features stored in the parquet (dtype ``image``: PNG/JPEG bytes, as in the openpi-converted
      LIBERO set and LeRobot's own LIBERO sets) are decoded with OpenCV.
    * Video features (dtype ``video``, mp4) are decoded with ``cv2.VideoCapture``, reading each file
      forward once: episodes are visited in storage order. LeRobot encodes its videos with AV1
      (libsvtav1) by default, and the ffmpeg inside the PyPI opencv wheels has no software AV1 decoder
      (no libdav1d/libaom; only the hardware-accelerated ``av1`` decoder, which fails with "Your platform
      doesn't support hardware accelerated AV1 decoding"; opencv issues #22304, #24430, opencv-python
      #908). So AV1 videos give a ValueError naming the file that says so; H.264/MPEG-4 videos decode.
      (PyAV or torchcodec would decode AV1; neither is used here.)
    * The datasets cannot be fetched from the hub here (no network to it from these machines); the
      code is tested on small folders of both layouts written in the tests.

Mapping: ``observation.state`` / ``state`` [8] = eef pos | axis-angle | gripper qpos (our proprio;
also split into ee_pos, ee_ori, gripper_states), ``action`` / ``actions`` [7]. Views: the one whose
name contains "wrist" is the eye-in-hand view; LeRobot's LIBERO sets call it ``observation.images.image2``
(its LIBERO env maps ``image`` to the agentview and ``image2`` to the wrist camera), which is recognised
too; anything else needs ``agentview_key`` / ``wrist_key``. Images: the LIBERO LeRobot sets (openpi's
regenerated data) are rotated by 180 degrees relative to robosuite's orientation (openpi feeds
``img[::-1, ::-1]`` at evaluation); ``rotate180=True`` (default) undoes that so the HDF5 holds robosuite's
orientation like the LIBERO files and our env. 256x256 images are kept at 256x256 (the caches resize to
the preset's view size).

Conversion writes one file per task as soon as the last of its episodes has been read (atomically, so a
crash loses only the tasks in flight), holding one episode per open task in memory; a second run skips
the tasks whose file exists.
"""

from __future__ import annotations

import json
import re
import sys
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from forewam_jax.data.hdf5 import DemoWriter

__all__ = ["LeRobotFolder", "convert_lerobot", "read_lerobot_episodes"]


def _pq():
    try:
        import pyarrow.parquet as pq
    except ImportError as e:
        raise ImportError("reading LeRobot datasets needs pyarrow (pip install pyarrow, or the project's "
                          "'lerobot' extra)") from e
    return pq


def _jsonl(p: Path) -> list[dict]:
    try:
        return [json.loads(line) for line in p.read_text().splitlines() if line.strip()]
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"{p}: cannot read ({e})") from e


def _parquet(fn, path: Path, **kw):
    """pyarrow's read_schema / read_table with its errors (truncated or not parquet) naming the file."""
    try:
        return fn(path, **kw)
    except Exception as e:
        raise ValueError(f"{path}: cannot read parquet ({type(e).__name__}: {e})") from e


def _decode_image(v, where: str) -> np.ndarray:
    import cv2

    b = v.get("bytes") if isinstance(v, dict) else v
    if b is None and isinstance(v, dict) and v.get("path"):
        b = Path(v["path"]).read_bytes()
    img = None if b is None else cv2.imdecode(np.frombuffer(b, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError(f"{where}: cannot decode an image")
    return img[..., ::-1]  # BGR -> RGB


_AV1_HINT = ("LeRobot's default AV1 videos cannot be decoded by the ffmpeg in the PyPI opencv wheels (no "
             "software AV1 decoder): re-encode them to H.264 or decode with PyAV")


class _VideoCursor:
    """Reads frames [start, start + n) of mp4 files, keeping the file open between calls so that
    episodes packed one after another in one file (v3.0) are decoded in a single forward pass."""

    def __init__(self):
        self.path, self.cap, self.pos = None, None, 0

    def read(self, path: Path, start: int, n: int) -> np.ndarray:
        import cv2

        if path != self.path or start < self.pos:
            self.close()
            if not path.exists():
                raise ValueError(f"{path}: video file not found")
            self.path, self.cap, self.pos = path, cv2.VideoCapture(str(path)), 0
        while self.pos < start:
            if not self.cap.grab():
                raise ValueError(f"{path}: ended after {self.pos} frames, before frame {start}; "
                                 + (_AV1_HINT if self.pos == 0 else "the episode metadata does not match the video"))
            self.pos += 1
        frames = []
        while len(frames) < n:
            ok, f = self.cap.read()
            if not ok:
                break
            frames.append(f[..., ::-1])
        self.pos += len(frames)
        if len(frames) < n:
            why = _AV1_HINT if self.pos == 0 else "the video is shorter than the episode"
            raise ValueError(f"{path}: decoded {len(frames)} of {n} frames from frame {start} with OpenCV; {why}")
        return np.stack(frames)

    def close(self):
        if self.cap is not None:
            self.cap.release()
        self.path, self.cap, self.pos = None, None, 0


@dataclass(frozen=True)
class LeRobotEpisode:
    """Where one episode lives: ``data_path`` (its rows: all of the file in v2.x, those with its
    ``episode_index`` in v3.0), and per video view ``(mp4 path, first frame)``."""

    index: int
    task: str
    length: int | None
    data_path: Path
    videos: dict = field(default_factory=dict)


def _pick(features: dict, names) -> str | None:
    return next((n for n in names if n in features), None)


class LeRobotFolder:
    """A LeRobot dataset folder (layout v2.x or v3.0), read episode by episode.

    ``episodes``: :class:`LeRobotEpisode` in storage order; ``read(ep)`` -> {"actions" [T, 7],
    "state" [T, 8], "agentview_rgb" [T, H, W, 3], "eye_in_hand_rgb" [T, H, W, 3]} (images as stored, RGB).
    Read the episodes in the order of ``episodes``: data and video files are then read once each."""

    def __init__(self, root, *, agentview_key: str | None = None, wrist_key: str | None = None):
        self._pq = _pq()
        self.root = root = Path(root)
        info_p = root / "meta" / "info.json"
        if not info_p.exists():
            raise ValueError(f"{root}: no meta/info.json (not a LeRobot dataset folder)")
        try:
            self.info = info = json.loads(info_p.read_text())
            self.features = feats = info["features"]
        except (json.JSONDecodeError, KeyError) as e:
            raise ValueError(f"{info_p}: not a LeRobot info.json ({e!r})") from e
        self.state_key = _pick(feats, ("observation.state", "state"))
        self.action_key = _pick(feats, ("action", "actions"))
        if self.state_key is None or self.action_key is None:
            raise ValueError(f"{root}: need a state ('observation.state' or 'state') and an action ('action' or "
                             f"'actions') feature; features are {sorted(feats)}")
        self.agentview_key, self.wrist_key = self._views(agentview_key, wrist_key)
        views = (self.agentview_key, self.wrist_key)
        self._image_views = [k for k in views if self.features[k]["dtype"] == "image"]  # bytes in the parquet
        self._video_views = [k for k in views if self.features[k]["dtype"] == "video"]  # mp4 files
        self.fps = float(info.get("fps") or 0)
        meta = root / "meta"
        if (meta / "episodes.jsonl").exists():
            self.layout = "v2"
            tasks = {int(t["task_index"]): t["task"] for t in _jsonl(meta / "tasks.jsonl")} \
                if (meta / "tasks.jsonl").exists() else {}
            self.episodes = self._episodes_v2(_jsonl(meta / "episodes.jsonl"), tasks)
        elif (meta / "episodes").is_dir():
            self.layout = "v3"
            self.episodes = self._episodes_v3(self._tasks_v3())
        else:
            raise ValueError(f"{root}: neither meta/episodes.jsonl (LeRobot v2.x) nor meta/episodes/ (v3.0)")
        self._table = (None, None)  # the data file read last: (path, pyarrow.Table)
        self._cursors: dict[str, _VideoCursor] = {}

    # -- metadata
    def _views(self, agent, wrist):
        views = [k for k, f in self.features.items() if f.get("dtype") in ("image", "video")]
        for flag, k in (("agentview_key", agent), ("wrist_key", wrist)):
            if k is not None and k not in views:
                raise ValueError(f"{self.root}: {flag} {k!r} is not an image/video feature; those are {views}")
        if wrist is None:
            cands = [k for k in views if "wrist" in k and k != agent] or \
                    [k for k in views if k.split(".")[-1] == "image2" and k != agent]
            if not cands:
                raise ValueError(f"{self.root}: no image feature with 'wrist' in its name (or LeRobot's LIBERO "
                                 f"'image2') among {views}; name it with wrist_key (--wrist-key)")
            wrist = cands[0]
        if agent is None:
            rest = [k for k in views if k != wrist]
            if len(rest) > 1:  # prefer the LIBERO names, else ask
                rest = [k for k in rest if k.split(".")[-1] in ("image", "agentview", "agentview_image",
                                                                "agentview_rgb")] or rest
            if len(rest) != 1:
                raise ValueError(f"{self.root}: which of {rest} is the agentview? name it with agentview_key "
                                 "(--agentview-key)" if rest else f"{self.root}: no agentview image among {views}")
            agent = rest[0]
        return agent, wrist

    def _path(self, template_key: str, **fmt) -> Path:
        tpl = self.info.get(template_key)
        if not tpl:
            raise ValueError(f"{self.root}/meta/info.json: no {template_key!r}")
        try:
            return self.root / tpl.format(**fmt)
        except (KeyError, IndexError, ValueError) as e:
            raise ValueError(f"{self.root}/meta/info.json: {template_key} {tpl!r} has a field we do not know "
                             f"({e!r}); known: {sorted(fmt)}") from e

    def _episodes_v2(self, rows, tasks):
        chunks = int(self.info.get("chunks_size") or 1000)
        out = []
        for r in rows:
            e = int(r["episode_index"])
            fmt = {"episode_chunk": e // chunks, "episode_index": e}
            p = self._path("data_path", **fmt)
            task = (r.get("tasks") or [None])[0]
            if task is None:  # older sets: the task index is only in the episode's rows
                if not p.exists():
                    raise ValueError(f"{p}: data file of episode {e} not found")
                ti = _parquet(self._pq.read_table, p, columns=["task_index"]).column("task_index")
                task = tasks.get(int(ti[0].as_py()), "") if len(ti) else ""
            videos = {k: (self._path("video_path", video_key=k, **fmt), 0) for k in self._video_views}
            out.append(LeRobotEpisode(e, task, int(r["length"]) if "length" in r else None, p, videos))
        return out

    def _tasks_v3(self) -> dict[int, str]:
        p = self.root / "meta" / "tasks.parquet"
        if not p.exists():
            return {}
        t = _parquet(self._pq.read_table, p).to_pydict()
        names = t.get("task") or t.get("__index_level_0__")
        if "task_index" not in t or names is None:
            raise ValueError(f"{p}: expected columns 'task_index' and 'task', got {sorted(t)}")
        return {int(i): s for i, s in zip(t["task_index"], names)}

    def _episodes_v3(self, tasks):
        files = sorted((self.root / "meta" / "episodes").rglob("*.parquet"))
        if not files:
            raise ValueError(f"{self.root}/meta/episodes: no parquet files")
        want = ["episode_index", "tasks", "length", "data/chunk_index", "data/file_index"]
        for k in self._video_views:
            want += [f"videos/{k}/chunk_index", f"videos/{k}/file_index", f"videos/{k}/from_timestamp"]
        if self._video_views and self.fps <= 0:
            raise ValueError(f"{self.root}/meta/info.json: video features need 'fps' to place episodes in their files")
        out = []
        for f in files:
            names = _parquet(self._pq.read_schema, f).names
            missing = [c for c in want if c not in names and c not in ("tasks", "length")]
            if missing:
                raise ValueError(f"{f}: episode metadata lacks columns {missing}")
            t = _parquet(self._pq.read_table, f, columns=[c for c in want if c in names]).to_pydict()
            task_lists = t.get("tasks", [None] * len(t["episode_index"]))
            for i, e in enumerate(t["episode_index"]):
                tl = task_lists[i]
                task = tl[0] if isinstance(tl, list) and tl else (tl if isinstance(tl, str) else None)
                if task is None and len(tasks) == 1:
                    task = next(iter(tasks.values()))
                p = self._path("data_path", chunk_index=t["data/chunk_index"][i], file_index=t["data/file_index"][i],
                               episode_chunk=t["data/chunk_index"][i], episode_index=e)
                videos = {}
                for k in self._video_views:
                    vp = self._path("video_path", video_key=k, chunk_index=t[f"videos/{k}/chunk_index"][i],
                                    file_index=t[f"videos/{k}/file_index"][i])
                    videos[k] = (vp, int(round(float(t[f"videos/{k}/from_timestamp"][i]) * self.fps)))
                out.append(LeRobotEpisode(int(e), task if task is not None else "",
                                          int(t["length"][i]) if "length" in t else None, p, videos))
        # storage order: each data file (and each view's video file) is then read forward once
        return sorted(out, key=lambda ep: (str(ep.data_path), ep.index))

    # -- data
    def _rows(self, ep: LeRobotEpisode) -> dict:
        cols = [self.state_key, self.action_key, *self._image_views]
        path, table = self._table
        if path != ep.data_path:
            if not ep.data_path.exists():
                raise ValueError(f"{ep.data_path}: data file of episode {ep.index} not found")
            names = _parquet(self._pq.read_schema, ep.data_path).names
            extra = [c for c in ("episode_index", "frame_index", "task_index") if c in names]
            missing = [c for c in cols if c not in names]
            if missing:
                raise ValueError(f"{ep.data_path}: no column(s) {missing}; columns are {names}")
            table = _parquet(self._pq.read_table, ep.data_path, columns=cols + extra)
            self._table = (ep.data_path, table)
        if self.layout == "v3":
            import pyarrow.compute as pc

            if "episode_index" not in table.column_names:
                raise ValueError(f"{ep.data_path}: no 'episode_index' column to find episode {ep.index}")
            table = table.filter(pc.equal(table["episode_index"], ep.index))
        if "frame_index" in table.column_names:
            table = table.sort_by("frame_index")
        return table.to_pydict()

    def read(self, ep: LeRobotEpisode) -> dict:
        rows = self._rows(ep)
        n = len(rows[self.action_key])
        if n == 0 or (ep.length is not None and n != ep.length):
            raise ValueError(f"{ep.data_path}: episode {ep.index} has {n} rows, its metadata says {ep.length}")
        imgs = {}
        for k in (self.agentview_key, self.wrist_key):
            if k in self._image_views:
                imgs[k] = np.stack([_decode_image(v, f"{ep.data_path}:{k}[{j}]") for j, v in enumerate(rows[k])])
            else:
                vp, start = ep.videos[k]
                imgs[k] = self._cursors.setdefault(k, _VideoCursor()).read(vp, start, n)
        return {"actions": np.asarray(rows[self.action_key], np.float32),
                "state": np.asarray(rows[self.state_key], np.float32),
                "agentview_rgb": imgs[self.agentview_key], "eye_in_hand_rgb": imgs[self.wrist_key]}

    def close(self):
        for c in self._cursors.values():
            c.close()
        self._table = (None, None)


def read_lerobot_episodes(root, **view_keys):
    """Yield (task, episode_index, {"actions", "state", "agentview_rgb", "eye_in_hand_rgb"}) per episode
    of a LeRobot folder (v2.x or v3.0), in storage order (images as stored, RGB)."""
    folder = LeRobotFolder(root, **view_keys)
    try:
        for ep in folder.episodes:
            yield ep.task, ep.index, folder.read(ep)
    finally:
        folder.close()


def task_file_name(task: str) -> str:
    return (re.sub(r"[^a-z0-9]+", "_", task.lower()).strip("_") or "task") + "_demo.hdf5"


def convert_lerobot(root, out_dir, *, rotate180: bool = True, agentview_key: str | None = None,
                    wrist_key: str | None = None, progress: bool = False) -> list[Path]:
    """Write one ``<task words>_demo.hdf5`` per task (LIBERO layout + obs/proprio) under ``out_dir``.

    Tasks whose file already exists are skipped (rerun to resume after a crash); returns every task's
    file, written now or before."""
    folder = LeRobotFolder(root, agentview_key=agentview_key, wrist_key=wrist_key)
    out_dir = Path(out_dir)
    left = Counter(ep.task for ep in folder.episodes)  # episodes still to read, per task
    files = {t: out_dir / task_file_name(t) for t in left}
    clash = {}
    for t, p in files.items():
        clash.setdefault(p.name, []).append(t)
    clash = {k: v for k, v in clash.items() if len(v) > 1}
    if clash:
        raise ValueError(f"{root}: tasks whose file names coincide: {clash}")
    todo = {t for t, p in files.items() if not p.exists()}
    say = (lambda m: print(f"[lerobot] {m}", file=sys.stderr, flush=True)) if progress else (lambda m: None)
    say(f"{folder.root}: layout {folder.layout}, {len(folder.episodes)} episodes, {len(left)} tasks "
        f"({len(left) - len(todo)} already converted); views {folder.agentview_key} (agentview), "
        f"{folder.wrist_key} (wrist)")
    writers: dict[str, DemoWriter] = {}
    done = len(left) - len(todo)
    try:
        for ep in folder.episodes:
            if ep.task not in todo:
                continue
            d = folder.read(ep)
            o = {}
            for k in ("agentview_rgb", "eye_in_hand_rgb"):
                x = d[k][:, ::-1, ::-1] if rotate180 else d[k]
                o[k] = np.ascontiguousarray(x, np.uint8)
            s = d["state"]
            if s.ndim != 2 or s.shape[1] != 8:
                raise ValueError(f"{ep.data_path}: episode {ep.index}: state {folder.state_key} has shape {s.shape}, "
                                 "expected [T, 8] (eef pos | axis-angle | gripper qpos)")
            o.update(proprio=s, ee_pos=s[:, :3], ee_ori=s[:, 3:6], ee_states=s[:, :6], gripper_states=s[:, 6:8])
            w = writers.get(ep.task)
            if w is None:
                w = writers[ep.task] = DemoWriter(files[ep.task], language=ep.task, attrs={
                    "source": f"lerobot:{folder.root.name}", "rotate180": rotate180})
            w.add({"actions": d["actions"], "obs": o, "attrs": {"episode_index": ep.index}})
            left[ep.task] -= 1
            if left[ep.task] == 0:
                writers.pop(ep.task).close()
                done += 1
                say(f"{done}/{len(left)} tasks: {files[ep.task].name} ({ep.task!r})")
    except BaseException:
        for w in writers.values():
            w.abort()
        raise
    finally:
        folder.close()
    return [files[t] for t in left]

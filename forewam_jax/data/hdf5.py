"""LIBERO-layout (robomimic-style) demonstration files: write ours, read ours and the real ones.

    write_demos(path, demos, language=..., problem_info={...}, env_args={...}, bddl_file="x.bddl")
    ds = read_dataset(path)            # lazy: only shapes are read on open
    ds.language, len(ds), ds[0].actions(), ds[0].proprio(), ds[0].obs("agentview_rgb", [0, 4, 8])

Layout (the real LIBERO datasets, e.g. ``libero_object/<task>_demo.hdf5``; checked against LIBERO's
``scripts/create_dataset.py`` and robomimic's dataset docs)::

    data                    group; attrs (JSON strings): env_args, problem_info (holds
                            language_instruction, problem_name, domain_name), bddl_file_name;
                            also env_name, macros_image_convention ("opengl"), bddl_file_content,
                            num_demos, total (sum of num_samples)
    data/demo_<i>           attrs: num_samples, model_file (xml), init_state (some versions)
        actions   [T, 7]    float64 in LIBERO (OSC_POSE delta pos, delta axis-angle, gripper -1/+1)
        states    [T, n]    flattened MuJoCo states (time, qpos, qvel)
        robot_states [T, 9] gripper qpos, eef pos, eef quat
        rewards, dones [T]  uint8, zeros with a 1 at the last step
        obs/agentview_rgb, obs/eye_in_hand_rgb   [T, 128, 128, 3] uint8, robosuite orientation
                            (IMAGE_CONVENTION "opengl": row 0 is the BOTTOM of the picture)
        obs/ee_pos [T, 3], obs/ee_ori [T, 3] (axis-angle of the eef quat), obs/ee_states [T, 6]
                            (= ee_pos | ee_ori), obs/gripper_states [T, 2], obs/joint_states [T, 7]

    Step t holds the observation *before* action t (create_dataset.py replays state t, renders it,
    and stores it next to action t); the last action is the one after which the task succeeded.

Ours (``write_demos``, ``python -m forewam_jax.data generate``) is the same layout plus: ``obs/proprio``
[T, 8] (eef pos | axis-angle | gripper qpos, what the env calls ``proprio``), ``obs/ee_quat`` [T, 4]
(xyzw), file attrs ``forewam_format``, ``suite``, ``task_id``, ``task_name``, ... and demo attrs
``init_id``, ``seed``, ``num_wait_steps``. Non-string attribute values are stored JSON-encoded (and
decoded again on read) when they are not plain numbers/strings/arrays.

A real file has no ``obs/proprio``: :meth:`Demo.proprio` derives it from ``ee_pos | ee_ori |
gripper_states`` (or ``ee_states[:, :6] | gripper_states``), which is what ``proprio`` is.

Errors: a file that is not HDF5, truncated or corrupt, or lacks a key / has a mis-shaped array
raises ``ValueError`` naming the file and the key. Writes are atomic (temporary file, then rename).
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

__all__ = ["write_demos", "DemoWriter", "read_dataset", "Dataset", "Demo", "IMAGE_KEYS", "FORMAT", "list_dataset_files"]

FORMAT = "forewam-libero-demos/1"
IMAGE_KEYS = ("agentview_rgb", "eye_in_hand_rgb")  # the two policy views, in model order
_DEMO_RE = re.compile(r"^demo_(\d+)$")


def _h5py():
    import h5py

    return h5py


# ------------------------------------------------------------------------------------------------
# attributes


def _encode_attr(v: Any):
    if isinstance(v, (str, bytes, int, float, bool, np.integer, np.floating, np.bool_, np.ndarray)):
        return v
    return json.dumps(v)


def _decode_attr(v: Any):
    if isinstance(v, bytes):
        v = v.decode("utf-8")
    if isinstance(v, np.generic):
        return v.item()
    return v


def _maybe_json(v: Any):
    v = _decode_attr(v)
    if isinstance(v, str):
        try:
            return json.loads(v)
        except (json.JSONDecodeError, ValueError):
            return v
    return v


# ------------------------------------------------------------------------------------------------
# writing


def _as_demo(d: Mapping, i: int) -> dict:
    if "actions" not in d or "obs" not in d:
        raise ValueError(f"demo {i}: needs 'actions' [T, 7] and 'obs' {{name: [T, ...]}}, got keys {sorted(d)}")
    actions = np.asarray(d["actions"])
    if actions.ndim != 2:
        raise ValueError(f"demo {i}: actions has shape {actions.shape}, expected [T, action_dim]")
    t = actions.shape[0]
    obs = {k: np.asarray(v) for k, v in d["obs"].items()}
    for k, v in obs.items():
        if v.shape[:1] != (t,):
            raise ValueError(f"demo {i}: obs/{k} has shape {v.shape}, expected leading T={t}")
    out = {"actions": actions, "obs": obs, "attrs": dict(d.get("attrs", {}))}
    for k in ("states", "robot_states", "rewards", "dones"):
        if d.get(k) is not None:
            v = np.asarray(d[k])
            if v.shape[:1] != (t,):
                raise ValueError(f"demo {i}: {k} has shape {v.shape}, expected leading T={t}")
            out[k] = v
    for k in ("rewards", "dones"):
        if k not in out:
            v = np.zeros(t, np.uint8)
            if t:
                v[-1] = 1
            out[k] = v
    return out


class DemoWriter:
    """One LIBERO-layout file written demo by demo: ``add(demo)`` appends ``data/demo_<i>``, ``close()``
    moves the finished file into place atomically (``path.tmp-<pid>`` then ``os.replace``), ``abort()``
    deletes the partial file. As a context manager it closes on success and aborts on an exception, so
    an interrupted write never leaves a file at ``path`` (an existing one stays as it was).

    Several writers can be open at once (a converter that meets episodes of many tasks in storage
    order keeps one per task), and each holds one demo in memory at a time."""

    def __init__(self, path: str | os.PathLike, *, language: str, problem_info: Mapping | None = None,
                 env_args: Mapping | None = None, bddl_file: str = "", attrs: Mapping | None = None,
                 image_compression: str | None = "lzf"):
        h5py = _h5py()
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._tmp = self.path.with_name(f"{self.path.name}.tmp-{os.getpid()}")
        self._compression = image_compression
        self._n = self._total = 0
        pinfo = dict(problem_info or {})
        pinfo["language_instruction"] = language
        self._f = h5py.File(self._tmp, "w")
        try:
            g = self._g = self._f.create_group("data")
            g.attrs["env_args"] = json.dumps(dict(env_args or {}))
            g.attrs["problem_info"] = json.dumps(pinfo)
            g.attrs["bddl_file_name"] = bddl_file
            g.attrs["macros_image_convention"] = "opengl"
            g.attrs["forewam_format"] = FORMAT
            for k, v in (attrs or {}).items():
                g.attrs[k] = _encode_attr(v)
        except BaseException:
            self.abort()
            raise

    def __len__(self) -> int:
        return self._n

    def add(self, demo: Mapping) -> int:
        """Append one demo (the layout of :func:`write_demos`); returns its index."""
        if self._f is None:
            raise ValueError(f"{self.path}: the writer is already closed")
        i = self._n
        d = _as_demo(demo, i)
        dg = self._g.create_group(f"demo_{i}")
        t = d["actions"].shape[0]
        dg.attrs["num_samples"] = t
        for k, v in d["attrs"].items():
            dg.attrs[k] = _encode_attr(v)
        dg.create_dataset("actions", data=d["actions"])
        for k in ("states", "robot_states", "rewards", "dones"):
            if k in d:
                dg.create_dataset(k, data=d[k])
        og = dg.create_group("obs")
        for k, v in d["obs"].items():
            if v.ndim == 4 and v.dtype == np.uint8 and t > 0:
                og.create_dataset(k, data=v, chunks=(1,) + v.shape[1:], compression=self._compression)
            else:
                og.create_dataset(k, data=v)
        self._n += 1
        self._total += t
        return i

    def close(self) -> Path:
        """Finish the file and move it to ``path``."""
        if self._f is None:
            raise ValueError(f"{self.path}: the writer is already closed")
        try:
            self._g.attrs["num_demos"] = self._n
            self._g.attrs["total"] = self._total
            self._f.close()
            self._f = None
            os.replace(self._tmp, self.path)
        except BaseException:
            self.abort()
            raise
        return self.path

    def abort(self) -> None:
        """Drop the partial file (``path`` itself is not touched)."""
        if self._f is not None:
            try:
                self._f.close()
            except Exception:
                pass
            self._f = None
        if self._tmp.exists():
            self._tmp.unlink()

    def __enter__(self):
        return self

    def __exit__(self, exc_type, *exc):
        if exc_type is None:
            self.close()
        else:
            self.abort()


def write_demos(path: str | os.PathLike, demos: Iterable[Mapping], *, language: str,
                problem_info: Mapping | None = None, env_args: Mapping | None = None, bddl_file: str = "",
                attrs: Mapping | None = None, image_compression: str | None = "lzf") -> Path:
    """Write demos in LIBERO's layout, atomically (``path.tmp-<pid>`` then ``os.replace``).

    demos[i]: {"actions": [T, 7], "obs": {name: [T, ...]}, optional "states", "robot_states", "rewards",
    "dones" (default: uint8 zeros with 1 at the last step), "attrs": {...} (demo attributes)}.
    ``language`` goes into ``problem_info["language_instruction"]``; ``attrs``: extra file attributes.
    Images (4-D uint8 obs) are chunked per frame and compressed with ``image_compression`` (lossless;
    None = raw like the LIBERO release). Everything reads back bit-exactly. ``demos`` may be a generator:
    each demo is written as it comes (:class:`DemoWriter`)."""
    with DemoWriter(path, language=language, problem_info=problem_info, env_args=env_args, bddl_file=bddl_file,
                    attrs=attrs, image_compression=image_compression) as w:
        for d in demos:
            w.add(d)
    return w.path


# ------------------------------------------------------------------------------------------------
# reading


class Demo:
    """One ``data/demo_<i>`` group, read lazily. Arrays are numpy; ``idx`` selects time steps (any
    order, repeats allowed)."""

    def __init__(self, ds: "Dataset", name: str):
        self._ds, self.name = ds, name
        self.index = int(_DEMO_RE.match(name).group(1))
        g = self._group()
        self.attrs = {k: _maybe_json(v) for k, v in g.attrs.items()}
        self.length = int(g["actions"].shape[0])

    def __len__(self) -> int:
        return self.length

    def __repr__(self):
        return f"Demo({self._ds.path.name}:{self.name}, T={self.length})"

    def _group(self):
        return self._ds._file()["data"][self.name]

    @property
    def obs_keys(self) -> tuple[str, ...]:
        return tuple(self._group()["obs"].keys())

    def _read(self, key: str, idx=None) -> np.ndarray:
        g = self._group()
        if key not in g:
            raise ValueError(f"{self._ds.path}: data/{self.name} has no '{key}' (has {sorted(g.keys())})")
        dset = g[key]
        try:
            if idx is None:
                return dset[()]
            idx = np.asarray(idx, np.int64)
            if idx.size == 0:
                return np.zeros((0,) + dset.shape[1:], dset.dtype)
            if idx.min() < 0 or idx.max() >= dset.shape[0]:
                raise ValueError(f"{self._ds.path}: data/{self.name}/{key}: indices out of range [0, {dset.shape[0]})")
            lo, hi = int(idx.min()), int(idx.max()) + 1
            if hi - lo <= 4 * idx.size:  # one contiguous read, then gather
                return dset[lo:hi][idx - lo]
            uniq, inv = np.unique(idx, return_inverse=True)
            return dset[uniq][inv]
        except OSError as e:
            raise ValueError(f"{self._ds.path}: cannot read data/{self.name}/{key} (truncated or corrupt "
                             f"file?): {e}") from e

    def actions(self, idx=None) -> np.ndarray:
        return self._read("actions", idx)

    def states(self, idx=None) -> np.ndarray:
        return self._read("states", idx)

    def rewards(self) -> np.ndarray:
        return self._read("rewards")

    def dones(self) -> np.ndarray:
        return self._read("dones")

    def obs(self, key: str, idx=None) -> np.ndarray:
        return self._read(f"obs/{key}", idx)

    def images(self, idx=None, keys: Sequence[str] = IMAGE_KEYS) -> np.ndarray:
        """uint8 [len(idx), V, H, W, 3], the views stacked in ``keys`` order (agentview, eye-in-hand)."""
        return np.stack([self.obs(k, idx) for k in keys], axis=1)

    def proprio(self, idx=None) -> np.ndarray:
        """float32 [T, 8]: eef pos | axis-angle | gripper qpos (stored ``obs/proprio`` if present, else
        derived from ``ee_pos``/``ee_ori`` or ``ee_states``, and ``gripper_states``)."""
        keys = set(self.obs_keys)
        if "proprio" in keys:
            return self.obs("proprio", idx).astype(np.float32)
        if {"ee_pos", "ee_ori"} <= keys:
            ee = np.concatenate([self.obs("ee_pos", idx), self.obs("ee_ori", idx)], -1)
        elif "ee_states" in keys:
            ee = self.obs("ee_states", idx)[..., :6]
        else:
            raise ValueError(f"{self._ds.path}: data/{self.name}/obs has neither 'proprio' nor 'ee_pos'+'ee_ori' "
                             f"nor 'ee_states' (has {sorted(keys)})")
        if "gripper_states" not in keys:
            raise ValueError(f"{self._ds.path}: data/{self.name}/obs has no 'gripper_states' (has {sorted(keys)})")
        return np.concatenate([ee, self.obs("gripper_states", idx)], -1).astype(np.float32)


class Dataset:
    """One LIBERO-layout HDF5 file (one task). ``ds[i]`` is demo i in numeric order (demo_0, demo_1,
    ..., demo_10), ``ds.language`` the instruction. Keeps the file open (read-only) until ``close()``;
    re-opens lazily, also in another process after pickling."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self._f = None
        f = self._file()
        if "data" not in f or not isinstance(f["data"], _h5py().Group):
            raise ValueError(f"{self.path}: no 'data' group (not a LIBERO/robomimic demo file); top-level "
                             f"keys {sorted(f.keys())}")
        g = f["data"]
        self.attrs = {k: _maybe_json(v) for k, v in g.attrs.items()}
        names = [k for k in g.keys() if _DEMO_RE.match(k)]
        self.demo_names = sorted(names, key=lambda k: int(_DEMO_RE.match(k).group(1)))
        if not self.demo_names:
            raise ValueError(f"{self.path}: 'data' holds no demo_<i> groups (keys {sorted(g.keys())[:10]})")
        self._demos = []
        for n in self.demo_names:
            self._validate(g, n)
            self._demos.append(Demo(self, n))
        self.problem_info = self.attrs.get("problem_info") if isinstance(self.attrs.get("problem_info"), dict) else {}
        self.env_args = self.attrs.get("env_args") if isinstance(self.attrs.get("env_args"), dict) else {}
        self.bddl_file = str(self.attrs.get("bddl_file_name", ""))

    def _validate(self, g, name: str) -> None:
        h5py = _h5py()
        try:
            dg = g[name]
            where = f"{self.path}: data/{name}"
            if "actions" not in dg:
                raise ValueError(f"{where} has no 'actions' dataset (keys {sorted(dg.keys())})")
            a = dg["actions"]
            if len(a.shape) != 2 or a.shape[1] < 1:
                raise ValueError(f"{where}/actions has shape {a.shape}, expected [T, 7]")
            t = a.shape[0]
            if "num_samples" in dg.attrs and int(dg.attrs["num_samples"]) != t:
                raise ValueError(f"{where}: num_samples={int(dg.attrs['num_samples'])} but actions has T={t}")
            if "obs" not in dg or not isinstance(dg["obs"], h5py.Group):
                raise ValueError(f"{where} has no 'obs' group (keys {sorted(dg.keys())})")
            for k, v in dg["obs"].items():
                if v.shape[:1] != (t,):
                    raise ValueError(f"{where}/obs/{k} has shape {v.shape}, expected leading T={t} (actions)")
                if k in IMAGE_KEYS and (len(v.shape) != 4 or v.shape[-1] != 3 or v.dtype != np.uint8):
                    raise ValueError(f"{where}/obs/{k} has shape {v.shape} dtype {v.dtype}, expected uint8 "
                                     f"[T, H, W, 3]")
            for k in ("states", "robot_states", "rewards", "dones"):
                if k in dg and dg[k].shape[:1] != (t,):
                    raise ValueError(f"{where}/{k} has shape {dg[k].shape}, expected leading T={t}")
        except (OSError, KeyError, RuntimeError) as e:
            raise ValueError(f"{self.path}: cannot read data/{name} (truncated or corrupt file?): {e}") from e

    def _file(self):
        if self._f is None:
            h5py = _h5py()
            if not self.path.exists():
                raise ValueError(f"{self.path}: no such file")
            try:
                self._f = h5py.File(self.path, "r")
            except OSError as e:
                raise ValueError(f"{self.path}: not a readable HDF5 file (truncated or corrupt?): {e}") from e
        return self._f

    def close(self) -> None:
        if self._f is not None:
            self._f.close()
            self._f = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __getstate__(self):
        return {k: v for k, v in self.__dict__.items() if k != "_f"} | {"_f": None}

    def __len__(self) -> int:
        return len(self._demos)

    def __getitem__(self, i: int) -> Demo:
        return self._demos[i]

    def __iter__(self) -> Iterable[Demo]:
        return iter(self._demos)

    def __repr__(self):
        return f"Dataset({self.path}, {len(self)} demos, {self.language!r})"

    @property
    def lengths(self) -> np.ndarray:
        return np.array([d.length for d in self._demos], np.int64)

    @property
    def language(self) -> str:
        """problem_info['language_instruction']; else derived from the BDDL/file name like LIBERO's
        ``grab_language_from_filename`` (drop a ``SCENEn_`` prefix and ``_demo``, '_' -> ' ')."""
        lang = self.problem_info.get("language_instruction")
        if isinstance(lang, list):  # some converted files keep a list of words
            lang = " ".join(lang)
        if lang:
            return str(lang)
        stem = Path(self.bddl_file).stem if self.bddl_file else self.path.stem
        stem = re.sub(r"_demo$", "", stem)
        stem = re.sub(r"^[A-Z_]*SCENE\d+_", "", stem)
        return stem.replace("_", " ")


def read_dataset(path: str | os.PathLike) -> Dataset:
    """Open one LIBERO-layout HDF5 file (ValueError naming the file for corrupt/truncated/mis-shaped)."""
    return Dataset(path)


def list_dataset_files(root: str | os.PathLike) -> list[Path]:
    """``*.hdf5`` files under ``root`` (recursively, sorted), or ``[root]`` for a file."""
    root = Path(root)
    if root.is_file():
        return [root]
    if not root.is_dir():
        raise ValueError(f"{root}: no such file or folder")
    files = sorted(p for p in root.rglob("*.hdf5") if ".tmp-" not in p.name)
    if not files:
        raise ValueError(f"{root}: holds no *.hdf5 demonstration files")
    return files

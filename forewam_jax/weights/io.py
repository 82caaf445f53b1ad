"""Torch-free, streaming checkpoint readers: safetensors (single file or sharded), PyTorch `.pth`.

    ckpt = open_checkpoint("diffusion_pytorch_model.safetensors")   # or an index.json, a .pth, a dir
    for name, t in ckpt.items():
        t.shape, t.dtype          # no data read yet
        arr = t.load()            # np.ndarray (bf16 as ml_dtypes.bfloat16), read now, owned by the caller

Nothing is read until `.load()`, and each `.load()` reads only that tensor's bytes, so a converter can
keep at most one source tensor in memory at a time. Every error is a `CheckpointError` whose message
starts with the offending file's path.

Formats:
* safetensors: 8-byte little-endian header length N, N bytes of JSON `{name: {dtype, shape,
  data_offsets: [begin, end]}, "__metadata__": {...}}`, then the raw little-endian data (offsets are
  relative to the data start). Parsed here, so bf16 needs no torch.
* sharded safetensors: `*.safetensors.index.json` with `{"weight_map": {name: shard_file}}`.
* `.pth` (PyTorch >= 1.6 zip format): `<root>/data.pkl` is a pickle whose tensors are
  `torch._utils._rebuild_tensor_v2(storage, offset, size, stride, ...)` with storages as persistent
  ids `("storage", <dtype>Storage, key, location, numel)` stored raw in `<root>/data/<key>`. Read by a
  restricted unpickler that resolves only those callables (no arbitrary code runs).
"""

from __future__ import annotations

import collections
import json
import math
import os
import pickle
import struct
import zipfile
from typing import Iterator, Mapping

import ml_dtypes
import numpy as np


class CheckpointError(ValueError):
    """A checkpoint file is missing, truncated, malformed or does not match the expected model."""


# safetensors dtype strings -> numpy dtypes
_ST_DTYPES = {
    "F64": np.dtype("<f8"), "F32": np.dtype("<f4"), "F16": np.dtype("<f2"),
    "BF16": np.dtype(ml_dtypes.bfloat16), "F8_E4M3": np.dtype(ml_dtypes.float8_e4m3fn),
    "F8_E5M2": np.dtype(ml_dtypes.float8_e5m2),
    "I64": np.dtype("<i8"), "I32": np.dtype("<i4"), "I16": np.dtype("<i2"), "I8": np.dtype("i1"),
    "U64": np.dtype("<u8"), "U32": np.dtype("<u4"), "U16": np.dtype("<u2"), "U8": np.dtype("u1"),
    "BOOL": np.dtype("bool"),
}
_MAX_HEADER = 256 * 1024 * 1024


class LazyTensor:
    """A tensor in a checkpoint file: `.shape`, `.dtype` (numpy), `.load() -> np.ndarray`."""

    __slots__ = ("path", "name", "shape", "dtype", "_reader")

    def __init__(self, path: str, name: str, shape: tuple[int, ...], dtype: np.dtype, reader):
        self.path, self.name, self.shape, self.dtype, self._reader = path, name, tuple(shape), dtype, reader

    @property
    def size(self) -> int:
        return math.prod(self.shape)

    @property
    def nbytes(self) -> int:
        return self.size * self.dtype.itemsize

    def load(self) -> np.ndarray:
        arr = self._reader()
        if arr.shape != self.shape or arr.dtype != self.dtype:  # defensive; readers build exact arrays
            raise CheckpointError(f"{self.path}: tensor {self.name!r} read as {arr.dtype}{list(arr.shape)}, "
                                  f"header says {self.dtype}{list(self.shape)}")
        return arr

    def __repr__(self) -> str:
        return f"LazyTensor({self.name!r}, {self.dtype}, {list(self.shape)})"


class Checkpoint(Mapping[str, LazyTensor]):
    """Read-only name -> LazyTensor mapping (insertion order = file order). `.files` lists sources."""

    def __init__(self, tensors: dict[str, LazyTensor], files: list[str], fmt: str, metadata=None):
        self._t, self.files, self.format, self.metadata = tensors, files, fmt, metadata or {}

    def __getitem__(self, k: str) -> LazyTensor:
        return self._t[k]

    def __iter__(self) -> Iterator[str]:
        return iter(self._t)

    def __len__(self) -> int:
        return len(self._t)

    @property
    def path(self) -> str:
        return self.files[0] if len(self.files) == 1 else os.path.dirname(self.files[0]) or "."

    def __repr__(self) -> str:
        return f"Checkpoint({self.format}, {len(self)} tensors, files={self.files})"


def _read_exact(path: str, offset: int, nbytes: int) -> bytearray:
    buf = bytearray(nbytes)
    with open(path, "rb") as f:
        f.seek(offset)
        n = f.readinto(buf)
    if n != nbytes:
        raise CheckpointError(f"{path}: truncated file: wanted {nbytes} bytes at offset {offset}, got {n}")
    return buf


# ---------------------------------------------------------------------------------------------
# safetensors


def read_safetensors_header(path: str) -> tuple[dict, int]:
    """-> (header dict without __metadata__ folded in, absolute offset of the data section)."""
    try:
        size = os.path.getsize(path)
    except OSError as e:
        raise CheckpointError(f"{path}: cannot open: {e}") from None
    if size < 8:
        raise CheckpointError(f"{path}: truncated file ({size} bytes): no safetensors header")
    with open(path, "rb") as f:
        (n,) = struct.unpack("<Q", f.read(8))
        if n > _MAX_HEADER or 8 + n > size:
            raise CheckpointError(f"{path}: bad safetensors header length {n} (file has {size} bytes); "
                                  "truncated or not a safetensors file")
        raw = f.read(n)
    try:
        header = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise CheckpointError(f"{path}: bad safetensors header (not JSON: {e})") from None
    if not isinstance(header, dict):
        raise CheckpointError(f"{path}: bad safetensors header (not a JSON object)")
    return header, 8 + n


def open_safetensors(path: str) -> Checkpoint:
    path = os.fspath(path)
    header, data_start = read_safetensors_header(path)
    data_len = os.path.getsize(path) - data_start
    meta = header.pop("__metadata__", None) or {}
    tensors: dict[str, LazyTensor] = {}
    entries = []
    for name, info in header.items():
        try:
            dt, shape, (b, e) = info["dtype"], tuple(int(s) for s in info["shape"]), info["data_offsets"]
        except (KeyError, TypeError, ValueError):
            raise CheckpointError(f"{path}: bad safetensors header entry for {name!r}: {info!r}") from None
        if dt not in _ST_DTYPES:
            raise CheckpointError(f"{path}: tensor {name!r} has unsupported dtype {dt!r}")
        dtype = _ST_DTYPES[dt]
        if e - b != math.prod(shape) * dtype.itemsize or b < 0:
            raise CheckpointError(f"{path}: bad safetensors header: tensor {name!r} {dt}{list(shape)} "
                                  f"spans bytes [{b}, {e})")
        if e > data_len:
            raise CheckpointError(f"{path}: truncated file: tensor {name!r} needs data bytes up to {e}, "
                                  f"file has {data_len} after the header")
        entries.append((b, name, shape, dtype))
    for b, name, shape, dtype in sorted(entries, key=lambda x: x[0]):  # file order = sequential reads
        off = data_start + b

        def reader(off=off, shape=shape, dtype=dtype):
            buf = _read_exact(path, off, math.prod(shape) * dtype.itemsize)
            return np.frombuffer(buf, dtype=dtype).reshape(shape)

        tensors[name] = LazyTensor(path, name, shape, dtype, reader)
    return Checkpoint(tensors, [path], "safetensors", meta)


def open_safetensors_index(index_path: str) -> Checkpoint:
    index_path = os.fspath(index_path)
    try:
        with open(index_path) as f:
            index = json.load(f)
        weight_map = index["weight_map"]
    except OSError as e:
        raise CheckpointError(f"{index_path}: cannot open: {e}") from None
    except (json.JSONDecodeError, KeyError, TypeError) as e:
        raise CheckpointError(f"{index_path}: bad safetensors index ({type(e).__name__}: {e})") from None
    root = os.path.dirname(index_path)
    shard_names = list(dict.fromkeys(weight_map.values()))
    missing = [s for s in shard_names if not os.path.isfile(os.path.join(root, s))]
    if missing:
        raise CheckpointError(f"{index_path}: missing shard file(s) {missing} (looked in {root or '.'})")
    shards = {s: open_safetensors(os.path.join(root, s)) for s in shard_names}
    tensors: dict[str, LazyTensor] = {}
    for s, ck in shards.items():  # shard order, file order within shards
        for name, t in ck.items():
            if weight_map.get(name) == s:
                tensors[name] = t
    absent = [(n, s) for n, s in weight_map.items() if n not in tensors]
    if absent:
        raise CheckpointError(f"{index_path}: {len(absent)} tensor(s) listed in the index are missing from "
                              f"their shard, e.g. {absent[:5]}")
    return Checkpoint(tensors, [os.path.join(root, s) for s in shard_names], "safetensors-sharded",
                      index.get("metadata"))


# ---------------------------------------------------------------------------------------------
# PyTorch zip (.pth / .pt / .bin) without torch


_TORCH_STORAGES = {
    "FloatStorage": np.float32, "DoubleStorage": np.float64, "HalfStorage": np.float16,
    "BFloat16Storage": ml_dtypes.bfloat16, "LongStorage": np.int64, "IntStorage": np.int32,
    "ShortStorage": np.int16, "CharStorage": np.int8, "ByteStorage": np.uint8, "BoolStorage": np.bool_,
}


class _StorageType:
    def __init__(self, name: str):
        self.name, self.dtype = name, np.dtype(_TORCH_STORAGES[name])


class _Storage:
    """A storage of the zip: `data/<key>`, raw bytes in the archive's byte order."""

    def __init__(self, zpath: str, entry: zipfile.ZipInfo, dtype: np.dtype, key: str, swap: bool):
        self.zpath, self.entry, self.dtype, self.key, self.swap = zpath, entry, dtype, key, swap

    @property
    def numel(self) -> int:
        return self.entry.file_size // self.dtype.itemsize

    def read(self) -> np.ndarray:
        with zipfile.ZipFile(self.zpath) as z, z.open(self.entry) as f:
            buf = bytearray(self.entry.file_size)
            n = f.readinto(buf)
        if n != len(buf):
            raise CheckpointError(f"{self.zpath}: truncated storage data/{self.key}")
        if self.swap and self.dtype.itemsize > 1:  # big-endian archive: swap bytes via a uint view
            u = np.frombuffer(buf, dtype=f"u{self.dtype.itemsize}").byteswap()
            return u.view(self.dtype)
        return np.frombuffer(buf, dtype=self.dtype)


class _PendingTensor:
    """What `_rebuild_tensor_v2` returns while unpickling; turned into a LazyTensor afterwards."""

    def __init__(self, storage: _Storage, offset: int, size, stride):
        self.storage, self.offset, self.shape, self.stride = storage, int(offset), tuple(size), tuple(stride)


def _rebuild_tensor_v2(storage, storage_offset, size, stride, requires_grad=False, backward_hooks=None,
                       metadata=None):
    return _PendingTensor(storage, storage_offset, size, stride)


def _rebuild_parameter(data, requires_grad=False, backward_hooks=None):
    return data


class _TorchUnpickler(pickle.Unpickler):
    """Resolves only tensor rebuilding, typed storages and OrderedDict; anything else is refused."""

    def __init__(self, f, zpath: str, z: zipfile.ZipFile, root: str, byteorder: str):
        super().__init__(f, encoding="utf-8")
        self.zpath, self.z, self.root, self.byteorder = zpath, z, root, byteorder

    def find_class(self, module: str, name: str):
        if module == "torch._utils" and name == "_rebuild_tensor_v2":
            return _rebuild_tensor_v2
        if module == "torch._utils" and name == "_rebuild_parameter":
            return _rebuild_parameter
        if module == "torch" and name in _TORCH_STORAGES:
            return _StorageType(name)
        if module == "collections" and name == "OrderedDict":
            return collections.OrderedDict
        raise CheckpointError(f"{self.zpath}: refusing to unpickle {module}.{name} (only tensors, storages "
                              "and dicts are allowed)")

    def persistent_load(self, pid):
        if not (isinstance(pid, tuple) and len(pid) >= 3 and pid[0] == "storage"):
            raise CheckpointError(f"{self.zpath}: unsupported persistent id {pid!r}")
        stype, key = pid[1], str(pid[2])
        if not isinstance(stype, _StorageType):
            raise CheckpointError(f"{self.zpath}: unsupported storage type {stype!r}")
        try:
            entry = self.z.getinfo(f"{self.root}data/{key}")
        except KeyError:
            raise CheckpointError(f"{self.zpath}: storage data/{key} is missing from the archive "
                                  "(truncated file?)") from None
        return _Storage(self.zpath, entry, stype.dtype, key, swap=self.byteorder == "big")


def _strided_reader(pt: _PendingTensor, path: str, name: str):
    st, shape, stride, off = pt.storage, pt.shape, pt.stride, pt.offset
    dtype = st.dtype
    if len(stride) != len(shape):
        raise CheckpointError(f"{path}: tensor {name!r}: stride {stride} does not match shape {shape}")
    need = off + 1 + sum((n - 1) * s for n, s in zip(shape, stride)) if all(shape) else off
    if need > st.numel:
        raise CheckpointError(f"{path}: tensor {name!r} {list(shape)} (offset {off}, stride {stride}) exceeds "
                              f"its storage data/{st.key} of {st.numel} elements (truncated file?)")

    def reader():
        flat = st.read()
        view = np.lib.stride_tricks.as_strided(flat[off:] if flat.size else flat, shape=shape,
                                               strides=tuple(s * dtype.itemsize for s in stride))
        return np.array(view, order="C")  # copy: C-contiguous, owns its memory

    return reader


def _flatten(obj, prefix: str, out: dict, path: str):
    if isinstance(obj, _PendingTensor):
        out[prefix] = obj
    elif isinstance(obj, dict):
        for k, v in obj.items():
            _flatten(v, f"{prefix}.{k}" if prefix else str(k), out, path)
    # other leaves (ints, strings, None) are metadata: ignored


def open_torch_zip(path: str) -> Checkpoint:
    path = os.fspath(path)
    try:
        z = zipfile.ZipFile(path)
    except (OSError, zipfile.BadZipFile) as e:
        with open(path, "rb") as f:
            magic = f.read(2)
        if magic == b"\x80\x02" or magic[:1] == b"\x80":
            raise CheckpointError(f"{path}: legacy (pre-1.6, non-zip) torch format is not supported; "
                                  "re-save it with torch.save(..., _use_new_zipfile_serialization=True)") from None
        raise CheckpointError(f"{path}: not a readable PyTorch zip checkpoint ({e}); truncated file?") from None
    with z:
        pkls = [n for n in z.namelist() if n.endswith("data.pkl") and n.count("/") <= 1]
        if not pkls:
            raise CheckpointError(f"{path}: no data.pkl in the archive (not a torch.save file?)")
        root = pkls[0][: -len("data.pkl")]
        byteorder = "little"
        if f"{root}byteorder" in z.namelist():
            byteorder = z.read(f"{root}byteorder").decode().strip()
        try:
            with z.open(pkls[0]) as f:
                obj = _TorchUnpickler(f, path, z, root, byteorder).load()
        except CheckpointError:
            raise
        except Exception as e:  # corrupted pickle stream
            raise CheckpointError(f"{path}: cannot unpickle {pkls[0]}: {type(e).__name__}: {e}") from None
    flat: dict[str, _PendingTensor] = {}
    _flatten(obj, "", flat, path)
    tensors = {n: LazyTensor(path, n, pt.shape, pt.storage.dtype, _strided_reader(pt, path, n))
               for n, pt in flat.items()}
    return Checkpoint(tensors, [path], "torch-zip")


# ---------------------------------------------------------------------------------------------


def open_checkpoint(path) -> Checkpoint:
    """Open a checkpoint lazily: `.safetensors`, `*.safetensors.index.json`, `.pth/.pt/.bin/.ckpt` (torch
    zip), or a directory holding exactly one of (index.json | one .safetensors | one .pth).

    Returns a Mapping name -> LazyTensor. Raises CheckpointError naming the file on any problem."""
    path = os.fspath(path)
    if os.path.isdir(path):
        names = sorted(os.listdir(path))
        idx = [n for n in names if n.endswith(".safetensors.index.json")]
        st = [n for n in names if n.endswith(".safetensors")]
        pth = [n for n in names if n.endswith((".pth", ".pt", ".bin", ".ckpt"))]
        for group in (idx, st if len(st) == 1 else [], pth if len(pth) == 1 else []):
            if len(group) == 1:
                return open_checkpoint(os.path.join(path, group[0]))
        raise CheckpointError(f"{path}: cannot tell which checkpoint to read in this directory "
                              f"(index files {idx}, safetensors {st}, torch files {pth})")
    if not os.path.exists(path):
        raise CheckpointError(f"{path}: no such file")
    if path.endswith(".json"):
        return open_safetensors_index(path)
    with open(path, "rb") as f:
        magic = f.read(9)
    if magic[:4] == b"PK\x03\x04" or path.endswith((".pth", ".pt", ".bin", ".ckpt")):
        return open_torch_zip(path)
    return open_safetensors(path)


def sha256_file(path: str, chunk: int = 16 << 20) -> str:
    import hashlib

    h = hashlib.sha256()
    with open(path, "rb") as f:
        while b := f.read(chunk):
            h.update(b)
    return h.hexdigest()


_NP_TO_ST = {v: k for k, v in _ST_DTYPES.items()}


def write_safetensors(path: str, tensors, metadata: dict | None = None) -> None:
    """Write a safetensors file, streaming: `tensors` is a Mapping or an iterable of (name, array) or
    (name, shape, dtype, fn) where fn() -> array is called only when that tensor is written (so a
    multi-GB file can be produced with one tensor in memory). Used by tests and tools."""
    items = list(tensors.items()) if isinstance(tensors, Mapping) else list(tensors)
    specs, header, off = [], {}, 0
    for it in items:
        if len(it) == 2:
            name, a = it
            a = np.asarray(a)
            shape, dt, fn = a.shape, a.dtype, (lambda a=a: a)
        else:
            name, shape, dt, fn = it
        dt = np.dtype(dt)
        n = math.prod(shape) * dt.itemsize
        header[name] = {"dtype": _NP_TO_ST[dt.newbyteorder("<") if dt.byteorder == ">" else dt],
                        "shape": list(shape), "data_offsets": [off, off + n]}
        specs.append((name, tuple(shape), dt, fn))
        off += n
    if metadata:
        header["__metadata__"] = {str(k): str(v) for k, v in metadata.items()}
    raw = json.dumps(header, separators=(",", ":")).encode()
    raw += b" " * (-len(raw) % 8)
    with open(path, "wb") as f:
        f.write(struct.pack("<Q", len(raw)))
        f.write(raw)
        for name, shape, dt, fn in specs:
            a = np.asarray(fn(), dtype=dt.newbyteorder("<") if dt.byteorder == ">" else dt)
            if a.shape != shape:
                raise ValueError(f"{path}: tensor {name!r} produced shape {a.shape}, declared {shape}")
            f.write(memoryview(np.ascontiguousarray(a.reshape(-1)).view(np.uint8)))

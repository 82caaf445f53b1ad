"""Scalar metrics as TensorBoard event files, without TensorFlow or tensorboard installed.

    w = EventWriter("runs/small/tb")          # events.out.tfevents.<time>.<host>.<pid> inside
    w.scalars(step, {"loss": 1.2, "lr": 1e-4})
    w.close()
    read_scalars("runs/small/tb")             # {"loss": [(step, value), ...], ...}

An event file is a sequence of TFRecords (little-endian u64 length, masked CRC-32C of the length,
the payload, masked CRC-32C of the payload), each payload a serialized `tensorflow.Event` protobuf.
We write only the few fields TensorBoard needs for scalars (wall_time=1 double, step=2 int64,
file_version=3 string, summary=5 {value=1 {tag=1 string, simple_value=2 float}}), encoded by hand:
the format is small and stable, and this keeps TensorFlow and protobuf out of our dependencies.
`tensorboard --logdir runs/` reads the files.
"""

from __future__ import annotations

import os
import socket
import struct
import time
from pathlib import Path

# ---------------------------------------------------------------------------------------------
# CRC-32C (Castagnoli), reflected polynomial 0x82F63B78, as TFRecord uses it.

_CRC_TABLE = []
for _i in range(256):
    _c = _i
    for _ in range(8):
        _c = (_c >> 1) ^ 0x82F63B78 if _c & 1 else _c >> 1
    _CRC_TABLE.append(_c)


def crc32c(data: bytes) -> int:
    crc = 0xFFFFFFFF
    for b in data:
        crc = _CRC_TABLE[(crc ^ b) & 0xFF] ^ (crc >> 8)
    return crc ^ 0xFFFFFFFF


def _masked_crc(data: bytes) -> int:
    c = crc32c(data)
    return (((c >> 15) | (c << 17)) + 0xA282EAD8) & 0xFFFFFFFF


# ---------------------------------------------------------------------------------------------
# protobuf wire format (varints, length-delimited fields)


def _varint(n: int) -> bytes:
    n &= (1 << 64) - 1  # int64 two's complement, as protobuf encodes negative ints
    out = bytearray()
    while True:
        b = n & 0x7F
        n >>= 7
        out.append(b | (0x80 if n else 0))
        if not n:
            return bytes(out)


def _field(num: int, wire: int, payload: bytes) -> bytes:
    return _varint((num << 3) | wire) + payload


def _bytes_field(num: int, data: bytes) -> bytes:
    return _field(num, 2, _varint(len(data)) + data)


def encode_event(wall_time: float, step: int | None = None, *, file_version: str | None = None,
                 scalars: dict[str, float] | None = None) -> bytes:
    out = _field(1, 1, struct.pack("<d", wall_time))
    if step is not None:
        out += _field(2, 0, _varint(int(step)))
    if file_version is not None:
        out += _bytes_field(3, file_version.encode())
    if scalars:
        values = b"".join(_bytes_field(1, _bytes_field(1, tag.encode()) + _field(2, 5, struct.pack("<f", float(v))))
                          for tag, v in scalars.items())
        out += _bytes_field(5, values)
    return out


def _record(payload: bytes) -> bytes:
    n = struct.pack("<Q", len(payload))
    return n + struct.pack("<I", _masked_crc(n)) + payload + struct.pack("<I", _masked_crc(payload))


class EventWriter:
    """Append-only TensorBoard scalar log in ``logdir`` (one new file per writer)."""

    def __init__(self, logdir: str | os.PathLike):
        self.dir = Path(logdir)
        self.dir.mkdir(parents=True, exist_ok=True)
        name = f"events.out.tfevents.{int(time.time())}.{socket.gethostname()}.{os.getpid()}"
        self.path = self.dir / name
        self._f = open(self.path, "ab")
        self._f.write(_record(encode_event(time.time(), 0, file_version="brain.Event:2")))
        self._f.flush()

    def scalars(self, step: int, values: dict[str, float]) -> None:
        self._f.write(_record(encode_event(time.time(), step, scalars=values)))
        self._f.flush()

    def close(self) -> None:
        if not self._f.closed:
            self._f.close()


# ---------------------------------------------------------------------------------------------
# reading back (tests; quick looks without tensorboard)


def _read_varint(buf: bytes, i: int) -> tuple[int, int]:
    shift = n = 0
    while True:
        b = buf[i]
        i += 1
        n |= (b & 0x7F) << shift
        shift += 7
        if not b & 0x80:
            return n, i


def _fields(buf: bytes):
    i = 0
    while i < len(buf):
        key, i = _read_varint(buf, i)
        num, wire = key >> 3, key & 7
        if wire == 0:
            v, i = _read_varint(buf, i)
        elif wire == 1:
            v, i = buf[i:i + 8], i + 8
        elif wire == 5:
            v, i = buf[i:i + 4], i + 4
        elif wire == 2:
            n, i = _read_varint(buf, i)
            v, i = buf[i:i + n], i + n
        else:
            raise ValueError(f"unsupported protobuf wire type {wire}")
        yield num, v


def read_records(path: str | os.PathLike):
    """Payloads of a TFRecord file, checking both CRCs (ValueError naming the file and offset)."""
    data = Path(path).read_bytes()
    i = 0
    while i < len(data):
        if i + 12 > len(data):
            raise ValueError(f"{path}: truncated record header at byte {i}")
        head = data[i:i + 8]
        (n,) = struct.unpack("<Q", head)
        if struct.unpack("<I", data[i + 8:i + 12])[0] != _masked_crc(head):
            raise ValueError(f"{path}: bad length CRC at byte {i}")
        payload = data[i + 12:i + 12 + n]
        crc = data[i + 12 + n:i + 16 + n]
        if len(payload) != n or len(crc) != 4 or struct.unpack("<I", crc)[0] != _masked_crc(payload):
            raise ValueError(f"{path}: truncated or corrupt record at byte {i}")
        yield payload
        i += 16 + n


def read_scalars(logdir: str | os.PathLike) -> dict[str, list[tuple[int, float]]]:
    out: dict[str, list[tuple[int, float]]] = {}
    for path in sorted(Path(logdir).glob("events.out.tfevents.*")):
        for payload in read_records(path):
            step = 0
            for num, v in _fields(payload):
                if num == 2:
                    step = v
                elif num == 5:
                    for _, value in _fields(v):
                        tag, x = None, None
                        for vn, vv in _fields(value):
                            if vn == 1:
                                tag = vv.decode()
                            elif vn == 2:
                                (x,) = struct.unpack("<f", vv)
                        if tag is not None and x is not None:
                            out.setdefault(tag, []).append((step, x))
    return out


# ---------------------------------------------------------------------------------------------
# per-step bookkeeping shared by the training loops


def _drop_steps_after(path: str, start: int) -> None:
    """Keep only the lines of a metrics JSONL file with ``step <= start``. A run killed after its last
    checkpoint logged steps that its resumption (from ``start``) runs again; without this the file
    would hold those steps twice. A torn last line (the kill came mid-write) goes too. The file is
    replaced atomically, and only when it changes. (TensorBoard's event files are
    append-only and keep the old points; its charts then show both.)"""
    import json

    if not os.path.exists(path):
        return
    with open(path) as f:
        lines = f.readlines()
    keep = []
    for line in lines:
        try:
            if int(json.loads(line)["step"]) <= start:
                keep.append(line if line.endswith("\n") else line + "\n")
        except (ValueError, KeyError, TypeError):
            pass
    if keep != lines:
        tmp = path + ".tmp"
        with open(tmp, "w") as f:
            f.writelines(keep)
        os.replace(tmp, path)


class RunLog:
    """What every training loop does with a step's metrics: a JSONL line and TensorBoard scalars in
    ``log_dir`` (if given; process 0 only), a tqdm bar (``progress``; default: stderr is a terminal),
    and every ``log_every`` steps a line with steps/s and examples/s measured after the first step
    (which includes compilation). ``self.print`` is the print function to use meanwhile (the bar's
    ``write`` while a bar is shown)."""

    def __init__(self, log_dir, total: int, start: int, *, log_every: int, fmt, print_fn=print,
                 progress: bool | None = None, name: str = "step", jsonl: str = "metrics.jsonl", tb: str = "tb"):
        import sys

        import jax

        main = jax.process_index() == 0
        self.total, self.log_every, self.fmt, self.name = total, log_every, fmt, name
        if log_dir and main:
            _drop_steps_after(os.path.join(log_dir, jsonl), start)
        self._f = open(os.path.join(log_dir, jsonl), "a") if log_dir and main else None
        self._tb = EventWriter(os.path.join(log_dir, tb)) if self._f is not None else None
        self._bar = None
        if (sys.stderr.isatty() if progress is None else progress) and main:
            from tqdm.auto import tqdm

            self._bar = tqdm(total=total, initial=start, desc=name, unit="step", dynamic_ncols=True)
        self.print = self._bar.write if self._bar is not None and print_fn is print else print_fn
        self._t_start, self._t0, self._n0 = time.perf_counter(), None, 0

    def record(self, step: int, m: dict, batch_size: int) -> None:
        """m: this step's float metrics (``m["step"] == step``)."""
        import json

        if self._f is not None:
            self._f.write(json.dumps(m) + "\n")
            self._tb.scalars(step, {k: v for k, v in m.items() if k != "step"})
        now, rate = time.perf_counter(), 0.0
        if self._t0 is None:  # the first step includes compilation: rates are measured after it
            self._t0, self._n0 = now, step
            if self.log_every:
                self.print(f"{self.name} {step}/{self.total} {self.fmt(m)} | first step (incl. compile) "
                           f"{now - self._t_start:.1f} s")
        else:
            rate = (step - self._n0) / max(now - self._t0, 1e-9)
            if self.log_every and (step % self.log_every == 0 or step == self.total):
                self.print(f"{self.name} {step}/{self.total} {self.fmt(m)} | {rate:.2f} steps/s "
                           f"{rate * batch_size:.1f} ex/s")
        if self._bar is not None:
            self._bar.set_postfix_str(f"{self.fmt(m)} | {rate * batch_size:.1f} ex/s", refresh=False)
            self._bar.update(1)

    def elapsed(self) -> float:
        return time.perf_counter() - self._t_start

    def close(self) -> None:
        if self._f is not None:
            self._f.close()
            self._tb.close()
        if self._bar is not None:
            self._bar.close()

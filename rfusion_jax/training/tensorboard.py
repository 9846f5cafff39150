"""TensorBoard scalars beside ``metrics.jsonl``, with no dependency (``train.tensorboard``).

A training run writes each chunk's numbers to ``<train.out_dir>/tb/events.out.tfevents.*``,
the file ``tensorboard --logdir <train.out_dir>`` reads. The format is small enough to write
here (no TensorFlow, PyTorch or tensorboardX): a sequence of TFRecords, each

    uint64 length (little-endian) · uint32 masked CRC-32C of those 8 bytes ·
    data (length bytes) · uint32 masked CRC-32C of data

(masked CRC: ``((crc >> 15 | crc << 17) + 0xA282EAD8) mod 2**32``), and each record's data an
``Event`` protobuf: ``wall_time`` (field 1, double), ``step`` (2, int64), ``file_version`` (3,
string; the first record, ``brain.Event:2``) or ``summary`` (5), a ``Summary`` of repeated
``value`` (1), each a ``tag`` (1, string) and a ``simple_value`` (2, float32). The tag is the
metrics key (``return``, ``loss``, ``env_steps_per_s``…; a list such as ``return_per_agent``
becomes ``return_per_agent/0``, ``/1``…); the step is the record's ``env_steps``.

Every chunk's event is appended and the file closed at once, so a killed run keeps every chunk
it logged. A resumed run drops the events of the chunks its checkpoint does not hold, as it
drops their ``metrics.jsonl`` lines: the events up to the kept step move into a new file and the
old files go. :func:`read_events` reads a file back, checking both CRCs of every record. No JAX
import.
"""

from __future__ import annotations

import math
import os
import socket
import struct
import time
from pathlib import Path
from typing import Any

FILE_VERSION = "brain.Event:2"
#: metrics keys that are not curves: the chunk index (the step is ``env_steps``)
NOT_SCALARS = ("chunk", "env_steps")


def _crc32c_table() -> tuple[int, ...]:
    table = []
    for n in range(256):
        c = n
        for _ in range(8):
            c = (c >> 1) ^ 0x82F63B78 if c & 1 else c >> 1  # Castagnoli, reflected
        table.append(c)
    return tuple(table)


_CRC32C = _crc32c_table()


def crc32c(data: bytes) -> int:
    """CRC-32C (Castagnoli) of ``data``: ``crc32c(b"123456789") == 0xE3069283``."""
    c = 0xFFFFFFFF
    for b in data:
        c = _CRC32C[(c ^ b) & 0xFF] ^ (c >> 8)
    return c ^ 0xFFFFFFFF


def masked_crc(data: bytes) -> int:
    """TFRecord's masked CRC-32C of ``data``."""
    c = crc32c(data)
    return (((c >> 15) | (c << 17)) + 0xA282EAD8) & 0xFFFFFFFF


def frame(data: bytes) -> bytes:
    """One TFRecord around ``data``."""
    head = struct.pack("<Q", len(data))
    return head + struct.pack("<I", masked_crc(head)) + data + struct.pack("<I", masked_crc(data))


# ------------------------------------------------------------------------- protobuf, by hand
def _varint(n: int) -> bytes:
    n &= (1 << 64) - 1  # int64: a negative value is its two's complement, 10 bytes
    out = bytearray()
    while True:
        low = n & 0x7F
        n >>= 7
        if n:
            out.append(low | 0x80)
        else:
            out.append(low)
            return bytes(out)


def _key(field: int, wire: int) -> bytes:
    return _varint(field << 3 | wire)


def _bytes_field(field: int, payload: bytes) -> bytes:
    return _key(field, 2) + _varint(len(payload)) + payload


def encode_event(
    wall_time: float,
    step: int,
    scalars: dict[str, float] | None = None,
    file_version: str | None = None,
) -> bytes:
    """An ``Event`` message: the time (s since the epoch), the step, and either the file's
    version record or a ``Summary`` of ``scalars`` (tag -> value, stored as float32)."""
    out = _key(1, 1) + struct.pack("<d", float(wall_time))
    if step:
        out += _key(2, 0) + _varint(int(step))
    if file_version is not None:
        out += _bytes_field(3, file_version.encode())
    if scalars:
        values = b"".join(
            _bytes_field(1, _bytes_field(1, tag.encode()) + _key(2, 5) + struct.pack("<f", v))
            for tag, v in scalars.items()
        )
        out += _bytes_field(5, values)
    return out


def _fields(buf: bytes) -> list[tuple[int, int, Any]]:
    """(field, wire type, value) of a protobuf message: an int for varints, bytes for
    fixed64 / fixed32 / length-delimited fields."""
    out, i = [], 0

    def varint() -> int:
        nonlocal i
        n = shift = 0
        while True:
            if i >= len(buf):
                raise ValueError("protobuf message ends inside a varint")
            b = buf[i]
            i += 1
            n |= (b & 0x7F) << shift
            shift += 7
            if not b & 0x80:
                return n

    while i < len(buf):
        key = varint()
        field, wire = key >> 3, key & 7
        if wire == 0:
            val: Any = varint()
        elif wire in (1, 5):
            size = 8 if wire == 1 else 4
            val, i = buf[i : i + size], i + size
        elif wire == 2:
            size = varint()
            val, i = buf[i : i + size], i + size
        else:
            raise ValueError(
                f"protobuf wire type {wire} (field {field}) is not one TensorBoard uses"
            )
        if i > len(buf):
            raise ValueError(f"protobuf field {field} runs past the end of its message")
        out.append((field, wire, val))
    return out


def decode_event(data: bytes) -> dict:
    """The ``Event`` fields written here: ``wall_time``, ``step``, ``file_version`` (or None)
    and ``scalars`` (tag -> float)."""
    ev: dict[str, Any] = {"wall_time": 0.0, "step": 0, "file_version": None, "scalars": {}}
    for field, wire, val in _fields(data):
        if field == 1 and wire == 1:
            ev["wall_time"] = struct.unpack("<d", val)[0]
        elif field == 2 and wire == 0:
            ev["step"] = val - (1 << 64) if val >= 1 << 63 else val
        elif field == 3 and wire == 2:
            ev["file_version"] = val.decode()
        elif field == 5 and wire == 2:
            for vf, vw, value in _fields(val):
                if vf != 1 or vw != 2:
                    continue
                tag, x = None, None
                for f, w, v in _fields(value):
                    if f == 1 and w == 2:
                        tag = v.decode()
                    elif f == 2 and w == 5:
                        x = struct.unpack("<f", v)[0]
                if tag is not None and x is not None:
                    ev["scalars"][tag] = x
    return ev


def _scan(raw: bytes, name: str) -> tuple[list[bytes], str | None]:
    """The data of the TFRecords in ``raw`` up to the first that fails to read, and what
    failed there (None: the whole file read)."""
    out, i = [], 0
    while i < len(raw):
        where = f"{name}: record {len(out)} at byte {i}"
        if i + 12 > len(raw):
            return out, f"{where}: the file ends in its header"
        head = raw[i : i + 8]
        (n,) = struct.unpack("<Q", head)
        if struct.unpack("<I", raw[i + 8 : i + 12])[0] != masked_crc(head):
            return out, f"{where}: length CRC mismatch"
        end = i + 16 + n
        if end > len(raw):
            return out, f"{where}: the file ends in its data"
        data = raw[i + 12 : end - 4]
        if struct.unpack("<I", raw[end - 4 : end])[0] != masked_crc(data):
            return out, f"{where}: data CRC mismatch"
        out.append(data)
        i = end
    return out, None


def read_records(path: str | Path) -> list[bytes]:
    """The data of every TFRecord in ``path``; raises ValueError naming the record and the
    byte offset where a CRC does not match or the file ends inside a record."""
    out, err = _scan(Path(path).read_bytes(), str(path))
    if err is not None:
        raise ValueError(err)
    return out


def read_events(path: str | Path) -> list[dict]:
    """Every event of a TensorBoard events file (:func:`decode_event`), CRCs checked."""
    return [decode_event(d) for d in read_records(path)]


def scalars_of(rec: dict) -> dict[str, float]:
    """The curves of a ``metrics.jsonl`` record: every finite number but :data:`NOT_SCALARS`;
    a list of numbers becomes ``key/0``, ``key/1``…"""
    out: dict[str, float] = {}

    def put(tag: str, v: Any) -> None:
        if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v):
            out[tag] = float(v)

    for k, v in rec.items():
        if k in NOT_SCALARS:
            continue
        if isinstance(v, (list, tuple)):
            for i, x in enumerate(v):
                put(f"{k}/{i}", x)
        else:
            put(k, v)
    return out


class ScalarWriter:
    """Appends one event per ``metrics.jsonl`` record to an events file in ``log_dir``.

    ``keep_step``: on opening, the events of earlier files in ``log_dir`` at steps ≤ this (a
    resumed run's kept chunks) are carried into the new file and those files removed; -1 (a
    new run) drops them all."""

    def __init__(self, log_dir: str | Path, keep_step: int = -1) -> None:
        self.log_dir = Path(log_dir)
        self.log_dir.mkdir(parents=True, exist_ok=True)
        old = sorted(self.log_dir.glob("events.out.tfevents.*"))
        kept: list[dict] = []
        for p in old:
            # a killed run's half-written last record: the records before it are kept
            events = [decode_event(d) for d in _scan(p.read_bytes(), str(p))[0]]
            kept += [e for e in events if e["scalars"] and e["step"] <= keep_step]
        stamp = f"{time.time():.6f}".replace(".", "")
        self.path = self.log_dir / (
            f"events.out.tfevents.{stamp[:10]}.{socket.gethostname()}.{os.getpid()}.{stamp[10:]}"
        )
        body = frame(encode_event(time.time(), 0, file_version=FILE_VERSION))
        body += b"".join(frame(encode_event(e["wall_time"], e["step"], e["scalars"])) for e in kept)
        tmp = self.path.with_name(self.path.name + ".tmp")
        tmp.write_bytes(body)
        os.replace(tmp, self.path)
        for p in old:
            p.unlink()

    def add(self, step: int, scalars: dict[str, float], wall_time: float | None = None) -> None:
        """Append one event of ``scalars`` at ``step`` (now, unless ``wall_time``)."""
        data = frame(encode_event(time.time() if wall_time is None else wall_time, step, scalars))
        with open(self.path, "ab") as f:
            f.write(data)

    def add_record(self, rec: dict) -> None:
        """Append a ``metrics.jsonl`` record: its :func:`scalars_of` at its ``env_steps``."""
        self.add(int(rec["env_steps"]), scalars_of(rec))


__all__ = [
    "FILE_VERSION",
    "crc32c",
    "masked_crc",
    "frame",
    "encode_event",
    "decode_event",
    "read_records",
    "read_events",
    "scalars_of",
    "ScalarWriter",
]

"""The runtime's run log, written as the run goes: ``log.mcap`` (Foxglove-native MCAP) and
``log.jsonl`` (the loop events, one per line).

:class:`RunLog` streams MCAP with JSON messages in small chunks (``CHUNK_BYTES``), the file
flushed after each one, so a killed run keeps every message up to its last complete chunk and
:func:`read_log` recovers such a file (``truncated=True``, with a warning saying how far it
got). Channels (docs/foxglove.md lists them all):

* the loop events (``/vantage_point``, ``/grasp``, ``/rfid_check``, ``/relocalize``, any other
  ``/<event>``) under typed schemas (``rfusion.VantagePoint``, ...), each also a
  ``foxglove.Log`` line on ``/log``;
* Foxglove's well-known schemas (:mod:`rfusion_jax.runtime.foxglove`): ``/tf`` (world → base
  → tool → camera, tx, rx), ``/camera/depth`` (32FC1) with ``/camera/calibration``,
  ``/fusion/candidates`` and ``/fusion/centers`` (point clouds), ``/scene/*`` (scene updates:
  the estimate, the range spheroid, the path, the attention mask, the grasp, the pile);
* raw records (``/backend/<method>``, ``/rf/reading``: :mod:`.backends.record`) for replay.

The resolved config goes in as metadata (``rfusion.config``) and attachments
(``config.yaml``; the policy's ``policy.json``, the robot YAML when the run names them); the
run's ``meta`` as the ``rfusion.run`` metadata. No JAX import.
"""

from __future__ import annotations

import base64
import json
import math
import time
import warnings
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import yaml

from rfusion_jax.config import Config
from rfusion_jax.geometry import tool_rotation
from rfusion_jax.runtime import foxglove as fx
from rfusion_jax.runtime import foxglove_scene as viz
from rfusion_jax.runtime.log_schemas import EVENT_SCHEMAS, LEVELS, OTHER_EVENT, record_schema
from rfusion_jax.world.ur5e import base_position

CHUNK_BYTES = 32 * 1024  # an MCAP chunk is written (and the file flushed) past this size


def jsonable(x: Any) -> Any:
    """``x`` with NumPy arrays and scalars turned into lists and numbers (for JSON)."""
    if isinstance(x, dict):
        return {k: jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, np.ndarray) or isinstance(x, np.generic):
        return x.tolist()
    return x


def finite_json(x: Any) -> Any:
    """:func:`jsonable`, with NaN and ±inf as None (strict JSON, which Foxglove parses)."""
    x = jsonable(x)
    if isinstance(x, dict):
        return {k: finite_json(v) for k, v in x.items()}
    if isinstance(x, list):
        return [finite_json(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def encode_array(a: Any) -> dict:
    """A NumPy array or scalar as ``{"dtype", "shape", "b64"}``: its bytes, lossless."""
    arr = np.asarray(a)
    if arr.dtype == object:
        raise TypeError(f"cannot encode an object array {arr!r}")
    return {
        "dtype": arr.dtype.str,  # with the byte order, e.g. "<f4"
        "shape": list(arr.shape),
        "b64": base64.b64encode(arr.tobytes(order="C")).decode("ascii"),
    }


def is_encoded_array(x: Any) -> bool:
    return isinstance(x, dict) and set(x) == {"dtype", "shape", "b64"}


def decode_array(d: dict) -> Any:
    """The array :func:`encode_array` encoded (a NumPy scalar for shape ``[]``)."""
    arr = np.frombuffer(base64.b64decode(d["b64"]), dtype=np.dtype(d["dtype"]))
    arr = arr.reshape(tuple(d["shape"])).copy()
    return arr[()] if arr.ndim == 0 else arr


def decode_arrays(x: Any) -> Any:
    """``x`` (decoded JSON) with every encoded array decoded, recursively."""
    if is_encoded_array(x):
        return decode_array(x)
    if isinstance(x, dict):
        return {k: decode_arrays(v) for k, v in x.items()}
    if isinstance(x, list):
        return [decode_arrays(v) for v in x]
    return x


class _Mcap:
    """An MCAP writer that registers schemas and channels on first use and flushes the file
    after each chunk it finishes."""

    def __init__(self, path: Path, chunk_bytes: int = CHUNK_BYTES):
        from mcap.writer import CompressionType, Writer

        self.f = open(path, "wb")  # noqa: SIM115 (closed by close())
        self.w = Writer(self.f, chunk_size=int(chunk_bytes), compression=CompressionType.ZSTD)
        self.w.start(profile="", library="rfusion_jax")
        self.f.flush()
        self.schemas: dict[str, int] = {}
        self.channels: dict[str, int] = {}
        self.seq = 0

    def channel(self, topic: str, schema: dict, kind: str) -> int:
        if topic not in self.channels:
            name = schema["title"]
            if name not in self.schemas:
                self.schemas[name] = self.w.register_schema(
                    name=name, encoding="jsonschema", data=json.dumps(schema).encode()
                )
            self.channels[topic] = self.w.register_channel(
                topic=topic,
                message_encoding="json",
                schema_id=self.schemas[name],
                metadata={"rfusion": kind},
            )
        return self.channels[topic]

    def write(self, topic: str, schema: dict, kind: str, msg: dict, time_ns: int) -> None:
        ch = self.channel(topic, schema, kind)
        data = json.dumps(msg, allow_nan=False, separators=(",", ":")).encode()
        self.w.add_message(ch, log_time=time_ns, publish_time=time_ns, sequence=self.seq, data=data)
        self.seq += 1
        self.f.flush()  # a chunk just finished is on disk (nothing else is buffered)

    def flush(self) -> None:
        self.w.flush()  # finishes the chunk in progress

    def close(self) -> None:
        self.w.finish()
        self.f.close()


class RunLog:
    """The run log in ``out_dir`` (module docstring); a context manager. ``meta``: what the
    run was (policy path, command, seed, backend...), JSON-able."""

    def __init__(
        self,
        out_dir: Path,
        cfg: Config,
        *,
        meta: dict | None = None,
        chunk_bytes: int = CHUNK_BYTES,
    ) -> None:
        self.out = Path(out_dir)
        self.out.mkdir(parents=True, exist_ok=True)
        self.cfg = cfg
        self.meta = dict(meta or {})
        self.trial = 0
        self.path = self.out / "log.mcap"
        self._jsonl = open(self.out / "log.jsonl", "w")  # noqa: SIM115 (closed by close())
        self._mcap = _Mcap(self.path, chunk_bytes)
        self._closed = False
        self._scene = viz.SceneState()
        self._metadata()
        self._static_frames(time.time_ns())
        self._mcap.flush()  # the metadata and the static frames are on disk before any event

    # ------------------------------------------------------------------- setup
    def _metadata(self) -> None:
        w, now = self._mcap.w, time.time_ns()
        cfg_dict = self.cfg.to_dict()
        w.add_metadata("rfusion.run", {k: json.dumps(jsonable(v)) for k, v in self.meta.items()})
        w.add_metadata("rfusion.config", {"json": json.dumps(jsonable(cfg_dict))})
        cfg_yaml = yaml.safe_dump(jsonable(cfg_dict), sort_keys=False).encode()
        w.add_attachment(now, now, "config.yaml", "application/yaml", cfg_yaml)
        files = {"policy": ("policy.json", "application/json"), "robot": (None, "application/yaml")}
        for key, (name, media) in files.items():
            if not self.meta.get(key):
                continue
            p = Path(self.meta[key])
            p = p.with_name(name) if name else p
            if p.is_file():
                w.add_attachment(now, now, name or p.name, media, p.read_bytes())
        self._mcap.f.flush()

    def _static_frames(self, t: int) -> None:
        tc = self.cfg.tool
        eye = np.eye(3)
        self._tf(t, "world", "base", base_position(self.cfg), eye)
        self._tf(t, "tool", "camera", tc.camera_offset_m, eye)
        self._tf(t, "tool", "tx", tc.tx_offset_m, eye)
        self._tf(t, "tool", "rx", tc.rx_offset_m, eye)

    def _tf(self, t: int, parent: str, child: str, trans: Any, rot: Any) -> None:
        self._fox(
            "/tf", "foxglove.FrameTransform", fx.frame_transform(t, parent, child, trans, rot), t
        )

    def _fox(self, topic: str, schema: str, msg: dict, t: int) -> None:
        self._mcap.write(topic, fx.SCHEMAS[schema], "foxglove", msg, t)

    # ------------------------------------------------------------ what callers log
    def event(self, e: dict) -> None:
        """One loop event (``runtime/loop.py``'s ``log`` callback), stamped with ``trial``
        (:meth:`begin_trial`'s when missing) and ``time_ns`` (now when missing). Its
        ``viz`` entry (arrays for the 3-D panel) goes to the Foxglove channels only."""
        e = dict(e)
        extra = e.pop("viz", None) or {}
        t = int(e.pop("time_ns", None) or time.time_ns())
        out = finite_json({"trial": int(e.pop("trial", self.trial)), "time_ns": t, **e})
        name = str(out["event"])
        if not name or "/" in name:
            raise ValueError(f"event name {name!r} must be a plain word")
        self._jsonl.write(json.dumps(out, allow_nan=False) + "\n")
        self._jsonl.flush()
        self._mcap.write("/" + name, EVENT_SCHEMAS.get(name, OTHER_EVENT), "event", out, t)
        level = LEVELS.get(name, fx.INFO)
        self._fox("/log", "foxglove.Log", fx.log_message(t, viz.describe(out), level), t)
        for topic, schema, msg in viz.event_messages(self.cfg, self._scene, out, extra, t):
            self._fox(topic, schema, msg, t)

    def record(self, topic: str, payload: dict, schema: dict | None = None) -> None:
        """A raw JSON message on ``topic`` (``/backend/move_to``, ...), under ``schema`` (on
        the topic's first message; default :func:`record_schema`). ``payload`` must be
        JSON-able (NumPy values become lists and numbers; encode arrays that must stay exact
        with :func:`encode_array`); ``time_ns`` is added when missing."""
        if not topic.startswith("/"):
            raise ValueError(f"record topic {topic!r} must start with '/'")
        msg = finite_json(payload)
        t = int(msg.setdefault("time_ns", time.time_ns()))
        self._mcap.write(topic, schema or record_schema(topic), "record", msg, t)

    def begin_trial(self, trial: int) -> None:
        """Trial ``trial`` starts: events without a ``trial`` get it; the 3-D scene clears."""
        self.trial = int(trial)
        t = time.time_ns()
        for topic, msg in viz.clear_scene(self._scene, t):
            self._fox(topic, "foxglove.SceneUpdate", msg, t)

    def tool_pose(self, pos_m: Any, yaw_rad: float, time_ns: int | None = None) -> None:
        """The tool's pose (world frame): the base → tool transform on ``/tf``."""
        t = int(time_ns or time.time_ns())
        trans = np.asarray(pos_m, np.float64) - base_position(self.cfg)
        self._tf(t, "base", "tool", trans, tool_rotation(float(yaw_rad), np))

    def depth_image(self, depth: Any, time_ns: int | None = None) -> None:
        """A depth image (H, W) m: ``/camera/depth`` (32FC1) and ``/camera/calibration``."""
        t = int(time_ns or time.time_ns())
        self._fox("/camera/depth", "foxglove.RawImage", fx.raw_depth_image(t, depth), t)
        cal = fx.camera_calibration(t, self.cfg.camera)
        self._fox("/camera/calibration", "foxglove.CameraCalibration", cal, t)

    def pile(self, obj_pos_m: Any, radius_m: Any, active: Any, target: int = -1) -> None:
        """The pile's items (the twin knows them): spheres on ``/scene/pile``, the target's
        red."""
        t = time.time_ns()
        self._fox("/scene/pile", "foxglove.SceneUpdate", viz.pile(obj_pos_m, radius_m, active,
                                                                  target, t), t)  # fmt: skip

    def flush(self) -> None:
        """Finish the chunk in progress (e.g. at the end of a trial) and flush both files."""
        if not self._closed:
            self._mcap.flush()
            self._jsonl.flush()

    def close(self) -> None:
        """Finish the MCAP file (summary, indexes); idempotent."""
        if self._closed:
            return
        self._closed = True
        try:
            self._mcap.close()
        finally:
            self._jsonl.close()

    def __enter__(self) -> RunLog:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


# ------------------------------------------------------------------------------ reading


class TruncatedLogWarning(UserWarning):
    """A log file ended (or was damaged) before its footer: read up to the damage."""


class LogRead(NamedTuple):
    messages: list[tuple[str, dict]]  # (topic, decoded JSON) in log order
    metadata: dict  # MCAP metadata by name (JSON values decoded); "attachments": name → bytes
    truncated: bool  # the file ended or was damaged before its footer


class LogChannel(NamedTuple):
    topic: str
    schema_name: str
    schema: dict | None  # the JSON schema (None for another schema encoding)
    message_encoding: str
    kind: str  # "event", "foxglove" or "record"


def _scan(path: str | Path) -> tuple[list, dict[int, LogChannel], dict, bool]:
    """Every message of an MCAP file in file order, chunk by chunk, up to the first damage:
    (messages (channel id, record), channels, metadata, truncated)."""
    from mcap.records import Attachment, Channel, Footer, Message, Metadata, Schema
    from mcap.stream_reader import StreamReader

    path = Path(path)
    size = path.stat().st_size
    schemas: dict[int, Any] = {}
    channels: dict[int, LogChannel] = {}
    metadata: dict = {"attachments": {}}
    msgs: list = []
    footer, good, err = False, 0, None
    with open(path, "rb") as f:
        try:
            for rec in StreamReader(f, validate_crcs=True).records:
                if isinstance(rec, Schema):
                    schemas[rec.id] = rec
                elif isinstance(rec, Channel):
                    s = schemas.get(rec.schema_id)
                    js = (
                        json.loads(s.data) if s is not None and s.encoding == "jsonschema" else None
                    )
                    name = s.name if s is not None else ""
                    kind = rec.metadata.get("rfusion", "")
                    channels[rec.id] = LogChannel(rec.topic, name, js, rec.message_encoding, kind)
                elif isinstance(rec, Message):
                    msgs.append(rec)
                elif isinstance(rec, Metadata):
                    metadata[rec.name] = {k: _maybe_json(v) for k, v in rec.metadata.items()}
                elif isinstance(rec, Attachment):
                    metadata["attachments"][rec.name] = bytes(rec.data)
                elif isinstance(rec, Footer):
                    footer = True
                good = f.tell()
        except Exception as e:  # noqa: BLE001 (a cut or damaged file fails in many ways)
            err = e
    truncated = not footer or err is not None
    if truncated:
        why = f"{type(err).__name__}: {err}" if err is not None else "no footer"
        warnings.warn(
            f"{path}: the log is truncated or damaged after byte {good} of {size} ({why}); "
            f"read {len(msgs)} messages up to there",
            TruncatedLogWarning,
            stacklevel=3,
        )
    if "rfusion.config" in metadata:
        metadata["config"] = metadata.pop("rfusion.config").get("json")
    if "rfusion.run" in metadata:
        metadata["run"] = metadata.pop("rfusion.run")
    return msgs, channels, metadata, truncated


def _maybe_json(v: str) -> Any:
    try:
        return json.loads(v)
    except ValueError:
        return v


def read_log(path: str | Path) -> LogRead:
    """Every message of a run log in log order, its metadata (``config``: the resolved config
    as a dict, ``run``: the run's meta, ``attachments``), and whether it was cut short. A
    truncated or damaged file is read up to its last complete chunk, with a
    :class:`TruncatedLogWarning` naming how far."""
    msgs, channels, metadata, truncated = _scan(path)
    out = []
    for m in msgs:
        ch = channels[m.channel_id]
        if ch.message_encoding == "json":
            out.append((ch.topic, json.loads(m.data)))
        else:
            out.append((ch.topic, {"encoding": ch.message_encoding, "data": bytes(m.data)}))
    return LogRead(out, metadata, truncated)


def log_channels(path: str | Path) -> dict[str, LogChannel]:
    """The channels of a run log by topic (with their schemas)."""
    return {c.topic: c for c in _scan(path)[1].values()}


def read_mcap(path: str | Path) -> list[dict]:
    """The loop events of a run log (what ``log.jsonl`` holds), in log order."""
    msgs, channels, _, _ = _scan(path)
    return [json.loads(m.data) for m in msgs if channels[m.channel_id].kind == "event"]


__all__ = [
    "CHUNK_BYTES",
    "jsonable",
    "finite_json",
    "encode_array",
    "decode_array",
    "decode_arrays",
    "RunLog",
    "LogRead",
    "LogChannel",
    "TruncatedLogWarning",
    "read_log",
    "log_channels",
    "read_mcap",
]

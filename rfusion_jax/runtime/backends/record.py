"""The recorder: wraps any backend (an object with the ``Arm``, ``DepthCamera``, ``Ranger`` and
``Gripper`` methods of :mod:`rfusion_jax.runtime.backends`) and logs every call's inputs and
outputs to a :class:`~rfusion_jax.runtime.log.RunLog`, so that a run can be replayed offline.

Each call is one message on ``/backend/<method>`` (``pose``, ``move_to``, ``depth``,
``measure``, ``pick``, ``set_aside``)::

    {"trial": t, "call": k, "args": {...}, "result": {...}, "time_ns": ...}

``call`` counts the trial's calls from 0, over all methods, in the order they were made. NumPy
arrays and scalars are stored losslessly as ``{"dtype", "shape", "b64"}``
(:func:`~rfusion_jax.runtime.log.encode_array`; ``decode_arrays`` restores them); Python
numbers and booleans as themselves. What each method stores:

* ``pose``: result ``pos_m``, ``yaw_rad``; ``move_to``: args ``pos_m``, ``yaw_rad``;
* ``depth``: result ``depth`` (H, W) m;
* ``measure``: result ``tx_m``, ``rx_m``, ``range_m``, ``snr_db``, ``valid`` (every
  orientation-module rotation's reading is its own call);
* ``pick``: args ``grasp`` (``pixel``, ``quality``, ``grasp_m``, ``mask_px``,
  ``mask_top_m``) and ``lift_to_m``, result ``held``; ``set_aside``: nothing.

:meth:`Recorder.begin` writes ``/backend/trial_start`` (``trial``, ``seed``, ``start_m``,
``start_yaw_rad``, ``scene``). The recorder also feeds the log's Foxglove channels: each pose
read becomes the base → tool transform, each depth image a ``RawImage``, each reading an
``rfusion.RFReading`` on ``/rf/reading``; a ``pile`` callable (the twin's scene) redraws the
pile after every pick and set-aside. No JAX import.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from rfusion_jax.runtime.log import RunLog, encode_array
from rfusion_jax.runtime.log_schemas import record_schema

_ARRAY = {
    "type": "object",
    "description": "a NumPy array or scalar: dtype (with byte order), shape, base64 bytes",
    "properties": {
        "dtype": {"type": "string"},
        "shape": {"type": "array", "items": {"type": "integer", "minimum": 0}},
        "b64": {"type": "string", "contentEncoding": "base64"},
    },
    "required": ["dtype", "shape", "b64"],
}
_VALUE = {"anyOf": [_ARRAY, {"type": ["number", "boolean", "null"]}]}
_I = {"type": "integer", "minimum": 0}


def _io(args: tuple[str, ...], result: tuple[str, ...]) -> dict:
    obj = lambda keys: {  # noqa: E731
        "type": "object",
        "properties": {k: _VALUE for k in keys},
        "required": list(keys),
    }
    return {"trial": _I, "call": _I, "args": obj(args), "result": obj(result)}


_GRASP = ("pixel", "quality", "grasp_m", "mask_px", "mask_top_m")
_MEASUREMENT = ("tx_m", "rx_m", "range_m", "snr_db", "valid")
CALLS = {
    "pose": _io((), ("pos_m", "yaw_rad")),
    "move_to": _io(("pos_m", "yaw_rad"), ()),
    "depth": _io((), ("depth",)),
    "measure": _io((), _MEASUREMENT),
    "pick": _io(("grasp", "lift_to_m"), ("held",)),
    "set_aside": _io((), ()),
}
CALLS["pick"]["args"]["properties"]["grasp"] = {
    "type": "object",
    "properties": {k: _VALUE for k in _GRASP},
    "required": list(_GRASP),
}
SCHEMAS = {f"/backend/{m}": record_schema(f"/backend/{m}", p) for m, p in CALLS.items()}
SCHEMAS["/backend/trial_start"] = record_schema(
    "/backend/trial_start",
    {"trial": _I, "seed": _I, "start_m": _VALUE, "start_yaw_rad": _VALUE, "scene": _VALUE},
)
SCHEMAS["/backend/trial_end"] = record_schema(
    "/backend/trial_end", {"trial": _I, "calls": _I, "outcome": {"type": "string"}}
)
_N, _V3 = {"type": "number"}, {"type": "array", "items": {"type": "number"}}
RF_READING = {
    "title": "rfusion.RFReading",
    "description": "one RFID round-trip reading (each orientation-module rotation's too)",
    "type": "object",
    "properties": {
        "time_ns": _I,
        "trial": _I,
        "call": _I,
        "tx_m": _V3,
        "rx_m": _V3,
        "range_m": {"type": ["number", "null"]},
        "snr_db": {"type": ["number", "null"]},
        "valid": {"type": "boolean"},
    },  # fmt: skip
    "required": ["time_ns", "trial", "call", "tx_m", "rx_m", "range_m", "snr_db", "valid"],
}


def encode_value(x: Any) -> Any:
    """A call's input or output for the record: NumPy values (and non-finite Python floats)
    encoded losslessly, Python numbers and booleans as they are."""
    if isinstance(x, (np.ndarray, np.generic)):
        return encode_array(x)
    if isinstance(x, float) and not math.isfinite(x):
        return encode_array(np.float64(x))
    if x is None or isinstance(x, (bool, int, float)):
        return x
    raise TypeError(f"cannot record a {type(x).__name__} ({x!r})")


def _fields(obj: Any, names: tuple[str, ...]) -> dict:
    return {k: encode_value(getattr(obj, k)) for k in names}


class Recorder:
    """``backend`` with every call logged to ``log`` (module docstring). Other attributes
    pass through to the backend. ``pile``: a callable giving (obj_pos_m, radius_m, active,
    target) of the scene (the twin knows it; a robot does not)."""

    def __init__(
        self, backend: Any, log: RunLog, *, trial: int = 0, pile: Callable | None = None
    ) -> None:
        self.backend, self.log, self.pile = backend, log, pile
        self.trial, self.call = int(trial), 0

    def __getattr__(self, name: str) -> Any:  # counters, the twin's scene, ...
        return getattr(self.backend, name)

    def begin(self, trial: int, seed: int, start_m: Any, start_yaw_rad: float = 0.0,
              scene: int | None = None) -> None:  # fmt: skip
        """Trial ``trial`` starts (``seed``: its seed; ``start_m``: the tool's start; ``scene``:
        the bank row on the twin)."""
        self.trial, self.call = int(trial), 0
        self.log.begin_trial(trial)
        payload = {
            "trial": self.trial,
            "seed": int(seed),
            "start_m": encode_value(np.asarray(start_m)),
            "start_yaw_rad": encode_value(start_yaw_rad),
            "scene": None if scene is None else int(scene),
        }
        self.log.record("/backend/trial_start", payload, SCHEMAS["/backend/trial_start"])
        self._draw_pile()

    def end(self, outcome: str) -> None:
        """The trial ended normally (``retrieve`` returned ``outcome``) after ``self.call``
        calls: ``/backend/trial_end``, so a replay knows the trial is complete in the log."""
        payload = {"trial": self.trial, "calls": self.call, "outcome": str(outcome)}
        self.log.record("/backend/trial_end", payload, SCHEMAS["/backend/trial_end"])

    def _record(self, method: str, args: dict, result: dict) -> int:
        t = time.time_ns()
        msg = {"trial": self.trial, "call": self.call, "args": args, "result": result, "time_ns": t}
        self.log.record(f"/backend/{method}", msg, SCHEMAS[f"/backend/{method}"])
        self.call += 1
        return t

    def _draw_pile(self) -> None:
        if self.pile is not None:
            self.log.pile(*self.pile())

    # ------------------------------------------------------------------------ Arm
    def pose(self) -> tuple[Any, float]:
        pos, yaw = self.backend.pose()
        t = self._record("pose", {}, {"pos_m": encode_value(pos), "yaw_rad": encode_value(yaw)})
        self.log.tool_pose(pos, yaw, t)
        return pos, yaw

    def move_to(self, pos_m: Any, yaw_rad: float) -> None:
        self.backend.move_to(pos_m, yaw_rad)
        self._record(
            "move_to", {"pos_m": encode_value(pos_m), "yaw_rad": encode_value(yaw_rad)}, {}
        )

    # ---------------------------------------------------------------- DepthCamera
    def depth(self) -> Any:
        img = self.backend.depth()
        t = self._record("depth", {}, {"depth": encode_value(img)})
        self.log.depth_image(img, t)
        return img

    # --------------------------------------------------------------------- Ranger
    def measure(self) -> Any:
        r = self.backend.measure()
        k = self.call
        t = self._record("measure", {}, _fields(r, _MEASUREMENT))
        reading = {
            "time_ns": t,
            "trial": self.trial,
            "call": k,
            "tx_m": np.asarray(r.tx_m, np.float64).tolist(),
            "rx_m": np.asarray(r.rx_m, np.float64).tolist(),
            "range_m": float(r.range_m),
            "snr_db": float(r.snr_db),
            "valid": bool(r.valid),
        }
        self.log.record("/rf/reading", reading, RF_READING)
        return r

    # -------------------------------------------------------------------- Gripper
    def pick(self, grasp: Any, lift_to_m: Any) -> bool:
        held = self.backend.pick(grasp, lift_to_m)
        args = {"grasp": _fields(grasp, _GRASP), "lift_to_m": encode_value(lift_to_m)}
        self._record("pick", args, {"held": encode_value(held)})
        self._draw_pile()
        return held

    def set_aside(self) -> None:
        self.backend.set_aside()
        self._record("set_aside", {}, {})
        self._draw_pile()


__all__ = ["CALLS", "SCHEMAS", "RF_READING", "encode_value", "Recorder"]

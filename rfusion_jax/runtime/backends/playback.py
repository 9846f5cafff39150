"""A backend that plays one trial's recorded device calls back (``rfusion replay``).

The recorder (:mod:`rfusion_jax.runtime.backends.record`) logs every call the loop makes on its
backend as ``/backend/<method>`` with the call's ``args`` and ``result``. :class:`ReplayBackend`
is an ``Arm``, ``DepthCamera``, ``Ranger`` and ``Gripper`` that answers the k-th call with the
k-th record's result (arrays bit-exact: they are stored losslessly) and checks what the loop
asks against what it asked then:

* the **method** of every call, in order, exactly: the same sequence of moves, images,
  readings, picks and set-asides;
* the **arguments**: the poses sent (``move_to``'s position and yaw), the grasp asked for
  (``pick``'s grasp point, pixel, quality, mask and lift pose); integers and booleans exactly,
  floats within :class:`Tolerance` (|Δ| ≤ ``atol``, 1e-6 m or rad, by default).

The first call that differs raises :class:`Divergence`, naming the trial, the vantage point,
the call and what differed (logged vs re-run). When the records run out (the log was cut, or
the run stopped there) it raises :class:`EndOfRecord`. No JAX import.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import numpy as np

from rfusion_jax.runtime.log import decode_arrays as decode
from rfusion_jax.sensors.rf import Measurement


class Tolerance(NamedTuple):
    """A float agrees when |re-run − logged| ≤ ``atol`` + ``rtol`` · |logged|; integers,
    booleans, strings and array shapes must be equal."""

    atol: float = 1e-6  # m (poses, ranges) or rad (yaws)
    rtol: float = 0.0


class Divergence(Exception):
    """The re-run did something other than the logged run: ``trial``, ``step`` (where in the
    trial, in words), ``what`` differed, the ``logged`` and the ``rerun`` values."""

    def __init__(self, trial: int, step: str, what: str, logged: Any, rerun: Any) -> None:
        self.trial, self.step, self.what, self.logged, self.rerun = trial, step, what, logged, rerun
        super().__init__(
            f"trial {trial}, {step}: {what} differs: logged {_show(logged)}, re-run {_show(rerun)}"
        )


class EndOfRecord(Exception):
    """The loop made a call after the trial's last record (``calls`` records were replayed)."""

    def __init__(self, trial: int, calls: int, method: str) -> None:
        self.trial, self.calls, self.method = trial, calls, method
        super().__init__(
            f"trial {trial}: the log ends after {calls} calls; the loop called {method}"
        )


class RecordedCall(NamedTuple):
    """One ``/backend/<method>`` record: the call's index in its trial, its method, what it
    was asked (``args``) and what it answered (``result``), both as logged (JSON)."""

    call: int
    method: str
    args: dict
    result: dict


def _show(x: Any) -> str:
    if isinstance(x, np.ndarray):
        x = x.tolist()
    if isinstance(x, float):
        return f"{x:.9g}"
    if isinstance(x, list) and len(x) <= 8:
        return "[" + ", ".join(_show(v) for v in x) + "]"
    s = repr(x)
    return s if len(s) <= 120 else s[:117] + "..."


def _plain(x: Any) -> Any:
    """``x`` as JSON-like Python values (NamedTuples as dicts, arrays as lists) for comparing."""
    if hasattr(x, "_asdict"):
        x = x._asdict()
    if isinstance(x, dict):
        return {k: _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    if isinstance(x, (np.ndarray, np.generic)):
        return _plain(x.tolist()) if isinstance(x, np.ndarray) else x.item()
    return x


def first_difference(logged: Any, rerun: Any, tol: Tolerance, path: str = "") -> tuple | None:
    """The first place where ``rerun`` departs from ``logged`` (both JSON-like, arrays as
    lists or decoded): ``(path, logged value, re-run value)``, or None when they agree. Keys
    only the re-run has are ignored (a newer recorder may log more); a key the re-run lacks
    differs."""
    logged, rerun = _plain(decode(logged)), _plain(rerun)
    if isinstance(logged, dict):
        if not isinstance(rerun, dict):
            return path or "value", logged, rerun
        for k, v in logged.items():
            where = f"{path}.{k}" if path else k
            if k not in rerun:
                return where, v, "(missing)"
            d = first_difference(v, rerun[k], tol, where)
            if d is not None:
                return d
        return None
    if isinstance(logged, list):
        if not isinstance(rerun, list) or len(rerun) != len(logged):
            return path or "value", logged, rerun
        for i, (a, b) in enumerate(zip(logged, rerun, strict=True)):
            d = first_difference(a, b, tol, f"{path}[{i}]")
            if d is not None:  # a vector is shown whole, a list of records by its item
                return d if isinstance(a, (dict, list)) else (path or "value", logged, rerun)
        return None
    if logged is None and isinstance(rerun, float) and not math.isfinite(rerun):
        return None  # the log writes NaN and ±inf as null (strict JSON)
    if isinstance(logged, bool) or isinstance(rerun, bool) or logged is None or rerun is None:
        return None if logged == rerun else (path or "value", logged, rerun)
    if isinstance(logged, (int, float)) and isinstance(rerun, (int, float)):
        if isinstance(logged, int) and isinstance(rerun, int):
            return None if logged == rerun else (path or "value", logged, rerun)
        a, b = float(logged), float(rerun)
        if a == b or (math.isnan(a) and math.isnan(b)):
            return None
        if math.isfinite(a) and math.isfinite(b) and abs(b - a) <= tol.atol + tol.rtol * abs(a):
            return None
        return path or "value", logged, rerun
    return None if logged == rerun else (path or "value", logged, rerun)


class ReplayBackend:
    """Trial ``trial``'s recorded calls (in call order) behind the four Protocols; ``tol``:
    how far the arguments' floats may be off (its ``atol`` alone). ``step`` (in words) is set
    by the caller as the loop goes, to say where a divergence happened; ``next`` counts the
    calls replayed."""

    def __init__(self, trial: int, calls: list[RecordedCall], tol: Tolerance = Tolerance()):
        self.trial, self.calls, self.tol = trial, list(calls), Tolerance(tol.atol, 0.0)
        self.next = 0
        self.step = "before the first vantage point"

    @property
    def remaining(self) -> list[RecordedCall]:
        return self.calls[self.next :]

    def _take(self, method: str, args: dict) -> dict:
        if self.next >= len(self.calls):
            raise EndOfRecord(self.trial, len(self.calls), method)
        rec = self.calls[self.next]
        where = f"{self.step}, call {rec.call}"
        if rec.method != method:
            raise Divergence(self.trial, where, "the device call", rec.method, method)
        d = first_difference(rec.args, args, self.tol)
        if d is not None:
            raise Divergence(self.trial, f"{where} ({method})", f"args.{d[0]}", d[1], d[2])
        self.next += 1
        return rec.result

    # ------------------------------------------------------------------------ Arm
    def pose(self) -> tuple[np.ndarray, float]:
        r = decode(self._take("pose", {}))
        return r["pos_m"], r["yaw_rad"]

    def move_to(self, pos_m: Any, yaw_rad: float) -> None:
        self._take("move_to", {"pos_m": pos_m, "yaw_rad": yaw_rad})

    # ---------------------------------------------------------------- DepthCamera
    def depth(self) -> np.ndarray:
        return decode(self._take("depth", {})["depth"])

    # --------------------------------------------------------------------- Ranger
    def measure(self) -> Measurement:
        r = decode(self._take("measure", {}))
        return Measurement(r["tx_m"], r["rx_m"], r["range_m"], r["snr_db"], r["valid"])

    # -------------------------------------------------------------------- Gripper
    def pick(self, grasp: Any, lift_to_m: Any) -> bool:
        logged = self.calls[self.next].args.get("grasp", {}) if self.next < len(self.calls) else {}
        fields = {k: getattr(grasp, k, "(missing)") for k in logged}  # the fields the log kept
        return bool(self._take("pick", {"grasp": fields, "lift_to_m": lift_to_m})["held"])

    def set_aside(self) -> None:
        self._take("set_aside", {})


__all__ = [
    "Tolerance",
    "Divergence",
    "EndOfRecord",
    "RecordedCall",
    "first_difference",
    "ReplayBackend",
]

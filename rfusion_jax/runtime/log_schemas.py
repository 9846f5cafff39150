"""The JSON schemas of the run log's own messages (:mod:`rfusion_jax.runtime.log`): the loop
events (``rfusion.VantagePoint``, ``rfusion.Grasp``, ``rfusion.RFIDCheck``,
``rfusion.Relocalize``, ``rfusion.Event`` for any other) and the raw records
(``rfusion.backend.<method>``, named after their topic). No JAX import.
"""

from __future__ import annotations

from rfusion_jax.runtime import foxglove as fx

_N, _B, _I = {"type": "number"}, {"type": "boolean"}, {"type": "integer"}
_V3 = {"type": "array", "items": _N, "minItems": 3, "maxItems": 3}
_NUL = lambda t: {"type": [t["type"], "null"]}  # noqa: E731 (None: not a number / not set)
_BASE = {"event": {"type": "string"}, "trial": _I, "time_ns": _I}


def _event_schema(name: str, what: str, props: dict, required: tuple[str, ...]) -> dict:
    return {
        "title": name,
        "description": what,
        "type": "object",
        "properties": {**_BASE, **props},
        "required": ["event", "trial", "time_ns", *required],
    }


EVENT_SCHEMAS = {
    "vantage_point": _event_schema(
        "rfusion.VantagePoint",
        "one vantage point: the reading the orientation module kept, the estimate after fusing "
        "it, and the policy's decision (action index, or null at the stop)",
        {
            "n": _I,
            "tool_m": _V3,
            "yaw_rad": _N,
            "rotations": _I,
            "tx_m": _V3,
            "rx_m": _V3,
            "range_m": _N,
            "snr_db": _N,
            "valid": _B,
            "estimate_m": _V3,
            "estimate_ok": _B,
            "stop": _B,
            "action": _NUL(_I),
        },  # fmt: skip
        ("n", "tool_m", "yaw_rad", "range_m", "snr_db", "valid", "estimate_m", "estimate_ok"),
    ),
    "grasp": _event_schema(
        "rfusion.Grasp",
        "a pick: the grasp point in the RF attention mask, its quality, whether it held",
        {"grasp_m": _V3, "quality": _N, "held": _B, "estimate_m": _V3, "mask_px": _I},
        ("grasp_m", "quality", "held"),
    ),
    "rfid_check": _event_schema(
        "rfusion.RFIDCheck",
        "the RFID check after a pick: is the target between the fingers?",
        {"range_m": _N, "valid": _B, "target": _B},
        ("range_m", "valid", "target"),
    ),
    "relocalize": _event_schema(
        "rfusion.Relocalize",
        "a re-localization before a re-attempt, and why",
        {
            "expected_m": _N,
            "range_m": _N,
            "range_valid": _B,
            "mask_top_m": _NUL(_N),
            "mask_px": _I,
        },  # fmt: skip
        ("expected_m", "range_m", "range_valid", "mask_px"),
    ),
}
OTHER_EVENT = _event_schema("rfusion.Event", "another runtime event", {}, ())
LEVELS = {"relocalize": fx.WARNING, "abort": fx.ERROR, "error": fx.ERROR}


def record_schema(topic: str, props: dict | None = None) -> dict:
    """The schema of a raw record on ``topic`` (named after it: ``/backend/move_to`` →
    ``rfusion.backend.move_to``)."""
    return {
        "title": "rfusion" + topic.replace("/", "."),
        "type": "object",
        "properties": {"time_ns": _I, **(props or {})},
        "required": ["time_ns", *(props or {})],
    }


__all__ = ["EVENT_SCHEMAS", "OTHER_EVENT", "LEVELS", "record_schema"]

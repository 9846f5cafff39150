"""Builders of the JSON messages of Foxglove's well-known schemas (``SCHEMAS``, from
:mod:`rfusion_jax.runtime.foxglove_schemas`), which the run log writes.

Foxglove recognizes a channel by its schema *name* (``foxglove.FrameTransform``, ...); the
schema text follows Foxglove's published JSON schemas field for field, so the log reads in
Foxglove's 3-D, Image, Plot and Log panels and validates in any JSON-schema tool. Frames: the
world (``world``), the UR5e base (``base``), the tool (``tool``), the depth camera
(``camera``, OpenCV axes: x right, y down, z along the optical axis, as
:mod:`rfusion_jax.geometry`) and the two antennas (``tx``, ``rx``). No JAX import.
"""

from __future__ import annotations

import base64
import math
from typing import Any

import numpy as np

from rfusion_jax.config import CameraConfig
from rfusion_jax.geometry import intrinsics_of
from rfusion_jax.runtime.foxglove_schemas import SCHEMAS

# ------------------------------------------------------------------------- message builders

INFO, WARNING, ERROR = 2, 3, 4  # foxglove.LogLevel
FLOAT32 = 7  # foxglove.NumericType
LINE_LOOP = 1  # foxglove.LineType


def stamp(time_ns: int) -> dict:
    """A Foxglove time ``{sec, nsec}`` from nanoseconds."""
    sec, nsec = divmod(int(time_ns), 1_000_000_000)
    return {"sec": sec, "nsec": nsec}


def vec3(p: Any) -> dict:
    x, y, z = (float(v) for v in np.asarray(p, np.float64).reshape(3))
    return {"x": x, "y": y, "z": z}


def quaternion(rot: Any) -> dict:
    """The unit quaternion ``{x, y, z, w}`` (w ≥ 0) of a rotation matrix (3, 3)."""
    R = np.asarray(rot, np.float64)
    # the largest of the four |components| first, for a well-conditioned square root
    t = np.array([1 + R[0, 0] - R[1, 1] - R[2, 2], 1 - R[0, 0] + R[1, 1] - R[2, 2],
                  1 - R[0, 0] - R[1, 1] + R[2, 2], 1 + np.trace(R)])  # fmt: skip
    i = int(np.argmax(t))
    s = 0.5 / math.sqrt(t[i])
    if i == 0:
        q = [0.25 / s, (R[0, 1] + R[1, 0]) * s, (R[0, 2] + R[2, 0]) * s, (R[2, 1] - R[1, 2]) * s]
    elif i == 1:
        q = [(R[0, 1] + R[1, 0]) * s, 0.25 / s, (R[1, 2] + R[2, 1]) * s, (R[0, 2] - R[2, 0]) * s]
    elif i == 2:
        q = [(R[0, 2] + R[2, 0]) * s, (R[1, 2] + R[2, 1]) * s, 0.25 / s, (R[1, 0] - R[0, 1]) * s]
    else:
        q = [(R[2, 1] - R[1, 2]) * s, (R[0, 2] - R[2, 0]) * s, (R[1, 0] - R[0, 1]) * s, 0.25 / s]
    q = np.asarray(q) * (1.0 if q[3] >= 0 else -1.0)
    q = q / np.linalg.norm(q)
    return {"x": float(q[0]), "y": float(q[1]), "z": float(q[2]), "w": float(q[3])}


IDENTITY = {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}


def pose(position: Any, rot: Any = None) -> dict:
    return {"position": vec3(position), "orientation": IDENTITY if rot is None else quaternion(rot)}


def color(r: float, g: float, b: float, a: float = 1.0) -> dict:
    return {"r": float(r), "g": float(g), "b": float(b), "a": float(a)}


def frame_transform(time_ns: int, parent: str, child: str, translation: Any, rot: Any) -> dict:
    """``foxglove.FrameTransform``: the pose of ``child`` in ``parent``."""
    return {
        "timestamp": stamp(time_ns),
        "parent_frame_id": parent,
        "child_frame_id": child,
        "translation": vec3(translation),
        "rotation": quaternion(rot),
    }


def raw_depth_image(time_ns: int, depth: Any, frame_id: str = "camera") -> dict:
    """``foxglove.RawImage`` of a depth image (H, W) in metres: encoding 32FC1, little-endian
    float32 rows (0: missing, as the runtime's images)."""
    img = np.ascontiguousarray(np.asarray(depth, dtype="<f4"))
    h, w = img.shape
    return {
        "timestamp": stamp(time_ns),
        "frame_id": frame_id,
        "width": int(w),
        "height": int(h),
        "encoding": "32FC1",
        "step": int(4 * w),
        "data": base64.b64encode(img.tobytes()).decode("ascii"),
    }


def camera_calibration(time_ns: int, cam_cfg: CameraConfig, frame_id: str = "camera") -> dict:
    """``foxglove.CameraCalibration`` of the runtime's pinhole (no distortion: the images are
    rendered, or undistorted by the RealSense backend, onto this pinhole). Pixel centers are at
    (u + 0.5, v + 0.5) in :mod:`rfusion_jax.geometry` but at whole pixel coordinates in
    Foxglove's (ROS's, OpenCV's) convention, so the principal point is (W/2 − 0.5, H/2 − 0.5)."""
    fx, fy, cx, cy = intrinsics_of(cam_cfg)
    cx, cy = cx - 0.5, cy - 0.5
    return {
        "timestamp": stamp(time_ns),
        "frame_id": frame_id,
        "width": int(cam_cfg.width),
        "height": int(cam_cfg.height),
        "distortion_model": "plumb_bob",
        "D": [0.0] * 5,
        "K": [fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0],
        "R": [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
        "P": [fx, 0.0, cx, 0.0, 0.0, fy, cy, 0.0, 0.0, 0.0, 1.0, 0.0],
    }


def point_cloud(time_ns: int, points_m: Any, frame_id: str = "world") -> dict:
    """``foxglove.PointCloud`` of points (N, 3) m: x, y, z little-endian float32, stride 12."""
    pts = np.ascontiguousarray(np.asarray(points_m, dtype="<f4").reshape(-1, 3))
    return {
        "timestamp": stamp(time_ns),
        "frame_id": frame_id,
        "pose": pose(np.zeros(3)),
        "point_stride": 12,
        "fields": [{"name": n, "offset": 4 * i, "type": FLOAT32} for i, n in enumerate("xyz")],
        "data": base64.b64encode(pts.tobytes()).decode("ascii"),
    }


def entity(time_ns: int, id: str, frame_id: str = "world", **primitives: list) -> dict:
    """A ``foxglove.SceneEntity`` (every primitive list present; the unnamed ones empty)."""
    kinds = ("arrows", "cubes", "spheres", "cylinders", "lines", "triangles", "texts", "models")
    unknown = set(primitives) - set(kinds)
    if unknown:
        raise ValueError(f"unknown SceneEntity primitive lists {sorted(unknown)}")
    return {
        "timestamp": stamp(time_ns),
        "frame_id": frame_id,
        "id": id,
        "lifetime": {"sec": 0, "nsec": 0},
        "frame_locked": False,
        "metadata": [],
        **{k: list(primitives.get(k, [])) for k in kinds},
    }


def scene_update(entities: list[dict], time_ns: int | None = None, clear: bool = False) -> dict:
    """``foxglove.SceneUpdate``; ``clear`` first deletes every entity of the topic."""
    dels = [{"timestamp": stamp(time_ns or 0), "type": 1, "id": ""}] if clear else []
    return {"deletions": dels, "entities": entities}


def sphere(center_m: Any, size_m: Any, rgba: dict, rot: Any = None) -> dict:
    """A ``SpherePrimitive``: an ellipsoid of diameters ``size_m`` (3,) along its axes."""
    return {"pose": pose(center_m, rot), "size": vec3(size_m), "color": rgba}


def cylinder(center_m: Any, diameter_m: float, height_m: float, rgba: dict) -> dict:
    """An upright ``CylinderPrimitive``."""
    return {
        "pose": pose(center_m),
        "size": vec3([diameter_m, diameter_m, height_m]),
        "bottom_scale": 1.0,
        "top_scale": 1.0,
        "color": rgba,
    }


def arrow(tail_m: Any, direction: Any, length_m: float, rgba: dict) -> dict:
    """An ``ArrowPrimitive`` from ``tail_m`` along ``direction`` (3,)."""
    d = np.asarray(direction, np.float64)
    d = d / np.linalg.norm(d)
    # the rotation that takes +x (the arrow's axis) to d
    x = np.array([1.0, 0.0, 0.0])
    v, c = np.cross(x, d), float(np.dot(x, d))
    if np.linalg.norm(v) < 1e-9:
        rot = np.eye(3) if c > 0 else np.diag([-1.0, -1.0, 1.0])
    else:
        k = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
        rot = np.eye(3) + k + k @ k / (1 + c)
    head = 0.25 * length_m
    return {
        "pose": pose(tail_m, rot),
        "shaft_length": float(length_m - head),
        "shaft_diameter": float(0.1 * length_m),
        "head_length": float(head),
        "head_diameter": float(0.2 * length_m),
        "color": rgba,
    }


def text(at_m: Any, words: str, rgba: dict, font_size: float = 14.0) -> dict:
    """A billboard ``TextPrimitive`` (screen-sized)."""
    return {
        "pose": pose(at_m),
        "billboard": True,
        "font_size": float(font_size),
        "scale_invariant": True,
        "color": rgba,
        "text": words,
    }


def spheroid(tx_m: Any, rx_m: Any, round_trip_m: float) -> tuple[Any, Any, Any] | None:
    """The range spheroid of one round trip: the points p with |p - tx| + |p - rx| = d, a
    prolate ellipsoid with foci tx, rx. Returns (center (3,), diameters (3,), rotation
    (3, 3) whose x axis runs tx → rx), or None when d does not exceed |tx - rx|."""
    tx, rx = np.asarray(tx_m, np.float64), np.asarray(rx_m, np.float64)
    c = 0.5 * float(np.linalg.norm(rx - tx))
    a = 0.5 * float(round_trip_m)
    if not np.isfinite(a) or a <= c:
        return None
    b = math.sqrt(a * a - c * c)
    ax = (rx - tx) / (2 * c) if c > 0 else np.array([1.0, 0.0, 0.0])
    up = np.array([0.0, 0.0, 1.0]) if abs(ax[2]) < 0.9 else np.array([0.0, 1.0, 0.0])
    ay = np.cross(up, ax)
    ay /= np.linalg.norm(ay)
    rot = np.stack([ax, ay, np.cross(ax, ay)], axis=1)
    return (tx + rx) / 2, np.array([2 * a, 2 * b, 2 * b]), rot


def log_message(time_ns: int, words: str, level: int = INFO, name: str = "rfusion") -> dict:
    """``foxglove.Log``."""
    return {
        "timestamp": stamp(time_ns),
        "level": int(level),
        "message": words,
        "name": name,
        "file": "",
        "line": 0,
    }


__all__ = [
    "SCHEMAS",
    "stamp",
    "quaternion",
    "frame_transform",
    "raw_depth_image",
    "camera_calibration",
    "point_cloud",
    "entity",
    "scene_update",
    "sphere",
    "cylinder",
    "arrow",
    "text",
    "spheroid",
    "log_message",
]

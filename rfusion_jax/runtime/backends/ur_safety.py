"""What the UR5e backend checks before and while it moves the arm: the controller's robot and
safety modes, the cell's box, the straight path of a ``moveL`` sampled against the UR5e's IK,
the table and the box, and how long a move may take.

``moveL`` moves the TCP on a straight line while its orientation turns by spherical
interpolation, so the tool frame (``tcp_from_tool`` away from the TCP) follows that path, not
necessarily a straight one: :func:`tool_path` samples it as the controller runs it, and
:func:`path_problem` names the first sample that leaves the reach (any IK branch with the elbow
above the table, clear of the base column: ``world.reach``), puts the fingertips below the
table or leaves the box. No JAX import.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from rfusion_jax.actions import tool_box
from rfusion_jax.config import Config
from rfusion_jax.runtime.backends import FINGERTIP_M
from rfusion_jax.world import reach

# RTDE robot modes (getRobotMode) and safety modes (getSafetyMode), from UR's RTDE guide
ROBOT_MODE_RUNNING = 7
ROBOT_MODES = {
    -1: "no controller",
    0: "disconnected",
    1: "confirm safety",
    2: "booting",
    3: "power off",
    4: "power on",
    5: "idle",
    6: "backdrive",
    7: "running",
    8: "updating firmware",
}
SAFETY_MODES = {
    1: "normal",
    2: "reduced",
    3: "protective stop",
    4: "recovery",
    5: "safeguard stop",
    6: "system emergency stop",
    7: "robot emergency stop",
    8: "violation",
    9: "fault",
    10: "validate joint id",
    11: "undefined safety mode",
    12: "automatic mode safeguard stop",
    13: "system three-position enabling stop",
}
SAFETY_OK = (1, 2)  # normal, reduced: the arm may move

# this backend's caps on moveL (the UR5e's rated tool speed is 1 m/s) and on stopL
MAX_SPEED_M_S = 1.0
MAX_ACCEL_M_S2 = 3.0
MAX_STOP_DECEL_M_S2 = 10.0  # ur_rtde's default stopL deceleration
ROT_STEP_RAD = math.radians(5.0)  # path samples at least this close in orientation
PATH_STEPS = 12  # bisection steps to the reach limit between two path samples


def cell_box(
    cfg: Config, extra_m: Any = (), margin_m: float = 0.05
) -> tuple[np.ndarray, np.ndarray]:
    """The box (lo, hi) (3,) world m the tool may be in: the workspace footprint grown by
    ``margin_m`` in x and y, from the fingertips on the table (tool z = table +
    ``FINGERTIP_M``) up to the top of ``tool.height_range_m``, grown to hold each point of
    ``extra_m`` (n, 3) (e.g. the gripper's drop pose)."""
    lo, hi = (np.asarray(c, np.float64) for c in tool_box(cfg))
    lo = np.array([lo[0] - margin_m, lo[1] - margin_m, cfg.world.table_height_m + FINGERTIP_M])
    hi = np.array([hi[0] + margin_m, hi[1] + margin_m, hi[2]])
    pts = np.asarray(extra_m, np.float64).reshape(-1, 3)
    if len(pts):
        lo, hi = np.minimum(lo, pts.min(0)), np.maximum(hi, pts.max(0))
    return lo, hi


def as_box(box_m: Any) -> tuple[np.ndarray, np.ndarray]:
    """``[[x, y, z], [x, y, z]]`` (lo, hi) as two (3,) arrays; ValueError when it is not one."""
    b = np.asarray(box_m, np.float64)
    if b.shape != (2, 3) or not np.all(np.isfinite(b)) or np.any(b[0] >= b[1]):
        raise ValueError(f"box_m must be [[x, y, z] low, [x, y, z] high] (m), got {box_m!r}")
    return b[0], b[1]


def pose_reachable(T: np.ndarray) -> np.ndarray:
    """(n,) bool: the tool (= flange, ``world.ur5e``) poses ``T`` (n, 4, 4) in the base frame
    have an IK branch with the elbow above the table, clear of the base column (the rule of
    ``world.reach.reachable``, for any orientation)."""
    q, ok = reach.ik_branches(np.asarray(T, np.float64))
    p = T[:, :3, 3]
    clear = p[:, 0] ** 2 + p[:, 1] ** 2 >= reach.MIN_RADIUS_M**2
    return clear & np.any(ok & reach.elbow_up(q), -1)


def tcp_transform(pose6: Any) -> np.ndarray:
    """(4, 4) of a UR pose [x, y, z, rx, ry, rz] (m, rotation vector rad)."""
    p = np.asarray(pose6, np.float64)
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(p[3:]).as_matrix()
    T[:3, 3] = p[:3]
    return T


def move_extent(tcp_from: Any, tcp_to: Any) -> tuple[float, float]:
    """(length m, rotation angle rad) of the moveL from one TCP pose to another."""
    a, b = np.asarray(tcp_from, np.float64), np.asarray(tcp_to, np.float64)
    ra, rb = Rotation.from_rotvec(a[3:]), Rotation.from_rotvec(b[3:])
    return float(np.linalg.norm(b[:3] - a[:3])), float((ra.inv() * rb).magnitude())


def tool_path(
    tcp_from: Any, tcp_to: Any, tcp_from_tool: np.ndarray, step_m: float, s: Any = None
) -> tuple[np.ndarray, np.ndarray]:
    """The tool poses (n, 4, 4) (base frame) along the moveL from ``tcp_from`` to ``tcp_to``,
    at path parameters ``s`` (n,) in [0, 1] (default: every ``step_m`` and ``ROT_STEP_RAD``,
    both ends included), and ``s``."""
    a, b = np.asarray(tcp_from, np.float64), np.asarray(tcp_to, np.float64)
    if s is None:
        length, angle = move_extent(a, b)
        n = max(2, math.ceil(max(length / step_m, angle / ROT_STEP_RAD)) + 1)
        s = np.linspace(0.0, 1.0, n)
    s = np.asarray(s, np.float64)
    slerp = Slerp([0.0, 1.0], Rotation.from_rotvec([a[3:], b[3:]]))
    T = np.zeros((len(s), 4, 4))
    T[:, :3, :3] = slerp(s).as_matrix()
    T[:, :3, 3] = a[:3] + s[:, None] * (b[:3] - a[:3])
    T[:, 3, 3] = 1.0
    return T @ tcp_from_tool, s


def path_problem(
    T: np.ndarray, base_m: np.ndarray, table_z_m: float, box: tuple[np.ndarray, np.ndarray]
) -> tuple[str, int] | None:
    """The first problem on the tool path ``T`` (n, 4, 4) (base frame): ``("reach", i)``,
    ``("table", i)`` or ``("box", i)`` with the index of the first sample at fault, or None.
    A path that starts outside the box must end inside it and never leave it again (the way
    back in from where an operator left the arm)."""
    pos = T[:, :3, 3] + base_m  # world
    tips = pos + T[:, :3, 2] * FINGERTIP_M  # the tool's z axis points at the fingertips
    lo, hi = box
    inside = np.all((pos >= lo - 1e-6) & (pos <= hi + 1e-6), -1)
    bad_table = tips[:, 2] < table_z_m - 1e-6
    bad_reach = ~pose_reachable(T)
    first_in = int(np.argmax(inside)) if inside.any() else len(inside)
    bad_box = np.zeros_like(inside)
    bad_box[first_in:] = ~inside[first_in:]
    if not inside.any():
        bad_box[-1] = True
    found = [(int(np.argmax(b)), name) for name, b in (("table", bad_table), ("box", bad_box),
             ("reach", bad_reach)) if b.any()]  # fmt: skip
    if not found:
        return None
    i, name = min(found)
    return name, i


def last_reachable_s(
    tcp_from: Any, tcp_to: Any, tcp_from_tool: np.ndarray, s0: float, s1: float
) -> float:
    """The path parameter in [s0, s1] where the reach ends, by bisection (``s0`` reachable,
    ``s1`` not)."""
    for _ in range(PATH_STEPS):
        mid = 0.5 * (s0 + s1)
        T, _ = tool_path(tcp_from, tcp_to, tcp_from_tool, 1.0, [mid])
        s0, s1 = (mid, s1) if pose_reachable(T)[0] else (s0, mid)
    return s0


def profile_time_s(distance: float, speed: float, accel: float) -> float:
    """Duration (s) of a trapezoidal move over ``distance`` at ``speed`` and ``accel`` (a
    triangle when it never reaches the speed)."""
    if distance <= 0.0:
        return 0.0
    if distance >= speed * speed / accel:
        return distance / speed + speed / accel
    return 2.0 * math.sqrt(distance / accel)


def move_time_s(length_m: float, angle_rad: float, speed: float, accel: float) -> float:
    """Nominal duration (s) of a moveL: the slower of its translation and of its rotation
    with the same numbers in rad/s and rad/s² (a bound for the move's timeout)."""
    return max(profile_time_s(length_m, speed, accel), profile_time_s(angle_rad, speed, accel))


def mode_name(table: dict, mode: int) -> str:
    return f"{mode} ({table.get(mode, 'unknown')})"


__all__ = [
    "ROBOT_MODE_RUNNING",
    "SAFETY_OK",
    "MAX_SPEED_M_S",
    "MAX_ACCEL_M_S2",
    "MAX_STOP_DECEL_M_S2",
    "cell_box",
    "as_box",
    "pose_reachable",
    "tcp_transform",
    "move_extent",
    "tool_path",
    "path_problem",
    "last_reachable_s",
    "profile_time_s",
    "move_time_s",
    "mode_name",
]

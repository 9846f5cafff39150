"""UR5e kinematics (NumPy): forward kinematics from the public DH parameters, a damped
least-squares IK used as a reachability check, and the arm's visual geometry for the cell.

The arm is kinematic in simulation (DESIGN: the gripper is kinematic; UR5e IK is a runtime
safety check, not part of the jitted env). The tool frame is the flange frame displaced by
``TCP_OFFSET_M`` along the flange z axis; looking down it matches ``geometry.tool_rotation``.
The base sits at the world origin (``geometry``), on the table plane.
"""

from __future__ import annotations

from typing import Any

import numpy as np

# Universal Robots' published DH parameters for the UR5e (m, rad).
DH_D = np.array([0.1625, 0.0, 0.0, 0.1333, 0.0997, 0.0996])
DH_A = np.array([0.0, -0.425, -0.3922, 0.0, 0.0, 0.0])
DH_ALPHA = np.array([np.pi / 2, 0.0, 0.0, np.pi / 2, -np.pi / 2, 0.0])
REACH_M = 0.85
TCP_OFFSET_M = 0.0  # tool frame = flange frame (camera/antenna offsets are given in it)


def base_position(cfg: Any) -> np.ndarray:
    """UR5e base position in the world frame (3,): the origin, on the table plane."""
    return np.array([0.0, 0.0, cfg.world.table_height_m], np.float64)


def forward_kinematics(q: np.ndarray, base_m: np.ndarray | None = None) -> np.ndarray:
    """Tool pose (..., 4, 4) in the world frame for joint angles q (..., 6) rad."""
    q = np.asarray(q, np.float64)
    T = np.broadcast_to(np.eye(4), q.shape[:-1] + (4, 4)).copy()
    if base_m is not None:
        T[..., :3, 3] = base_m
    for i in range(6):
        c, s = np.cos(q[..., i]), np.sin(q[..., i])
        ca, sa = np.cos(DH_ALPHA[i]), np.sin(DH_ALPHA[i])
        A = np.zeros(q.shape[:-1] + (4, 4))
        A[..., 0, 0], A[..., 0, 1], A[..., 0, 2], A[..., 0, 3] = c, -s * ca, s * sa, DH_A[i] * c
        A[..., 1, 0], A[..., 1, 1], A[..., 1, 2], A[..., 1, 3] = s, c * ca, -c * sa, DH_A[i] * s
        A[..., 2, 1], A[..., 2, 2], A[..., 2, 3] = sa, ca, DH_D[i]
        A[..., 3, 3] = 1.0
        T = T @ A
    tcp = np.eye(4)
    tcp[2, 3] = TCP_OFFSET_M
    return T @ tcp


def _down_rotation(yaw_rad: float) -> np.ndarray:
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    return np.array([[c, s, 0.0], [s, -c, 0.0], [0.0, 0.0, -1.0]])


def _pose_error(T: np.ndarray, pos: np.ndarray, R: np.ndarray) -> np.ndarray:
    dp = pos - T[:3, 3]
    Re = R @ T[:3, :3].T
    dr = 0.5 * np.array([Re[2, 1] - Re[1, 2], Re[0, 2] - Re[2, 0], Re[1, 0] - Re[0, 1]])
    return np.concatenate([dp, dr])


_SEEDS = np.array(
    [
        [0.0, -1.2, 1.6, -1.97, -1.57, 0.0],
        [0.0, -2.0, 2.2, -1.77, -1.57, 0.0],
        [0.0, -0.7, 0.6, -1.47, -1.57, 0.0],
    ]
)


def inverse_kinematics(
    pos_m: np.ndarray,
    yaw_rad: float = 0.0,
    base_m: np.ndarray | None = None,
    iters: int = 100,
    tol_m: float = 1e-4,
) -> tuple[np.ndarray, bool]:
    """Joint angles (6,) reaching a downward tool pose, and whether IK converged (≤ tol_m).

    Damped least squares from a few elbow-up seeds pointed at the target; joint limits ±2π.
    """
    pos = np.asarray(pos_m, np.float64)
    base = np.zeros(3) if base_m is None else np.asarray(base_m, np.float64)
    R = _down_rotation(yaw_rad)
    best, best_err = _SEEDS[0].copy(), np.inf
    heading = np.arctan2(pos[1] - base[1], pos[0] - base[0]) + np.pi
    for seed in _SEEDS:
        q = seed.copy()
        q[0] = heading
        for _ in range(iters):
            T = forward_kinematics(q, base)
            e = _pose_error(T, pos, R)
            if np.linalg.norm(e[:3]) < tol_m and np.linalg.norm(e[3:]) < 1e-3:
                break
            J = np.zeros((6, 6))
            for j in range(6):
                dq = np.zeros(6)
                dq[j] = 1e-6
                J[:, j] = -_pose_error(forward_kinematics(q + dq, base), pos, R) / 1e-6 + e / 1e-6
            lam = 1e-2
            q = q + J.T @ np.linalg.solve(J @ J.T + lam * np.eye(6), e)
        err = np.linalg.norm(_pose_error(forward_kinematics(q, base), pos, R)[:3])
        if err < best_err:
            best, best_err = q, err
        if err < tol_m:
            break
    return best, bool(best_err < tol_m)


def reachable(
    pos_m: np.ndarray,
    yaw_rad: float = 0.0,
    base_m: np.ndarray | None = None,
    min_radius_m: float = 0.15,
) -> bool:
    """Whether a downward tool pose is reachable (IK converges, clear of the base column)."""
    pos = np.asarray(pos_m, np.float64)
    base = np.zeros(3) if base_m is None else np.asarray(base_m, np.float64)
    if np.hypot(*(pos[:2] - base[:2])) < min_radius_m:
        return False
    return inverse_kinematics(pos, yaw_rad, base)[1]


def reachable_fraction(cfg: Any, n_xy: int = 5, heights: int = 2) -> tuple[float, np.ndarray]:
    """Fraction of a grid over the workspace footprint × tool heights that is reachable, and
    the (n, 4) array of grid points (x, y, z, reachable)."""
    w = cfg.world
    cx, cy = w.workspace_center_xy_m
    xs = np.linspace(cx - w.workspace_m[0] / 2, cx + w.workspace_m[0] / 2, n_xy)
    ys = np.linspace(cy - w.workspace_m[1] / 2, cy + w.workspace_m[1] / 2, n_xy)
    zs = w.table_height_m + np.linspace(*cfg.tool.height_range_m, heights)
    base = base_position(cfg)
    pts = np.array([(x, y, z) for x in xs for y in ys for z in zs])
    ok = np.array([reachable(p, 0.0, base) for p in pts])
    return float(ok.mean()), np.concatenate([pts, ok[:, None]], 1)


def visual_geoms_mjcf(base_m: np.ndarray, group: int) -> str:
    """Non-colliding visual geometry of the arm's base column (capsules only)."""
    b = np.asarray(base_m)
    return (
        f'<geom name="ur5e_base" type="capsule" size="0.075 0.06" '
        f'pos="{b[0]:.6g} {b[1]:.6g} {b[2] + 0.08:.6g}" contype="0" conaffinity="0" '
        f'group="{group}" material="robot"/>'
    )

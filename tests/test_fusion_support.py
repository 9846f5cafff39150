"""Synthetic scenes for the fusion tests: analytic depth of boxes on a table, RF noise draws.

Plain NumPy, no JAX. Boxes are axis-aligned (lo, hi) corners; the camera follows
``rfusion_jax.geometry`` (tool looks down, camera = tool frame, depth = z along the axis).
"""

from __future__ import annotations

import numpy as np

from rfusion_jax.geometry import antenna_positions, camera_pose, pixel_rays_of, workspace_bounds


def render_depth(boxes: np.ndarray, cam_pos: np.ndarray, cam_rot: np.ndarray, cfg) -> np.ndarray:
    """Depth (H, W) float32 of boxes (B, 2, 3) on the table plane; 0 where out of range."""
    rays = pixel_rays_of(cfg.camera).reshape(-1, 3).astype(np.float64)
    dirs = rays @ np.asarray(cam_rot, np.float64).T  # world, camera-z component 1
    o = np.asarray(cam_pos, np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (cfg.world.table_height_m - o[2]) / dirs[:, 2]
    t = np.where(t > 0, t, np.inf)
    for lo, hi in np.asarray(boxes, np.float64).reshape(-1, 2, 3):
        with np.errstate(divide="ignore", invalid="ignore"):
            t1 = (lo[None, :] - o[None, :]) / dirs
            t2 = (hi[None, :] - o[None, :]) / dirs
        tn = np.nanmax(np.minimum(t1, t2), axis=1)
        tf = np.nanmin(np.maximum(t1, t2), axis=1)
        hit = (tf >= tn) & (tn > 0)
        t = np.where(hit & (tn < t), tn, t)
    d = np.where((t >= cfg.camera.min_range_m) & (t <= cfg.camera.max_range_m), t, 0.0)
    return d.reshape(cfg.camera.height, cfg.camera.width).astype(np.float32)


def range_noise(rng: np.random.Generator, n, rf) -> np.ndarray:
    """Round-trip errors (m): Gaussian core + uniform multipath outliers (config.RFConfig)."""
    core = rng.normal(0.0, rf.noise_sigma_m, n)
    out = rng.uniform(-rf.outlier_halfwidth_m, rf.outlier_halfwidth_m, n)
    return np.where(rng.random(n) < rf.outlier_rate, out, core)


def random_tool_poses(rng: np.random.Generator, n: int, cfg, span=(0.75, 1.0, 0.2)):
    """n tool positions over the paper's measurement range (x, y, z spans, m) and yaws."""
    lo, hi = workspace_bounds(cfg.world)
    c = (lo + hi) / 2
    h0, h1 = cfg.tool.height_range_m
    z0 = cfg.world.table_height_m + (h0 + h1) / 2
    p = np.stack(
        [
            c[0] + rng.uniform(-span[0] / 2, span[0] / 2, n),
            c[1] + rng.uniform(-span[1] / 2, span[1] / 2, n),
            z0 + rng.uniform(-span[2] / 2, span[2] / 2, n),
        ],
        -1,
    )
    yaw = rng.uniform(-np.pi, np.pi, n)
    return p.astype(np.float32), yaw.astype(np.float32)


def vantage(pos, yaw, cfg):
    """(cam_pos, cam_rot, tx, rx) for tool poses (numpy)."""
    cam_pos, cam_rot = camera_pose(np.asarray(pos), np.asarray(yaw), cfg.tool)
    tx, rx = antenna_positions(np.asarray(pos), np.asarray(yaw), cfg.tool)
    return (
        cam_pos.astype(np.float32),
        cam_rot.astype(np.float32),
        tx.astype(np.float32),
        rx.astype(np.float32),
    )


def round_trip(tag, tx, rx) -> np.ndarray:
    return (np.linalg.norm(tag - tx, axis=-1) + np.linalg.norm(tag - rx, axis=-1)).astype(
        np.float32
    )


def random_scene(rng: np.random.Generator, cfg, kind: str):
    """Boxes (B, 2, 3) standing on the table and a tag position (3,) for a scenario kind:
    'hidden' (inside a box, below its top), 'top' (on a box top), 'table' (on the open table)."""
    lo, hi = workspace_bounds(cfg.world)
    z0 = cfg.world.table_height_m
    n = int(rng.integers(3, 9))
    c = rng.uniform(lo[:2] + 0.1, hi[:2] - 0.1, (n, 2))
    half = rng.uniform(0.025, 0.08, (n, 2))
    h = rng.uniform(0.03, 0.16, n)
    boxes = np.zeros((n, 2, 3), np.float32)
    boxes[:, 0, :2], boxes[:, 1, :2] = c - half, c + half
    boxes[:, 0, 2], boxes[:, 1, 2] = z0, z0 + h
    if kind == "table":
        for _ in range(100):
            xy = rng.uniform(lo[:2] + 0.03, hi[:2] - 0.03)
            if not np.any(np.all((xy >= boxes[:, 0, :2]) & (xy <= boxes[:, 1, :2]), -1)):
                break
        tag = np.array([xy[0], xy[1], z0 + 0.003])
    else:
        b = boxes[0]
        xy = rng.uniform(b[0, :2] + 0.005, b[1, :2] - 0.005)
        z = b[1, 2] + 0.002 if kind == "top" else rng.uniform(z0 + 0.003, b[1, 2] - 0.01)
        tag = np.array([xy[0], xy[1], z])
    return boxes, tag.astype(np.float32)

"""RF-visual grasping in simulation (§5): an attention-masked grasp chosen from depth alone.

After localization the gripper moves above the estimate (the grasp point: the estimate raised
by ``env.pregrasp_height_m``, kept above the pile) and takes a depth image. Every pixel gets an
analytic grasp quality computed from **depth only** (a real camera gives no segmentation, and
no pretrained GG-CNN is available here):

* *clearance*: the pixel's surface stands above the surface under both fingers (±``eval.
  finger_half_open_m`` across the pixel, at four closing angles; the best angle wins), scaled
  by ``eval.grasp_clearance_m`` and clipped to 1 — something the fingers can close around;
* *flatness*: exp(−(height range of the 3 × 3 neighbourhood) / ``eval.grasp_flat_m``) — a
  suction-free parallel gripper wants a locally smooth top, not an edge.

The attention mask (§6.3) keeps the pixels whose world point lies within ``eval.
mask_radius_m`` (a radius, DESIGN) of the estimate in x-y; the best-quality pixel in the mask
is the grasp. Only then does simulation look at segmentation: the slot hit by that pixel is
what the gripper would close on (-1: the table, nothing). Whether the grasp holds is drawn by
the caller from :func:`fail_probability` of the quality.

Before the grasp, the view also takes an RF range measurement (the orientation module as in
the env): §5's "obtain a new distance measurement before re-attempting to grasp", which the
retrieval compares with the range the estimate predicts (``eval.relocalize_check``).
"""

from __future__ import annotations

import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from rfusion_jax import fusion
from rfusion_jax.env.actions import clip_to_reach, min_tool_height
from rfusion_jax.env.core import grasp_point, sense_rf
from rfusion_jax.geometry import camera_pose, intrinsics_of
from rfusion_jax.world.scene import geom_poses


def finger_offset_px(cfg: Any) -> int:
    """Finger offset (pixels) at the nominal grasp-view range (pile clearance + pregrasp): a
    static shift, so the quality map is a few shifted copies of the height image."""
    fx, _, _, _ = intrinsics_of(cfg.camera)
    nominal_m = float(cfg.env.pile_clearance_m) + float(cfg.env.pregrasp_height_m)
    return max(1, int(round(float(cfg.eval.finger_half_open_m) * fx / nominal_m)))


def _shift(a: jax.Array, di: int, dj: int) -> jax.Array:
    """``a`` (H, W) shifted so out[i, j] = a[i + di, j + dj], edges replicated."""
    p = max(abs(di), abs(dj))
    ap = jnp.pad(a, p, mode="edge")
    h, w = a.shape
    return ap[p + di : p + di + h, p + dj : p + dj + w]


def grasp_quality(
    height_m: jax.Array, valid: jax.Array, offset_px: int, clearance_m: float, flat_m: float
) -> jax.Array:
    """Depth-only grasp quality (H, W) in [0, 1] from a height image (H, W) m (world z of
    each pixel's surface point) and its valid mask (H, W); missing pixels score 0."""
    z = jnp.where(valid, height_m, 0.0)
    o, od = offset_px, max(1, int(round(offset_px / math.sqrt(2.0))))
    best = jnp.zeros_like(z)
    for di, dj in ((0, o), (o, 0), (od, od), (od, -od)):
        zp, zm = _shift(z, di, dj), _shift(z, -di, -dj)
        vp, vm = _shift(valid, di, dj), _shift(valid, -di, -dj)
        side = jnp.maximum(jnp.where(vp, zp, z), jnp.where(vm, zm, z))
        clear = jnp.clip((z - side) / clearance_m, 0.0, 1.0) * (vp & vm)
        best = jnp.maximum(best, clear)
    nb = [
        jnp.where(_shift(valid, a, b), _shift(z, a, b), z) for a in (-1, 0, 1) for b in (-1, 0, 1)
    ]
    rng = jnp.max(jnp.stack(nb), 0) - jnp.min(jnp.stack(nb), 0)
    return jnp.where(valid, best * jnp.exp(-rng / flat_m), 0.0)


def make_grasp(env: Any) -> Any:
    """Jitted ``grasp(scenes (B,), estimate_m (B, 3), keys (B,)) -> dict`` of (B, ...) arrays:
    ``slot`` int32 (what the chosen grasp closes on, -1 nothing), ``quality`` in [0, 1],
    ``grasp_m`` (3,) world point of the grasp, ``mask_px`` pixels in the attention mask,
    ``view_m`` (3,) tool position of the grasp view, and the view's RF measurement:
    ``check_range_m`` (round trip), ``check_valid``, ``check_expected_m`` (the round trip the
    estimate predicts from the same antennas)."""
    from rfusion_jax.sensors.rf import draw_noise, round_trip_m

    cfg = env.cfg
    ec = cfg.eval
    h, w = int(cfg.camera.height), int(cfg.camera.width)
    off = finger_offset_px(cfg)
    r2 = float(ec.mask_radius_m) ** 2

    def one(scene, est, key):
        z_min = min_tool_height(cfg, scene.pile_top_m, jnp)
        view = clip_to_reach(cfg, grasp_point(cfg, est, jnp), z_min, jnp)
        yaw = jnp.zeros((), jnp.float32)
        key, k_rf = jax.random.split(key)
        draws = draw_noise(k_rf, (int(cfg.env.max_rotations) + 1,), cfg)
        tx, rx, rng, valid, _, _, _ = sense_rf(cfg, scene, view, yaw, draws, jnp)
        expect = round_trip_m(est, tx, rx)
        xpos, xmat = geom_poses(env.cell, scene.obj_pos, scene.obj_quat, scene.geom_size)
        depth, seg = env.camera(
            key, xpos, xmat, scene.geom_size, env.geom_active(scene.active), view, yaw
        )
        cam_pos, cam_rot = camera_pose(view, yaw, cfg.tool, jnp)
        pts, ok = fusion.backproject(depth, cam_pos, cam_rot, cfg)
        q = grasp_quality(
            pts[:, 2].reshape(h, w),
            ok.reshape(h, w),
            off,
            float(ec.grasp_clearance_m),
            float(ec.grasp_flat_m),
        ).reshape(-1)
        in_mask = ok & (jnp.sum((pts[:, :2] - est[:2]) ** 2, -1) <= r2)
        i = jnp.argmax(jnp.where(in_mask, q, -1.0))
        any_px = jnp.any(in_mask)
        return {
            "slot": jnp.where(any_px, seg.reshape(-1)[i], -1).astype(jnp.int32),
            "quality": jnp.where(any_px, q[i], 0.0),
            "grasp_m": jnp.where(any_px, pts[i], est),
            "mask_px": jnp.sum(in_mask.astype(jnp.int32)),
            "view_m": view,
            "check_range_m": rng,
            "check_valid": valid,
            "check_expected_m": expect,
        }

    return jax.jit(jax.vmap(one))


def run_grasp(fn: Any, scenes: Any, estimate_m: np.ndarray, keys: Any) -> dict:
    """Call a ``make_grasp`` function on NumPy inputs; returns NumPy outputs."""
    to_j = lambda x: jax.tree_util.tree_map(jnp.asarray, x)  # noqa: E731
    out = fn(to_j(scenes), jnp.asarray(estimate_m, jnp.float32), keys)
    return {k: np.asarray(v) for k, v in jax.device_get(out).items()}


def fail_probability(quality: np.ndarray, cfg: Any) -> np.ndarray:
    """Chance (...,) that a grasp of quality ``quality`` (...,) in [0, 1] holds nothing:
    ``fail_min + (fail_max - fail_min) * (1 - quality) ** fail_power`` (``eval.grasp_*``)."""
    ec = cfg.eval
    q = np.clip(np.asarray(quality, np.float64), 0.0, 1.0)
    return (
        ec.grasp_fail_min
        + (ec.grasp_fail_max - ec.grasp_fail_min) * (1.0 - q) ** ec.grasp_fail_power
    )


__all__ = ["finger_offset_px", "grasp_quality", "make_grasp", "run_grasp", "fail_probability"]

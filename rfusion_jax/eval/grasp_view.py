"""The grasp view in simulation (§5): above the estimate, one RF range and one depth image,
and the attention-masked grasp chosen from depth alone.

After localization the gripper moves above the estimate (the grasp point: the estimate raised
by ``env.pregrasp_height_m``, kept above the pile) and takes a depth image; the grasp is chosen
from depth alone inside the RF attention mask by :func:`rfusion_jax.grasping.choose_grasp`
(the same function the NumPy runtime calls). Only then does simulation look at segmentation:
the slot hit by that pixel is what the gripper would close on (-1: the table, nothing). Whether
the grasp holds is drawn by the caller from :func:`fail_probability` of the quality.

Before the grasp, the view also takes an RF range measurement (the orientation module as in
the env): §5's "obtain a new distance measurement before re-attempting to grasp", which the
retrieval compares with the range the estimate predicts (``eval.relocalize_check``).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from rfusion_jax.actions import clip_to_reach, min_tool_height
from rfusion_jax.env.core import grasp_point, sense_rf, world_scene
from rfusion_jax.geometry import camera_pose
from rfusion_jax.grasping import choose_grasp
from rfusion_jax.sensors.rf import draw_noise, round_trip_m
from rfusion_jax.sensors.truth import WORLD_STREAM, draw_world, world_config
from rfusion_jax.world.scene import geom_poses


def make_grasp(env: Any) -> Any:
    """Jitted ``grasp(scenes (B,), estimate_m (B, 3), keys (B,), world_keys (B,)) -> dict`` of
    (B, ...) arrays (``world_keys``: what each trial's world, ``cfg.truth``, is drawn from):
    ``slot`` int32 (what the chosen grasp closes on, -1 nothing), ``quality`` in [0, 1],
    ``grasp_m`` (3,) world point of the grasp, ``mask_px`` pixels in the attention mask,
    ``mask_top_m`` its highest surface z (-inf when empty; ``grasping.bare_mask``),
    ``view_m`` (3,) tool position of the grasp view, and the view's RF measurement:
    ``check_range_m`` (round trip), ``check_valid``, ``check_expected_m`` (the round trip the
    estimate predicts from the same antennas)."""
    cfg = env.cfg

    def one(scene, est, key, world_key):
        z_min = min_tool_height(cfg, scene.pile_top_m, jnp)
        view = clip_to_reach(cfg, grasp_point(cfg, est, jnp), z_min, jnp)
        yaw = jnp.zeros((), jnp.float32)
        # the world the sensors see (sensors.truth; None at the calibrated world): the trial's,
        # drawn from its key as the env draws an episode's (fold_in of WORLD_STREAM)
        world = draw_world(cfg, jax.random.fold_in(world_key, WORLD_STREAM))
        key, k_rf = jax.random.split(key)
        draws = draw_noise(k_rf, (int(cfg.env.max_rotations) + 1,), world_config(cfg))
        seen = world_scene(scene, world)
        tx, rx, rng, valid, _, _, _ = sense_rf(
            world_config(cfg), seen, view, yaw, draws, jnp, world
        )
        expect = round_trip_m(est, tx, rx)
        xpos, xmat = geom_poses(env.cell, scene.obj_pos, scene.obj_quat, scene.geom_size)
        active = env.geom_active(scene.active)
        depth, seg = env.camera(key, xpos, xmat, scene.geom_size, active, view, yaw, world)
        cam_pos, cam_rot = camera_pose(view, yaw, cfg.tool, jnp)
        g = choose_grasp(cfg, depth, cam_pos, cam_rot, est)
        any_px = g.mask_px > 0
        return {
            "slot": jnp.where(any_px, seg.reshape(-1)[g.pixel], -1).astype(jnp.int32),
            "quality": g.quality,
            "grasp_m": g.grasp_m,
            "mask_px": g.mask_px,
            "mask_top_m": g.mask_top_m,
            "view_m": view,
            "check_range_m": rng,
            "check_valid": valid,
            "check_expected_m": expect,
        }

    return jax.jit(jax.vmap(one))


def run_grasp(
    fn: Any, scenes: Any, estimate_m: np.ndarray, keys: Any, world_keys: Any = None
) -> dict:
    """Call a ``make_grasp`` function on NumPy inputs; returns NumPy outputs. ``world_keys``
    (B,): the trials' keys their worlds are drawn from (default: each view's own key)."""
    to_j = lambda x: jax.tree_util.tree_map(jnp.asarray, x)  # noqa: E731
    wk = keys if world_keys is None else world_keys
    out = fn(to_j(scenes), jnp.asarray(estimate_m, jnp.float32), keys, wk)
    return {k: np.asarray(v) for k, v in jax.device_get(out).items()}


__all__ = ["make_grasp", "run_grasp"]

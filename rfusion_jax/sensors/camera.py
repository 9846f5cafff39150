"""Wrist depth camera proxy: pinhole geometry, ray-cast depth + segmentation, D415 noise.

Frames and pixel conventions are those of :mod:`rfusion_jax.geometry` (OpenCV pinhole on the
tool, depth = z along the optical axis in metres, 0 = missing). The ray caster is
:mod:`rfusion_jax.sensors.raycast`; this module binds it to a config and adds the noise model.

Public API::

    geoms = geoms_from_cell(cell)               # or ray_hits.geoms_from_model(mj_model, slot)
    camera = make_camera(cfg.camera, cfg.tool, geoms)
    depth, seg = camera(key, xpos, xmat, size, active, tool_pos_m, yaw_rad)   # one env
    jax.vmap(camera)(keys, xpos, xmat, size, active, tool_pos_m, yaw_rad)      # batched

D415 noise (``camera.noise``): depth std ``noise_z2_coef * z^2``; pixels seen at grazing
incidence (``|cos| < grazing_cos`` between the surface normal and the ray) go missing; pixels on
a segmentation boundary (object/object or object/table) go missing with probability
``edge_dropout``; depths outside [min_range_m, max_range_m] are missing. Segmentation is the
ground truth of what each ray hit (range-limited, unaffected by the noise): the real camera has
none, and in simulation it only decides what a grasp picks up.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from rfusion_jax import geometry as geo
from rfusion_jax.config import CameraConfig, ToolConfig
from rfusion_jax.sensors.ray_hits import Geoms, geoms_from_model
from rfusion_jax.sensors.raycast import render_depth
from rfusion_jax.sensors.truth import true_camera_pose
from rfusion_jax.xp import xp_of

__all__ = [
    "Geoms",
    "add_d415_noise",
    "cast_loop",
    "geom_active",
    "geoms_from_cell",
    "geoms_from_model",
    "make_camera",
    "render_depth",
    "seg_edges",
]


def geoms_from_cell(cell: Any) -> Geoms:
    """Static geoms of a :class:`rfusion_jax.world.scene.Cell` seen by the wrist camera.

    Casts the object slots and the table; leaves out the robot's visual geoms (the camera
    rides on the arm and looks down, away from it).
    """
    m = cell.model
    slot = np.asarray(cell.geom_slot)
    table = np.asarray(m.geom_type) == 0  # plane
    return geoms_from_model(m, slot, geom_mask=(slot >= 0) | table)


def geom_active(geom_slot: Any, slot_active: Any) -> Any:
    """Per-geom active mask (..., ngeom) from per-slot ``slot_active`` (..., N) (Array API).

    Static geoms (slot -1: the table) are always active.
    """
    xp = xp_of(slot_active)
    slot = np.asarray(geom_slot)
    a = xp.asarray(slot_active)[..., np.maximum(slot, 0)]
    return xp.where(xp.asarray(slot < 0), True, a)


def seg_edges(seg: Any) -> Any:
    """(H, W) bool: pixels whose segmentation differs from a 4-neighbour's."""
    import jax.numpy as jnp

    p = jnp.pad(seg, 1, mode="edge")
    c = p[1:-1, 1:-1]
    return (p[:-2, 1:-1] != c) | (p[2:, 1:-1] != c) | (p[1:-1, :-2] != c) | (p[1:-1, 2:] != c)


def add_d415_noise(
    key: Any,
    depth: Any,
    seg: Any,
    normals: Any,
    rays: Any,
    cam_cfg: CameraConfig,
    noise_scale: Any = None,
) -> Any:
    """D415-like noise on a clean depth image.

    Args:
      key: PRNG key (same key → same image).
      depth (H, W) m, 0 = missing; seg (H, W) int slot ids (-1 table/none).
      normals (H, W, 3): unit surface normals, camera frame (or None to skip grazing dropout).
      rays (H, W, 3): unit ray directions, camera frame.
      cam_cfg: ``CameraConfig`` (noise_z2_coef, grazing_cos, edge_dropout, min/max range).
      noise_scale: () the world's factor on the z² noise std (``sensors.truth``); None: 1.
    Returns the noisy depth (H, W) float32, 0 = missing.
    """
    import jax
    import jax.numpy as jnp

    k_z, k_edge = jax.random.split(key)
    valid = depth > 0
    coef = cam_cfg.noise_z2_coef if noise_scale is None else cam_cfg.noise_z2_coef * noise_scale
    z = depth + coef * depth * depth * jax.random.normal(k_z, depth.shape)
    if normals is not None and cam_cfg.grazing_cos > 0:
        cos = jnp.abs(jnp.sum(normals * rays, -1))
        valid &= cos >= cam_cfg.grazing_cos
    if cam_cfg.edge_dropout > 0:
        drop = jax.random.uniform(k_edge, depth.shape) < cam_cfg.edge_dropout
        valid &= ~(seg_edges(seg) & drop)
    valid &= (z >= cam_cfg.min_range_m) & (z <= cam_cfg.max_range_m)
    return jnp.where(valid, z, 0.0).astype(jnp.float32)


def cast_loop(cam_cfg: CameraConfig) -> bool:
    """Whether ``cam_cfg.cast`` casts one geom at a time: ``loop``, or ``auto`` on a CPU
    backend (there 2.9x the broadcast form's images/s at 64 envs, ``sensors-b64-cpu2.json``;
    on a GPU the broadcast form's wide kernels won, ``sensors-h200.json``)."""
    cast = cam_cfg.cast
    if cast == "auto":
        import jax

        return jax.default_backend() == "cpu"
    return cast == "loop"


def make_camera(
    cam_cfg: CameraConfig,
    tool_cfg: ToolConfig,
    geoms: Geoms,
    cull: Any = None,
    noise_scale_max: float = 1.0,
) -> Callable:
    """Bind the camera config, tool frame and static geoms into a pure per-env camera.

    Returns ``camera(key, xpos, xmat, size, active, tool_pos_m, yaw_rad, world=None) -> (depth,
    seg)``: xpos (ngeom, 3), xmat (ngeom, 3, 3), size (ngeom, 3) world geom poses and MuJoCo
    sizes; active (ngeom,) bool; tool_pos_m (3,), yaw_rad () the tool pose (``geometry``
    frames); ``world`` a ``sensors.truth.WorldDraw`` (the camera's true pose and noise scale;
    None: the calibrated camera). ``noise_scale_max``: the largest noise scale a world draws
    (``truth.depth_noise_scale``'s high end), which widens the cast range the noise may cross.
    depth (H, W) float32 m (0 = missing), seg (H, W) int32 slot ids (-1 table/none/missing).
    jit/vmap friendly; with ``cam_cfg.noise`` off the key is unused and the image exact.
    ``cull``: None (all pairs) or a ``sensors.culling.TileCull`` (same image, per-tile culling).
    ``cam_cfg.cast`` picks the all-pairs form (:func:`cast_loop`).
    """
    import jax.numpy as jnp

    loop = cast_loop(cam_cfg)

    rays = jnp.asarray(geo.pixel_rays_of(cam_cfg, normalize=True))
    lo, hi = float(cam_cfg.min_range_m), float(cam_cfg.max_range_m)
    noisy = bool(cam_cfg.noise)
    # noise pushes depth across the range limits: cast a little wider, clip after the noise
    margin = 4.0 * cam_cfg.noise_z2_coef * hi * hi if noisy else 0.0
    if noise_scale_max != 1.0:
        margin *= float(noise_scale_max)
    grazing = noisy and cam_cfg.grazing_cos > 0

    def camera(
        key: Any,
        xpos: Any,
        xmat: Any,
        size: Any,
        active: Any,
        tool_pos_m: Any,
        yaw_rad: Any,
        world: Any = None,
    ) -> tuple:
        pos = jnp.asarray(tool_pos_m, jnp.float32)
        yaw = jnp.asarray(yaw_rad, jnp.float32)
        if world is None:
            cam_pos, cam_rot = geo.camera_pose(pos, yaw, tool_cfg, xp=jnp)
        else:  # the camera's true pose: the world's mounting error on the calibrated one
            cam_pos, cam_rot = true_camera_pose(pos, yaw, tool_cfg, world, jnp)
        out = render_depth(
            geoms,
            xpos,
            xmat,
            size,
            active,
            cam_pos,
            cam_rot,
            rays,
            max(lo - margin, 0.0),
            hi + margin,
            with_normals=grazing,
            cull=cull,
            loop=loop,
        )
        depth, seg = out[0], out[1]
        if not noisy:
            return depth, seg
        scale = None if world is None else world.depth_noise_scale
        depth = add_d415_noise(key, depth, seg, out[2] if grazing else None, rays, cam_cfg, scale)
        # segmentation stays the range-limited truth
        return depth, jnp.where((out[0] >= lo) & (out[0] <= hi), seg, -1)

    return camera

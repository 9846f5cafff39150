"""The world the sensors measure, drawn per episode from ``cfg.truth`` (docs/calibration.md).

The simulator's sensors read the world; everything the system computes (fusion, the stop
rule, the validity model, the planner, the features, the runtime loop) reads the calibration
(``cfg.rf``, ``cfg.tool``, ``cfg.camera``, ``cfg.fusion``). ``cfg.truth`` says how the world
departs from that calibration, as ranges; :func:`draw_world` draws one world from them
(:class:`WorldDraw`: the jitted env at each reset, from a key folded off the episode key; the
NumPy twin once per trial, from its seed). At the calibrated world (every ``truth`` key at its
default) it returns None, and the sensors run exactly the calibration's arithmetic.

Static choices that pick code paths (the RF model level, a fixed SNR offset at the channel
level) cannot be array data: :func:`world_config` puts them into the Config the simulator's
sensors are called with.

Array API (NumPy or ``jax.numpy``) like the rest of ``sensors``; JAX is imported lazily, only
to draw from a key.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, NamedTuple

import numpy as np

from rfusion_jax.config import Config, ToolConfig, TruthConfig
from rfusion_jax.geometry import tool_point, tool_rotation
from rfusion_jax.sensors.rf import noise_params
from rfusion_jax.xp import xp_of

# fold_in constant for the world's key off the episode key: the existing key streams (scene,
# pose, per-step draws) stay untouched
WORLD_STREAM = 0x57D
# the uniforms one world draws, in order; and the directions (unit vectors)
_SCALARS = (
    "rf_sigma_scale",
    "outlier_frac",
    "outlier_halfwidth_m",
    "snr_offset_db",
    "depth_noise_scale",
    "camera_pos_err_m",
    "camera_rot_err_deg",
    "tx_err_m",  # truth.antenna_pos_err_m, the tx antenna's magnitude
    "rx_err_m",  # truth.antenna_pos_err_m, the rx antenna's magnitude
    "tag_standoff_m",
)
_DIRECTIONS = ("camera_pos", "camera_rot_axis", "tx", "rx")


class WorldDraw(NamedTuple):
    """One drawn world (constant over an episode), in the units the sensors use.

    sigma_m, outlier_rate, outlier_halfwidth_m () the level-1 ranging noise; snr_threshold_db
    () a range is valid at SNR ≥ this; depth_noise_scale () × the camera's z² noise;
    camera_offset_m (3,) the camera's true origin in the tool frame; camera_rot (3, 3) the
    camera's true frame in its calibrated one (world-from-camera = tool rotation @ this);
    tx_offset_m, rx_offset_m (3,) the antennas' true phase centers in the tool frame;
    tag_standoff_m () how far the tag sits off its item's surface, along the outward normal.
    """

    sigma_m: Any
    outlier_rate: Any
    outlier_halfwidth_m: Any
    snr_threshold_db: Any
    depth_noise_scale: Any
    camera_offset_m: Any
    camera_rot: Any
    tx_offset_m: Any
    rx_offset_m: Any
    tag_standoff_m: Any


def world_varies(truth_cfg: TruthConfig) -> bool:
    """Whether any drawn key departs from the calibration (Python-level: no draw, no
    perturbation arithmetic and no new random stream otherwise)."""
    return truth_cfg.ranges() != TruthConfig().ranges()


def world_fidelity(cfg: Config) -> int:
    """The world's RF model level: ``truth.rf_fidelity``, or ``rf.fidelity`` at −1."""
    return cfg.truth.world_fidelity(cfg.rf)


def world_config(cfg: Config) -> Config:
    """The Config the simulator's sensors are called with: ``cfg`` itself unless the world's
    RF level differs from the calibration's or sits at the channel level with an SNR offset
    (then ``rf.fidelity`` and ``rf.snr_threshold_db`` are the world's). Never for the system."""
    cfg.truth.check_world(cfg.rf)
    fid = world_fidelity(cfg)
    off = float(cfg.truth.snr_offset_db[0])
    if fid == int(cfg.rf.fidelity) and not (fid == 2 and off != 0.0):
        return cfg
    thr = float(cfg.rf.snr_threshold_db) + (off if fid == 2 else 0.0)
    rf = dataclasses.replace(cfg.rf, fidelity=fid, snr_threshold_db=thr)
    return cfg.replace(rf=rf)


def _draw_inputs(key_or_rng: Any) -> tuple:
    """Uniforms (S,) in [0, 1) and standard normals (D, 3) for one world."""
    n, d = len(_SCALARS), len(_DIRECTIONS)
    if isinstance(key_or_rng, np.random.Generator):
        return key_or_rng.random(n), key_or_rng.standard_normal((d, 3))
    import jax

    k_u, k_n = jax.random.split(key_or_rng)
    return jax.random.uniform(k_u, (n,)), jax.random.normal(k_n, (d, 3))


def world_from_uniforms(cfg: Config, u: Any, normals: Any) -> WorldDraw:
    """The world for uniforms ``u`` (S,) in [0, 1) and normals (D, 3) (Array API): each key
    ``lo + u · (hi − lo)`` (exactly ``lo`` when lo == hi), directions the normals made unit
    (uniform on the sphere)."""
    xp = xp_of(u, normals)
    t, f32 = cfg.truth, xp.float32
    r = t.ranges()
    ant = r["antenna_pos_err_m"]
    spans = {**r, "tx_err_m": ant, "rx_err_m": ant}

    def val(i: int) -> Any:
        lo, hi = spans[_SCALARS[i]]
        return xp.astype(f32(lo) + u[i] * f32(hi - lo), f32)

    v = {name: val(i) for i, name in enumerate(_SCALARS)}
    dirs = normals / xp.maximum(xp.sqrt(xp.sum(normals * normals, axis=-1)), 1e-12)[:, None]
    dirs = xp.astype(dirs, f32)
    cal = noise_params(cfg.rf)
    sigma = f32(cal.sigma_m) * v["rf_sigma_scale"]
    rate = f32(cal.outlier_rate) if r["outlier_frac"][0] < 0 else v["outlier_frac"]
    hw = (
        f32(cal.outlier_halfwidth_m)
        if r["outlier_halfwidth_m"][0] < 0
        else v["outlier_halfwidth_m"]
    )
    tool = cfg.tool

    def off(base: tuple, mag: Any, k: int) -> Any:
        return xp.asarray(base, dtype=f32) + mag * dirs[k]

    angle = v["camera_rot_err_deg"] * f32(math.pi / 180.0)
    return WorldDraw(
        sigma_m=xp.astype(sigma, f32),
        outlier_rate=xp.astype(xp.asarray(rate), f32),
        outlier_halfwidth_m=xp.astype(xp.asarray(hw), f32),
        snr_threshold_db=f32(cfg.rf.snr_threshold_db) + v["snr_offset_db"],
        depth_noise_scale=v["depth_noise_scale"],
        camera_offset_m=off(tool.camera_offset_m, v["camera_pos_err_m"], 0),
        camera_rot=axis_angle_matrix(dirs[1], angle),
        tx_offset_m=off(tool.tx_offset_m, v["tx_err_m"], 2),
        rx_offset_m=off(tool.rx_offset_m, v["rx_err_m"], 3),
        tag_standoff_m=v["tag_standoff_m"],
    )


def draw_world(cfg: Config, key_or_rng: Any) -> WorldDraw | None:
    """One world from ``cfg.truth`` (a JAX key: JAX arrays; a NumPy Generator: NumPy arrays);
    None at the calibrated world (:func:`world_varies`), where nothing is drawn."""
    cfg.truth.check_world(cfg.rf)
    if not world_varies(cfg.truth):
        return None
    return world_from_uniforms(cfg, *_draw_inputs(key_or_rng))


def axis_angle_matrix(axis: Any, angle_rad: Any) -> Any:
    """Rotation (3, 3) by ``angle_rad`` () about the unit ``axis`` (3,) (Rodrigues; exactly
    the identity at angle 0)."""
    xp = xp_of(axis, angle_rad)
    x, y, z = axis[0], axis[1], axis[2]
    zero = xp.zeros_like(x)
    k = xp.stack([xp.stack([zero, -z, y]), xp.stack([z, zero, -x]), xp.stack([-y, x, zero])])
    eye = xp.eye(3, dtype=k.dtype)
    return eye + xp.sin(angle_rad) * k + (1.0 - xp.cos(angle_rad)) * (k @ k)


def true_camera_pose(
    tool_pos_m: Any, yaw_rad: Any, tool_cfg: ToolConfig, world: WorldDraw | None, xp: Any
) -> tuple:
    """The camera's TRUE origin (..., 3) and world-from-camera rotation (..., 3, 3), which the
    depth image is rendered from (``geometry.camera_pose`` when ``world`` is None)."""
    rot = tool_rotation(yaw_rad, xp)
    if world is None:
        return tool_point(tool_pos_m, yaw_rad, tool_cfg.camera_offset_m, xp), rot
    pos = tool_point(tool_pos_m, yaw_rad, world.camera_offset_m, xp)
    return pos, rot @ xp.asarray(world.camera_rot, dtype=rot.dtype)


def tag_normal(tag_axis: Any, tag_width_axis: Any) -> Any:
    """The tag's outward face normal (..., 3): dipole × width axis (``world.objects`` builds
    the width axis as normal × dipole)."""
    xp = xp_of(tag_axis, tag_width_axis)
    a, b = tag_axis, tag_width_axis
    n = xp.stack(
        [
            a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1],
            a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2],
            a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0],
        ],
        axis=-1,
    )
    return n / xp.maximum(xp.sqrt(xp.sum(n * n, axis=-1)), 1e-12)[..., None]


def standoff_tag_m(
    tag_pos_m: Any, tag_axis: Any, tag_width_axis: Any, world: WorldDraw | None
) -> Any:
    """The tag's TRUE center (..., 3): ``tag_pos_m`` (on its item's surface) moved
    ``world.tag_standoff_m`` along the outward normal; unchanged when ``world`` is None."""
    if world is None:
        return tag_pos_m
    return tag_pos_m + world.tag_standoff_m * tag_normal(tag_axis, tag_width_axis)


__all__ = [
    "WORLD_STREAM",
    "WorldDraw",
    "axis_angle_matrix",
    "draw_world",
    "standoff_tag_m",
    "tag_normal",
    "true_camera_pose",
    "world_config",
    "world_fidelity",
    "world_from_uniforms",
    "world_varies",
]

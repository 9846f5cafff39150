"""One vantage point of the retrieval env, written once for JAX and NumPy (Array API).

The jitted env (``retrieval.py``) and the MuJoCo-C/NumPy CPU reference (``cpu_reference.py``)
both call :func:`visit`; they differ only in the depth renderer they pass in and in how random
draws are made (JAX keys or a NumPy ``Generator``). Same scene, same poses and the same draws
therefore give the same features in both (a parity test holds them together).

A visit (paper §4.2–§4.3): move to a target tool position (the caller clips it), the
orientation module (measure at yaws ``yaw + k·rotation_step`` for k = 0..max_rotations, all at
once, and keep the first valid one; none valid: move on with the last, invalid, measurement),
the depth image at the final yaw, fusion, k-means, localization, features, the stop rule,
then reward and per-episode metrics.

``Scene``, ``EnvData`` and ``RFReading`` are NamedTuples: JAX treats them as pytrees without a
registration, so this module imports no JAX and the NumPy runtime (``rfusion_jax.runtime``)
steps the same ``visit`` as the jitted env.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import numpy as np

from rfusion_jax import fusion
from rfusion_jax.config import Config, ConfigError, WorldConfig
from rfusion_jax.geometry import camera_pose, orientation_yaws, over_workspace
from rfusion_jax.sensors.rf import Blockers, RangeDraws, measure
from rfusion_jax.sensors.truth import WorldDraw, standoff_tag_m, world_config
from rfusion_jax.world.bank import PileBank, world_tag_pose
from rfusion_jax.world.objects import TAG_LENGTH_M, TAG_WIDTH_M
from rfusion_jax.world.scene import Cell, geom_poses
from rfusion_jax.world.settle_c import slot_radius
from rfusion_jax.xp import at_set


class Scene(NamedTuple):
    """One env's scene (gathered from the bank at reset; constant during an episode).

    obj_pos (N, 3) m, obj_quat (N, 4) wxyz, active (N,) bool, obj_radius_m (N,) bounding
    spheres about the body origins, geom_size (G, 3); target () int32 slot; tag_pos_m,
    tag_axis, tag_width_axis (3,) the target tag's world center, dipole (long side) and width
    axes; scenario () int32 (-1 training); pile_top_m () highest point of any object (m).
    """

    obj_pos: Any
    obj_quat: Any
    active: Any
    obj_radius_m: Any
    geom_size: Any
    target: Any
    tag_pos_m: Any
    tag_axis: Any
    tag_width_axis: Any
    scenario: Any
    pile_top_m: Any

    def replace(self, **changes: Any) -> Scene:
        return self._replace(**changes)


class EnvData(NamedTuple):
    """Everything an episode carries besides the observation. T = env.max_vantage_points.

    key: PRNG key (JAX env; split every step) or a placeholder (CPU reference).
    init_pos_m (3,) episode start; tool_pos_m (3,), tool_yaw_rad (); z_min_m () floor of
    the tool above this scene's pile; n_vantage () int32 vantage points taken; travel_m ()
    between vantage points; rotations () int32 orientation-module rotations; fusion: the
    voxel grid; hist_* (T, ...) measurement and estimate history; estimate_m (3,),
    estimate_ok (); n_distinct () distinct vantage points; world: the episode's drawn world
    (``sensors.truth.WorldDraw``, what the simulated sensors measure; None: the calibration's).
    """

    key: Any
    scene: Scene
    init_pos_m: Any
    tool_pos_m: Any
    tool_yaw_rad: Any
    z_min_m: Any
    n_vantage: Any
    travel_m: Any
    rotations: Any
    fusion: Any
    hist_tool_m: Any
    hist_tx_m: Any
    hist_rx_m: Any
    hist_range_m: Any
    hist_valid: Any
    hist_est_m: Any
    hist_est_ok: Any
    estimate_m: Any
    estimate_ok: Any
    n_distinct: Any
    world: Any = None

    def replace(self, **changes: Any) -> EnvData:
        return self._replace(**changes)


class RFReading(NamedTuple):
    """What :func:`sense_rf` returns: the kept measurement of the orientation module.

    tx_m, rx_m (3,) antenna positions; range_m () m round trip; valid () bool; snr_db (); yaw_rad
    () the yaw it was taken at; rotations () int32 the rotations it took to get there.
    """

    tx_m: Any
    rx_m: Any
    range_m: Any
    valid: Any
    snr_db: Any
    yaw_rad: Any
    rotations: Any


METRIC_NAMES = (
    "success",
    "travel_m",
    "error_m",
    "error_x_m",
    "error_y_m",
    "error_z_m",
    "error_center_m",
    "vantage_points",
    "rotations",
    "valid_measurements",
    "scenario",
    "return",
)


def empty_data(
    cfg: Config,
    xp: Any,
    key: Any,
    scene: Scene,
    init_pos_m: Any,
    z_min_m: Any,
    world: WorldDraw | None = None,
) -> EnvData:
    """Episode data before the first vantage point (nothing measured, nothing fused);
    ``world`` the episode's drawn world (:func:`world_scene` places its tag)."""
    t = int(cfg.env.max_vantage_points)
    f32, i32 = xp.float32, xp.int32
    z3 = xp.zeros((t, 3), dtype=f32)
    return EnvData(
        key=key,
        scene=scene,
        init_pos_m=xp.asarray(init_pos_m, dtype=f32),
        tool_pos_m=xp.asarray(init_pos_m, dtype=f32),
        tool_yaw_rad=xp.zeros((), dtype=f32),
        z_min_m=xp.asarray(z_min_m, dtype=f32),
        n_vantage=xp.zeros((), dtype=i32),
        travel_m=xp.zeros((), dtype=f32),
        rotations=xp.zeros((), dtype=i32),
        fusion=fusion.init_fusion(cfg, xp),
        hist_tool_m=z3,
        hist_tx_m=z3,
        hist_rx_m=z3,
        hist_range_m=xp.zeros((t,), dtype=f32),
        hist_valid=xp.zeros((t,), dtype=bool),
        hist_est_m=z3,
        hist_est_ok=xp.zeros((t,), dtype=bool),
        estimate_m=xp.asarray(init_pos_m, dtype=f32),
        estimate_ok=xp.zeros((), dtype=bool),
        n_distinct=xp.zeros((), dtype=i32),
        world=world,
    )


def world_scene(scene: Scene, world: WorldDraw | None) -> Scene:
    """The scene as the drawn world has it: the tag ``world.tag_standoff_m`` off its item's
    surface along the outward normal (the true tag, which the RF measures and the metrics
    score against); ``scene`` itself when ``world`` is None."""
    if world is None:
        return scene
    tag = standoff_tag_m(scene.tag_pos_m, scene.tag_axis, scene.tag_width_axis, world)
    return scene.replace(tag_pos_m=tag)


def tag_offset(point_m: Any, center_m: Any, axis: Any, width_axis: Any, xp: Any) -> Any:
    """Vector (3,) from the closest point of the tag rectangle (9 × 2.5 cm) to ``point_m``."""
    d = point_m - center_m
    a = xp.clip(xp.sum(d * axis), -TAG_LENGTH_M / 2, TAG_LENGTH_M / 2)
    b = xp.clip(xp.sum(d * width_axis), -TAG_WIDTH_M / 2, TAG_WIDTH_M / 2)
    return point_m - (center_m + a * axis + b * width_axis)


def wrap_angle(a: Any, xp: Any) -> Any:
    return xp.atan2(xp.sin(a), xp.cos(a))


def sense_rf(
    cfg: Config,
    scene: Scene,
    pos_m: Any,
    yaw_rad: Any,
    draws: RangeDraws,
    xp: Any,
    world: WorldDraw | None = None,
) -> RFReading:
    """Orientation module + RF measurement at ``pos_m``.

    draws: ``RangeDraws`` with batch shape (K + 1,), one per attempted yaw. Returns the first
    valid reading (none valid: the last) as an :class:`RFReading`. ``cfg``: the simulator's
    (``sensors.truth.world_config``); ``world`` the drawn world (None: the calibrated one):
    its tx_m, rx_m are the calibrated antenna positions (what the system believes).
    """
    yaws = orientation_yaws(cfg.env, yaw_rad, xp)
    n = yaws.shape[0]
    pos = xp.broadcast_to(pos_m, (n, 3))
    m = measure(
        xp.broadcast_to(scene.tag_pos_m, (n, 3)),
        xp.broadcast_to(scene.tag_axis, (n, 3)),
        pos,
        yaws,
        Blockers(scene.obj_pos, scene.obj_radius_m, scene.active, scene.target),
        draws,
        cfg,
        world,
    )
    anyv = xp.any(m.valid)
    k = xp.where(anyv, xp.argmax(xp.astype(m.valid, xp.int32)), n - 1)
    k = xp.astype(k, xp.int32)
    pick = lambda a: xp.take(a, k, axis=0)  # noqa: E731
    return RFReading(
        tx_m=pick(m.tx_m),
        rx_m=pick(m.rx_m),
        range_m=pick(m.range_m),
        valid=pick(m.valid),
        snr_db=pick(m.snr_db),
        yaw_rad=wrap_angle(pick(yaws), xp),
        rotations=k,
    )


def visit(
    cfg: Config,
    data: EnvData,
    target_pos_m: Any,
    rf_draws: RangeDraws,
    km_draws: Any,
    cam_noise: Any,
    render: Callable,
    xp: Any,
    allow_stop: Any = True,
    force_stop: Any = False,
) -> tuple:
    """Take one vantage point at ``target_pos_m`` (3,) (already clipped to reach).

    rf_draws: (K + 1,) ``RangeDraws``; km_draws (k,) uniforms for k-means; cam_noise: what
    ``render`` needs for depth noise (a JAX key or a NumPy Generator; unused with noise off).
    ``render(cam_noise, scene, tool_pos_m, yaw_rad[, world]) -> depth (H, W)`` (``world`` passed
    only when ``data.world`` is set). ``allow_stop`` gates the stop rule; ``force_stop`` ends
    the episode after this point. The sensors simulate the world (``data.world`` and
    ``sensors.truth.world_config(cfg)``); everything after them reads the calibration, ``cfg``.
    Returns (data, obs (F,), reward (), done (), metrics dict of () float32).
    """
    pos = xp.asarray(target_pos_m, dtype=xp.float32)
    world = data.world
    tx, rx, rng, valid, _, yaw, k_rot = sense_rf(
        world_config(cfg), data.scene, pos, data.tool_yaw_rad, rf_draws, xp, world
    )
    if world is None:
        depth = render(cam_noise, data.scene, pos, yaw)
    else:
        depth = render(cam_noise, data.scene, pos, yaw, world)
    data, obs, done = assimilate(
        cfg, data, pos, yaw, k_rot, tx, rx, rng, valid, depth, km_draws, xp, allow_stop, force_stop
    )
    reward, metrics = outcome(cfg, data, done, xp)
    return data, obs, reward, done, metrics


def assimilate(
    cfg: Config,
    data: EnvData,
    pos_m: Any,
    yaw_rad: Any,
    rotations: Any,
    tx_m: Any,
    rx_m: Any,
    range_m: Any,
    valid: Any,
    depth: Any,
    km_draws: Any,
    xp: Any,
    allow_stop: Any = True,
    force_stop: Any = False,
) -> tuple:
    """Everything a vantage point does after sensing, on measurements from any source (the
    simulated sensors of :func:`visit`, or a robot's radios and camera in the runtime).

    pos_m (3,) tool position and yaw_rad () final yaw where the measurement and the depth image
    (H, W) were taken; rotations () orientation-module rotations it took; tx_m, rx_m (3,),
    range_m (), valid () the RF measurement; km_draws (k,) k-means uniforms. ``data.scene`` is
    not read. Returns (data, obs (F,), done ()).
    """
    ec, f32 = cfg.env, xp.float32
    t_cap = int(ec.max_vantage_points)
    pos, yaw, k_rot = xp.asarray(pos_m, dtype=f32), xp.asarray(yaw_rad, dtype=f32), rotations
    tx, rx, rng = xp.asarray(tx_m, dtype=f32), xp.asarray(rx_m, dtype=f32), range_m
    travel = data.travel_m + xp.where(
        data.n_vantage > 0, xp.sqrt(xp.sum((pos - data.tool_pos_m) ** 2)), f32(0.0)
    )
    cam_pos, cam_rot = camera_pose(pos, yaw, cfg.tool, xp)
    fstate = fusion.fuse(data.fusion, depth, cam_pos, cam_rot, tx, rx, rng, valid, cfg)
    i = xp.minimum(data.n_vantage, t_cap - 1)
    n = xp.minimum(data.n_vantage + 1, t_cap)
    taken = xp.arange(t_cap) < n
    h_tool = at_set(xp, data.hist_tool_m, i, pos)
    h_tx = at_set(xp, data.hist_tx_m, i, tx)
    h_rx = at_set(xp, data.hist_rx_m, i, rx)
    h_rng = at_set(xp, data.hist_range_m, i, rng)
    h_val = at_set(xp, data.hist_valid, i, valid) & taken
    n_distinct = fusion.count_distinct(h_tool, taken, float(cfg.fusion.stop_same_point_m))
    clusters = fusion.cluster_candidates(fstate, cfg, km_draws)
    if ec.rf_only:  # RL-no-vision: trilateration alone
        est = fusion.locate_rf(
            h_tx, h_rx, h_rng, h_val, cfg, prev_m=data.estimate_m, prev_ok=data.estimate_ok
        )
    else:
        est = fusion.locate_fused(
            h_tx,
            h_rx,
            h_rng,
            h_val,
            fstate,
            clusters,
            cfg,
            prev_m=data.estimate_m,
            prev_ok=data.estimate_ok,
        )
    h_est = at_set(xp, data.hist_est_m, i, est.pos_m)
    h_eok = at_set(xp, data.hist_est_ok, i, est.ok)
    ant_mid = (h_tx + h_rx) / 2.0
    obs = fusion.encode_features(
        fstate,
        clusters,
        est,
        pos,
        yaw,
        ant_mid,
        h_rng,
        h_val,
        rng,
        valid,
        n_distinct,
        cfg,
        prev_est_m=data.estimate_m,
        prev_est_ok=data.estimate_ok & (data.n_vantage > 0),
        hist_tool_m=h_tool,
        taken=taken,
        hist_tx_m=h_tx,
        hist_rx_m=h_rx,
    )
    n_valid = xp.sum(xp.astype(h_val, xp.int32))
    stop = fusion.stop_rule(h_est, h_eok, n, n_distinct, cfg, n_valid, est.sigma_m)
    done = (
        (xp.asarray(allow_stop, dtype=bool) & stop)
        | (n >= t_cap)
        | xp.asarray(force_stop, dtype=bool)
    )
    data = data.replace(
        tool_pos_m=pos,
        tool_yaw_rad=yaw,
        n_vantage=xp.astype(n, xp.int32),
        travel_m=travel,
        rotations=data.rotations + k_rot,
        fusion=fstate,
        hist_tool_m=h_tool,
        hist_tx_m=h_tx,
        hist_rx_m=h_rx,
        hist_range_m=h_rng,
        hist_valid=h_val,
        hist_est_m=h_est,
        hist_est_ok=h_eok,
        estimate_m=est.pos_m,
        estimate_ok=est.ok,
        n_distinct=xp.astype(n_distinct, xp.int32),
    )
    return data, obs, done


def grasp_point(cfg: Config, estimate_m: Any, xp: Any) -> Any:
    """The grasp point: the estimate raised by ``env.pregrasp_height_m`` (the same for every
    policy, docs/design.md)."""
    up = xp.asarray([0.0, 0.0, float(cfg.env.pregrasp_height_m)], dtype=xp.float32)
    return estimate_m + up


def last_leg_m(cfg: Config, estimate_m: Any, tool_pos_m: Any, xp: Any) -> Any:
    """d_total's last leg (...,): from tool positions (..., 3) to the grasp point over the
    estimate (..., 3), broadcast."""
    d = grasp_point(cfg, estimate_m, xp) - tool_pos_m
    return xp.sqrt(xp.sum(d * d, axis=-1))


def outcome(cfg: Config, data: EnvData, done: Any, xp: Any) -> tuple:
    """Reward () (§4.2, given when ``done``) and the episode's metrics if it ended now.

    d_total = travel between vantage points + the last leg to the grasp point; grasped = the
    final estimate within ``env.grasp_tol_m`` of the tag rectangle.
    """
    ec, f32 = cfg.env, xp.float32
    s = data.scene
    off = tag_offset(data.estimate_m, s.tag_pos_m, s.tag_axis, s.tag_width_axis, xp)
    err = xp.sqrt(xp.sum(off * off))
    err_c = xp.sqrt(xp.sum((data.estimate_m - s.tag_pos_m) ** 2))
    leg = last_leg_m(cfg, data.estimate_m, data.tool_pos_m, xp)
    d_total = data.travel_m + leg
    success = err <= float(ec.grasp_tol_m)
    n = xp.astype(data.n_vantage, f32)
    r = float(ec.zeta) - float(ec.beta) * d_total - float(ec.eta) * n
    reward = xp.where(xp.asarray(done, dtype=bool) & success, r, f32(0.0))
    reward = xp.astype(reward, f32)
    b = lambda v: xp.astype(xp.asarray(v), f32)  # noqa: E731
    metrics = {
        "success": b(success),
        "travel_m": b(d_total),
        "error_m": b(err),
        "error_x_m": b(xp.abs(off[0])),
        "error_y_m": b(xp.abs(off[1])),
        "error_z_m": b(xp.abs(off[2])),
        "error_center_m": b(err_c),
        "vantage_points": n,
        "rotations": b(data.rotations),
        "valid_measurements": b(xp.sum(xp.astype(data.hist_valid, xp.int32))),
        "scenario": b(s.scenario),
        "return": reward,
    }
    return reward, metrics


def scene_tops(
    cell: Cell, obj_pos: np.ndarray, obj_quat: np.ndarray, geom_size: np.ndarray, active: np.ndarray
) -> np.ndarray:
    """Highest point (S,) m of any active object: max over its geoms of center z + bounding
    radius (NumPy; computed once per bank)."""
    xpos, _ = geom_poses(
        cell, obj_pos.astype(np.float32), obj_quat.astype(np.float32), geom_size.astype(np.float32)
    )
    s0 = np.where(cell.geom_size0[:, 0] > 0, cell.geom_size0[:, 0], 1.0)
    scale = np.where(cell.geom_mesh >= 0, 1.0, geom_size[..., 0] / s0)
    rb = cell.geom_rbound0 * scale
    slot = np.where(cell.geom_slot >= 0, cell.geom_slot, 0)
    g_act = np.take_along_axis(
        active, np.broadcast_to(slot, active.shape[:1] + slot.shape), axis=1
    ) & (cell.geom_slot >= 0)
    top = np.where(g_act, xpos[..., 2] + rb, -np.inf).max(-1)
    return np.where(np.isfinite(top), top, float(cell.table_height_m)).astype(np.float32)


def bank_tables(cfg: Config, bank: PileBank, cell: Cell) -> dict:
    """Per-scene arrays the env gathers from at reset (NumPy, computed once per bank)."""
    if bank.n_slots != cfg.world.n_slots:
        raise ConfigError(
            f"the pile bank has {bank.n_slots} slots but world.n_slots="
            f"{cfg.world.n_slots}; use the bank's config or rebuild the bank"
        )
    if bank.geom_size.shape[1] != cell.n_geoms:
        raise ConfigError(
            f"the pile bank has {bank.geom_size.shape[1]} geoms per scene, the "
            f"cell {cell.n_geoms}: it was built for another world config"
        )
    if bank.n_scenes < 1 or not np.any(bank.active, axis=1).all():
        raise ConfigError("every scene of the pile bank needs at least one active object")
    return {
        "obj_pos": bank.obj_pos.astype(np.float32),
        "obj_quat": bank.obj_quat.astype(np.float32),
        "active": bank.active.astype(bool),
        "obj_radius_m": slot_radius(cell, bank.obj_scale).astype(np.float32),
        "geom_size": bank.geom_size.astype(np.float32),
        "tag_pos_local": bank.tag_pos_local.astype(np.float32),
        "tag_axis_local": bank.tag_axis_local.astype(np.float32),
        "tag_width_local": bank.tag_width_local.astype(np.float32),
        "target": bank.target.astype(np.int32),
        "scenario": bank.scenario.astype(np.int32),
        "pile_top_m": scene_tops(cell, bank.obj_pos, bank.obj_quat, bank.geom_size, bank.active),
        "targetable": targetable(cfg.world, bank),
    }


def targetable(world_cfg: WorldConfig, bank: PileBank) -> np.ndarray:
    """(S, N) bool: active objects whose tag lies over the workspace footprint (an object that
    rolled off the workspace in settling cannot be localized by fusion, whose grid spans the
    workspace). A scene with none keeps all active objects."""
    tag, _, _ = world_tag_pose(
        bank.obj_pos, bank.obj_quat, bank.tag_pos_local, bank.tag_axis_local, bank.tag_width_local
    )
    ok = bank.active.astype(bool) & over_workspace(world_cfg, tag)
    return np.where(ok.any(axis=1, keepdims=True), ok, bank.active.astype(bool))


def pick_scene(tables: dict, idx: Any, target: Any, xp: Any) -> Scene:
    """The Scene of bank scene ``idx`` with tagged slot ``target`` (Array API)."""
    g = {k: v[idx] for k, v in tables.items()}
    tp, ta, tw = world_tag_pose(
        g["obj_pos"][target],
        g["obj_quat"][target],
        g["tag_pos_local"][target],
        g["tag_axis_local"][target],
        g["tag_width_local"][target],
    )
    return Scene(
        obj_pos=g["obj_pos"],
        obj_quat=g["obj_quat"],
        active=g["active"],
        obj_radius_m=g["obj_radius_m"],
        geom_size=g["geom_size"],
        target=xp.astype(xp.asarray(target), xp.int32),
        tag_pos_m=tp,
        tag_axis=ta,
        tag_width_axis=tw,
        scenario=g["scenario"],
        pile_top_m=g["pile_top_m"],
    )


__all__ = [
    "Scene",
    "EnvData",
    "RFReading",
    "METRIC_NAMES",
    "empty_data",
    "world_scene",
    "tag_offset",
    "orientation_yaws",
    "sense_rf",
    "visit",
    "assimilate",
    "grasp_point",
    "outcome",
    "scene_tops",
    "bank_tables",
    "targetable",
    "pick_scene",
]

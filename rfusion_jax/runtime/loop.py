"""The robot loop (§4–§5) in NumPy: sense, fuse, act until the stop rule; then grasp inside the
RF attention mask, check with the RFID whether the target came up, and repeat.

It drives any backend that implements the Protocols of :mod:`rfusion_jax.runtime.backends`
(the MuJoCo twin by default) and runs the *same* per-vantage-point code as the jitted env:
:func:`rfusion_jax.env.core.assimilate` (fusion, k-means, localization, features, stop rule),
:func:`rfusion_jax.grasping.choose_grasp` and the exported policy's NumPy forward pass. What
the env reads from the simulator, the loop measures:

* **orientation module** (§4.3): measure; while invalid, rotate the wrist by
  ``env.rotation_step_deg``, at most ``env.max_rotations`` times (the env's rule);
* **pile top**: the highest surface point the depth images have shown over the workspace
  (the env knows the scene's); it keeps the tool ``env.pile_clearance_m`` above the pile;
* **RFID check** (§5): after a pick the tool lifts to the top of its reach and measures; the
  target is held when the round trip is closer to the one a tag between the fingers would give
  than to the one of a tag at the estimate;
* **re-localization** (§5): before a re-attempt, a valid range that disagrees with the
  estimate's by more than ``eval.check_tol_m`` starts a new localization from that view; so
  does (``eval.relocalize_bare``, any attempt) a depth image that shows bare table in the
  whole attention mask (:func:`rfusion_jax.grasping.bare_mask`), as the evaluation does.

No JAX import.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np

from rfusion_jax import fusion
from rfusion_jax.actions import action_offsets, apply_action, clip_to_reach, min_tool_height
from rfusion_jax.config import Config, EnvConfig
from rfusion_jax.env.core import (
    assimilate,
    empty_data,
    grasp_point,
    last_leg_m,
    orientation_yaws,
    wrap_angle,
)
from rfusion_jax.geometry import camera_pose, over_workspace
from rfusion_jax.grasping import choose_grasp, wants_relocalization
from rfusion_jax.runtime.backends import FINGERTIP_M
from rfusion_jax.runtime.policy import Policy
from rfusion_jax.sensors.rf import Measurement, round_trip_m

Log = Callable[[dict], None]


def _no_log(event: dict) -> None:
    return None


def orient_and_measure(env_cfg: EnvConfig, robot: Any) -> tuple[Measurement, int]:
    """The orientation module, one yaw at a time (the env tries the same
    :func:`~rfusion_jax.env.core.orientation_yaws` at once): (the first valid reading, or the
    last one, rotations taken)."""
    pos, yaw = robot.pose()
    yaws = wrap_angle(orientation_yaws(env_cfg, np.float32(yaw), np), np)
    for k, y in enumerate(yaws):
        if k:
            robot.move_to(pos, float(y))
        r = robot.measure()
        if r.valid:
            return r, k
    return r, len(yaws) - 1


def pile_top_m(cfg: Config, depth: Any, pos_m: Any, yaw_rad: float) -> float:
    """Highest surface point (world z, m) the image shows over the workspace (the table when
    it shows nothing there)."""
    cam_pos, cam_rot = camera_pose(np.float32(pos_m), np.float32(yaw_rad), cfg.tool, np)
    pts, ok = fusion.backproject(depth, cam_pos, cam_rot, cfg.camera)
    keep = ok & over_workspace(cfg.world, pts)
    table = float(cfg.world.table_height_m)
    return max(table, float(pts[keep, 2].max())) if keep.any() else table


def fusion_view(cfg: Config, data: Any, km_draws: Any) -> dict:
    """What the log's 3-D panel shows of the fusion after a vantage point (not used by any
    decision): the candidate voxel centers (N, 3) m and the non-empty k-means centers (k', 3)
    m, recomputed from ``data.fusion`` with the vantage point's own k-means draws."""
    pts, mask = fusion.candidates(data.fusion, cfg)
    cl = fusion.cluster_candidates(data.fusion, cfg, km_draws)
    return {
        "candidates_m": np.asarray(pts)[np.asarray(mask)],
        "centers_m": np.asarray(cl.centers_m)[np.asarray(cl.mask)],
    }


def localize(
    cfg: Config, policy: Policy, robot: Any, rng: np.random.Generator, log: Log = _no_log
) -> dict:
    """Localize the target tag from the robot's current pose with ``policy`` (greedy).

    Returns ``estimate_m`` (3,), ``estimate_ok``, ``vantage_points``, ``travel_m`` (d_total as
    the env counts it: between vantage points, then to the grasp point), ``rotations``,
    ``valid_measurements``, ``stopped`` (the stop rule fired, not the vantage-point cap),
    ``path_m`` (T, 3) and ``z_min_m`` (the tool's floor above the pile seen)."""
    offsets = action_offsets(cfg.env)
    pos, yaw = robot.pose()
    top = pile_top_m(cfg, robot.depth(), pos, yaw)
    z_min = float(min_tool_height(cfg, np.float32(top), np))
    start = clip_to_reach(cfg, np.asarray(pos, np.float32), np.float32(z_min), np)
    if np.any(start != pos):
        robot.move_to(start, yaw)
    data = empty_data(cfg, np, np.zeros(2, np.uint32), None, start, z_min)
    path, stopped = [], False
    while True:
        reading, k_rot = orient_and_measure(cfg.env, robot)
        pos, yaw = robot.pose()
        depth = robot.depth()
        top = max(top, pile_top_m(cfg, depth, pos, yaw))
        data = data.replace(z_min_m=np.float32(min_tool_height(cfg, np.float32(top), np)))
        km = rng.random(int(cfg.fusion.n_clusters)).astype(np.float32)
        data, obs, done = assimilate(
            cfg,
            data,
            pos,
            yaw,
            k_rot,
            reading.tx_m,
            reading.rx_m,
            np.float32(reading.range_m),
            bool(reading.valid),
            depth,
            km,
            np,
        )
        path.append(np.asarray(pos, np.float32))
        n = int(data.n_vantage)
        a = None if bool(done) else int(policy.act(obs))
        event = {
            "event": "vantage_point",
            "n": n,
            "tool_m": pos,
            "yaw_rad": yaw,
            "rotations": k_rot,
            "tx_m": reading.tx_m,
            "rx_m": reading.rx_m,
            "range_m": reading.range_m,
            "snr_db": reading.snr_db,
            "valid": reading.valid,
            "estimate_m": data.estimate_m,
            "estimate_ok": data.estimate_ok,
            "stop": bool(done),
            "action": a,
        }
        log(event if log is _no_log else {**event, "viz": fusion_view(cfg, data, km)})
        if a is None:
            stopped = n < int(cfg.env.max_vantage_points)
            break
        nxt = apply_action(cfg, data.tool_pos_m, np.asarray(a), data.z_min_m, offsets, np)
        robot.move_to(nxt, float(data.tool_yaw_rad))
    leg = last_leg_m(cfg, data.estimate_m, data.tool_pos_m, np)
    return {
        "estimate_m": np.asarray(data.estimate_m, np.float32),
        "estimate_ok": bool(data.estimate_ok),
        "vantage_points": int(data.n_vantage),
        "travel_m": float(data.travel_m + leg),
        "rotations": int(data.rotations),
        "valid_measurements": int(np.sum(data.hist_valid)),
        "stopped": stopped,
        "path_m": np.stack(path),
        "z_min_m": float(data.z_min_m),
    }


def holds_target(reading: Measurement, tool_m: Any, estimate_m: Any) -> bool:
    """The RFID check: is the measured round trip closer to a tag between the fingers
    (``FINGERTIP_M`` below the tool) than to a tag still at the estimate?"""
    fingers = np.asarray(tool_m, np.float32) - np.array([0.0, 0.0, FINGERTIP_M], np.float32)
    held = float(round_trip_m(fingers, reading.tx_m, reading.rx_m))
    pile = float(round_trip_m(np.asarray(estimate_m, np.float32), reading.tx_m, reading.rx_m))
    r = float(reading.range_m)
    return abs(r - held) < abs(r - pile)


def retrieve(cfg: Config, policy: Policy, robot: Any, seed: int = 0, log: Log = _no_log) -> dict:
    """One retrieval: localize, then grasp / check / set aside until the target is held, the
    trial aborts (``eval.abort_after`` consecutive empty grasps, §9.5) or ``eval.max_picks``
    attempts are spent. Returns the outcome, counts, the localizations and the wall time."""
    ec = cfg.eval
    rng = np.random.default_rng([int(seed), 0x5EED])
    t0 = time.perf_counter()
    locs = [localize(cfg, policy, robot, rng, log)]
    est, z_min = locs[-1]["estimate_m"], locs[-1]["z_min_m"]
    lo_z = float(cfg.world.table_height_m) + float(cfg.tool.height_range_m[1])
    picks = wrong = empty = consec = reloc = 0
    outcome = "failed"
    for attempt in range(int(ec.max_picks)):
        _, yaw = robot.pose()
        view = clip_to_reach(cfg, grasp_point(cfg, est, np), np.float32(z_min), np)
        robot.move_to(view, yaw)
        reading, _ = orient_and_measure(cfg.env, robot)
        view, yaw = robot.pose()
        cam_pos, cam_rot = camera_pose(view, np.float32(yaw), cfg.tool, np)
        grasp = choose_grasp(cfg, robot.depth(), cam_pos, cam_rot, est)
        expect = float(round_trip_m(est, reading.tx_m, reading.rx_m))
        need = wants_relocalization(
            cfg, attempt, bool(reading.valid), float(reading.range_m), expect, grasp.mask_top_m
        )
        if bool(need) and reloc < int(ec.max_relocalizations):
            reloc += 1
            top = float(grasp.mask_top_m)  # -inf: the mask holds no depth pixel
            log(
                {
                    "event": "relocalize",
                    "expected_m": expect,
                    "range_m": reading.range_m,
                    "range_valid": reading.valid,
                    "mask_top_m": top if np.isfinite(top) else None,
                    "mask_px": int(grasp.mask_px),
                }
            )
            locs.append(localize(cfg, policy, robot, rng, log))
            est, z_min = locs[-1]["estimate_m"], locs[-1]["z_min_m"]
            continue
        lift = np.array([view[0], view[1], lo_z], np.float32)
        held = robot.pick(grasp, lift)
        log(
            {
                "event": "grasp",
                "grasp_m": grasp.grasp_m,
                "quality": grasp.quality,
                "held": held,
                "estimate_m": est,
                "mask_px": int(grasp.mask_px),
            }
        )
        if not held:
            empty += 1
            consec += 1
            if consec >= int(ec.abort_after):
                outcome = "aborted"
                break
            continue
        consec = 0
        picks += 1
        check, _ = orient_and_measure(cfg.env, robot)
        got = bool(check.valid) and holds_target(check, robot.pose()[0], est)
        log({"event": "rfid_check", "range_m": check.range_m, "valid": check.valid, "target": got})
        robot.set_aside()
        if got:
            outcome = "success"
            break
        wrong += 1
    return {
        "outcome": outcome,
        "picks": picks,
        "wrong_picks": wrong,
        "failed_grasps": empty,
        "relocalizations": reloc,
        "localizations": locs,
        "wall_s": time.perf_counter() - t0,
    }


__all__ = [
    "orient_and_measure",
    "pile_top_m",
    "fusion_view",
    "localize",
    "holds_target",
    "retrieve",
]

"""What a run log shows in Foxglove's 3-D panel, built from the loop's events: the estimate, the
range spheroid of the reading, the vantage-point path, the fused candidate voxels and the
k-means centers, the RF attention mask, the grasp and the pile's items. Every message is a
``foxglove.SceneUpdate`` or ``foxglove.PointCloud`` in the ``world`` frame
(:mod:`rfusion_jax.runtime.foxglove`). No JAX import.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from rfusion_jax.config import Config
from rfusion_jax.runtime import foxglove as fx

SCENE_TOPICS = ("/scene/estimate", "/scene/range", "/scene/path", "/scene/attention",
                "/scene/grasp")  # fmt: skip
_ORANGE, _GREY = fx.color(1.0, 0.55, 0.0), fx.color(0.6, 0.6, 0.6)
_BLUE = fx.color(0.2, 0.5, 1.0, 0.15)
_PATH = fx.color(0.1, 0.3, 0.9)
_HELD, _EMPTY = fx.color(0.1, 0.8, 0.2), fx.color(0.9, 0.1, 0.1)
_MASK = fx.color(1.0, 0.9, 0.1, 0.25)
_ITEM, _TARGET = fx.color(0.55, 0.45, 0.35, 0.8), fx.color(0.9, 0.1, 0.1, 0.9)


class SceneState:
    """What the 3-D scene accumulates within a trial: the vantage-point path."""

    def __init__(self) -> None:
        self.path: list[Any] = []


def clear_scene(state: SceneState, t: int) -> list[tuple[str, dict]]:
    """A new trial: every scene topic's entities deleted (the pile is sent anew)."""
    state.path = []
    return [(topic, fx.scene_update([], t, clear=True)) for topic in (*SCENE_TOPICS, "/scene/pile")]


def describe(e: dict) -> str:
    """One line for the Log panel: the event and its scalar fields."""

    def fmt(v: Any) -> str:
        if isinstance(v, float):
            return f"{v:.4g}"
        if isinstance(v, list) and all(isinstance(x, (int, float)) for x in v):
            return "(" + ", ".join(f"{x:.3f}" for x in v) + ")"
        return str(v)

    rest = ", ".join(
        f"{k} {fmt(v)}" for k, v in e.items() if k not in ("event", "trial", "time_ns")
    )
    return f"trial {e['trial']} {e['event']}: {rest}"


def event_messages(
    cfg: Config, state: SceneState, e: dict, extra: dict, t: int
) -> list[tuple[str, str, dict]]:
    """The (topic, schema name, message) triples one event adds to the 3-D scene."""
    kind = e["event"]
    if kind == "vantage_point":
        return _vantage_point(state, e, extra, t)
    if kind == "grasp":
        return _grasp(cfg, e, t)
    return []


def _vantage_point(state: SceneState, e: dict, extra: dict, t: int) -> list:
    su = "foxglove.SceneUpdate"
    out = []
    est = e.get("estimate_m")
    if est is not None and None not in est:
        ok = bool(e.get("estimate_ok"))
        words = f"estimate (vantage point {e.get('n')})" if ok else "no estimate yet"
        ent = fx.entity(
            t,
            "estimate",
            spheres=[fx.sphere(est, [0.03] * 3, _ORANGE if ok else _GREY)],
            texts=[fx.text(np.asarray(est) + [0, 0, 0.05], words, _ORANGE if ok else _GREY)],
        )
        out.append(("/scene/estimate", su, fx.scene_update([ent])))
    sph = None
    if e.get("valid") and e.get("tx_m") and e.get("rx_m") and e.get("range_m") is not None:
        sph = fx.spheroid(e["tx_m"], e["rx_m"], float(e["range_m"]))
    if sph is not None:
        center, size, rot = sph
        ent = fx.entity(t, "spheroid", spheres=[fx.sphere(center, size, _BLUE, rot)])
        out.append(("/scene/range", su, fx.scene_update([ent])))
    else:  # an invalid reading: no spheroid
        out.append(("/scene/range", su, fx.scene_update([], t, clear=True)))
    if e.get("tool_m") is not None:
        state.path.append([float(v) for v in e["tool_m"]])
        pts = [fx.vec3(p) for p in state.path]
        line = {
            "type": 0,  # LINE_STRIP
            "pose": fx.pose(np.zeros(3)),
            "thickness": 3.0,
            "scale_invariant": True,
            "points": pts,
            "color": _PATH,
            "colors": [],
            "indices": [],
        }
        dots = [fx.sphere(p, [0.015] * 3, _PATH) for p in state.path]
        ent = fx.entity(t, "path", lines=[line], spheres=dots)
        out.append(("/scene/path", su, fx.scene_update([ent])))
    if "candidates_m" in extra:
        out.append(("/fusion/candidates", "foxglove.PointCloud",
                    fx.point_cloud(t, extra["candidates_m"])))  # fmt: skip
    if "centers_m" in extra:
        out.append(
            ("/fusion/centers", "foxglove.PointCloud", fx.point_cloud(t, extra["centers_m"]))
        )
    return out


def _grasp(cfg: Config, e: dict, t: int) -> list:
    su = "foxglove.SceneUpdate"
    out = []
    g = e.get("grasp_m")
    if g is not None and None not in g:
        held = bool(e.get("held"))
        c = _HELD if held else _EMPTY
        top = np.asarray(g, np.float64) + [0.0, 0.0, 0.15]
        ent = fx.entity(
            t,
            "grasp",
            arrows=[fx.arrow(top, [0.0, 0.0, -1.0], 0.15, c)],
            spheres=[fx.sphere(g, [0.02] * 3, c)],
            texts=[fx.text(top, f"grasp q={float(e.get('quality') or 0):.2f}", c)],
        )
        out.append(("/scene/grasp", su, fx.scene_update([ent])))
    est = e.get("estimate_m")
    if est is not None and None not in est:
        z0, h = float(cfg.world.table_height_m), float(cfg.world.workspace_m[2])
        r = float(cfg.eval.mask_radius_m)
        center = [float(est[0]), float(est[1]), z0 + h / 2]
        ent = fx.entity(t, "attention_mask", cylinders=[fx.cylinder(center, 2 * r, h, _MASK)])
        out.append(("/scene/attention", su, fx.scene_update([ent])))
    return out


def pile(obj_pos_m: Any, radius_m: Any, active: Any, target: int, t: int) -> dict:
    """The pile's active items as spheres of their bounding radii, the target red."""
    pos, rad = np.asarray(obj_pos_m, np.float64), np.asarray(radius_m, np.float64)
    act = np.asarray(active, bool)
    ents = [
        fx.entity(
            t,
            f"item{i}",
            spheres=[fx.sphere(pos[i], [2 * rad[i]] * 3, _TARGET if i == target else _ITEM)],
        )
        for i in np.flatnonzero(act)
    ]
    return fx.scene_update(ents, t, clear=True)


__all__ = ["SCENE_TOPICS", "SceneState", "clear_scene", "describe", "event_messages", "pile"]

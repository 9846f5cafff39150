"""MJX vs MuJoCo C settling validity on a few scenes, runnable on a CPU.

    python scripts/world_validity.py [--n 48] [--out bench/results] [key=value ...]

The world bench's validity check (``rfusion_jax.bench.world.validity``) without its timing
parts: N validity scenes (seed ``world.seed + 1``, as the bench uses) dropped and settled for
2000 steps by MJX and by MuJoCo C from the same initial states. Penetration is measured three
ways: MJX's own contact depths, MuJoCo C's uncapped collision detection on MJX's settled
poses (the pass criterion), and C on its own poses. Writes
``bench/results/world-validity-nN-DEVICE.json`` with the per-scene depths in ``extra``. On the
2-core CPU, 48 scenes take about 13 minutes of MJX settling.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np


def deepest_pairs(cell, fields, qpos: np.ndarray, depth: np.ndarray, n: int = 3) -> list:
    """For the ``n`` scenes whose poses overlap deepest (``depth`` (S,) m), C's three deepest
    contacts there: depth (mm), geom names and MuJoCo geom types."""
    import mujoco

    from rfusion_jax.world.scene import scene_mjmodel

    d = mujoco.MjData(cell.model)
    out = []
    for s in np.argsort(-depth)[:n]:
        m = scene_mjmodel(cell, fields, int(s))
        mujoco.mj_resetData(m, d)
        d.qpos[:] = qpos[s]
        mujoco.mj_forward(m, d)
        con = sorted(range(d.ncon), key=lambda i: d.contact.dist[i])[:3]
        rows = []
        for i in con:
            g = [int(x) for x in d.contact.geom[i]]
            rows.append(
                {
                    "depth_mm": float(-d.contact.dist[i] * 1e3),
                    "geoms": [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, x) for x in g],
                    "types": [mujoco.mjtGeom(int(m.geom_type[x])).name for x in g],
                }
            )
        out.append({"scene": int(s), "ncon_c": int(d.ncon), "contacts": rows})
    return out


def mjx_sees(cfg, cell, fields, qpos: np.ndarray, pairs: list) -> list:
    """Does MJX's collision find C's deepest pairs on the same poses? For each entry of
    :func:`deepest_pairs`, MJX's depth (mm) for its deepest geom pair with the cell's contact
    caps and with none (None: MJX returned no contact for that pair). Tells a pair the caps
    dropped from one MJX's collision function misses."""
    import dataclasses as dc

    import jax
    from mujoco import mjx

    from rfusion_jax.world import narrowphase
    from rfusion_jax.world.scene import build_cell, scene_mjmodel

    narrowphase.install(cell.convex_collision)
    uncapped = build_cell(
        cfg.replace(world=dc.replace(cfg.world, max_geom_pairs=-1, max_contact_points=-1))
    )
    fwd = jax.jit(mjx.forward)
    out = []
    for row in pairs:
        s = row["scene"]
        names = set(row["contacts"][0]["geoms"]) if row["contacts"] else set()
        res = {"scene": s, "pair": sorted(names), "c_depth_mm": row["contacts"][0]["depth_mm"]}
        for label, c in (("capped", cell), ("uncapped", uncapped)):
            m = scene_mjmodel(c, fields, s)
            ids = {int(m.geom(n).id) for n in names}
            mx = mjx.put_model(m)
            d = fwd(mx, mjx.make_data(mx).replace(qpos=qpos[s].astype(np.float32)))
            con = d._impl.contact
            geom, dist = np.asarray(con.geom), np.asarray(con.dist)
            hit = [i for i in range(len(dist)) if set(geom[i].tolist()) == ids]
            res[f"mjx_{label}_depth_mm"] = float(-dist[hit].min() * 1e3) if hit else None
            res[f"mjx_{label}_slots"] = int(len(dist))
        out.append(res)
    return out


def main() -> None:
    from rfusion_jax.bench.world import VALIDITY_STEPS, _scenes, settle_control, validity
    from rfusion_jax.common import enable_compilation_cache, write_bench
    from rfusion_jax.config import load_config
    from rfusion_jax.world.piles import settle_mjx
    from rfusion_jax.world.settle_c import penetration_c, settle_c

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=48, help="validity scenes")
    ap.add_argument("--out", default="bench/results", help="folder for the JSON")
    ap.add_argument("--save-qpos", default="", help="also save both engines' settled qpos (.npz)")
    ap.add_argument("overrides", nargs="*", help="config overrides (world.max_geom_pairs=96 ...)")
    args = ap.parse_args()
    enable_compilation_cache()
    cfg = load_config(overrides=args.overrides)
    w = dataclasses.replace(cfg.world, settle_steps=max(cfg.world.settle_steps, VALIDITY_STEPS))
    cfg = cfg.replace(world=w)
    cell, init, fields, q = _scenes(cfg, args.n, seed=w.seed + 1)
    t0 = time.perf_counter()
    rc = settle_c(cell, fields, q, init.active, init.obj_scale, w)
    t_c = time.perf_counter() - t0
    t0 = time.perf_counter()
    rm = settle_mjx(cell, fields, q, init.active, init.obj_scale, w)
    t_m = time.perf_counter() - t0
    geom, _ = penetration_c(cell, fields, np.asarray(rm.qpos), init.active)
    if args.save_qpos:
        np.savez_compressed(
            args.save_qpos, qpos0=q, mjx=rm.qpos, c=rc.qpos, active=init.active, type=cell.slot_type
        )
    ctrl = settle_control(cell, fields, q, init, w)
    v = validity(cell, init, rm, rc, fields, pen_geom=geom, res_control=ctrl)
    worst = v.pop("worst_scenes")
    figures = {f"validity_{k}": val for k, val in v.items()}
    figures["c_settle_scenes_per_s"] = args.n / t_c
    figures["settle_scenes_per_s"] = args.n / t_m
    figures["scenes_over_5mm_mjx_geom"] = v["scenes_over_5mm_mjx_geom"]  # the JSON key so far
    config = {
        "validity_scenes": args.n,
        "settle_steps": w.settle_steps,
        "max_geom_pairs": w.max_geom_pairs,
        "max_contact_points": w.max_contact_points,
        "solver_iterations": w.solver_iterations,
        "object_geoms": w.object_geoms,
        "mjx_convex_collision": w.mjx_convex_collision,
        "overrides": list(args.overrides),
    }
    pairs = deepest_pairs(cell, fields, np.asarray(rm.qpos), geom)
    extra = {
        "worst_scenes": worst,
        "deepest_pairs": pairs,
        "mjx_sees_deepest_pairs": mjx_sees(cfg, cell, fields, np.asarray(rm.qpos), pairs),
        "per_scene_penetration_mm": {
            "mjx_own": np.round(rm.max_penetration_m * 1e3, 3).tolist(),
            "mjx_geom": np.round(geom * 1e3, 3).tolist(),
            "c": np.round(rc.max_penetration_m * 1e3, 3).tolist(),
        },
    }
    name = (
        f"world-validity-n{args.n}"
        + (f"-caps{w.max_geom_pairs}" if w.max_geom_pairs != 64 else "")
        + ("-prim" if w.object_geoms == "primitives" else "")
        + ("-mjxcol" if w.mjx_convex_collision == "mjx" else "")
    )
    ratios = {"settle_mjx_vs_mujoco_c": t_c / t_m}
    path = write_bench(name, figures, ratios, config, out_dir=args.out, extra=extra)
    print(
        f"MJX own {v['penetration_max_mm_mjx']:.2f} mm · C on MJX's poses "
        f"{v['penetration_max_mm_mjx_geom']:.2f} mm · C {v['penetration_max_mm_c']:.2f} mm · "
        f"height mean diff {v['height_mean_diff_mm']:.2f} mm · valid {v['valid']:.0f} -> {path}"
    )


if __name__ == "__main__":
    main()

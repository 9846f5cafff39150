"""MuJoCo C settling diagnostics of training scenes: penetration, off-table and at-rest shares.

    python scripts/settle_stats.py [--n 512] [--out bench/results] [key=value ...]

Settles ``--n`` training scenes (§6.2, 35 objects) with MuJoCo C on all host threads, with
``world.settle_steps`` and with 2000 steps, and writes ``settle-c-DEVICE.json``: the per-scene
deepest contact (p50/p90/p99/max), the share of contacts deeper than 5 mm (none expected), the
share of objects whose origin ends beyond the table footprint, and the share of scenes at rest.
It is the quick, CPU-only check behind the world bench's penetration and off-table criteria.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time

import numpy as np

from rfusion_jax.common import write_bench
from rfusion_jax.config import load_config
from rfusion_jax.world.build import initial_qpos, poses_from_qpos, rng_from
from rfusion_jax.world.sampling import training_scenes
from rfusion_jax.world.scene import build_cell, scene_model_fields
from rfusion_jax.world.settle_c import settle_c


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=512)
    ap.add_argument("--out", default="bench/results")
    ap.add_argument("overrides", nargs="*")
    args = ap.parse_args()
    cfg = load_config(overrides=args.overrides)
    cell = build_cell(cfg)
    init = training_scenes(cell, cfg, rng_from(cfg.world.seed + 1), args.n)
    fields = scene_model_fields(cell, init.obj_scale, init.obj_density, init.active)
    q0 = initial_qpos(cell, init.obj_pos, init.obj_quat)
    threads = os.cpu_count() or 1
    figures: dict = {}
    for steps in sorted({cfg.world.settle_steps, 2000}):
        w = dataclasses.replace(cfg.world, settle_steps=steps)
        t0 = time.perf_counter()
        r = settle_c(cell, fields, q0, init.active, init.obj_scale, w, threads)
        figures[f"s{steps}_settle_scenes_per_s"] = args.n / (time.perf_counter() - t0)
        pen = r.max_penetration_m * 1e3
        for q in (50, 90, 99):
            figures[f"s{steps}_penetration_p{q}_mm"] = np.percentile(pen, q)
        figures[f"s{steps}_penetration_max_mm"] = pen.max()
        figures[f"s{steps}_scenes_over_5mm_frac"] = np.mean(pen > 5.0)
        pos, _ = poses_from_qpos(cell, r.qpos)
        off = (np.abs(pos[..., :2] - cell.table_center_xy_m) > cell.table_half_xy_m).any(-1)
        figures[f"s{steps}_off_table_frac"] = off[init.active].mean()
        figures[f"s{steps}_at_rest_frac"] = r.at_rest.mean()
        figures[f"s{steps}_steps_mean"] = r.steps.mean()
    config = {
        "n_scenes": args.n,
        "host_threads": threads,
        "contact_timeconst_s": cfg.world.contact_timeconst_s,
        "timestep_s": cfg.world.timestep_s,
        "rest_speed_m_s": cfg.world.rest_speed_m_s,
        "overrides": list(args.overrides),
    }
    path = write_bench("settle-c", figures, {}, config, out_dir=args.out)
    for k, v in figures.items():
        print(f"{k:40s} {v:.4g}")
    print(path)


if __name__ == "__main__":
    main()

"""What the exact convex narrow phase costs MJX's step rate, both settings in one run.

    python scripts/narrowphase_cost.py [--worlds 64] [--steps 200] [--out bench/results]

Settled 35-object piles (MuJoCo C), the same ones for both settings of
``world.mjx_convex_collision``; MJX world-steps/s of each (``bench.world.mjx_rate``: one
compiling call, then ``--reps`` timed calls, best kept). Writes
``bench/results/narrowphase-cost-DEVICE.json`` with ``ratios.exact_vs_mjx``. On the 2-core CPU
it takes about 15 minutes (two compiles of ~2 minutes, 64 worlds).
"""

from __future__ import annotations

import argparse


def main() -> None:
    from rfusion_jax.bench.world import _scenes, mjx_rate
    from rfusion_jax.common import enable_compilation_cache, write_bench
    from rfusion_jax.config import load_config
    from rfusion_jax.world.settle_c import settle_c

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--worlds", type=int, default=64)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--reps", type=int, default=2)
    ap.add_argument("--out", default="bench/results")
    args = ap.parse_args()
    enable_compilation_cache()
    figures: dict = {}
    for mode in ("mjx", "exact"):
        cfg = load_config(overrides=[f"world.mjx_convex_collision={mode}"])
        cell, init, fields, q = _scenes(cfg, args.worlds, seed=cfg.world.seed)
        piles = settle_c(cell, fields, q, init.active, init.obj_scale, cfg.world).qpos
        rates, firsts = [], []
        for _ in range(args.reps):
            r, first = mjx_rate(
                cell, fields, piles, init.active, init.obj_scale, cfg.world, args.worlds, args.steps
            )
            rates.append(r)
            firsts.append(first)
        figures[f"mjx_world_steps_per_s_{mode}"] = max(rates)
        figures[f"first_call_s_{mode}"] = firsts[0]  # compile included
        print(f"{mode}: {max(rates):.4g} world-steps/s (runs {rates})", flush=True)
    ratios = {
        "exact_vs_mjx": figures["mjx_world_steps_per_s_exact"]
        / figures["mjx_world_steps_per_s_mjx"]
    }
    config = {
        "worlds": args.worlds,
        "steps": args.steps,
        "reps": args.reps,
        "n_objects": cfg.world.n_objects,
    }
    path = write_bench("narrowphase-cost", figures, ratios, config, out_dir=args.out)
    print(f"exact / MJX's own step rate: {ratios['exact_vs_mjx']:.3f} -> {path}")


if __name__ == "__main__":
    main()

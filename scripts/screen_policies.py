"""Screen candidate RFusion policies on the paper suite's main trials, against the array and
the geometry planner's rows, reusing a report folder's cached runs.

    python scripts/screen_policies.py --report DIR POLICY.npz [POLICY.npz ...] [key=value ...]

``DIR`` is an ``rfusion eval --config configs/eval/paper.yaml eval.out_dir=DIR`` folder whose
cache holds ``run-main.npz`` (the array's trials) and ``run-planner.npz`` (the planner's rows)
and ``bank-eval.npz``. Each policy's ``rfusion`` row runs on the same trials and keys as the
main run (``experiments.run_main``), so its figures are the ones ``rfusion eval`` would report;
only the array, the no-RL-vision baselines and the planner are not re-run. The scene-bootstrap
90 % intervals and the check "no planner row dominates RFusion" are the report's own
(``eval.intervals``, ``eval.report.planner_dominance``). Writes ``DIR/screen.json``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--report", required=True, help="an rfusion eval folder with cached runs")
    p.add_argument("--config", default=str(ROOT / "configs/eval/paper.yaml"))
    p.add_argument("items", nargs="+", help="policy files, then key=value overrides")
    a = p.parse_args(argv)
    pols = [x for x in a.items if "=" not in x]
    overrides = [x for x in a.items if "=" in x]

    from rfusion_jax.common import device_name, git_commit, now_iso
    from rfusion_jax.config import load_config
    from rfusion_jax.eval.experiments import (
        _tables,
        localize,
        main_trials,
        trial_keys,
    )
    from rfusion_jax.eval.intervals import scene_bootstrap
    from rfusion_jax.eval.pipeline import (
        load_or_build_eval_bank,
        match_feature_layout,
        policy_context,
    )
    from rfusion_jax.eval.report import planner_dominance
    from rfusion_jax.eval.results import load_raw
    from rfusion_jax.world.scene import build_cell

    out = Path(a.report)
    cached = {}
    for name in ("main", "planner"):
        f = out / f"run-{name}.npz"
        if not f.exists():
            p.error(f"{f} is missing: run `rfusion eval` into {out} first (eval.resume=true)")
        cached[name] = load_raw(f)[name]
    rows_ref = {"array": cached["main"]["array"]}
    rows_ref.update({f"planner_{k}": v for k, v in cached["planner"].items()})
    doc: dict = {"device": device_name(), "commit": git_commit(), "date": now_iso(), "rows": {}}
    for pol in pols:
        t0 = time.perf_counter()
        ov = [f"eval.bank={out / 'bank-eval.npz'}", f"eval.out_dir={out}", f"eval.policy={pol}"]
        cfg = load_config(a.config, [*ov, "eval.policy_rf_only=", *overrides])
        cfg, _ = match_feature_layout(cfg, pol)
        cell = build_cell(cfg)
        bank = load_or_build_eval_bank(cfg, out, cell)
        notes: list = []
        ctx = policy_context(cfg, cell, bank, pol, notes)
        idx, tgt = main_trials(ctx)
        keys = trial_keys(cfg.eval.seed, 1, idx.size)
        run = localize(ctx, _tables(ctx, bank), idx, tgt, keys, "rfusion", desc=Path(pol).name)
        run["scene_idx"] = idx
        iv = scene_bootstrap({"rfusion": run, **rows_ref})
        mine = iv["rfusion"]
        dom = {d.pop("row"): d for d in planner_dominance({"intervals": {"rows": iv}})}
        row = {k: v["value"] for k, v in mine.items()}
        row["median_error_cm"] = float(np.median(run["error_m"]) * 100)
        row["intervals"] = mine
        row["planner"] = dom
        row["notes"] = notes
        row["wall_s"] = time.perf_counter() - t0
        doc["rows"][Path(pol).name] = row  # by file name: no machine paths in the JSON
        ok = all(d["planner_worse"] for d in dom.values())
        print(
            f"{Path(pol).name}: travel {row['travel_ratio']:.3f}x  p90 x/y/z "
            f"{row['p90_x_cm']:.2f}/{row['p90_y_cm']:.2f}/{row['p90_z_cm']:.2f} cm  median "
            f"{row['median_error_cm']:.2f} cm  planner rows beaten: {ok}"
        )
        for name, d in dom.items():
            print(
                f"    λ {name}: planner - rfusion travel {d['travel_ratio']['by']:+.3f}x "
                f"(±{d['travel_ratio']['half_width']:.3f}), worst p90 "
                f"{d['p90_worst_cm']['by']:+.2f} cm (±{d['p90_worst_cm']['half_width']:.2f})"
            )
    (out / "screen.json").write_text(json.dumps(doc, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

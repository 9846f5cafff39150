"""``rfusion eval``: run the paper's experiments (``eval.experiments``) and write the report
folder ``eval.out_dir`` (REPORT.md, PNG figures, results.npz, tables.json, summary.json).

    rfusion eval --config configs/eval/paper.yaml eval.policy=runs/paper
    rfusion eval --config configs/eval/small.yaml            # CPU smoke
    rfusion eval --config SAME.yaml eval.replot=true         # the report again, no runs
    rfusion eval --config configs/eval/stress.yaml           # the stress suite (docs/stress.md)

The evaluation is :func:`rfusion_jax.eval.pipeline.evaluate` (``eval.experiments=[stress]``:
:func:`rfusion_jax.eval.stress.evaluate_stress`); this module prints its checks.
"""

from __future__ import annotations

import argparse

from rfusion_jax.cli.arguments import check_out_dir
from rfusion_jax.common import enable_compilation_cache, print_table
from rfusion_jax.config import Config
from rfusion_jax.eval.pipeline import evaluate, replot
from rfusion_jax.eval.stress import evaluate_stress, replot_stress
from rfusion_jax.run_folder import lock_run_folder

VERDICT = {None: "—", True: "PASS", False: "FAIL"}


def main(cfg: Config, args: argparse.Namespace) -> int:
    out = check_out_dir(cfg.eval.out_dir, "eval.out_dir", "rfusion eval")  # before any work
    enable_compilation_cache()
    with lock_run_folder(out, "rfusion eval", key="eval.out_dir"):  # one eval per folder
        stress = "stress" in cfg.eval.experiments
        if cfg.eval.replot:
            path = replot_stress(out) if stress else replot(cfg, out)
            print(f"rfusion eval: report rebuilt in {path}")
            return 0
        path, checks = (evaluate_stress if stress else evaluate)(
            cfg, getattr(args, "config", None), list(getattr(args, "overrides", []) or [])
        )
    print_table(
        "rfusion eval: checks",
        [(c["check"], f"{c['ours']} (target {c['target']}): {VERDICT[c['pass']]}") for c in checks],
    )
    print(f"rfusion eval: report in {path}")
    return 0


__all__ = ["main"]

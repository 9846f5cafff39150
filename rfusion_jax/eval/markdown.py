"""REPORT.md: the headline checks and one section per figure/table, ours beside the paper's."""

from __future__ import annotations

from typing import Any

import numpy as np


def _f(x: Any, nd: int = 2) -> str:
    if x is None:
        return "—"
    if isinstance(x, (bool, np.bool_)):
        return "yes" if x else "no"
    if isinstance(x, (int, np.integer)):
        return str(int(x))
    x = float(x)
    return "—" if not np.isfinite(x) else f"{x:.{nd}f}"


def _table(head: list[str], rows: list[list[Any]]) -> str:
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += [
        "| " + " | ".join(_f(c) if not isinstance(c, str) else c for c in r) + " |" for r in rows
    ]
    return "\n".join(lines) + "\n"


def _pct(st: dict, key: str = "median") -> str:
    return f"{_f(st[key])} ({_f(st['p10'])}–{_f(st['p90'])})"


def render_markdown(
    t: dict, ch: list[dict], figs: dict, paper: dict, meta: dict, notes: list[str], cfg: Any
) -> str:
    """REPORT.md: headline checks, one section per figure/table (ours beside the paper's),
    differences and their reasons, how it was run."""
    L = [
        "# RFusion in simulation: the paper's experiments\n",
        f"Device: {meta.get('device')} · commit `{meta.get('commit')}` · {meta.get('date')} · "
        f"trials per cell: {meta.get('trials_per_cell')} · wall time "
        f"{_f(meta.get('wall_s_total'), 0)} s\n",
        "Paper numbers: the real UR5e robot of RFusion (SenSys 2021), 10–140 trials per "
        "experiment (`rfusion_jax/data/paper_results.json`). Ours: simulation, the RF noise "
        "calibrated so p90 round-trip error = δ = 3.5 cm with multipath outliers (never tuned "
        "down to match).\n",
    ]
    L.append("## Headline checks\n")
    L.append(
        _table(
            ["check", "ours", "target", "pass"],
            [
                [
                    c["check"],
                    c["ours"],
                    c["target"],
                    "—" if c["pass"] is None else ("PASS" if c["pass"] else "**FAIL**"),
                ]
                for c in ch
            ],
        )
    )
    p8, p9, p10 = (
        paper["fig8_vantage_points"],
        paper["fig9_stopping"],
        paper["fig10_retrieval_efficiency"],
    )
    p11, p12, p13 = (
        paper["fig11_localization"],
        paper["fig12_travel_vs_baseline"],
        paper["fig13_ablations"],
    )
    p14, pt1, pt2 = (
        paper["fig14_picks"],
        paper["table1_orientation_error_cm"],
        paper["table2_success"],
    )
    if "fig8" in t:
        f = t["fig8"]
        rows = []
        for i, n in enumerate(f["n"]):
            if n < 3:
                continue
            rows.append(
                [
                    str(n),
                    f["error_cm"][i]["median"],
                    p8["median_error_cm"].get(str(n)),
                    f["error_cm"][i]["p90"],
                    p8["p90_error_cm"].get(str(n)),
                    f["travel_m"][i]["median"],
                    f["travel_m"][i]["p90"],
                ]
            )
        L.append("## Fig. 8: error and travel vs number of vantage points\n")
        L.append("RFusion's policy with the stop rule off; all measurements so far localize.\n")
        L.append(
            _table(
                [
                    "vantage points",
                    "median err (cm)",
                    "paper",
                    "p90 err (cm)",
                    "paper",
                    "median travel (m)",
                    "p90 travel (m)",
                ],
                rows,
            )
        )
    if "fig9" in t:
        rows = [
            [
                k,
                v["travel_m"]["median"],
                v["travel_m"]["p10"],
                v["travel_m"]["p90"],
                v["error_cm"]["median"],
                v["error_cm"]["p90"],
                v["vantage_points"]["median"],
            ]
            for k, v in t["fig9"].items()
        ]
        L.append("## Fig. 9: stopping criteria\n")
        lo3, hi3 = p9["three_vs_two_consecutive_extra_travel"]
        L.append(
            f"Paper: (4 cm, 2×) chosen; 3× costs {lo3:.0%}–{hi3:.0%} more travel than 2×; "
            f"1 cm costs {p9['one_cm_vs_four_cm_extra_travel']:.0%} more than 4 cm; "
            f"median error ≈ {p9['error_all_criteria_cm']} cm for all.\n"
        )
        mv = int(cfg.fusion.stop_min_valid) if cfg is not None else 0
        if mv:
            L.append(
                f"Ours: every criterion also waits for {mv} valid ranges "
                "(`fusion.stop_min_valid`; the paper has no such gate).\n"
            )
        L.append(
            _table(
                [
                    "criterion",
                    "median travel (m)",
                    "p10",
                    "p90",
                    "median err (cm)",
                    "p90 err (cm)",
                    "median points",
                ],
                rows,
            )
        )
    if "fig10" in t:
        rows = [
            [
                f"{e} cm",
                v["mean_efficiency"],
                v["ci95"],
                p10["mean_efficiency_by_error_cm"].get(e),
                v["success"],
                str(v["n"]),
            ]
            for e, v in t["fig10"].items()
        ]
        L.append("## Fig. 10: retrieval efficiency vs injected localization error\n")
        L.append(
            "LOS scenes; the estimate is the true tag plus the error in a random horizontal "
            "direction; efficiency = 1 / picks (picks that held an item), 0 for a trial "
            "that never got the target.\n"
        )
        L.append(
            _table(["error", "mean efficiency", "±95% CI", "paper", "success", "trials"], rows)
        )
    if "fig11" in t:
        rows = [
            [
                ax,
                t["fig11"][ax]["median"],
                p11["median_error_cm"][ax],
                t["fig11"][ax]["p90"],
                p11["p90_error_cm"][ax],
            ]
            for ax in "xyz"
        ]
        rows.append(
            [
                "3D (closest tag point)",
                t["fig11"]["3d"]["median"],
                None,
                t["fig11"]["3d"]["p90"],
                None,
            ]
        )
        rows.append(
            [
                "3D (tag center)",
                t["fig11"]["3d_center"]["median"],
                None,
                t["fig11"]["3d_center"]["p90"],
                None,
            ]
        )
        L.append("## Fig. 11: localization error per axis (RFusion)\n")
        L.append(_table(["axis", "median (cm)", "paper", "p90 (cm)", "paper"], rows))
    if "tail_by_tilt" in t:
        tt = t["tail_by_tilt"]
        names = list(tt)
        bins = list(tt[names[0]])
        rows = [
            [f"{b}°", tt[names[0]][b]["trials"]]
            + [
                f"{100 * tt[n][b]['over_5cm_frac']:.1f}% ({tt[n][b]['valid_mean']:.1f} valid)"
                for n in names
            ]
            for b in bins
        ]
        L.append("## Error tail by the tag's tilt from the table\n")
        L.append(
            "Share of trials ending more than 5 cm off (mean valid ranges) by the target "
            "dipole's tilt from the table plane. A dipole near the tool axis is read only from "
            "oblique views (the antenna's field is projected normal to the line of sight).\n"
        )
        L.append(_table(["tilt", "trials"] + [f"{n}: > 5 cm" for n in names], rows))
    if "travel_split" in t:
        ts = t["travel_split"]
        rows = [
            [n, r["travel_m"], r["path_m"], r["leg_m"], r["leg_vertical_m"]]
            for n, r in ts.items()
            if isinstance(r, dict)
        ]
        L.append("## Where the travel goes\n")
        L.append(
            "Median travel (m) split into the vantage-point path (first to last vantage point) "
            "and the last leg down to the grasp point, with that leg's vertical part (vantage "
            "points stay within tool.height_range_m above the table)."
            + (
                f" RFusion's path is {ts['path_ratio_vs_array']:.2f}× the array's."
                if "path_ratio_vs_array" in ts
                else ""
            )
            + "\n"
        )
        L.append(_table(["policy", "travel", "path", "last leg", "of it vertical"], rows))
    if "fig13" in t:
        pm = p13["median_travel_m"]
        alias = {"array": "array_baseline"}
        rows = [
            [
                k,
                _pct(v["travel_m"]),
                pm.get(alias.get(k, k)),
                _pct(v["error_cm"]),
                p13["median_error_cm"].get(k),
                v["vantage_points"]["median"],
                v["success"],
            ]
            for k, v in t["fig13"].items()
        ]
        pt, pe = p12["median_travel_m"], p12["median_error_cm"]
        L.append("## Fig. 12 and 13: travel (baseline, ablations)\n")
        L.append(
            f"Paper: RFusion {pt['rfusion']} m (p90 {p12['p90_travel_m']['rfusion']}), "
            f"array {pt['array_baseline']} m (p90 {p12['p90_travel_m']['array_baseline']});"
            f" error RFusion {pe['rfusion']} cm, array {pe['array_baseline']} cm; "
            f"no-RL-vision p90 error {p13['p90_error_cm']['no_rl_vision']} cm. "
            f"`no_rl_vision` reads the 0.6 m square as its {cfg.eval.square_reading}; "
            "`no_rl_vision_side` is the other reading.\n"
        )
        L.append(
            _table(
                [
                    "policy",
                    "travel m: median (p10–p90)",
                    "paper median",
                    "error cm: median (p10–p90)",
                    "paper median",
                    "median points",
                    "grasped (≤ tol)",
                ],
                rows,
            )
        )
    if "fig14" in t:
        rows = [
            [
                k,
                _pct(v["picks"]),
                p14["median_picks"].get(k),
                v["wrong_picks"]["median"],
                v["failed_grasps_mean"],
            ]
            for k, v in t["fig14"].items()
        ]
        L.append("## Fig. 14: picks per scenario\n")
        L.append(
            "Picks that held an item (wrong or target), successful trials (§9.3, fn. 16); "
            "failed grasps counted apart.\n"
        )
        L.append(
            _table(
                [
                    "scenario",
                    "picks: median (p10–p90)",
                    "paper median",
                    "median wrong picks",
                    "mean failed grasps",
                ],
                rows,
            )
        )
    if "table1" in t:
        angs = list(t["table1"]["rfusion"])
        rows = []
        for var in ("rfusion", "without_rotation"):
            r = [var]
            for j, a in enumerate(angs):
                v = t["table1"][var][a]
                pv = pt1[var][j] if j < len(pt1[var]) else None
                ours = "Failed" if v["failed"] else _f(v["error_cm"]["median"])
                r.append(
                    f"{ours} ({v['failed_frac']:.0%} fail) · paper {'Failed' if pv is None else pv}"
                )
            rows.append(r)
        L.append("## Table 1: error (cm) vs tag orientation\n")
        L.append(
            "Median error; 'Failed' when more than half of the trials end with the "
            "estimate beyond the grasp tolerance (env.grasp_tol_m).\n"
        )
        L.append(_table(["variant"] + [f"{a}°" for a in angs], rows))
    if "table2" in t:
        ceil = t.get("table2_ceiling", {})
        cs = ceil.get("scenarios", {})
        rows = [
            [
                k,
                f"{v['success']}/{v['n']}",
                v["rate"],
                f"{p2}/10",
                str(v["aborted"]),
                v["relocalizations_mean"],
            ]
            + ([cs[k]["rate"], str(cs[k]["aborted"])] if cs else [])  # the same trials
            for (k, v), p2 in zip(
                t["table2"].items(), [pt2["success"].get(k) for k in t["table2"]], strict=True
            )
        ]
        head = ["scenario", "success", "rate", "paper", "aborted", "mean re-localizations"]
        L.append("## Table 2: end-to-end success per scenario\n")
        if cs:
            e = ceil["error_cm"]
            head += [f"ceiling: rate from tag + {e:g} cm", "ceiling: aborted"]
            L.append(
                f"The ceiling columns retrieve the same trials from the true tag plus {e:g} cm "
                "in a random horizontal direction (the paper's median RFusion error, the "
                "estimate the grasp-failure model is calibrated from): what the grasp and pick "
                "model allows a near-perfect localizer.\n"
            )
        L.append(_table(head, rows))
        for label, ab in (
            ("end-to-end", t.get("table2_aborts_by_item", {})),
            ("ceiling", ceil.get("aborts_by_item", {})),
        ):
            if ab:
                L.append(
                    f"Aborted trials ({label}) by the item their last empty grasp closed on: "
                    + ", ".join(f"{k} {v}" for k, v in ab.items())
                    + ".\n"
                )
    L.append("## Figures\n")
    L += [f"![{k}]({v})\n" for k, v in figs.items()]
    L.append("## Differences from the paper, and why\n")
    L += [f"- {n}\n" for n in notes] or ["- none noted\n"]
    L.append("\n## How this was run\n")
    cmd = ["rfusion eval --config", str(meta.get("config_path")), *meta.get("overrides", [])]
    where, made = meta.get("run_device", {}), meta.get("run_commit", {})

    def run_note(k: str) -> str:
        bits = [where[k]] if k in where else []
        bits += [f"commit {made[k][:10]}"] if made.get(k, "unknown") != "unknown" else []
        return f" ({', '.join(bits)})" if bits else ""

    L.append(
        f"`{' '.join(cmd)}` · wall time per run: "
        + ", ".join(f"{k} {v:.0f} s{run_note(k)}" for k, v in meta.get("wall_s", {}).items())
        + f"; {float(meta.get('wall_s_total', 0.0)):.0f} s in all\n"
    )
    return "\n".join(L)


__all__ = ["render_markdown"]

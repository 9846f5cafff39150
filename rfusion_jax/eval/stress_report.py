"""The stress suite's report: REPORT.md (the grid at a glance, then one table per cell) and
``stress_grid.png`` (cells × targets, each colored pass or fail), from ``stress.stress_summary``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from rfusion_jax.eval.markdown import _f, _table

# (target key, column title) in the grid; end-to-end success has no target (shown, not judged)
GRID = (
    ("within_tol", "within grasp tol (≥ 83%)"),
    ("p90_worst_cm", "worst-axis p90 (≤ 5 cm; σ ×2: 6)"),
    ("travel_ratio", "travel ÷ array (≤ 0.65)"),
    ("ahead_of_array_p90", "worst p90 − array's (< 0 cm)"),
)
ROW_COLUMNS = (
    ("travel_ratio", "travel ÷ array", 3),
    ("p90_x_cm", "p90 x (cm)", 2),
    ("p90_y_cm", "p90 y (cm)", 2),
    ("p90_z_cm", "p90 z (cm)", 2),
    ("p90_worst_cm", "worst-axis p90 (cm)", 2),
    ("median_error_cm", "median 3-D (cm)", 2),
    ("within_tol", "within grasp tol", 3),
    ("success", "end-to-end success", 3),
    ("median_vantage_points", "median points", 1),
)


def _verdict(ok: bool) -> str:
    return "PASS" if ok else "**FAIL**"


def _target_text(t: dict) -> str:
    v = f"{t['value']:.0%}" if t["limit"] < 1.0 and t["op"] == "≥" else _f(t["value"])
    return f"{v} ({t['op']} {_f(t['limit'])}) {'✓' if t['pass'] else '✗'}"


def _grid(s: dict) -> list[str]:
    rows = []
    for name, c in s["cells"].items():
        tg = c["targets"]
        within, ah = tg["within_tol"], tg["ahead_of_array_p90"]
        cells = [
            f"{within['value']:.1%} {'✓' if within['pass'] else '✗'}",
            _target_text(tg["p90_worst_cm"]),
            _target_text(tg["travel_ratio"]),
            f"RFusion {_f(ah['value'])} vs {_f(ah['limit'])} {'✓' if ah['pass'] else '✗'}",
        ]
        rf = c["rows"]["rfusion"]
        rows.append(
            [name, " ".join(c["overrides"]) or "—", *cells, rf["success"], _verdict(c["pass"])]
        )
    head = ["cell", "world", "within grasp tol (≥ 83%)", "worst-axis p90 (cm)"]
    head += ["travel ÷ array", "worst p90 vs the array", "end-to-end success", "targets"]
    return [
        "## The grid\n",
        "RFusion's row of each cell against the issue's targets (✓ holds, ✗ misses). "
        f"All cells pass: **{'yes' if s['all_pass'] else 'no'}**.\n",
        _table(head, rows),
    ]


def _cell(name: str, c: dict) -> list[str]:
    rows = []
    for row, f in c["rows"].items():
        vals = []
        for k, _, nd in ROW_COLUMNS:
            v = _f(f[k], nd)
            if f"{k}_lo" in f:
                v += f" [{_f(f[f'{k}_lo'], nd)}, {_f(f[f'{k}_hi'], nd)}]"
            vals.append(v)
        rows.append([row, *vals, str(f["n_trials"])])
    head = ["policy", *(t for _, t, _ in ROW_COLUMNS), "trials"]
    sc = c["rows"]["rfusion"]["scenarios"]
    return [
        f"### {name}: {' '.join(c['overrides']) or 'the calibrated world'}\n",
        f"Scenario types: {', '.join(sc)}. Targets: {_verdict(c['pass'])}.\n",
        _table(head, rows),
    ]


def render_stress_markdown(s: dict, meta: dict, notes: list, figs: dict) -> str:
    """REPORT.md of the stress suite: header, targets, the grid, one table per cell, the
    figure, notes, how it was run."""
    lams = ", ".join(f"{x:g}" for x in meta.get("planner_lams", []))
    lim = s["target_limits"]
    by_cell = ", ".join(f"{k} ≤ {v:g} cm" for k, v in lim["p90_worst_max_cm_by_cell"].items())
    L = [
        "# Stress suite: the system's calibration in worlds that differ from it\n",
        f"Device: {meta.get('device')} · commit `{meta.get('commit')}` · {meta.get('date')} · "
        f"trials per cell and scenario type: {meta.get('trials_per_cell')} · wall time "
        f"{_f(meta.get('wall_s_total'), 0)} s\n",
        "Each cell changes the simulated world only (`truth.*`, world and scene keys); the "
        "policy, the fusion, the stop rule, the validity model and the planner keep the "
        "calibration (docs/stress.md). Rows: RFusion (the policy), the 9-point array and the "
        f"two-move pvalid planner at λ {lams or '—'} (togo {meta.get('planner_togo', 2.0):g}), "
        "all on the same trials (same scenes, initial poses and sensor draws). Travel ratio: "
        "median travel ÷ the array's in the same cell; within grasp tol: the final estimate "
        "within env.grasp_tol_m of the tag; end-to-end success: the retrieval (grasp, RFID "
        "check, re-localization by the row's own policy). Brackets: scene-bootstrap 90% "
        "intervals.\n",
        f"Targets, on RFusion's row of every cell: ≥ {lim['within_tol_min']:.0%} within the "
        f"grasp tolerance; worst-axis p90 ≤ {lim['p90_worst_max_cm']:g} cm ({by_cell}); "
        f"travel ≤ {lim['travel_ratio_max']:g}× the array; worst-axis p90 below the array's.\n",
    ]
    L += _grid(s)
    L.append("## Per cell\n")
    for name, c in s["cells"].items():
        L += _cell(name, c)
    if figs:
        L.append("## Figure\n")
        L += [f"![{k}]({v})\n" for k, v in figs.items()]
    L.append("## Notes\n")
    L += [f"- {n}\n" for n in notes] or ["- none\n"]
    cmd = ["rfusion eval --config", str(meta.get("config_path")), *meta.get("overrides", [])]
    L.append(f"## How this was run\n\n`{' '.join(cmd)}`\n")
    return "\n".join(L)


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_grid(s: dict, out: Path) -> dict:
    """``stress_grid.png``: one row per cell, one column per target (RFusion's value, green
    where it holds, red where not) and end-to-end success (grey: no target); returns
    {name: file name}."""
    plt = _plt()
    from matplotlib.colors import ListedColormap

    names = list(s["cells"])
    cols = [t for _, t in GRID] + ["end-to-end success"]
    state = np.zeros((len(names), len(cols)))  # 0 fail, 1 pass, 2 no target
    text = []
    for i, n in enumerate(names):
        c = s["cells"][n]
        row = []
        for j, (k, _) in enumerate(GRID):
            t = c["targets"][k]
            state[i, j] = 1.0 if t["pass"] else 0.0
            if k == "ahead_of_array_p90":
                row.append(f"{t['value'] - t['limit']:+.2f}")
            else:
                row.append(f"{t['value']:.0%}" if k == "within_tol" else f"{t['value']:.2f}")
        state[i, -1] = 2.0
        row.append(f"{c['rows']['rfusion']['success']:.0%}")
        text.append(row)
    fig, ax = plt.subplots(figsize=(1.9 * len(cols) + 2.2, 0.42 * len(names) + 1.4))
    cmap = ListedColormap(["#e8837c", "#8cc98c", "#d9d9d9"])
    ax.imshow(state, cmap=cmap, vmin=0, vmax=2, aspect="auto")
    for i in range(len(names)):
        for j in range(len(cols)):
            ax.text(j, i, text[i][j], ha="center", va="center", fontsize=8)
    ax.set_xticks(range(len(cols)), cols, rotation=15, ha="right", fontsize=8)
    labels = [f"{n} {'✓' if s['cells'][n]['pass'] else '✗'}" for n in names]
    ax.set_yticks(range(len(names)), labels, fontsize=8)
    verdict = "all cells pass" if s["all_pass"] else "not every cell passes"
    ax.set_title(f"Stress suite, RFusion per cell: green = target holds ({verdict})", fontsize=9)
    fig.tight_layout()
    path = out / "stress_grid.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return {"stress_grid": path.name}


__all__ = ["render_stress_markdown", "plot_grid"]

"""The stress suite (issue 44): RFusion, the 9-point array and the geometry planner in worlds
that differ from what the system believes, one perturbation of the world per cell.

``eval.experiments=[stress]`` with ``eval.stress_cells`` (``configs/eval/stress.yaml``). A cell
is ``"NAME KEY=VALUE ..."``: its config is this one with those overrides, which may change only
the world (``truth.*``, ``world.*``) and the scene choice (``eval.target_min_tilt_deg``,
``eval.scene_piles``), never the calibration the system runs on (``rf``, ``tool``, ``camera``,
``fusion``, ``env``, ...): :func:`cell_config` refuses a cell that does. A cell with no
overrides is the calibrated world itself (``nominal``).

Per cell, on ``eval.n_trials`` trials per scenario type (the main run's trials and keys):
RFusion and the array localize, the planner at each λ of ``eval.planner_lams`` (togo
``eval.planner_togo``) localizes on the same trials, and each row's estimate is then retrieved
(grasp, RFID check, re-localization by the same row's policy). Each finished run is cached in
``eval.out_dir/cells/NAME/`` (``experiments.cached_run``) so a cut suite resumes. A cell that
changes the scenes (world keys, ``eval.scene_piles``) builds its own bank there; the others
share the report folder's ``bank-eval.npz``. The figures, targets and report:
:func:`cell_figures`, :func:`judge`, :mod:`rfusion_jax.eval.stress_report`.
"""

from __future__ import annotations

import dataclasses
import json
import re
import shlex
import time
from dataclasses import dataclass
from pathlib import Path

import jax
import numpy as np

from rfusion_jax.common import atomic_write, device_name, git_commit, now_iso, progress
from rfusion_jax.config import Config, ConfigError, EvalConfig, load_config
from rfusion_jax.env.core import bank_tables
from rfusion_jax.eval.experiments import (
    Context,
    cached_run,
    localize,
    main_trials,
    retrieval_trials,
    trial_keys,
)
from rfusion_jax.eval.intervals import FIGURES, scene_bootstrap
from rfusion_jax.eval.pipeline import (
    eval_scene_keys,
    fingerprint,
    load_or_build_eval_bank,
    policy_context,
    run_fingerprints,
)
from rfusion_jax.eval.planner_rows import row_name
from rfusion_jax.eval.policy_match import match_feature_layout, policy_path
from rfusion_jax.eval.results import load_raw, save_raw
from rfusion_jax.eval.stress_report import plot_grid, render_stress_markdown
from rfusion_jax.world.bank import PileBank, bank_fingerprint
from rfusion_jax.world.sampling import SCENARIOS
from rfusion_jax.world.scene import build_cell

# the targets, on RFusion's row of every cell
WITHIN_TOL_MIN = 0.83  # share of trials whose estimate is within env.grasp_tol_m
P90_MAX_CM = 5.0  # worst-axis p90 error
P90_MAX_CM_BY_CELL = {"rf_sigma_x2": 6.0}  # a cell's own limit, by the cell's name
TRAVEL_MAX = 0.65  # median travel ÷ the array's in the same cell
# the sections a cell may change: the world and the scene choice (eval: only SCENE_KEYS)
WORLD_SECTIONS = ("truth", "world", "eval", "schema_version")
SCENE_KEYS = ("target_min_tilt_deg", "scene_piles")
# world keys the system also reads (the workspace the fusion and features bound, the table the
# loop and the grasp stand on, the slot layout): not a world-only change, so a cell may not
# set them
WORLD_BELIEF_KEYS = ("workspace_m", "workspace_center_xy_m", "table_height_m", "n_slots")
TARGET_KEYS = ("within_tol", "p90_worst_cm", "travel_ratio", "ahead_of_array_p90")
RETRIEVAL_TAG = 300  # the main suite's retrieval tag: the same grasp draws as its Table 2
_NAME = re.compile(r"^[A-Za-z0-9_.+-]+$")


@dataclass(frozen=True)
class StressCell:
    """One cell of the suite: its name and its dotted overrides of the world."""

    name: str
    overrides: tuple


def parse_cells(eval_cfg: EvalConfig) -> list[StressCell]:
    """``eval.stress_cells`` as cells: each entry ``"NAME KEY=VALUE ..."`` (shell-quoted where
    a value has spaces); names unique, of letters, digits and ``_ . + -``."""
    cells = []
    for text in eval_cfg.stress_cells:
        if not isinstance(text, str):
            raise ConfigError(f"eval.stress_cells entries are strings, got {text!r}")
        parts = shlex.split(text)
        if not parts or "=" in parts[0] or not _NAME.match(parts[0]):
            raise ConfigError(
                f"eval.stress_cells entry {text!r} must start with a name "
                "(letters, digits, _ . + -), then KEY=VALUE overrides"
            )
        bad = [p for p in parts[1:] if "=" not in p]
        if bad:
            raise ConfigError(f"eval.stress_cells entry {text!r}: {bad} are not KEY=VALUE")
        cells.append(StressCell(parts[0], tuple(parts[1:])))
    names = [c.name for c in cells]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ConfigError(f"eval.stress_cells names {dup} more than once")
    return cells


def cell_config(cfg: Config, cell: StressCell) -> Config:
    """``cfg`` with the cell's overrides; a ConfigError if they reach beyond the world (any
    section but ``truth``/``world``, or an eval key but :data:`SCENE_KEYS`)."""
    try:
        c = load_config(data=cfg.to_dict(), overrides=list(cell.overrides))
    except ConfigError as e:
        raise ConfigError(f"stress cell {cell.name}: {e}") from None
    changed = [
        f.name
        for f in dataclasses.fields(Config)
        if f.name not in WORLD_SECTIONS and getattr(c, f.name) != getattr(cfg, f.name)
    ]
    keep = {k: getattr(cfg.eval, k) for k in SCENE_KEYS}
    if dataclasses.replace(c.eval, **keep) != cfg.eval:
        changed.append("eval (beyond " + ", ".join(f"eval.{k}" for k in SCENE_KEYS) + ")")
    changed += [
        f"world.{k}" for k in WORLD_BELIEF_KEYS if getattr(c.world, k) != getattr(cfg.world, k)
    ]
    if changed:
        raise ConfigError(
            f"stress cell {cell.name} ({' '.join(cell.overrides)}) changes {changed}, not the "
            "world: a cell leaves the system's calibration alone and perturbs truth.*, world.*, "
            + ", ".join(f"eval.{k}" for k in SCENE_KEYS)
        )
    return c


def _bank_key(cfg: Config) -> str:
    return bank_fingerprint(cfg, True, eval_scene_keys(cfg))["sha256"]


@dataclass
class _Base:
    """What every cell starts from: the config, its cell model, bank and policy."""

    cfg: Config
    out: Path
    policy: str
    model: object
    bank: PileBank
    ctx: Context | None = None


def cell_context(base: _Base, name: str, cfg: Config, notes: list) -> Context:
    """The cell's Context: the base bank unless the cell changes the scenes (then its own,
    cached in ``cells/NAME/``), and the base env and compiled programs when the cell changes
    only which of the base bank's scenes are tried."""
    same_world = cfg.world == base.cfg.world
    model = base.model if same_world else build_cell(cfg)
    if same_world and _bank_key(cfg) == _bank_key(base.cfg):
        bank = base.bank
    else:
        own = dataclasses.replace(cfg, eval=dataclasses.replace(cfg.eval, bank=""))
        bank = load_or_build_eval_bank(own, base.out / "cells" / name, model)
        notes.append(f"{name}: its own {bank.n_scenes} evaluation scenes (cells/{name}/).")
    keep = {k: getattr(base.cfg.eval, k) for k in SCENE_KEYS}
    only_scenes = dataclasses.replace(cfg, eval=dataclasses.replace(cfg.eval, **keep)) == base.cfg
    if only_scenes and bank is base.bank:
        if base.ctx is None:
            base.ctx = policy_context(base.cfg, base.model, base.bank, base.policy, notes)
        return dataclasses.replace(base.ctx, cfg=cfg, notes=[])  # shares the compiled programs
    return policy_context(cfg, model, bank, base.policy, notes)


def _planner_ctx(ctx: Context, lam: float) -> Context:
    pc = ctx.planner(lam)
    pc._fns["grasp"] = ctx.grasp_fn()  # one compiled grasp for every row
    return pc


def run_cell(ctx: Context, name: str, cache_dir: Path | None, policies: list) -> dict:
    """The cell's runs: ``main`` {rfusion, array}, ``planner`` {lam_λ}, ``retrieval``
    {rfusion, array, planner_lam_λ} (per-trial arrays), each cached in ``cache_dir``; plus
    ``wall_s``, ``device``, ``commit`` per run."""
    ec = ctx.cfg.eval
    idx, tgt = main_trials(ctx)
    keys = trial_keys(ec.seed, 1, idx.size)  # the main suite's keys: the same initial poses
    tables = bank_tables(ctx.cfg, ctx.bank, ctx.cell)
    fps = run_fingerprints(ctx.cfg, policies, ctx.bank)
    out: dict = {"wall_s": {}, "device": {}, "commit": {}}

    def run(run_name, fp, fn):
        res, w, d, c = cached_run(cache_dir, run_name, fp, fn)
        out[run_name] = res
        out["wall_s"][run_name], out["device"][run_name], out["commit"][run_name] = w, d, c

    def loc(c, kind, label):
        r = localize(c, tables, idx, tgt, keys, kind, desc=f"{name}: {label}")
        return r | {"scene_idx": idx}

    run("main", fps["main"], lambda: {k: loc(ctx, k, k) for k in ("rfusion", "array")})
    lams = {row_name(lam): lam for lam in ec.planner_lams}
    run(
        "planner",
        fps["planner"],
        lambda: {
            k: loc(_planner_ctx(ctx, lam), "rfusion", f"planner {k}") for k, lam in lams.items()
        },
    )

    def retrieval():
        rows = {}
        for kind in ("rfusion", "array"):
            est = out["main"][kind]["estimate_m"]
            rows[kind] = retrieval_trials(
                ctx,
                idx,
                est,
                RETRIEVAL_TAG,
                desc=f"{name}: retrieval {kind}",
                kind=kind,
                world_keys=keys,
            )
        for k, lam in lams.items():
            est = out["planner"][k]["estimate_m"]
            rows[f"planner_{k}"] = retrieval_trials(
                _planner_ctx(ctx, lam),
                idx,
                est,
                RETRIEVAL_TAG,
                desc=f"{name}: retrieval {k}",
                world_keys=keys,
            )
        return rows

    run("retrieval", fingerprint(ctx.cfg, policies, ctx.bank), retrieval)
    return out


def row_runs(raw_cell: dict) -> dict:
    """{row: localization arrays}: rfusion, array, then planner_lam_λ."""
    main = raw_cell["main"]
    rows = {"rfusion": main["rfusion"], "array": main["array"]}
    return rows | {f"planner_{k}": v for k, v in raw_cell.get("planner", {}).items()}


def cell_figures(raw_cell: dict) -> dict:
    """{row: figures} of one cell: ``intervals.FIGURES`` (travel ratio vs the array, median
    travel m, p90 per axis and worst axis cm) with scene-bootstrap intervals of the travel
    ratio and worst-axis p90 (``*_lo``/``*_hi``), the median 3-D error (cm), the share within
    the grasp tolerance, end-to-end success, median vantage points, trials and scenario types."""
    rows = row_runs(raw_cell)
    iv = scene_bootstrap(rows)
    out = {}
    for name, m in rows.items():
        ret = raw_cell["retrieval"][name]
        f = {k: iv[name][k]["value"] for k in FIGURES}
        for k in ("travel_ratio", "p90_worst_cm"):
            f[f"{k}_lo"], f[f"{k}_hi"] = iv[name][k]["lo"], iv[name][k]["hi"]
        sc = np.unique(np.asarray(m["scenario_id"], np.int64))
        f |= {
            "median_error_cm": float(np.median(np.asarray(m["error_m"], np.float64)) * 100.0),
            "within_tol": float(np.mean(np.asarray(m["success"], np.float64))),
            "success": float(np.mean(np.asarray(ret["success"], np.float64))),
            "median_vantage_points": float(np.median(m["vantage_points"])),
            "n_trials": int(np.asarray(m["error_m"]).size),
            "scenarios": [SCENARIOS[int(i)] for i in sc if 0 <= i < len(SCENARIOS)],
        }
        out[name] = f
    return out


def judge(cell: str, rows: dict) -> dict:
    """The issue's targets on RFusion's row of cell ``cell`` ({row: figures}): {target:
    {"value", "limit", "op", "pass"}}; a NaN figure fails."""
    rf, ar = rows["rfusion"], rows["array"]
    p90_max = P90_MAX_CM_BY_CELL.get(cell, P90_MAX_CM)

    def t(value, op, limit):
        ok = {"≥": value >= limit, "≤": value <= limit, "<": value < limit}[op]
        return {"value": float(value), "limit": float(limit), "op": op, "pass": bool(ok)}

    return {
        "within_tol": t(rf["within_tol"], "≥", WITHIN_TOL_MIN),
        "p90_worst_cm": t(rf["p90_worst_cm"], "≤", p90_max),
        "travel_ratio": t(rf["travel_ratio"], "≤", TRAVEL_MAX),
        "ahead_of_array_p90": t(rf["p90_worst_cm"], "<", ar["p90_worst_cm"]),
    }


def stress_summary(raw: dict, cells: dict, meta: dict) -> dict:
    """``summary.json``: every cell's overrides, figures per row and targets, ``all_pass``."""
    out: dict = {"cells": {}}
    for name, overrides in cells.items():
        rows = cell_figures(raw[name])
        tg = judge(name, rows)
        out["cells"][name] = {
            "overrides": list(overrides),
            "rows": rows,
            "targets": tg,
            "pass": all(v["pass"] for v in tg.values()),
        }
    out["all_pass"] = bool(out["cells"]) and all(c["pass"] for c in out["cells"].values())
    out["all_pass_covers"] = (
        "the per-cell targets of every cell, nominal included (within tolerance, worst-axis "
        "p90, travel, ahead of the array); the nominal world's learning targets (travel, p90 "
        "and median against the planner rows) are the paper suite's, not judged here"
    )
    out["target_limits"] = {
        "within_tol_min": WITHIN_TOL_MIN,
        "p90_worst_max_cm": P90_MAX_CM,
        "p90_worst_max_cm_by_cell": P90_MAX_CM_BY_CELL,
        "travel_ratio_max": TRAVEL_MAX,
        "ahead_of_array_p90": "RFusion's worst-axis p90 < the array's in the same cell",
    }
    for k in ("trials_per_cell", "device", "commit", "date", "wall_s_total"):
        if k in meta:
            out[k] = meta[k]
    return out


def stress_checks(s: dict) -> list[dict]:
    """One line per cell for the command's table (``report.checks``' shape), then all_pass."""
    out = []
    for name, c in s["cells"].items():
        w, p, tr, ah = (c["targets"][k] for k in TARGET_KEYS)
        out.append(
            {
                "check": f"stress {name}",
                "ours": f"{w['value']:.0%} · {p['value']:.2f} cm · {tr['value']:.2f}× · "
                f"array {ah['limit']:.2f} cm",
                "target": f"≥ {w['limit']:.0%} · ≤ {p['limit']:g} cm · ≤ {tr['limit']:g}× · "
                "< array",
                "pass": c["pass"],
            }
        )
    out.append({"check": "stress: every cell", "ours": "", "target": "all", "pass": s["all_pass"]})
    return out


def write_stress_report(out: Path, raw: dict, cells: dict, meta: dict, notes: list) -> tuple:
    """REPORT.md, stress_grid.png, summary.json (and, unless replotting, results.npz and
    meta.json); returns (path of REPORT.md, checks)."""
    out.mkdir(parents=True, exist_ok=True)
    s = stress_summary(raw, cells, meta)
    notes = list(notes)
    try:
        figs = plot_grid(s, out)
    except ImportError:  # the GPU image has no matplotlib: replot elsewhere from results.npz
        figs = {}
        notes.append(
            "No figure: matplotlib is not installed here. Rebuild the report with its PNG: "
            "`rfusion eval --config SAME.yaml eval.replot=true` where it is installed."
        )
    if not meta.get("replot"):
        save_raw(out / "results.npz", {"raw": raw})
        doc = {"meta": meta, "notes": notes, "cells": {k: list(v) for k, v in cells.items()}}
        atomic_write(out / "meta.json", json.dumps(doc, indent=1, default=str) + "\n")
    atomic_write(out / "summary.json", json.dumps(s, indent=1) + "\n")
    atomic_write(out / "REPORT.md", render_stress_markdown(s, meta, notes, figs))
    return out / "REPORT.md", stress_checks(s)


def evaluate_stress(
    cfg: Config, config_path: str | None = None, overrides: list[str] | None = None
) -> tuple[Path, list[dict]]:
    """Run the stress suite of ``cfg`` (module docstring) into ``eval.out_dir``; returns the
    path of REPORT.md and one check per cell."""
    t0 = time.perf_counter()
    out = Path(cfg.eval.out_dir)
    policy = policy_path(cfg.eval)  # fail before any work when there is no policy
    cfg, layout_note = match_feature_layout(cfg, policy)
    cells = parse_cells(cfg.eval)
    cfgs = {c.name: cell_config(cfg, c) for c in cells}  # every cell checked before any run
    out.mkdir(parents=True, exist_ok=True)
    model = build_cell(cfg)
    base = _Base(cfg, out, policy, model, load_or_build_eval_bank(cfg, out, model))
    notes: list[str] = [layout_note] if layout_note else []
    raw: dict = {}
    wall: dict = {}
    where: dict = {}
    made: dict = {}
    for c in progress(cells, total=len(cells), desc="stress cells"):
        ctx = cell_context(base, c.name, cfgs[c.name], notes)
        cache = out / "cells" / c.name if cfg.eval.resume else None
        r = run_cell(ctx, c.name, cache, [policy])
        for k, d in (("wall_s", wall), ("device", where), ("commit", made)):
            d.update({f"{c.name}/{run}": v for run, v in r.pop(k).items()})
        raw[c.name] = r
        if ctx.cfg.eval.target_min_tilt_deg > 0:
            kept = sorted(set(np.asarray(r["main"]["rfusion"]["scenario_id"]).astype(int)))
            missing = [SCENARIOS[i] for i in range(len(SCENARIOS)) if i not in kept]
            if missing:
                notes.append(
                    f"{c.name}: no scene of {missing} has its target tilted ≥ "
                    f"{ctx.cfg.eval.target_min_tilt_deg:g}°; those types are not in the cell."
                )
    runs_on = sorted(set(where.values()))
    meta = {
        "device": " + ".join(runs_on) if runs_on else device_name(),
        "commit": git_commit(),
        "date": now_iso(),
        "trials_per_cell": int(cfg.eval.n_trials),
        "planner_lams": [float(x) for x in cfg.eval.planner_lams],
        "planner_togo": float(cfg.eval.planner_togo),
        "wall_s_total": float(sum(wall.values())),
        "wall_s_this_call": time.perf_counter() - t0,
        "wall_s": wall,
        "run_device": where,
        "run_commit": made,
        "config_path": config_path,
        "overrides": list(overrides or []),
        "jax": jax.__version__,
        "n_scenes": int(base.bank.n_scenes),
    }
    cell_overrides = {c.name: c.overrides for c in cells}
    return write_stress_report(out, raw, cell_overrides, meta, notes)


def replot_stress(out: Path) -> Path:
    """Rebuild the stress report of ``out`` from its results.npz and meta.json (no runs)."""
    res, mj = out / "results.npz", out / "meta.json"
    if not res.exists() or not mj.exists():
        raise FileNotFoundError(
            f"eval.replot=true needs {res} and {mj} from an earlier stress run into the same "
            "eval.out_dir"
        )
    doc = json.loads(mj.read_text())
    notes = [n for n in doc["notes"] if not n.startswith("No figure: matplotlib")]
    meta = {**doc["meta"], "replot": True}
    return write_stress_report(out, load_raw(res), doc["cells"], meta, notes)[0]


__all__ = [
    "WITHIN_TOL_MIN",
    "P90_MAX_CM",
    "P90_MAX_CM_BY_CELL",
    "TRAVEL_MAX",
    "SCENE_KEYS",
    "TARGET_KEYS",
    "StressCell",
    "parse_cells",
    "cell_config",
    "cell_context",
    "run_cell",
    "row_runs",
    "cell_figures",
    "judge",
    "stress_summary",
    "stress_checks",
    "write_stress_report",
    "evaluate_stress",
    "replot_stress",
]

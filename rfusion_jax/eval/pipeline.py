"""One evaluation, from config to report folder: the policy files, the evaluation bank, the
paper's experiments (``eval.experiments``, each run cached by a fingerprint of what it depends
on), the tables and checks, the notes that explain them, and ``eval.out_dir`` (REPORT.md, PNG
figures, results.npz, tables.json, summary.json).

The evaluation scenes come from ``eval.bank`` or are built once (``eval.n_scenes``, seed
``eval.seed``) and cached as ``bank-eval.npz`` in the report folder.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import sys
import time
from pathlib import Path

import jax
import numpy as np

from rfusion_jax.common import device_name, git_commit, now_iso
from rfusion_jax.config import Config
from rfusion_jax.env import make_env
from rfusion_jax.eval import policies as P
from rfusion_jax.eval.diagnostics import explain
from rfusion_jax.eval.experiments import Context, has_rf_only_env, run_suite
from rfusion_jax.eval.policy_match import (
    config_drift,
    match_feature_layout,
    policy_path,
    resolve_policy_file,
)
from rfusion_jax.eval.report import checks, tables, write_report
from rfusion_jax.eval.results import load_raw
from rfusion_jax.world.bank import (
    PileBank,
    bank_fingerprint,
    check_named_bank,
    load_cached_bank,
    save_bank,
)
from rfusion_jax.world.build import build_bank
from rfusion_jax.world.scene import Cell, build_cell

# eval keys only the retrieval (grasp, pick, re-localize) reads: the localization runs' cache
# does not key on them, so a changed grasp model re-runs only the retrieval runs
RETRIEVAL_KEYS = (
    "mask_radius_m",
    "finger_half_open_m",
    "grasp_clearance_m",
    "grasp_flat_m",
    "grasp_noise_floor_m",
    "grasp_fail_min",
    "grasp_fail_max",
    "grasp_fail_power",
    "abort_after",
    "max_picks",
    "relocalize_check",
    "check_tol_m",
    "max_relocalizations",
    "moved_tol_m",
    "relocalize_bare",
    "bare_table_m",
)
LOCALIZATION_RUNS = ("main", "fixed13", "table1")
# eval keys only the planner's rows read: no other run keys on them
PLANNER_KEYS = ("planner_lams", "planner_togo")
# eval keys that name where things are or what to report, not what the runs compute
REPORT_ONLY_KEYS = (
    "out_dir",
    "experiments",
    "replot",
    "resume",
    "bank",
    "policy",
    "policy_rf_only",
    "stress_cells",
)


def eval_scene_keys(cfg: Config) -> dict:
    """The keys that choose a run's §7 evaluation scenes (the bank fingerprint's ``scenes``):
    ``eval.n_scenes``, ``eval.seed`` and, when set, ``eval.scene_piles``."""
    keys = {"eval.n_scenes": cfg.eval.n_scenes, "eval.seed": cfg.eval.seed}
    if cfg.eval.scene_piles >= 0:
        keys["eval.scene_piles"] = cfg.eval.scene_piles
    return keys


def load_or_build_eval_bank(cfg: Config, out: Path, cell: Cell) -> PileBank:
    """``eval.bank`` (checked against the config's world settings), else the report folder's
    cached bank if its fingerprint matches ``eval.n_scenes``/``eval.seed`` and the world
    settings, else a new §7 bank (cached), saying why."""
    if cfg.eval.bank:
        bank, note = check_named_bank(cfg.eval.bank, cfg, "eval.bank")
        if note:
            print(f"rfusion eval: warning: {note}", file=sys.stderr)
        return bank
    cache = out / "bank-eval.npz"
    want = bank_fingerprint(cfg, True, eval_scene_keys(cfg))
    bank, why = load_cached_bank(cache, cfg, want)
    if bank is not None:
        return bank
    if why:
        print(f"rfusion eval: {why}", file=sys.stderr)
    print(
        f"rfusion eval: building {cfg.eval.n_scenes} evaluation scenes (seed {cfg.eval.seed}) "
        f"into {cache}; pass eval.bank=PATH to reuse a bank",
        file=sys.stderr,
    )
    piles = cfg.eval.scene_piles if cfg.eval.scene_piles >= 0 else None
    bank = build_bank(
        cfg, cfg.eval.n_scenes, seed=cfg.eval.seed, eval=True, cell=cell, n_piles=piles
    )
    save_bank(cache, bank, cfg, fingerprint=want)
    return bank


def fingerprint(
    cfg: Config, policy_paths: list, bank: PileBank | None = None, drop: tuple = ()
) -> str:
    """Hash of everything a run's results depend on: the config (less report-only keys, the
    bank's and policies' paths and the eval keys ``drop``), the policy files' bytes and the
    evaluation bank's arrays (so a bank or policy moved, or a bank rebuilt identically, still
    matches its cached runs)."""
    d = cfg.to_dict()
    for k in REPORT_ONLY_KEYS + tuple(drop):
        d["eval"].pop(k, None)
    h = hashlib.sha256(json.dumps(d, sort_keys=True).encode())
    for p in policy_paths:
        h.update(resolve_policy_file(p).read_bytes())
    if bank is not None:
        for f in dataclasses.fields(bank):
            h.update(np.ascontiguousarray(getattr(bank, f.name)).tobytes())
    return h.hexdigest()


def run_fingerprints(cfg: Config, policy_paths: list, bank: PileBank | None = None) -> dict:
    """{run name: fingerprint} for ``run_suite``'s cache: the localization runs leave out
    :data:`RETRIEVAL_KEYS`; ``"*"`` (every other run) keys on the whole config; only the
    planner's run keys on :data:`PLANNER_KEYS` (so adding a λ re-runs only the planner), and
    it alone not on the policy files (a new policy reuses the planner's rows)."""
    loc = fingerprint(cfg, policy_paths, bank, RETRIEVAL_KEYS + PLANNER_KEYS)
    return {
        "*": fingerprint(cfg, policy_paths, bank, PLANNER_KEYS),
        "planner": fingerprint(cfg, [], bank, RETRIEVAL_KEYS),
        **{r: loc for r in LOCALIZATION_RUNS},
    }


def replot(cfg: Config, out: Path) -> Path:
    """Rebuild the report of ``out`` from its results.npz and meta.json (no runs); returns the
    path of REPORT.md."""
    res, mj = out / "results.npz", out / "meta.json"
    if not res.exists() or not mj.exists():
        raise FileNotFoundError(
            f"eval.replot=true needs {res} and {mj} from an earlier "
            "`rfusion eval` into the same eval.out_dir"
        )
    doc = json.loads(mj.read_text())
    meta = {**doc["meta"], "replot": True}
    notes = [n for n in doc["notes"] if not n.startswith("No figures: matplotlib")]
    suite = {
        "raw": load_raw(res),
        "wall_s": meta.get("wall_s", {}),
        "device": meta.get("run_device", {}),
        "commit": meta.get("run_commit", {}),
    }
    if "n_setup_notes" in meta:  # the setup's notes as saved, the results' explained anew
        t = tables(suite, cfg)
        notes = notes[: int(meta["n_setup_notes"])] + explain(t, checks(t), suite, cfg)
    return write_report(out, suite, cfg, meta, notes)


def _rf_only_notes(cfg: Config, q_ro: tuple | None) -> list[str]:
    """What the report says about the RL-no-vision ablation's policy and env."""
    ec = cfg.eval
    notes = []
    if q_ro is None:
        notes.append(
            "RL-no-vision ablation not run: no RF-only policy (train one with "
            "train.feature_mask=rf_only and pass eval.policy_rf_only)."
        )
    elif q_ro[2].get("feature_mask") != "rf_only":
        notes.append(
            f"eval.policy_rf_only={ec.policy_rf_only} was not trained with "
            "train.feature_mask=rf_only; it still sees only RF features here, "
            "through its file's mask."
        )
    if not has_rf_only_env(cfg.env):
        notes.append(
            "RL-no-vision localizes with the env's fused (RF + depth) estimate: the env has "
            "no RF-only localization switch, so only its policy is blind to vision."
        )
    return notes


def drift_notes(cfg: Config, meta: dict) -> list[str]:
    """The report's note on a policy (its file's ``meta``) trained under other settings than
    ``cfg``'s evaluation; none when it was not."""
    drift = config_drift(cfg, meta)
    if not drift:
        return []
    return [
        "The policy was trained under other settings than this evaluation: "
        + "; ".join(drift)
        + "."
    ]


def policy_context(cfg: Config, cell: Cell, bank: PileBank, policy: str, notes: list) -> Context:
    """A :class:`Context` that runs one RFusion policy file (no RL-no-vision policy) on
    ``bank``; the drift note, if any, goes to ``notes``."""
    env = make_env(cfg, bank, cell)
    q = P.load_q(policy, env)
    notes += drift_notes(cfg, q[2])
    params = P.make_params(q, None, env)
    return Context(cfg, cell, bank, env, params, {"rfusion": True, "rl_no_vision": False}, [])


def evaluate(
    cfg: Config, config_path: str | None = None, overrides: list[str] | None = None
) -> tuple[Path, list[dict]]:
    """Run ``cfg``'s evaluation and write its report folder ``eval.out_dir``; returns the
    path of REPORT.md and the headline checks (``report.checks``). ``config_path`` and
    ``overrides`` are recorded in the report (how it was run)."""
    t0 = time.perf_counter()
    ec = cfg.eval
    out = Path(ec.out_dir)
    rfusion_path = policy_path(cfg.eval)  # fail before any work when there is no policy
    cfg, layout_note = match_feature_layout(cfg, rfusion_path)
    ec = cfg.eval
    out.mkdir(parents=True, exist_ok=True)
    cell = build_cell(cfg)
    bank = load_or_build_eval_bank(cfg, out, cell)
    env = make_env(cfg, bank, cell)
    notes: list[str] = [layout_note] if layout_note else []
    q_rf = P.load_q(rfusion_path, env)
    notes += drift_notes(cfg, q_rf[2])
    q_ro = P.load_q(ec.policy_rf_only, env) if ec.policy_rf_only else None
    notes += _rf_only_notes(cfg, q_ro)
    ctx = Context(
        cfg,
        cell,
        bank,
        env,
        P.make_params(q_rf, q_ro, env),
        {"rfusion": True, "rl_no_vision": q_ro is not None},
        notes,
    )
    paths = [rfusion_path] + ([ec.policy_rf_only] if ec.policy_rf_only else [])
    fp = run_fingerprints(cfg, paths, bank)
    suite = run_suite(ctx, tuple(ec.experiments), out if ec.resume else None, fp)
    t = tables(suite, cfg)
    ch = checks(t)
    n_setup = len(notes)  # notes on the setup; the rest explain the results (replot redoes them)
    notes += explain(t, ch, suite, cfg)
    runs_on = sorted(set(suite["device"].values()))
    meta = {
        "device": " + ".join(runs_on) if runs_on else device_name(),
        "commit": git_commit(),
        "date": now_iso(),
        "trials_per_cell": int(ec.n_trials),
        "n_setup_notes": n_setup,
        "wall_s_total": float(sum(suite["wall_s"].values())),  # the runs, wherever they ran
        "wall_s_this_call": time.perf_counter() - t0,
        "wall_s": suite["wall_s"],
        "run_device": suite["device"],
        "run_commit": suite["commit"],
        "config_path": config_path,
        "overrides": list(overrides or []),
        "jax": jax.__version__,
        "n_scenes": int(bank.n_scenes),
    }
    return write_report(out, suite, cfg, meta, notes, t), ch


__all__ = [
    "RETRIEVAL_KEYS",
    "LOCALIZATION_RUNS",
    "PLANNER_KEYS",
    "drift_notes",
    "policy_context",
    "eval_scene_keys",
    "load_or_build_eval_bank",
    "fingerprint",
    "run_fingerprints",
    "replot",
    "evaluate",
]

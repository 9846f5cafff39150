"""How short can the travel be under the stop gates? A greedy geometry policy as a yardstick.

    python scripts/dop_greedy.py [--policy policies/h100] [--n-trials 200] [--lam 0,0.02,0.05]
                                 [key=value ...]

Issue #7 asks for RFusion's median travel ≤ 0.5× the array baseline's. The stop rule fires only
once the estimate's predicted 3D std (``fusion.stop_max_sigma_m``) and its valid-range count
(``fusion.stop_min_valid``) allow it, so the travel a policy needs is set by how fast its
vantage points build a good range geometry. This script asks whether a simple geometric planner
on the 5 × 5 × 3 move grid gets there, without training: at every step it moves to the grid
action that minimizes

    σ_pred(after the move) + λ · move length,

where σ_pred is ``rf.noise_sigma_m`` · sqrt(trace((JᵀJ + εI)⁻¹)) over the valid ranges so far
plus the candidate's own (assumed valid), J the round trip's gradient at the current estimate
(the ``greedy_oracle_*`` rows: at the true tag, a bound no robot has), ε = 1e-3 so that the
first moves, before three ranges pin the fit, still rank by spread. After an invalid range
(the orientation module could not make it valid) it moves instead as close above the estimate
as one move goes. The ``greedy_2moves_*`` rows look two moves ahead: each move is ranked by the
best pair of moves that starts with it (σ after both + λ · both lengths); ``greedy_2moves_gate``
counts only the σ above the stop gate (``fusion.stop_max_sigma_m``) and may also stop after the
first move, so once the gate is in reach it stays and measures again. It runs on
the same §7 trials and keys as ``rfusion eval``'s ``main`` run (``eval.n_trials`` per scenario
type), beside the array baseline and the trained policy in the same run, and prints (and writes
to ``--out``) the median travel, its ratio to the array's, the median 3D error, p90 per axis,
vantage points, the share of trials more than 5 cm off and of trials at the vantage-point cap.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import jax.numpy as jnp
import numpy as np

EPS_H = 1e-3  # ridge on JᵀJ: ranks the first moves (fewer than 3 ranges) by spread


def trace_inv3(h):  # noqa: ANN001, ANN201
    """trace(h⁻¹) of positive definite (..., 3, 3) matrices, from fusion's adjugate."""
    from rfusion_jax.fusion._util import adj3, det3

    adj = adj3(jnp, h)
    return (adj[..., 0, 0] + adj[..., 1, 1] + adj[..., 2, 2]) / jnp.maximum(det3(jnp, h), 1e-30)


def dop_act(cfg, env, params, state, carry, key):  # noqa: ANN001, ARG001 (act's signature)
    """Greedy-geometry step (module doc); ``params`` is {"lam": () λ (m of σ per m moved),
    "oracle": () bool: the geometry at the true tag instead of the estimate, "two_moves": () bool:
    rank each move by the best pair of moves that starts with it, "gate": () bool: σ counts only
    above the stop gate}."""
    from rfusion_jax.env.actions import apply_action
    from rfusion_jax.fusion._util import norm
    from rfusion_jax.geometry import antenna_positions

    d = state.data
    p = jnp.where(params["oracle"], d.scene.tag_pos_m, d.estimate_m)
    n_act = env.offsets.shape[0]
    cand = apply_action(cfg, d.tool_pos_m, jnp.arange(n_act), d.z_min_m, env.offsets, jnp)
    tx_c, rx_c = antenna_positions(cand, d.tool_yaw_rad, cfg.tool, jnp)

    def grad(tx, rx):  # ∂(|p - tx| + |p - rx|)/∂p, (..., 3)
        return sum((p - a) / norm(jnp, p - a)[..., None] for a in (tx, rx))

    j = grad(d.hist_tx_m, d.hist_rx_m) * d.hist_valid[:, None].astype(jnp.float32)
    h = j.T @ j + EPS_H * jnp.eye(3)
    s0 = float(cfg.rf.noise_sigma_m)
    jc = grad(tx_c, rx_c)  # (A, 3)
    h_c = h[None] + jc[:, :, None] * jc[:, None, :]
    move = jnp.linalg.norm(cand - d.tool_pos_m, axis=-1)
    # with "gate": σ under the stop gate is worth nothing more (hinge at fusion.stop_max_sigma_m)
    floor = jnp.where(params["gate"], float(cfg.fusion.stop_max_sigma_m), 0.0)

    def cost(h_, m_):  # σ above the floor + λ · travel
        return jnp.maximum(s0 * jnp.sqrt(trace_inv3(h_)) - floor, 0.0) + params["lam"] * m_

    score = cost(h_c, move)  # (A,)
    # two moves ahead: the best second move after each first one (A, A)
    cand2 = apply_action(cfg, cand[:, None], jnp.arange(n_act)[None], d.z_min_m, env.offsets, jnp)
    jc2 = grad(*antenna_positions(cand2, d.tool_yaw_rad, cfg.tool, jnp))
    h_c2 = h_c[:, None] + jc2[..., :, None] * jc2[..., None, :]
    move2 = move[:, None] + jnp.linalg.norm(cand2 - cand[:, None], axis=-1)
    score2 = jnp.min(cost(h_c2, move2), axis=1)
    score2 = jnp.where(params["gate"], jnp.minimum(score, score2), score2)  # may stop after one
    a_geom = jnp.argmin(jnp.where(params["two_moves"], score2, score))
    # the last range was invalid (even after the orientation module): every candidate looks
    # alike to the geometry, so close in on the tag's estimated column instead
    a_near = jnp.argmin(jnp.linalg.norm(cand[:, :2] - p[:2], axis=-1))
    last_ok = d.hist_valid[jnp.clip(d.n_vantage - 1, 0, d.hist_valid.shape[0] - 1)]
    a = jnp.where(last_ok, a_geom, a_near)
    return cand[a], carry.allow_stop, jnp.asarray(False), carry


def summarize(out: dict, array_travel: float, cap: int) -> dict:
    from rfusion_jax.eval.report import OFF_5CM_M

    err = out["error_m"]
    axes = np.stack([out["error_x_m"], out["error_y_m"], out["error_z_m"]], -1)
    trav = float(np.median(out["travel_m"]))
    return {
        "median_travel_m": trav,
        "travel_ratio_vs_array": trav / array_travel,
        "p10_p90_travel_m": [float(np.percentile(out["travel_m"], q)) for q in (10, 90)],
        "median_error_cm": float(np.median(err) * 100),
        "p90_error_cm_xyz": [float(np.percentile(axes[:, i], 90) * 100) for i in range(3)],
        "off_5cm": float(np.mean(err > OFF_5CM_M)),
        "median_vantage_points": float(np.median(out["vantage_points"])),
        "cap_hit": float(np.mean(out["vantage_points"] >= cap)),
    }


def main() -> None:
    from rfusion_jax.common import device_name, enable_compilation_cache, git_commit
    from rfusion_jax.config import load_config
    from rfusion_jax.env import make_env
    from rfusion_jax.env.core import bank_tables
    from rfusion_jax.eval import policies as P
    from rfusion_jax.eval.cli import load_or_build_eval_bank, match_feature_layout
    from rfusion_jax.eval.experiments import Context, localize, main_trials, trial_keys
    from rfusion_jax.world.scene import build_cell

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="configs/eval/paper.yaml")
    ap.add_argument("--policy", default="policies/h100", help="the trained policy beside it")
    ap.add_argument("--n-trials", type=int, default=200, help="trials per scenario type")
    ap.add_argument("--lam", default="0,0.02,0.05", help="λ values, m of σ per m moved")
    ap.add_argument(
        "--variants", default="greedy,greedy_oracle,greedy_2moves", help="which planners to run"
    )
    ap.add_argument("--out", default="reports/paper/dop_greedy.json")
    ap.add_argument("overrides", nargs="*", help="config overrides (key=value)")
    args = ap.parse_args()
    enable_compilation_cache()
    ov = [f"eval.n_trials={args.n_trials}", *args.overrides]
    cfg = load_config(args.config, overrides=ov)
    cfg, _ = match_feature_layout(cfg, str(P.resolve_policy_file(args.policy)))
    cell = build_cell(cfg)
    bank = load_or_build_eval_bank(cfg, Path(args.out).parent, cell)
    env = make_env(cfg, bank, cell)
    params = P.make_params(P.load_q(args.policy, env), None, env)
    ctx = Context(cfg, cell, bank, env, params, {"rfusion": True, "rl_no_vision": False})
    idx, tgt = main_trials(ctx)
    keys = trial_keys(cfg.eval.seed, 1, idx.size)  # the main run's keys: same initial poses
    tables = bank_tables(cfg, bank, cell)
    # the planner runs through the eval's own batching, as a Context whose default localize
    # function steps dop_act and whose params are the planner's
    dop_fn = P.make_localize(env, dop_act)

    def run(prm, kind, desc):
        c = (
            ctx
            if prm is None
            else dataclasses.replace(ctx, params=prm, _fns={"loc/default": dop_fn})
        )
        return localize(c, tables, idx, tgt, keys, kind, desc=desc)

    cap = int(cfg.env.max_vantage_points)
    t0 = time.perf_counter()
    arr = run(None, "array", "array")
    arr_travel = float(np.median(arr["travel_m"]))
    rows = {"array": summarize(arr, arr_travel, cap), "rfusion": None}
    rows["rfusion"] = summarize(run(None, "rfusion", "rfusion"), arr_travel, cap)
    variants = {
        "greedy": (0, 0, 0),
        "greedy_oracle": (1, 0, 0),
        "greedy_2moves": (0, 1, 0),
        "greedy_2moves_gate": (0, 1, 1),
    }
    for tag in args.variants.split(","):
        oracle, two, gate = variants[tag]
        for lam in [float(x) for x in args.lam.split(",")]:
            name = f"{tag}_lam_{lam:g}"
            prm = {
                "lam": jnp.float32(lam),
                "oracle": jnp.asarray(bool(oracle)),
                "two_moves": jnp.asarray(bool(two)),
                "gate": jnp.asarray(bool(gate)),
            }
            rows[name] = summarize(run(prm, "rfusion", name), arr_travel, cap)
    res = {
        "device": device_name(),
        "commit": git_commit(),
        "policy": args.policy,
        "trials": int(idx.size),
        "overrides": ov,
        "wall_s": time.perf_counter() - t0,
        "rows": rows,
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(res, indent=1))
    print(f"{'run':18s} travel  ratio  err   p90 x/y/z          off5  VPs  cap")
    for k, r in rows.items():
        p9 = "/".join(f"{v:.2f}" for v in r["p90_error_cm_xyz"])
        print(
            f"{k:18s} {r['median_travel_m']:.2f}  {r['travel_ratio_vs_array']:.3f}  "
            f"{r['median_error_cm']:.2f}  {p9:18s} {r['off_5cm']:.3f} "
            f"{r['median_vantage_points']:4.0f} {r['cap_hit']:.3f}"
        )
    print(f"wrote {args.out} ({res['wall_s']:.0f} s on {res['device']})")


if __name__ == "__main__":
    main()

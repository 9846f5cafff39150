"""Why Fig. 8's error at 3-5 vantage points sits above the paper's: two tables from a stored
``fixed13`` run (RFusion, stop rule off, 13 vantage points per trial).

Table A (range-only, NumPy, seconds): for n = 3, 4, 5, 6 vantage points, among the trials with at
least 3 valid ranges in their first n points, the stored fusion estimate's error next to that of
an L2 least-squares fit of the same valid round-trip ranges (|p - tx| + |p - rx|) started from
the true tag (Levenberg-Marquardt run to convergence, 300 iterations): the local optimum the data
allow, i.e. the noise limit of the ranges themselves.
Equal medians with a worse fusion p90 say the tail is a choice-of-basin problem, not noise.

Table B (the candidate prior, minutes): the NumPy fusion re-run on the stored trajectories of a
subset of trials (depth rendered by MuJoCo C at the stored tool poses, yaw from the stored
tx -> rx antenna axis; fresh depth noise and k-means draws, so the re-run at the default
``fusion.unseen_height_m`` = 1.0 matches the stored run statistically, not bit for bit) with
``fusion.unseen_height_m`` at 1.0 and at 0.06 (unseen voxels count as candidates only up to
6 cm above the table), both chained over all 13 points as the env does (each estimate starts
from its own previous one), through the package's own ``fusion.fuse``,
``fusion.cluster_candidates`` and ``fusion.locate_fused``. Reported: median / p90 error at
n = 3, 4, 5, 6, 13 (trials with >= 3 valid ranges), and the share of those trials whose true
tag voxel is no candidate (excluded) under each setting.

Error: distance from the estimate to the closest point of the 9 x 2.5 cm tag rectangle
(``rfusion_jax.env.core.tag_offset``), as the report's Fig. 8.

Run (from the repository root). By default the committed report's own ``fixed13`` trials
(``reports/paper/results.npz``) and its evaluation bank, ``reports/paper/bank-eval.npz``: not
committed; ``rfusion eval --config configs/eval/paper.yaml world.backend=mujoco_c``
builds it there (its fingerprint: ``reports/paper/bank-eval.json``), or pass ``--bank``:

    .venv/bin/python scripts/fig8_gap.py                      # Table A + Table B on 1000 trials
    .venv/bin/python scripts/fig8_gap.py --trials 0           # Table A only
    .venv/bin/python scripts/fig8_gap.py --trials 5000 --workers 2 \\
        --out docs/learning/fig8_gap.json

Table A takes ~5 s; Table B ~0.15 s per trial and worker (2-core CPU box: 5000 trials, 2 workers,
~6.5 min).
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import dataclasses
import datetime
import json
import multiprocessing as mp
import os
import sys
import time
import types
from pathlib import Path

import numpy as np

from rfusion_jax import fusion
from rfusion_jax.common import git_commit
from rfusion_jax.config import load_config
from rfusion_jax.env.core import pick_scene, tag_offset
from rfusion_jax.env.cpu_reference import CpuReferenceEnv
from rfusion_jax.eval.experiments import main_trials
from rfusion_jax.geometry import camera_pose
from rfusion_jax.world.bank import load_bank
from rfusion_jax.world.scene import build_cell

REPO = Path(__file__).resolve().parents[1]
NS_A = (3, 4, 5, 6)
NS_B = (3, 4, 5, 6, 13)
HEIGHTS_M = (1.0, 0.06)
MIN_VALID = 3


# ----------------------------------------------------------------------------- shared helpers
def load_run(path: Path, prefix: str = "fixed13") -> dict:
    """The run file's ``prefix/...`` arrays, keys without the prefix."""
    z = np.load(path)
    p = prefix + "/"
    return {k[len(p) :]: z[k] for k in z.files if k.startswith(p)}


def tag_error_m(points_m: np.ndarray, run: dict, rows: np.ndarray) -> np.ndarray:
    """(len(rows),) distance (m) from ``points_m[j]`` to trial ``rows[j]``'s tag rectangle."""
    out = np.empty(len(rows))
    for j, i in enumerate(rows):
        off = tag_offset(
            np.asarray(points_m[j], np.float64),
            run["tag_pos_m"][i].astype(np.float64),
            run["tag_axis"][i].astype(np.float64),
            run["tag_width_axis"][i].astype(np.float64),
            np,
        )
        out[j] = np.linalg.norm(off)
    return out


def med_p90_cm(err_m: np.ndarray) -> list[float]:
    if len(err_m) == 0:
        return [float("nan"), float("nan")]
    q = np.percentile(err_m, [50, 90])
    return [round(100 * float(q[0]), 2), round(100 * float(q[1]), 2)]


def eligible(run: dict, n: int, rows: np.ndarray | None = None) -> np.ndarray:
    """Trials (of ``rows``, default all) with >= MIN_VALID valid ranges in their first n points."""
    rows = np.arange(run["hist_valid"].shape[0]) if rows is None else np.asarray(rows)
    return rows[run["hist_valid"][rows, :n].sum(1) >= MIN_VALID]


def rel(path: Path | str) -> str:
    """``path`` relative to the repository root (as given when it lies outside)."""
    p = Path(path)
    try:
        return str(p.resolve().relative_to(REPO))
    except ValueError:
        return str(path)


# ----------------------------------------------------------------------------- Table A
def range_fit_l2(p0, tx, rx, rng, w, iters: int = 300) -> np.ndarray:
    """Batched Levenberg-Marquardt L2 fit of round-trip ranges, unbounded, float64.

    p0 (N, 3) starts; tx, rx (N, T, 3); rng (N, T); w (N, T) 0/1 weights (valid ranges).
    """
    p = p0.astype(np.float64).copy()
    tx, rx, rng, w = (np.asarray(a, np.float64) for a in (tx, rx, rng, w))
    rng = np.where(w > 0, rng, 0.0)

    def resid(q):
        a, b = q[:, None] - tx, q[:, None] - rx
        na, nb = np.linalg.norm(a, axis=-1), np.linalg.norm(b, axis=-1)
        r = (na + nb - rng) * w
        jac = (a / na[..., None] + b / nb[..., None]) * w[..., None]
        return r, jac

    r, jac = resid(p)
    cost = (r * r).sum(1)
    lam = np.full(len(p), 1e-3)
    eye = np.eye(3)
    for _ in range(iters):
        h = np.einsum("nti,ntj->nij", jac, jac)
        g = np.einsum("nti,nt->ni", jac, r)
        diag = np.einsum("nii->ni", h)[:, :, None] * eye
        step = np.linalg.solve(h + lam[:, None, None] * (diag + 1e-9 * eye), -g[..., None])[..., 0]
        rn, jn = resid(p + step)
        cn = (rn * rn).sum(1)
        better = np.isfinite(cn) & (cn <= cost)
        p = np.where(better[:, None], p + step, p)
        r = np.where(better[:, None], rn, r)
        jac = np.where(better[:, None, None], jn, jac)
        cost = np.where(better, cn, cost)
        lam = np.clip(np.where(better, lam * 0.3, lam * 10.0), 1e-9, 1e9)
    return p


def table_a(run: dict) -> list[dict]:
    rows_out = []
    for n in NS_A:
        rows = eligible(run, n)
        fus = tag_error_m(run["hist_est_m"][rows, n - 1], run, rows)
        w = run["hist_valid"][rows, :n].astype(np.float64)
        p = range_fit_l2(
            run["tag_pos_m"][rows],
            run["hist_tx_m"][rows, :n],
            run["hist_rx_m"][rows, :n],
            run["hist_range_m"][rows, :n],
            w,
        )
        ls = tag_error_m(p, run, rows)
        row = {"n": n, "N": int(len(rows)), "fusion_cm": med_p90_cm(fus)}
        rows_out.append({**row, "ls_truth_cm": med_p90_cm(ls)})
    return rows_out


# ----------------------------------------------------------------------------- Table B
_W: dict = {}  # per-process state of the Table B workers


def _init_worker(config: str, overrides: tuple, bank_path: str, run_path: str) -> None:
    cfg = load_config(config, list(overrides))
    cfgs = [
        dataclasses.replace(cfg, fusion=dataclasses.replace(cfg.fusion, unseen_height_m=h))
        for h in HEIGHTS_M
    ]
    bank, _ = load_bank(bank_path)
    env = CpuReferenceEnv(cfg, bank, build_cell(cfg), n_threads=1)
    idx, tgt = main_trials(types.SimpleNamespace(cfg=cfg, bank=bank))  # the run's trial rows
    _W.update(cfg=cfg, cfgs=cfgs, env=env, idx=idx, tgt=tgt, run=load_run(Path(run_path)))


def _replay(trial: int, seed: int) -> dict:
    """One trial's 13 stored vantage points through the fusion under each ``HEIGHTS_M``:
    {"est": (H, T, 3), "truth_cand": (H, T) bool}."""
    cfg, cfgs, env, run = _W["cfg"], _W["cfgs"], _W["env"], _W["run"]
    i = int(trial)
    scene = pick_scene(env.tables, _W["idx"][i], _W["tgt"][i], np)
    if not np.allclose(np.asarray(scene.tag_pos_m), run["tag_pos_m"][i], atol=1e-5):
        raise RuntimeError(f"trial {i}: the bank's tag is not the run's (wrong bank or config?)")
    rng = np.random.default_rng([seed, i])
    tx_h, rx_h, rg_h = run["hist_tx_m"][i], run["hist_rx_m"][i], run["hist_range_m"][i]
    t_cap = tx_h.shape[0]
    tag_vox, _ = fusion.voxel_index(run["tag_pos_m"][i].astype(np.float32), cfg)
    state = fusion.init_fusion(cfg)
    prev = [(run["hist_tool_m"][i, 0], False) for _ in cfgs]
    est = np.zeros((len(cfgs), t_cap, 3), np.float32)
    truth_cand = np.zeros((len(cfgs), t_cap), bool)
    for t in range(t_cap):
        pos, tx, rx = run["hist_tool_m"][i, t], tx_h[t], rx_h[t]
        yaw = float(np.arctan2(tx[1] - rx[1], tx[0] - rx[0]))  # antenna axis = tool x
        depth = env.render(rng, scene, pos, yaw)
        cam_pos, cam_rot = camera_pose(pos.astype(np.float32), np.float32(yaw), cfg.tool, np)
        state = fusion.fuse(
            state, depth, cam_pos, cam_rot, tx, rx, rg_h[t], run["hist_valid"][i, t], cfg
        )
        valid = run["hist_valid"][i] & (np.arange(t_cap) <= t)
        draws = rng.random(int(cfg.fusion.n_clusters)).astype(np.float32)
        for h, c in enumerate(cfgs):  # fuse() does not read unseen_height_m: one state for all
            clusters = fusion.cluster_candidates(state, c, draws)
            e = fusion.locate_fused(
                tx_h, rx_h, rg_h, valid, state, clusters, c, prev_m=prev[h][0], prev_ok=prev[h][1]
            )
            prev[h] = (np.asarray(e.pos_m), bool(e.ok))
            est[h, t] = e.pos_m
            truth_cand[h, t] = bool(fusion.candidates(state, c)[1][tag_vox])
    return {"est": est, "truth_cand": truth_cand}


def _replay_chunk(trials: list[int], seed: int) -> list[dict]:
    return [_replay(i, seed) for i in trials]


def table_b(args, run: dict) -> tuple[list[dict], dict]:
    n_all = run["hist_valid"].shape[0]
    trials = np.sort(np.random.default_rng(args.seed).permutation(n_all)[: args.trials])
    init = (args.config, tuple(args.override), str(args.bank), str(args.run))
    chunks = [list(trials[s : s + 10]) for s in range(0, len(trials), 10)]
    t0, res = time.time(), []
    if args.workers <= 1:
        _init_worker(*init)
        for k, ch in enumerate(chunks):
            res += _replay_chunk(ch, args.seed)
            _progress(k + 1, len(chunks), t0)
    else:
        ctx = mp.get_context("spawn")
        with cf.ProcessPoolExecutor(args.workers, ctx, _init_worker, init) as ex:
            futs = [ex.submit(_replay_chunk, ch, args.seed) for ch in chunks]
            for k, f in enumerate(futs):
                res += f.result()
                _progress(k + 1, len(chunks), t0)
    wall = time.time() - t0
    est = np.stack([r["est"] for r in res])  # (N, H, T, 3)
    tcand = np.stack([r["truth_cand"] for r in res])  # (N, H, T)
    rows_out = []
    for n in NS_B:
        keep = run["hist_valid"][trials, :n].sum(1) >= MIN_VALID
        rows = trials[keep]
        row = {
            "n": n,
            "N": int(keep.sum()),
            "stored_cm": med_p90_cm(tag_error_m(run["hist_est_m"][rows, n - 1], run, rows)),
        }
        for h, hm in enumerate(HEIGHTS_M):
            err = tag_error_m(est[keep, h, n - 1], run, rows)
            row[f"uh_{hm:g}_cm"] = med_p90_cm(err)
            row[f"uh_{hm:g}_truth_excluded"] = round(float(1.0 - tcand[keep, h, n - 1].mean()), 4)
        rows_out.append(row)
    info = {"trials": int(len(trials)), "sample_seed": args.seed, "wall_s": round(wall, 1)}
    return rows_out, info


def _progress(k: int, n: int, t0: float) -> None:
    if k == n or k % 10 == 0:
        print(f"  table B: {k}/{n} chunks, {time.time() - t0:.0f} s", file=sys.stderr, flush=True)


# ----------------------------------------------------------------------------- output
def fmt(v: list[float]) -> str:
    return f"{v[0]:.2f} / {v[1]:.1f}"


def markdown_a(rows: list[dict]) -> str:
    out = [
        "Table A: error (cm, median / p90), trials with >= 3 valid ranges in the first n points",
        "",
        "| n | N | stored fusion | L2 range fit from the truth |",
        "|---|---|---|---|",
    ]
    for r in rows:
        out.append(f"| {r['n']} | {r['N']} | {fmt(r['fusion_cm'])} | {fmt(r['ls_truth_cm'])} |")
    return "\n".join(out)


def markdown_b(rows: list[dict], info: dict) -> str:
    hs = [f"{h:g}" for h in HEIGHTS_M]
    out = [
        f"Table B: fusion re-run on {info['trials']} stored trajectories, error (cm, median / p90)"
        " by fusion.unseen_height_m;",
        "excluded: share of those trials whose true tag voxel is no candidate at n points",
        "",
        "| n | N | stored | "
        + " | ".join(f"uh={h}" for h in hs)
        + " | "
        + " | ".join(f"excluded uh={h}" for h in hs)
        + " |",
        "|---|---|---|" + "---|" * (2 * len(hs)),
    ]
    for r in rows:
        cells = [fmt(r[f"uh_{h}_cm"]) for h in hs]
        cells += [f"{100 * r[f'uh_{h}_truth_excluded']:.1f}%" for h in hs]
        out.append(f"| {r['n']} | {r['N']} | {fmt(r['stored_cm'])} | " + " | ".join(cells) + " |")
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "--run", default="reports/paper/results.npz", help="fixed13 run (results.npz or run-*.npz)"
    )
    ap.add_argument(
        "--bank", default="reports/paper/bank-eval.npz", help="the run's evaluation bank"
    )
    ap.add_argument("--config", default="configs/eval/paper.yaml", help="the run's config")
    ap.add_argument("--override", action="append", default=[], help="dotted config override")
    ap.add_argument("--trials", type=int, default=1000, help="Table B trials (0: Table A only)")
    ap.add_argument("--seed", type=int, default=0, help="Table B's trial sample and draws")
    ap.add_argument("--workers", type=int, default=1, help="Table B processes")
    ap.add_argument("--out", default="", help="write both tables and the manifest as JSON")
    args = ap.parse_args(argv)
    for k in ("run", "bank", "config", "out"):  # paths as given, from the current directory
        if getattr(args, k):
            setattr(args, k, str(Path(getattr(args, k)).resolve()))
    os.chdir(REPO)  # the config's ``base:`` chain and the package's data files

    run_path = Path(args.run)
    run = load_run(run_path)
    t0 = time.time()
    ta = table_a(run)
    print(markdown_a(ta) + "\n", flush=True)
    result = {"table_a": ta, "table_a_wall_s": round(time.time() - t0, 1)}
    if args.trials > 0:
        tb, info = table_b(args, run)
        print(markdown_b(tb, info))
        result.update(table_b=tb, table_b_info=info)

    if args.out:
        side = run_path.with_suffix(".json")
        manifest = json.loads(side.read_text()) if side.exists() else {}
        doc = {
            "script": rel(__file__),
            "commit": git_commit(),
            "date": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
            "args": {
                **vars(args),
                "run": rel(args.run),
                "bank": rel(args.bank),
                "config": rel(args.config),
                "out": rel(args.out),
            },
            "run_manifest": {"file": rel(run_path), **manifest},
            "error": "distance to the closest point of the tag rectangle (env.core.tag_offset)",
            "min_valid_ranges": MIN_VALID,
            **result,
        }
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(doc, indent=1) + "\n")
        print(f"\nwrote {rel(args.out)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

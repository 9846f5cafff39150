"""Fit the fast RF noise model (level 1) from the channel level (level 2); write the calibration.

    python scripts/calibrate_rf.py [--n 100000] [--out rfusion_jax/data/rf_calibration.json]
                                   [--config FILE] [KEY=VALUE ...]

Method (NumPy only, seeded, reproducible):

1. Random geometries at default settings: the tool anywhere over the workspace at a height in
   ``tool.height_range_m``, any yaw; the tag anywhere in the workspace's lowest 15 cm with a
   dipole uniform on the sphere; 0-4 blocker crossings (1 dB each). Link SNR from level 1.
2. Level 2 on each: per-hop channels with multipath taps and thermal noise, the hop rules, the
   Array-API estimator. Only valid measurements count (the robot discards the rest).
3. Level 2's one loosely known parameter, the multipath strength (``rf.multipath_rel_amp``,
   log-uniform over [hi/100, hi]), is tuned by bisection on hi (common random numbers) so the
   level-2 p90 |round-trip error| equals δ; everything else stays at its configured value.
4. Level 1's mixture (Gaussian core σ, outlier rate r, uniform outliers ±hw) is fitted to the
   level-2 errors by matching log-quantiles p25..p99, with p90 = δ imposed exactly
   (σ follows from r, hw in closed form).

Copy the printed ``rf.*`` values into ``RFConfig``'s defaults (a test holds them equal).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
from pathlib import Path

import numpy as np
from scipy.optimize import minimize
from scipy.special import erf, erfinv

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from rfusion_jax.common import artifact_meta, atomic_write  # noqa: E402
from rfusion_jax.config import load_config  # noqa: E402
from rfusion_jax.geometry import antenna_positions, tool_axis, workspace_bounds  # noqa: E402
from rfusion_jax.radio import hopping  # noqa: E402
from rfusion_jax.sensors import rf  # noqa: E402

QS = (0.25, 0.5, 0.75, 0.9, 0.95, 0.975, 0.99)
TAG_LAYER_M = 0.15
MAX_BLOCKER_LEGS = 4
VANTAGE_HALF_M = (0.2, 0.3)
AMP_RATIO = 100.0  # taps log-uniform over two decades: weak reflections common, strong rare
CHUNK = 20_000


def sample_geometry(rng: np.random.Generator, n: int, cfg) -> dict:
    lo, hi = workspace_bounds(cfg.world)
    lo, hi = lo.astype(np.float64), hi.astype(np.float64)
    tag = rng.uniform(lo, hi, (n, 3))
    tag[:, 2] = lo[2] + rng.uniform(0.0, TAG_LAYER_M, n)
    axis = rng.standard_normal((n, 3))
    axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
    # vantage points over the tag's neighbourhood (the action grid spans 40 x 60 cm)
    tool = tag + rng.uniform(-1.0, 1.0, (n, 3)) * np.array(VANTAGE_HALF_M + (0.0,))
    tool[:, 2] = lo[2] + rng.uniform(*cfg.tool.height_range_m, n)
    n_blk = rng.integers(0, MAX_BLOCKER_LEGS + 1, n)
    # the orientation module (§4.3): rotate in steps until SNR ≥ threshold, at most max times
    yaw0 = rng.uniform(-math.pi, math.pi, n)
    step = math.radians(cfg.env.rotation_step_deg)
    snr = np.full(n, -np.inf)
    yaw = yaw0.copy()
    for k in range(cfg.env.max_rotations + 1):
        y = yaw0 + k * step
        tx, rx = antenna_positions(tool, y, cfg.tool)
        s = rf.snr_db(tag, axis, tx, rx, tool_axis(y, cfg.tool.antenna_axis), n_blk, cfg.rf)
        take = snr < cfg.rf.snr_threshold_db
        snr, yaw = np.where(take, s, snr), np.where(take, y, yaw)
    tx, rx = antenna_positions(tool, yaw, cfg.tool)
    return {
        "true_m": rf.round_trip_m(tag, tx, rx),
        "snr_db": snr,
        "los_loss_db": cfg.rf.occlusion_db_per_obj * n_blk,
        "standoff_m": np.linalg.norm(tag - tool, axis=-1),
    }


def level2_errors(geo: dict, draws: list, rf_cfg) -> tuple:
    """Signed errors of the valid level-2 measurements, their SNR, and the valid fraction."""
    errs, snrs, n_valid = [], [], 0
    for i, d in enumerate(draws):
        sl = slice(i * CHUNK, (i + 1) * CHUNK)
        est, snr_m, valid, _ = hopping.measure_channels(
            geo["true_m"][sl], geo["snr_db"][sl], d, rf_cfg, geo["los_loss_db"][sl]
        )
        errs.append((est - geo["true_m"][sl])[valid])
        snrs.append(snr_m[valid])
        n_valid += int(valid.sum())
    return np.concatenate(errs), np.concatenate(snrs), n_valid / len(geo["true_m"])


def with_amp(rf_cfg, hi: float):
    return dataclasses.replace(rf_cfg, multipath_rel_amp=(hi / AMP_RATIO, hi))


def tune_multipath(geo: dict, draws: list, rf_cfg, delta_m: float, iters: int) -> float:
    """Bisection on log(hi) so that the level-2 p90 |error| equals δ."""
    lo, hi = math.log(1e-3), math.log(1.0)
    for _ in range(iters):
        mid = 0.5 * (lo + hi)
        err, _, _ = level2_errors(geo, draws, with_amp(rf_cfg, math.exp(mid)))
        p90 = float(np.quantile(np.abs(err), 0.9))
        print(f"  multipath hi = {math.exp(mid):.4f}: level-2 p90 = {100 * p90:.2f} cm")
        lo, hi = (mid, hi) if p90 < delta_m else (lo, mid)
    return math.exp(0.5 * (lo + hi))


def mixture_sigma(rate: float, hw: float, delta_m: float) -> float:
    """Core σ that puts the mixture's p90 at δ (nan if impossible)."""
    y = (0.9 - rate * min(delta_m / hw, 1.0)) / (1.0 - rate)
    return float(delta_m / (math.sqrt(2.0) * erfinv(y))) if 0.0 < y < 1.0 else float("nan")


def mixture_quantiles(sigma: float, rate: float, hw: float, qs=QS) -> np.ndarray:
    x = np.linspace(0.0, max(hw, 8.0 * sigma) * 1.001, 40_001)
    cdf = (1.0 - rate) * erf(x / (sigma * math.sqrt(2.0))) + rate * np.minimum(x / hw, 1.0)
    return np.interp(qs, cdf, x)


def fit_level1(abs_err: np.ndarray, delta_m: float) -> tuple:
    target = np.log(np.quantile(abs_err, QS))

    def loss(p):
        rate, hw = float(p[0]), float(p[1])
        if not (0.0 <= rate < 0.6 and delta_m < hw < 5.0):
            return 1e9
        s = mixture_sigma(rate, hw, delta_m)
        if not s > 0:
            return 1e9
        return float(np.sum((np.log(mixture_quantiles(s, rate, hw)) - target) ** 2))

    grid = [(r, h) for r in np.linspace(0.0, 0.4, 21) for h in np.geomspace(0.05, 2.0, 21)]
    best = min(grid, key=loss)
    res = minimize(
        loss,
        np.array(best),
        method="Nelder-Mead",
        options={"xatol": 1e-5, "fatol": 1e-9, "maxiter": 400},
    )
    rate, hw = float(res.x[0]), float(res.x[1])
    return mixture_sigma(rate, hw, delta_m), rate, hw, float(res.fun)


def qdict(v: np.ndarray, qs=QS) -> dict:
    return {f"p{round(100 * q, 1):g}": round(float(x), 5) for q, x in zip(qs, v, strict=True)}


def snr_bins(abs_err: np.ndarray, snr: np.ndarray) -> dict:
    """Level-2 |error| p50/p90 by measured SNR: level 1 ignores this dependence (diagnostic)."""
    out = {}
    for lo, hi in ((3, 4), (4, 5), (5, 6), (6, 8), (8, 10), (10, 15), (15, 60)):
        m = (snr >= lo) & (snr < hi)
        if m.sum() >= 50:
            q50, q90 = np.quantile(abs_err[m], (0.5, 0.9))
            out[f"{lo}-{hi}"] = {
                "n": int(m.sum()),
                "p50_m": round(float(q50), 5),
                "p90_m": round(float(q90), 5),
            }
    return out


def aligned_snr_by_standoff(cfg) -> dict:
    out = {}
    for s in (0.3, 0.35, 0.4, 0.45, 0.5, 0.6):
        tool = np.array([0.55, 0.0, s])
        tx, rx = antenna_positions(tool, 0.0, cfg.tool)
        tag = np.array([0.55, 0.0, 0.0])
        snr = rf.snr_db(
            tag,
            tool_axis(0.0, cfg.tool.antenna_axis),
            tx,
            rx,
            tool_axis(0.0, cfg.tool.antenna_axis),
            0,
            cfg.rf,
        )
        out[f"{s:.2f}"] = round(float(snr), 2)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=200_000, help="random geometries")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--iters", type=int, default=14, help="bisection steps on the multipath")
    ap.add_argument("--out", default=str(rf.packaged_calibration_path()))
    ap.add_argument("--config", default=None)
    ap.add_argument("overrides", nargs="*", metavar="KEY=VALUE")
    args = ap.parse_args(argv)
    cfg = load_config(args.config, args.overrides)
    rfc, delta = cfg.rf, cfg.rf.delta_m
    n = (args.n // CHUNK) * CHUNK or CHUNK
    rng = np.random.default_rng(args.seed)
    geo = sample_geometry(rng, n, cfg)
    draws = [hopping.channel_draws_numpy(rng, (CHUNK,), rfc) for _ in range(n // CHUNK)]
    print(f"{n} geometries; tuning level-2 multipath so its p90 = {100 * delta:.1f} cm")
    amp_hi = float(f"{tune_multipath(geo, draws, rfc, delta, args.iters):.4g}")
    rfc2 = with_amp(rfc, amp_hi)
    err, snr, valid_frac = level2_errors(geo, draws, rfc2)
    abs_err = np.abs(err)
    sigma, rate, hw, fit_loss = fit_level1(abs_err, delta)
    sigma, rate, hw = (float(f"{v:.4g}") for v in (sigma, rate, hw))
    model_q = mixture_quantiles(sigma, rate, hw)
    data_q = np.quantile(abs_err, QS)
    doc = {
        "method": (
            "level 2 (per-hop channels: LOS + multipath taps + thermal noise, hop rules, "
            "Array-API estimator) over random geometries at default settings; "
            "multipath strength tuned by bisection so level-2 p90 = delta; level-1 "
            "mixture fitted by log-quantile matching with p90 = delta imposed"
        ),
        "family": "Gaussian core + uniform multipath outliers (mixture)",
        "delta_m": delta,
        "n_geometries": n,
        "n_valid": int(abs_err.size),
        "valid_fraction": round(valid_frac, 4),
        "seed": args.seed,
        "level1": {"noise_sigma_m": sigma, "outlier_rate": rate, "outlier_halfwidth_m": hw},
        "level1_quantiles_m": qdict(model_q),
        "level2": {
            "multipath_rel_amp": [float(f"{amp_hi / AMP_RATIO:.4g}"), amp_hi],
            "integration_gain_db": rfc.integration_gain_db,
            "multipath_taps": rfc.multipath_taps,
            "multipath_excess_m": list(rfc.multipath_excess_m),
            "hop_snr_jitter_db": rfc.hop_snr_jitter_db,
            "quantiles_m": qdict(data_q),
            "median_signed_error_m": round(float(np.median(err)), 5),
            "snr_db_quantiles": qdict(np.quantile(snr, (0.1, 0.5, 0.9)), (0.1, 0.5, 0.9)),
        },
        "level2_by_snr_db": snr_bins(abs_err, snr),
        "fit_log_quantile_sse": round(fit_loss, 6),
        "aligned_snr_db_by_standoff_m": aligned_snr_by_standoff(cfg),
        "meta": artifact_meta(cfg),
    }
    atomic_write(args.out, json.dumps(doc, indent=1) + "\n")
    print(f"level-2 |error| quantiles (cm): {np.round(100 * data_q, 2)} (valid {valid_frac:.1%})")
    print(f"level-1 fit       quantiles (cm): {np.round(100 * model_q, 2)} at {QS}")
    print(
        f"rf.noise_sigma_m={sigma} rf.outlier_rate={rate} rf.outlier_halfwidth_m={hw} "
        f"rf.multipath_rel_amp=[{amp_hi / AMP_RATIO:.4g}, {amp_hi}]"
    )
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""The online ranging-noise estimate (``fusion.noise``), the stop rule on it and its features.

NumPy throughout (one small JAX parity check). Hand-made residual sets of known spread are
what a fit leaves: Gaussian errors of σ minus their least-squares fit on a random 3-column
Jacobian (n − 3 degrees of freedom), outliers (a fixed share at ±6 cm) left out of that fit
as a robust fit leaves them. Tolerances are pooled over 300 sets per (σ, n), n = 6..13.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import rfusion_jax.fusion as F
from rfusion_jax.config import load_config
from rfusion_jax.geometry import workspace_bounds
from tests.test_fusion_support import random_tool_poses, range_noise, round_trip, vantage

CFG = load_config()
CFG_ON = load_config(overrides=["fusion.stop_sigma=online"])
# a calibration without outliers (Gaussian consistency constants), and no prior: the data alone
GAUSS_RF = dataclasses.replace(CFG.rf, outlier_rate=0.0, calibration_file="")
DATA_ONLY = dataclasses.replace(CFG.fusion, noise_prior_ranges=0.0)
SIGMAS_M = (0.01, 0.02, 0.04)
NS = range(6, 14)
N_SETS = 300
OUTLIER_M = 0.06
LO, HI = workspace_bounds(CFG.world)
T = 13


def residual_sets(seed: int, sigma_m: float, n: int, outlier_frac: float = 0.0) -> np.ndarray:
    """(N_SETS, n) float32 residuals of a 3-parameter fit (module doc); the first
    round(outlier_frac · n) ranges of each set are outliers at ±6 cm, not fitted."""
    rng = np.random.default_rng(seed)
    n_out = int(round(outlier_frac * n))
    jac = rng.normal(size=(N_SETS, n, 3))
    err = rng.normal(0.0, sigma_m, (N_SETS, n))
    fit = np.arange(n) >= n_out
    jf, ef = jac[:, fit], err[:, fit]
    delta = np.linalg.solve(jf.transpose(0, 2, 1) @ jf, (jf.transpose(0, 2, 1) @ ef[..., None]))
    err[:, ~fit] = OUTLIER_M * np.where(np.arange(n_out) % 2 == 0, 1.0, -1.0)
    return (err - (jac @ delta)[..., 0]).astype(np.float32)


def ratios(sigma_m: float, outlier_frac: float = 0.0, rf=GAUSS_RF) -> np.ndarray:
    """σ̂ / σ over all sets of every n (data only)."""
    out = []
    for n in NS:
        r = residual_sets(1000 * n + int(1e4 * sigma_m), sigma_m, n, outlier_frac)
        out.append(F.estimate_noise(r, np.ones(r.shape, bool), rf, DATA_ONLY).sigma_m / sigma_m)
    return np.concatenate(out)


@pytest.mark.parametrize("sigma_m", SIGMAS_M)
def test_gaussian_sets_give_their_spread(sigma_m):
    """Variance-unbiased within ±10 % pooled (the n − 3 correction: without it the mean
    square would be ≈ 0.6 at n = 6), ±20 % at each n; the median of σ̂ lies just below σ, as
    a χ-distributed estimate with 3-10 degrees of freedom does."""
    rat = ratios(sigma_m)
    assert 0.9 <= np.mean(rat**2) <= 1.1, np.mean(rat**2)
    assert 0.85 <= np.median(rat) <= 1.02, np.median(rat)
    for i, _ in enumerate(NS):
        assert 0.8 <= np.mean(rat[i * N_SETS : (i + 1) * N_SETS] ** 2) <= 1.2, i


def test_outliers_leave_it_unmoved():
    """20 % of the ranges at ±6 cm: at σ 1 cm (6σ) the median σ̂ moves ≤ 10 %, at 2 cm (3σ,
    where a contaminated median start cannot always tell them) ≤ 20 %; at 4 cm they lie at
    1.5σ, inside the core, and move it no more than they widen the set (RMS ×1.12, ≤ 25 %).
    A plain RMS over n − 3 reads the 1 cm sets as > 2× their σ."""
    for sigma_m, tol in zip(SIGMAS_M, (0.10, 0.20, 0.25), strict=True):
        clean, dirty = np.median(ratios(sigma_m)), np.median(ratios(sigma_m, 0.2))
        assert abs(dirty / clean - 1.0) <= tol, (sigma_m, clean, dirty)
    r = residual_sets(5, 0.01, 10, 0.2)
    assert np.median(np.sqrt(np.sum(r**2, -1) / 7) / 0.01) > 2.0


def test_scale_equivariant_and_calibrated_constants():
    r = residual_sets(3, 0.01, 9)
    a = F.estimate_noise(r, np.ones(r.shape, bool), GAUSS_RF, DATA_ONLY)
    b = F.estimate_noise(4 * r, np.ones(r.shape, bool), GAUSS_RF, DATA_ONLY)
    np.testing.assert_allclose(b.sigma_m, 4 * a.sigma_m, rtol=1e-5)
    np.testing.assert_array_equal(a.dof, b.dof)
    _, q, kappa = F.noise_constants(GAUSS_RF)  # the Gaussian's: median |z|, E[z² | |z| ≤ 2.5]
    assert abs(q - 0.6745) < 1e-3 and abs(kappa - 0.9113) < 1e-3
    _, q_mix, _ = F.noise_constants(CFG.rf)  # the calibrated mixture's median is wider
    assert q_mix > q + 0.1


def test_the_calibrated_world_reads_as_the_calibration():
    """Through locate's own residuals (random vantage points, the calibrated mixture: core
    1.26 cm + 21 % uniform ±6.4 cm): median σ̂ within 15 % of σ_cal; a world with twice the
    core reads ≥ 1.25 σ_cal (the robust fit hides part of a wider core in its rejections)."""
    cfg = dataclasses.replace(CFG, fusion=DATA_ONLY)
    ws = F.workspace_starts(CFG.world)
    for scale, lo, hi in ((1.0, 0.85, 1.15), (2.0, 1.25, 2.2)):
        rf = dataclasses.replace(CFG.rf, noise_sigma_m=scale * CFG.rf.noise_sigma_m)
        rng, rat = np.random.default_rng(11), []
        for i in range(150):
            n = 6 + i % 8
            tag = np.array([0.5, 0.0, 0.05], np.float32) + rng.uniform(-0.1, 0.1, 3)
            pos, yaw = random_tool_poses(rng, n, CFG)
            _, _, tx, rx = vantage(pos, yaw, CFG)
            d = round_trip(tag.astype(np.float32), tx, rx) + range_noise(rng, n, rf)
            e = F.locate(tx, rx, d.astype(np.float32), np.ones(n, bool), ws,
                         np.ones(len(ws), bool), cfg)  # fmt: skip
            if float(e.noise_dof) > 0:
                rat.append(float(e.noise_sigma_m) / CFG.rf.noise_sigma_m)
        assert len(rat) > 100 and lo <= np.median(rat) <= hi, (scale, np.median(rat))


def test_prior_shrinks_few_ranges_to_the_calibration():
    """≤ 3 ranges kept: σ̂ is σ_cal exactly (ν = 0), however wide they are; 4: the prior of
    n₀ = fusion.noise_prior_ranges degrees of freedom and one of data,
    σ̂² = (n₀ σ_cal² + Σr²/κ) / (n₀ + 1); the data's share grows with ν."""
    sigma_cal, _, kappa = F.noise_constants(CFG.rf)
    n0 = float(CFG.fusion.noise_prior_ranges)
    for n in (1, 2, 3):
        e = F.estimate_noise(np.full(n, 0.2, np.float32), np.ones(n, bool), CFG.rf, CFG.fusion)
        assert float(e.sigma_m) == np.float32(sigma_cal) and float(e.dof) == 0.0
    r = np.array([0.02, -0.025, 0.03, -0.022], np.float32)  # all within 2.5 s₀: all kept
    e = F.estimate_noise(r, np.ones(4, bool), CFG.rf, CFG.fusion)
    want = np.sqrt((n0 * sigma_cal**2 + np.sum(r.astype(np.float64) ** 2) / kappa) / (n0 + 1))
    assert float(e.dof) == 1.0 and abs(float(e.sigma_m) - want) < 1e-6 * want
    data = float(F.estimate_noise(r, np.ones(4, bool), CFG.rf, DATA_ONLY).sigma_m)
    assert sigma_cal < float(e.sigma_m) < data
    # more ranges of the same spread: closer to the data's own σ
    r9 = residual_sets(2, 0.03, 9)[:50]
    e9 = F.estimate_noise(r9, np.ones(r9.shape, bool), CFG.rf, CFG.fusion)
    d9 = F.estimate_noise(r9, np.ones(r9.shape, bool), CFG.rf, DATA_ONLY)
    w = e9.dof / (n0 + e9.dof)
    np.testing.assert_allclose(e9.sigma_m**2, (1 - w) * sigma_cal**2 + w * d9.sigma_m**2, rtol=1e-4)
    # invalid ranges are not read
    m = np.array([True, True, True, True, False])
    e5 = F.estimate_noise(np.append(r, 9.0), m, CFG.rf, CFG.fusion)
    assert float(e5.sigma_m) == float(e.sigma_m) and float(e5.dof) == 1.0


def test_numpy_and_jax_agree():
    jnp = pytest.importorskip("jax.numpy")
    r = np.concatenate([residual_sets(4, 0.02, 13, 0.2), residual_sets(6, 0.01, 13)])
    valid = np.random.default_rng(0).random(r.shape) < 0.8
    a = F.estimate_noise(r, valid, CFG.rf, CFG.fusion)
    b = F.estimate_noise(jnp.asarray(r), jnp.asarray(valid), CFG.rf, CFG.fusion)
    np.testing.assert_array_equal(np.asarray(b.dof), a.dof)
    np.testing.assert_allclose(np.asarray(b.sigma_m), a.sigma_m, rtol=1e-6)
    fa = F.noise_feature(F.NoiseEstimate(a.sigma_m[0], a.dof[0]), T, CFG.rf)
    fb = F.noise_feature(F.NoiseEstimate(b.sigma_m[0], b.dof[0]), T, CFG.rf)
    np.testing.assert_allclose(np.asarray(fb), fa, rtol=1e-6)


def _first_stop(cfg, tx, rx, d) -> tuple[int, list]:
    """The vantage point (1-based) the stop rule fires at over a T-long episode (T + 1:
    never), and every prefix's estimate."""
    hist, ok, ests = np.zeros((T, 3), np.float32), np.zeros(T, bool), []
    for n in range(1, T + 1):
        m = np.arange(T) < n
        prev = (hist[n - 2], ok[n - 2]) if n > 1 else (None, None)
        e = F.locate_rf(tx, rx, d, m, cfg, *prev)
        hist[n - 1], ok[n - 1] = e.pos_m, e.ok
        ests.append(e)
        nd = F.count_distinct((tx + rx) / 2, m, cfg.fusion.stop_same_point_m)
        if F.stop_rule(hist, ok, n, nd, cfg, n, e.sigma_m):
            return n, ests
    return T + 1, ests


def test_online_stop_rule_reads_a_noisier_world_and_stops_later():
    """The calibrated mixture with a 2.5× core, vantage points within 30 × 30 × 10 cm (where
    the σ gate binds), 16 episodes: the same estimates; a larger predicted σ at ≥ 2/3 of the
    determined prefixes with ν > 0 (σ̂ from 1-10 degrees of freedom, shrunk toward the
    calibration, scatters: not at all of them); later stops on average, earlier in few."""
    rf = dataclasses.replace(CFG.rf, noise_sigma_m=2.5 * CFG.rf.noise_sigma_m)
    rng, stops, ratio = np.random.default_rng(7), [], []
    for _ in range(16):
        tag = np.array([rng.uniform(LO[0] + 0.15, HI[0] - 0.15),
                        rng.uniform(LO[1] + 0.15, HI[1] - 0.15), 0.04], np.float32)  # fmt: skip
        pos, yaw = random_tool_poses(rng, T, CFG, span=(0.3, 0.3, 0.1))
        _, _, tx, rx = vantage(pos, yaw, CFG)
        d = (round_trip(tag, tx, rx) + range_noise(rng, T, rf)).astype(np.float32)
        a, ea = _first_stop(CFG, tx, rx, d)
        b, eb = _first_stop(CFG_ON, tx, rx, d)
        stops.append((a, b))
        for x, y in zip(ea, eb, strict=False):
            np.testing.assert_array_equal(x.pos_m, y.pos_m)  # the estimate is not touched
            if bool(x.ok) and float(y.noise_dof) > 0:
                ratio.append(float(y.sigma_m) / float(x.sigma_m))
    cal, onl = np.array(stops).T
    assert len(ratio) >= 40 and np.mean(np.array(ratio) > 1) >= 2 / 3, ratio
    assert np.median(ratio) >= 1.15, np.median(ratio)
    assert np.mean(onl) >= np.mean(cal) + 0.5 and np.sum(onl < cal) <= 4, stops


def _fixed_case():
    c = (LO + HI) / 2
    gx, gy = np.meshgrid([-0.25, 0.0, 0.25], [-0.3, 0.3], indexing="ij")
    pos = np.stack([c[0] + gx.ravel(), c[1] + gy.ravel(), np.full(6, 0.5)], -1)
    _, _, tx, rx = vantage(pos.astype(np.float32), np.linspace(-1, 1, 6, dtype=np.float32), CFG)
    tag = np.array([c[0] + 0.05, c[1] - 0.08, 0.04], np.float32)
    noise = 0.0126 * np.array([0.3, -1.1, 0.8, 0.1, -0.5, 1.4], np.float32)
    return tx, rx, round_trip(tag, tx, rx) + noise


def test_calibrated_stop_sigma_is_unchanged():
    """fusion.stop_sigma=calibrated (the default): the predicted σ of a fixed case is the one
    the code gave before the online estimate existed (recorded bit for bit) and
    rf.noise_sigma_m · sqrt(trace((JᵀJ)⁻¹)) of its inliers; online changes σ only."""
    tx, rx, d = _fixed_case()
    e = F.locate_rf(tx, rx, d, np.ones(6, bool), CFG)
    assert e.sigma_m.dtype == np.float32 and float(e.sigma_m) == float.fromhex("0x1.562464p-7")
    assert [float(x) for x in e.pos_m] == [
        float.fromhex(h) for h in ("0x1.303f4ap-1", "-0x1.476944p-4", "0x1.37c1acp-5")
    ]
    jac = F.features.round_trip_jacobian(e.pos_m, tx, rx)
    assert float(F.predicted_sigma(jac, e.inliers, CFG.rf)) == float(e.sigma_m)
    assert float(F.fit_sigma(e.pos_m, tx, rx, d, np.ones(6, bool), CFG)) == float(e.sigma_m)
    o = F.locate_rf(tx, rx, d, np.ones(6, bool), CFG_ON)
    np.testing.assert_array_equal(o.pos_m, e.pos_m)
    ratio = float(o.sigma_m) / float(e.sigma_m)
    assert ratio != 1.0
    assert abs(ratio - float(o.noise_sigma_m) / CFG.rf.noise_sigma_m) < 1e-5
    fs = F.fit_sigma(o.pos_m, tx, rx, d, np.ones(6, bool), CFG_ON)
    assert abs(float(fs) - float(o.sigma_m)) < 1e-6


def test_noise_features_extend_the_layout():
    cfg_n = load_config(overrides=["env.noise_features=true"])
    assert F.feature_layout(cfg_n) == F.feature_layout(CFG) + (("noise", 2),)
    assert F.layout_version(cfg_n) == F.layout_version(CFG) + 8 == 9
    assert F.feature_size(cfg_n) == F.feature_size(CFG) + 2
    tx, rx, d = _fixed_case()
    tx, rx, d = (np.concatenate([a, a[:4] + 0.1]) for a in (tx, rx, d))  # T = 10
    valid = np.arange(10) < 6
    est = F.locate_rf(tx, rx, d, valid, CFG)
    st = F.init_fusion(CFG, np)
    cl = F.cluster_candidates(st, CFG, np.linspace(0.1, 0.9, 4, dtype=np.float32))
    args = (np.array([0.5, 0.0, 0.5], np.float32), np.float32(0.3), (tx + rx) / 2, d, valid,
            d[5], True, np.int32(6))  # fmt: skip
    base = F.encode_features(st, cl, est, *args, CFG)
    vec = F.encode_features(st, cl, est, *args, cfg_n)
    np.testing.assert_array_equal(vec[:-2], base)
    want = [np.log2(float(est.noise_sigma_m) / CFG.rf.noise_sigma_m), float(est.noise_dof) / 10]
    assert float(est.noise_dof) == 3.0  # 6 ranges, all kept
    np.testing.assert_allclose(vec[-2:], want, rtol=1e-5, atol=1e-6)

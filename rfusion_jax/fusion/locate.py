"""Robust localization over the spheroid ranges (§4.3) and the stopping rule (§8.2).

``locate`` is a multi-start Levenberg–Marquardt IRLS: each start runs ``fusion.irls_iters``
damped Gauss–Newton steps on r_i(p) = |p − tx_i| + |p − rx_i| − d_i with Huber weights
(scale ``fusion.huber_m``); in the second half of the iterations residuals beyond
``fusion.outlier_m`` are rejected outright (weight 0, constant cost: a truncated Huber). A step
is kept only if it lowers the cost (LM damping adapts), iterates stay inside a box (the
workspace, or the candidates' box), and the start with the lowest truncated cost wins. Fixed
iteration counts, fixed shapes; ``ok`` says whether the estimate is determined (≥ 3 inlying
ranges from ≥ 3 distinct vantage points and a well-conditioned normal matrix). Outputs are
always finite. Every estimate carries the online ranging-noise estimate of its own residuals
(``fusion.noise``); with ``fusion.stop_sigma=online`` its predicted σ (the stop rule's) is
built on that σ̂ instead of the calibration's ``rf.noise_sigma_m``.

``locate_fused`` is the RF-visual version: starts at the cluster centers (and the previous
estimate), box = the candidates' bounding box, then the height is limited to the candidate
columns around the estimate (the tag lies between the table and the observed surface).
``locate_rf`` is RF alone (the RL-no-vision ablation): the same starts without the clusters.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np

from rfusion_jax.config import Config, RFConfig, WorldConfig
from rfusion_jax.fusion._util import (
    det3,
    f32,
    fori,
    norm,
    norm_xyz,
    solve3,
    trace_adj3,
    xyz,
)
from rfusion_jax.fusion.cloud import (
    FusionState,
    candidate_bounds,
    candidates,
    fusion_spec,
    voxel_index,
)
from rfusion_jax.fusion.clusters import Clusters
from rfusion_jax.fusion.noise import NoiseEstimate, estimate_noise
from rfusion_jax.geometry import workspace_bounds
from rfusion_jax.xp import xp_of

_BIG = 1e9
SIGMA_UNDEFINED_M = 1e3  # predicted_sigma where the geometry does not determine the fit


class Estimate(NamedTuple):
    pos_m: Any  # (3,) estimate (m), always finite
    ok: Any  # () bool: determined (see module doc)
    residuals_m: Any  # (T,) signed range residuals at pos_m (0 for invalid)
    inliers: Any  # (T,) bool: valid and |residual| ≤ outlier_m
    cost: Any  # () truncated-Huber cost at pos_m
    rms_m: Any  # () RMS of inlier residuals (m)
    sigma_m: Any  # () predicted 3D std (m) of pos_m from its inliers' geometry (predicted_sigma)
    noise_sigma_m: Any  # () online ranging σ̂ (m) from the valid ranges' residuals (fusion.noise)
    noise_dof: Any  # () residual degrees of freedom behind noise_sigma_m (0: the calibration)


def _weighted_normal(xp: Any, jac: tuple, w: Any) -> tuple[Any, Any]:
    """JᵀWJ (..., 3, 3) from its 6 distinct sums over the ranges (exactly symmetric) and WJ
    as (x, y, z); ``jac`` (x, y, z) and ``w`` each (..., T)."""
    wj = tuple(jk * w for jk in jac)
    hs = {(k, m): xp.sum(wj[k] * jac[m], -1) for k in range(3) for m in range(k, 3)}
    rows = [xp.stack([hs[min(k, m), max(k, m)] for m in range(3)], -1) for k in range(3)]
    return xp.stack(rows, -2), wj


def _normal_matrix(xp: Any, jac: Any, inliers: Any) -> tuple[Any, Any, Any]:
    """JᵀJ (3, 3) over the inlying rows of ``jac`` (T, 3), the inlier count, and whether the
    matrix is well-conditioned (the test :func:`locate`'s ``ok`` and the predicted σ share)."""
    w = xp.astype(xp.asarray(inliers, dtype=xp.bool), xp.float32)
    h, _ = _weighted_normal(xp, xyz(f32(xp, jac)), w)
    well = xp.abs(det3(xp, h)) > 1e-6 * xp.maximum(xp.sum(xp.abs(h)), 1e-12) ** 3 / 27.0
    return h, xp.sum(w), well


def _sigma_of(xp: Any, h: Any, n_in: Any, well: Any, rf_cfg: RFConfig, sigma0_m: Any = None) -> Any:
    det = det3(xp, h)
    ok_geom = well & (n_in >= 3)
    var = trace_adj3(xp, h) / xp.where(ok_geom, det, xp.ones_like(det))
    ok = ok_geom & xp.isfinite(var) & (var > 0)
    s0 = float(rf_cfg.noise_sigma_m) if sigma0_m is None else f32(xp, sigma0_m)
    sig = s0 * xp.sqrt(xp.where(ok, var, xp.ones_like(var)))
    return xp.where(ok, sig, xp.asarray(SIGMA_UNDEFINED_M, dtype=xp.float32))


def _stop_sigma0(noise: NoiseEstimate, cfg: Config) -> Any:
    """The σ the stop rule's predicted σ is built on: None (``rf.noise_sigma_m``, the
    calibration) or, with ``fusion.stop_sigma=online``, the online estimate σ̂."""
    return noise.sigma_m if cfg.fusion.stop_sigma == "online" else None


def predicted_sigma(jac: Any, inliers: Any, rf_cfg: RFConfig, sigma0_m: Any = None) -> Any:
    """Predicted 3D standard deviation () m of a range fit: σ·sqrt(trace((JᵀJ)⁻¹)) over the
    inlying rows of the Jacobian ``jac`` (T, 3) (∂ round trip / ∂ position), σ = the noise
    core ``rf.noise_sigma_m`` (or ``sigma0_m`` () m, given: the online estimate). It is the
    geometric dilution of precision of the vantage points actually used (the stop rule's
    ``fusion.stop_max_sigma_m`` gate); ``SIGMA_UNDEFINED_M`` (finite, like every output here)
    with < 3 inliers or a singular geometry."""
    xp = xp_of(jac, inliers)
    return _sigma_of(xp, *_normal_matrix(xp, jac, inliers), rf_cfg, sigma0_m)


def fit_sigma(pos_m: Any, tx_m: Any, rx_m: Any, range_m: Any, valid: Any, cfg: Config) -> Any:
    """:func:`predicted_sigma` of an estimate ``pos_m`` (3,) from its ranges (T,) (inliers:
    valid and |residual| ≤ ``fusion.outlier_m``, as :func:`locate` counts them), on the σ
    ``fusion.stop_sigma`` names (online: σ̂ of the valid ranges' residuals at ``pos_m``)."""
    xp = xp_of(pos_m, tx_m, rx_m, range_m, valid)
    p = f32(xp, pos_m)
    r, jac = _residuals(xp, p[None, :], f32(xp, tx_m), f32(xp, rx_m), f32(xp, range_m))
    v = xp.asarray(valid, dtype=xp.bool)
    inl = v & (xp.abs(r[0]) <= float(cfg.fusion.outlier_m))
    s0 = None
    if cfg.fusion.stop_sigma == "online":
        s0 = estimate_noise(r[0], v, cfg.rf, cfg.fusion).sigma_m
    return predicted_sigma(jac[0], inl, cfg.rf, s0)


def _residuals_xyz(xp: Any, p: tuple, tx: tuple, rx: tuple, d: Any) -> tuple[Any, tuple]:
    """:func:`_residuals` on coordinate arrays: p (x, y, z) each (S,), tx and rx each (T,)
    per coordinate → r (S, T), J as (x, y, z) each (S, T). The IRLS loop runs on these (2x
    faster per iteration under XLA on a CPU than on (S, T, 3) rows)."""
    a = [p[k][:, None] - tx[k][None, :] for k in range(3)]
    b = [p[k][:, None] - rx[k][None, :] for k in range(3)]
    na, nb = norm_xyz(xp, a), norm_xyz(xp, b)
    return na + nb - d[None, :], tuple(a[k] / na + b[k] / nb for k in range(3))


def _residuals(xp: Any, p: Any, tx: Any, rx: Any, d: Any) -> tuple[Any, Any]:
    """p (S, 3); tx, rx (T, 3); d (T,) → r (S, T), J (S, T, 3)."""
    r, jac = _residuals_xyz(xp, xyz(p), xyz(tx), xyz(rx), d)
    return r, xp.stack(jac, axis=-1)


def _huber(xp: Any, r: Any, c: float) -> Any:
    ar = xp.abs(r)
    return xp.where(ar <= c, 0.5 * r * r, c * (ar - 0.5 * c))


def _cost(xp: Any, r: Any, w_valid: Any, c: float, trunc: Any) -> Any:
    """Huber cost (S,), truncated at ``trunc`` (a scalar; _BIG = untruncated)."""
    rr = xp.clip(r, -trunc, trunc)
    return xp.sum(_huber(xp, rr, c) * w_valid[None, :], axis=-1)


def count_distinct(points_m: Any, mask: Any, eps_m: float) -> Any:
    """Number of distinct points among masked rows of (T, 3) (closer than eps_m = same)."""
    xp = xp_of(points_m, mask)
    p = f32(xp, points_m)
    m = xp.asarray(mask, dtype=xp.bool)
    t = p.shape[0]
    d = norm(xp, p[:, None, :] - p[None, :, :])
    earlier = xp.arange(t)[None, :] < xp.arange(t)[:, None]  # [i, j]: j < i
    dup = xp.any(earlier & m[None, :] & (d < eps_m), axis=-1)
    return xp.sum(xp.astype(m & ~dup, xp.int32))


def workspace_starts(world_cfg: WorldConfig) -> np.ndarray:
    """(9, 3) static starts: a 3 × 3 grid over the workspace, 5 cm above the table."""
    lo, hi = workspace_bounds(world_cfg)
    xs = np.linspace(lo[0], hi[0], 5)[1:4]
    ys = np.linspace(lo[1], hi[1], 5)[1:4]
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    z = np.full(gx.size, lo[2] + 0.05)
    return np.stack([gx.ravel(), gy.ravel(), z], -1).astype(np.float32)


def locate(
    tx_m: Any,
    rx_m: Any,
    range_m: Any,
    valid: Any,
    starts_m: Any,
    start_mask: Any,
    cfg: Config,
    box_lo_m: Any = None,
    box_hi_m: Any = None,
    n_iters: int | None = None,
    cand_mask: Any = None,
) -> Estimate:
    """Robust multi-start trilateration on the tx/rx spheroids.

    tx_m, rx_m (T, 3); range_m (T,) round trips (m); valid (T,) bool; starts_m (S, 3);
    start_mask (S,) bool; box (3,) each (default: the workspace ± 5 cm). ``cand_mask`` (V,)
    (optional, the fusion candidates): a start that ends outside every candidate voxel pays
    the cost of one rejected range when the starts are compared.
    """
    xp = xp_of(tx_m, rx_m, range_m, valid, starts_m, start_mask)
    fc = cfg.fusion
    n_iters = int(fc.irls_iters if n_iters is None else n_iters)
    c, rej = float(fc.huber_m), float(fc.outlier_m)
    tx, rx = f32(xp, tx_m), f32(xp, rx_m)
    d = f32(xp, range_m)
    vm = (
        xp.asarray(valid, dtype=xp.bool)
        & xp.isfinite(d)
        & xp.all(xp.isfinite(tx), -1)
        & xp.all(xp.isfinite(rx), -1)
    )
    d = xp.where(vm, d, xp.zeros_like(d))
    tx = xp.where(vm[:, None], tx, xp.zeros_like(tx))
    rx = xp.where(vm[:, None], rx, xp.zeros_like(rx))
    wv = xp.astype(vm, xp.float32)
    wlo, whi = workspace_bounds(cfg.world)
    lo = f32(xp, wlo - 0.05) if box_lo_m is None else f32(xp, box_lo_m)
    hi = f32(xp, whi + 0.05) if box_hi_m is None else f32(xp, box_hi_m)
    smask = xp.asarray(start_mask, dtype=xp.bool)
    p0 = xp.clip(f32(xp, starts_m), lo, hi)
    p0 = xp.where(xp.isfinite(p0), p0, xp.broadcast_to((lo + hi) / 2, p0.shape))
    eye = f32(xp, np.eye(3))
    half = n_iters // 2

    txc, rxc = xyz(tx), xyz(rx)

    def body(i: Any, carry: Any) -> Any:
        # p: (x, y, z) each (S,); r (S, T) and jac (x, y, z) each (S, T): the residuals at p,
        # carried from the step that accepted p (one residual evaluation per iteration)
        p, r, jac, lam = carry
        late = i >= half
        trunc = xp.where(late, f32(xp, rej), f32(xp, _BIG))
        ar = xp.abs(r)
        w = xp.where(ar <= c, 1.0, c / xp.maximum(ar, 1e-12)) * wv[None, :]
        w = xp.where(ar <= trunc, w, 0.0)
        h, wj = _weighted_normal(xp, jac, w)  # JᵀWJ (S, 3, 3)
        g = xp.stack([xp.sum(wj[k] * r, -1) for k in range(3)], -1)  # JᵀWr (S, 3)
        diag = xp.stack([h[:, k, k] for k in range(3)], -1)
        a = h + (lam[:, None, None] * (diag[:, :, None] + 1e-6)) * eye[None, :, :]
        step, _ = solve3(xp, a, -g)
        pn = tuple(xp.clip(p[k] + step[:, k], lo[k], hi[k]) for k in range(3))
        rn, jn = _residuals_xyz(xp, pn, txc, rxc, d)
        fin = xp.isfinite(pn[0]) & xp.isfinite(pn[1]) & xp.isfinite(pn[2])
        better = (_cost(xp, rn, wv, c, trunc) <= _cost(xp, r, wv, c, trunc)) & fin
        p = tuple(xp.where(better, pn[k], p[k]) for k in range(3))
        r = xp.where(better[:, None], rn, r)
        jac = tuple(xp.where(better[:, None], jn[k], jac[k]) for k in range(3))
        lam = xp.clip(xp.where(better, lam * 0.3, lam * 10.0), 1e-6, 1e6)
        return p, r, jac, lam

    lam0 = xp.full((p0.shape[0],), 1e-2, dtype=xp.float32)
    p0c = xyz(p0)
    r0, j0 = _residuals_xyz(xp, p0c, txc, rxc, d)
    p, r, _, _ = fori(xp, n_iters, body, (p0c, r0, j0, lam0))  # r: the residuals at p
    p = xp.stack(p, axis=-1)
    cost = _cost(xp, r, wv, c, f32(xp, rej))
    if cand_mask is not None:
        vi, inside = voxel_index(p, cfg)
        in_cand = inside & xp.take(xp.asarray(cand_mask, dtype=xp.bool), vi)
        cost = cost + xp.where(in_cand, 0.0, c * (rej - 0.5 * c))
    cost = xp.where(smask, cost, f32(xp, _BIG))
    best = xp.argmin(cost)
    pos = xp.take(p, best, axis=0)
    res, jac = _residuals(xp, pos[None, :], tx, rx, d)
    res, jac = res[0] * wv, jac[0]
    inl = vm & (xp.abs(res) <= rej)
    wi = xp.astype(inl, xp.float32)
    h, n_in, cond_ok = _normal_matrix(xp, jac, inl)
    mid = (tx + rx) / 2
    n_pts = count_distinct(mid, inl, float(fc.stop_same_point_m))
    finite = xp.all(xp.isfinite(pos))
    fallback = xp.where(xp.any(smask), xp.take(p0, best, axis=0), (lo + hi) / 2)
    pos = xp.where(finite, pos, fallback)
    rms = xp.sqrt(xp.sum(res * res * wi) / xp.maximum(n_in, 1.0))
    ok = (n_in >= 3) & (n_pts >= 3) & cond_ok & finite & xp.any(smask)
    best_cost = xp.take(cost, best)
    res = xp.where(xp.isfinite(res), res, 0.0)
    noise = estimate_noise(res, vm, cfg.rf, fc)
    return Estimate(
        pos_m=pos,
        ok=ok,
        residuals_m=res,
        inliers=inl,
        cost=xp.where(xp.isfinite(best_cost), best_cost, _BIG),
        rms_m=xp.where(xp.isfinite(rms), rms, 0.0),
        sigma_m=_sigma_of(xp, h, n_in, cond_ok, cfg.rf, _stop_sigma0(noise, cfg)),
        noise_sigma_m=noise.sigma_m,
        noise_dof=noise.dof,
    )


def candidate_box(state: FusionState, cfg: Config) -> tuple[Any, Any, Any]:
    """Bounding box of the candidates, each side grown by half a voxel: (lo (3,), hi (3,),
    any ()). No candidates: the workspace box."""
    xp = xp_of(state.vis)
    s = fusion_spec(cfg)
    _, mask = candidates(state, cfg)
    wlo, whi = workspace_bounds(cfg.world)
    lo, hi, anyc = candidate_bounds(mask, cfg)
    lo, hi = lo - 0.5 * s.voxel_m, hi + 0.5 * s.voxel_m
    return xp.where(anyc, lo, f32(xp, wlo)), xp.where(anyc, hi, f32(xp, whi)), anyc


def column_height_range(pos_m: Any, mask: Any, cfg: Config, radius: int = 2) -> tuple[Any, Any]:
    """Lowest and highest candidate voxel (bottom, top in m) in the columns within ``radius``
    voxels of pos_m's column; (-inf-like, +inf-like) when there is none."""
    xp = xp_of(pos_m, mask)
    s = fusion_spec(cfg)
    nx, ny, nz = s.dims
    flat, _ = voxel_index(pos_m, cfg)
    ix, iy = flat // (ny * nz), (flat // nz) % ny
    offs = np.arange(-radius, radius + 1)
    ox, oy = np.meshgrid(offs, offs, indexing="ij")
    cx = ix + xp.asarray(ox.ravel(), dtype=xp.int32)
    cy = iy + xp.asarray(oy.ravel(), dtype=xp.int32)
    inside = (cx >= 0) & (cx < nx) & (cy >= 0) & (cy < ny)
    base = (xp.clip(cx, 0, nx - 1) * ny + xp.clip(cy, 0, ny - 1)) * nz
    idx = base[:, None] + xp.arange(nz, dtype=xp.int32)[None, :]
    m = xp.take(mask, idx.reshape(-1)).reshape(idx.shape) & inside[:, None]
    zc = f32(xp, s.lo[2] + (np.arange(nz) + 0.5) * s.voxel_m)
    zlo = xp.min(xp.where(m, zc[None, :], _BIG)) - 0.5 * s.voxel_m
    zhi = xp.max(xp.where(m, zc[None, :], -_BIG)) + 0.5 * s.voxel_m
    return zlo, zhi


def _with_starts(
    xp: Any, starts: Any, smask: Any, prev_m: Any, prev_ok: Any, world_cfg: WorldConfig
) -> tuple[Any, Any]:
    """``starts`` (S, 3) / ``smask`` (S,) followed by the previous estimate (when given) and
    the workspace starts: the multi-start set of both localizers."""
    starts, smask = f32(xp, starts), xp.asarray(smask, dtype=xp.bool)
    if prev_m is not None:
        pm = xp.asarray(True if prev_ok is None else prev_ok, dtype=xp.bool)
        starts = xp.concat([starts, f32(xp, prev_m)[None, :]], axis=0)
        smask = xp.concat([smask, pm[None]], axis=0)
    ws = f32(xp, workspace_starts(world_cfg))
    starts = xp.concat([starts, ws], axis=0)
    smask = xp.concat([smask, xp.ones((ws.shape[0],), dtype=xp.bool)], axis=0)
    return starts, smask


def locate_rf(
    tx_m: Any,
    rx_m: Any,
    range_m: Any,
    valid: Any,
    cfg: Config,
    prev_m: Any = None,
    prev_ok: Any = None,
) -> Estimate:
    """RF-only localization (the RL-no-vision ablation, ``env.rf_only``): trilateration over
    the workspace from the previous estimate and the workspace starts, no vision candidates."""
    xp = xp_of(tx_m, range_m)
    none = xp.zeros((0, 3), dtype=xp.float32)
    starts, smask = _with_starts(
        xp, none, xp.zeros((0,), dtype=xp.bool), prev_m, prev_ok, cfg.world
    )
    return locate(tx_m, rx_m, range_m, valid, starts, smask, cfg)


def locate_fused(
    tx_m: Any,
    rx_m: Any,
    range_m: Any,
    valid: Any,
    state: FusionState,
    clusters: Clusters,
    cfg: Config,
    prev_m: Any = None,
    prev_ok: Any = None,
) -> Estimate:
    """RF-visual localization: starts at the cluster centers (+ the previous estimate, + the
    workspace starts), kept inside the candidates' box, ending outside the candidates costs
    one rejected range, then the height is limited to the nearby candidate columns."""
    xp = xp_of(tx_m, range_m, state.vis, clusters.centers_m)
    lo, hi, anyc = candidate_box(state, cfg)
    starts, smask = _with_starts(xp, clusters.centers_m, clusters.mask, prev_m, prev_ok, cfg.world)
    _, mask = candidates(state, cfg)
    e1 = locate(tx_m, rx_m, range_m, valid, starts, smask, cfg, lo, hi, cand_mask=mask)
    zlo, zhi = column_height_range(e1.pos_m, mask, cfg)
    has = zlo < zhi
    lo2 = xp.where(has, xp.stack([lo[0], lo[1], xp.maximum(lo[2], zlo)]), lo)
    hi2 = xp.where(has, xp.stack([hi[0], hi[1], xp.minimum(hi[2], zhi)]), hi)
    hi2 = xp.maximum(hi2, lo2)
    n2 = max(2, int(cfg.fusion.irls_iters) // 2)
    e2 = locate(
        tx_m,
        rx_m,
        range_m,
        valid,
        e1.pos_m[None, :],
        xp.ones((1,), dtype=xp.bool),
        cfg,
        lo2,
        hi2,
        n_iters=n2,
    )
    return e2._replace(ok=e2.ok & e1.ok)


def stop_rule(
    est_hist_m: Any,
    est_ok: Any,
    n_steps: Any,
    n_distinct: Any,
    cfg: Config,
    n_valid: Any = None,
    sigma_m: Any = None,
) -> Any:
    """§8.2 stop rule (X, k×): the last k estimates are valid and pairwise within X, there
    are ≥ ``fusion.stop_min_points`` distinct vantage points and (given ``n_valid``, the valid
    ranges so far) ≥ ``fusion.stop_min_valid`` valid ranges, and (given ``sigma_m``, the latest
    estimate's :func:`predicted_sigma`, on the calibrated σ or, with
    ``fusion.stop_sigma=online``, on the online σ̂ of ``fusion.noise``: :func:`locate` builds
    it so) σ ≤ ``fusion.stop_max_sigma_m``.

    est_hist_m (T, 3) estimates per vantage point; est_ok (T,) bool; n_steps () entries filled
    (the latest is n_steps − 1); n_distinct () distinct vantage points so far. → () bool.
    X = ``fusion.stop_move_m``, k = ``fusion.stop_consecutive``: (1/4/6 cm) × (2/3) all fit.
    """
    xp = xp_of(est_hist_m, est_ok, n_steps, n_distinct)
    fc = cfg.fusion
    k = int(fc.stop_consecutive)
    e = f32(xp, est_hist_m)
    t = e.shape[0]
    idx = xp.asarray(n_steps, dtype=xp.int32) - 1 - xp.arange(k, dtype=xp.int32)
    ok_idx = (idx >= 0) & (idx < t)
    ci = xp.clip(idx, 0, t - 1)
    last = xp.take(e, ci, axis=0)
    ok = (
        ok_idx & xp.take(xp.asarray(est_ok, dtype=xp.bool), ci) & xp.all(xp.isfinite(last), axis=-1)
    )
    dd = norm(xp, last[:, None, :] - last[None, :, :])
    close = xp.all(dd <= float(fc.stop_move_m))
    fire = xp.all(ok) & close & (xp.asarray(n_distinct) >= int(fc.stop_min_points))
    if n_valid is not None and int(fc.stop_min_valid) > 0:
        fire = fire & (xp.asarray(n_valid) >= int(fc.stop_min_valid))
    if sigma_m is not None and float(fc.stop_max_sigma_m) > 0:
        fire = fire & (xp.asarray(sigma_m) <= float(fc.stop_max_sigma_m))
    return fire

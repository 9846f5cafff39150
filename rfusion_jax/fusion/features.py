"""RF-visual encoding (§4.1): RF-DOP, the candidates' bounding box, the displacement vector and
the rest of the state, as one flat, named, versioned feature vector.

Every export records ``layout_meta(cfg)``; a policy runs only on its own layout, or (in
``rfusion eval``) on one that extends it: layout 1 plus ``STOP_FEATURES``
(``env.stop_features``), then ``valid_map`` (``env.valid_features``), ``dop_map``
(``env.dop_features``) and ``noise`` (``env.noise_features``) at the end, the version
1 + 1 (stop) + 2 (valid) + 4 (dop) + 8 (noise). Scales are O(1): lengths are divided by
the workspace size (box), by 0.5 m (relative vectors), DOP sigmas enter as
log10(σ)/log10(cap).

RL-no-vision (``rf_only=True``): the same vector, visual entries (``VISUAL_FEATURES``) zeroed,
and the DOP center x_u / displacement taken from the range-only estimate instead of the
cluster centers C (docs/design.md, "Settled readings of the paper").
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from rfusion_jax.actions import action_offsets, clip_to_reach
from rfusion_jax.config import Config, EnvConfig, FusionConfig
from rfusion_jax.fusion._util import adj3, det3, f32, norm, trace_adj3
from rfusion_jax.fusion.cloud import FusionState, candidate_bounds, candidates
from rfusion_jax.fusion.clusters import Clusters
from rfusion_jax.fusion.locate import Estimate, _residuals
from rfusion_jax.fusion.noise import NoiseEstimate, noise_feature
from rfusion_jax.fusion.validity import valid_prob
from rfusion_jax.geometry import antenna_positions, workspace_bounds
from rfusion_jax.xp import xp_of

FEATURE_LAYOUT_VERSION = 1
FEATURE_LAYOUT: tuple[tuple[str, int], ...] = (
    ("rf_dop", 3),  # log10(σx, σy, σz) / log10(dop_cap); cap while undefined (Eq. 3-5)
    ("bbox", 3),  # ΔX, ΔY, ΔZ of the candidates / workspace size
    ("displacement", 3),  # (p_gripper − mean C) / 0.5 m (Eq. 6)
    ("tool_pos", 3),  # (tool position − workspace center) / (workspace size / 2)
    ("tool_yaw", 2),  # cos, sin of the tool yaw
    ("last_range", 2),  # last round trip d / 1 m (0 if invalid), its valid flag
    ("counts", 2),  # valid ranges / T, distinct vantage points / T
    ("estimate_rel", 3),  # (estimate − p_gripper) / 0.5 m
    ("estimate_quality", 2),  # estimate ok flag, inlier RMS / fusion.huber_m (clipped at 5)
    ("candidates", 2),  # any candidate flag, candidate fraction of the grid ** (1/3)
    ("dop_ok", 1),  # RF-DOP defined (≥ 3 valid ranges, well-conditioned)
)
# Layout 2 (``env.stop_features``) appends how far the stop rule is from firing, each 0 at
# its gate's threshold: log2(predicted σ / σ_max) in [−2, 3], log2(estimate move / X) in
# [−3, 3] (3 without a previous valid estimate), (valid − min_valid) / min_valid in [−1, 1].
STOP_FEATURES: tuple[tuple[str, int], ...] = (("stop_progress", 3),)
VISUAL_FEATURES = ("bbox", "candidates")
_REL_SCALE_M = 0.5


# ``env.valid_features``: P(valid range) (``fusion.validity``) from the tool moved by each
# horizontal offset of the action grid (x, y sorted, z kept), from the estimate and the past views
VALID_MAP = "valid_map"
# ``env.dop_features``: the estimate's predicted σ after a range from each of those moves (the
# same 25, in the same order), then its σ now, each as log2(σ / σ₀) / 6 with σ₀ the range noise
DOP_MAP = "dop_map"
# ridge on JᵀJ (each valid row adds ≈ 4 along its direction), so σ is defined before three
# ranges pin a fit. The planner's 1e-3 (``planner.EPS_H``) leaves det(JᵀJ + εI) of one
# range's rank-1 JᵀJ at 1.6e-5, under float32's rounding of its 4³-sized terms: noise, not σ
DOP_EPS = 0.05
_DOP_CLIP = (0.25, 16.0)  # σ / σ₀ the feature spans: 13 spread ranges ≈ 0.4, none ≈ 7.7
# ``env.noise_features``: the ranging noise the fit meets (``fusion.noise``): log2(σ̂ / σ_cal)
# clipped to ±2, and the residual degrees of freedom behind σ̂ / T (0 while σ̂ is the prior)
NOISE_FEATURES: tuple[tuple[str, int], ...] = (("noise", 2),)


def _stop_features_on(cfg: Config | None) -> bool:
    return cfg is not None and bool(cfg.env.stop_features)


def _valid_features_on(cfg: Config | None) -> bool:
    return cfg is not None and bool(cfg.env.valid_features)


def _dop_features_on(cfg: Config | None) -> bool:
    return cfg is not None and bool(cfg.env.dop_features)


def _noise_features_on(cfg: Config | None) -> bool:
    return cfg is not None and bool(cfg.env.noise_features)


def valid_map_offsets(env_cfg: EnvConfig) -> np.ndarray:
    """(nx · ny, 3) float32: the action grid's distinct horizontal moves (z 0)."""

    offs = action_offsets(env_cfg)
    xy = np.unique(np.round(offs[:, :2], 6), axis=0)
    return np.concatenate([xy, np.zeros((xy.shape[0], 1))], 1).astype(np.float32)


def feature_layout(cfg: Config | None = None) -> tuple[tuple[str, int], ...]:
    """Ordered (name, size) pairs of ``cfg``'s layout (layout 1 without a config)."""
    out = FEATURE_LAYOUT + (STOP_FEATURES if _stop_features_on(cfg) else ())
    if _valid_features_on(cfg):
        out = out + ((VALID_MAP, int(valid_map_offsets(cfg.env).shape[0])),)
    if _dop_features_on(cfg):
        out = out + ((DOP_MAP, int(valid_map_offsets(cfg.env).shape[0]) + 1),)
    if _noise_features_on(cfg):
        out = out + NOISE_FEATURES
    return out


def layout_version(cfg: Config | None = None) -> int:
    return (
        FEATURE_LAYOUT_VERSION
        + int(_stop_features_on(cfg))
        + 2 * int(_valid_features_on(cfg))
        + 4 * int(_dop_features_on(cfg))
        + 8 * int(_noise_features_on(cfg))
    )


def feature_slices(cfg: Config | None = None) -> dict[str, slice]:
    out, i = {}, 0
    for name, n in feature_layout(cfg):
        out[name] = slice(i, i + n)
        i += n
    return out


def feature_size(cfg: Config | None = None) -> int:
    return sum(n for _, n in feature_layout(cfg))


def rf_only_mask(cfg: Config | None = None) -> np.ndarray:
    """(F,) float32: 1 for features an RF-only policy sees, 0 for the visual ones."""
    m = np.ones(feature_size(cfg), np.float32)
    for name, sl in feature_slices(cfg).items():
        if name in VISUAL_FEATURES:
            m[sl] = 0.0
    return m


def layout_meta(cfg: Config | None = None) -> dict:
    """What exports store: version, ordered (name, size) pairs, the visual names."""
    return {
        "version": layout_version(cfg),
        "layout": [list(x) for x in feature_layout(cfg)],
        "visual": list(VISUAL_FEATURES),
        "size": feature_size(cfg),
    }


def stop_progress(
    sigma_m: Any,
    est_m: Any,
    est_ok: Any,
    prev_m: Any,
    prev_ok: Any,
    n_valid: Any,
    fusion_cfg: FusionConfig,
) -> Any:
    """(3,) float32: how far the stop rule's gates are from firing (``STOP_FEATURES``).

    sigma_m () the latest estimate's predicted σ; est_m, prev_m (3,) the latest and the
    previous estimate with their ok flags; n_valid () valid ranges so far. A gate that is off
    (0) is measured against its default (σ 2 cm, 6 ranges).
    """
    xp = xp_of(sigma_m, est_m, prev_m)
    fc = fusion_cfg
    s_max = float(fc.stop_max_sigma_m) or float(FusionConfig.stop_max_sigma_m)
    v_min = float(int(fc.stop_min_valid) or int(FusionConfig.stop_min_valid))
    x = max(float(fc.stop_move_m), 1e-3)
    sig = f32(xp, sigma_m)
    sig = xp.where(xp.isfinite(sig) & (sig > 0), sig, xp.full_like(sig, 1e3))
    s_f = xp.clip(xp.log2(sig / s_max), -2.0, 3.0)
    both = xp.asarray(est_ok, dtype=xp.bool) & xp.asarray(prev_ok, dtype=xp.bool)
    mv = norm(xp, f32(xp, est_m) - f32(xp, prev_m))
    m_f = xp.where(both, xp.clip(xp.log2(xp.maximum(mv, 1e-6) / x), -3.0, 3.0), 3.0)
    v_f = xp.clip((f32(xp, n_valid) - v_min) / v_min, -1.0, 1.0)
    return xp.stack([s_f, f32(xp, m_f), v_f])


def rf_dop(ant_m: Any, range_m: Any, valid: Any, x_u_m: Any, cap: float) -> tuple[Any, Any]:
    """RF-DOP (σx, σy, σz) of Eq. 3–5 about x_u.

    ant_m (T, 3) antenna (vantage) positions; range_m (T,) round trips, R_i = d_i / 2;
    valid (T,) bool; x_u_m (3,). Returns (sigma (3,), ok ()); sigma = cap where undefined
    (< 3 valid ranges, singular geometry) and clipped to cap otherwise.
    """
    xp = xp_of(ant_m, range_m, valid, x_u_m)
    p, d = f32(xp, ant_m), f32(xp, range_m)
    v = (
        xp.asarray(valid, dtype=xp.bool)
        & xp.isfinite(d)
        & (d > 1e-6)
        & xp.all(xp.isfinite(p), axis=-1)
    )
    half = xp.where(v, d / 2.0, xp.ones_like(d))
    a = (p - f32(xp, x_u_m)[None, :]) / half[:, None]
    a = xp.where(v[:, None], a, xp.zeros_like(a))
    ata = xp.matrix_transpose(a) @ a
    det = det3(xp, ata)
    tr = xp.sum(xp.abs(ata)) + 1e-12
    well = xp.abs(det) > 1e-7 * (tr / 3.0) ** 3
    safe = xp.where(well, det, xp.ones_like(det))
    q = adj3(xp, ata) / safe
    var = xp.stack([q[0, 0], q[1, 1], q[2, 2]])
    ok = well & (xp.sum(xp.astype(v, xp.int32)) >= 3) & xp.all(xp.isfinite(var)) & xp.all(var > 0)
    sig = xp.sqrt(xp.where(var > 0, var, xp.ones_like(var)))
    sig = xp.where(ok, xp.minimum(sig, cap), xp.full((3,), cap, dtype=xp.float32))
    return sig, ok


def round_trip_jacobian(p_m: Any, tx_m: Any, rx_m: Any) -> Any:
    """∂(|p − tx| + |p − rx|)/∂p (..., 3) at one point ``p_m`` (3,) for antenna pairs
    ``tx_m``/``rx_m`` (..., 3): the localizer's own residual Jacobian
    (``fusion.locate._residuals``)."""

    xp = xp_of(p_m, tx_m, rx_m)
    shape = tuple(tx_m.shape[:-1])
    tx, rx = (xp.reshape(f32(xp, a), (-1, 3)) for a in (tx_m, rx_m))
    zero = xp.zeros((tx.shape[0],), dtype=xp.float32)
    _, jac = _residuals(xp, xp.reshape(f32(xp, p_m), (1, 3)), tx, rx, zero)
    return xp.reshape(jac[0], shape + (3,))


def range_information(p_m: Any, tx_m: Any, rx_m: Any, valid: Any, eps: float = DOP_EPS) -> Any:
    """JᵀJ + εI (3, 3) of the valid round trips (T,) from antenna pairs ``tx_m``/``rx_m``
    (T, 3) at the point ``p_m`` (3,), J from :func:`round_trip_jacobian`, so
    σ₀ · sqrt(trace((JᵀJ)⁻¹)) is the fit's predicted σ."""
    xp = xp_of(p_m, tx_m, rx_m)
    j = round_trip_jacobian(p_m, tx_m, rx_m)
    j = j * xp.astype(xp.asarray(valid, dtype=xp.bool), xp.float32)[:, None]
    return xp.matrix_transpose(j) @ j + eps * xp.eye(3, dtype=xp.float32)


def trace_inv3(h: Any) -> Any:
    """trace(h⁻¹) (...) of positive definite (..., 3, 3) matrices (the adjugate's trace)."""
    xp = xp_of(h)
    return trace_adj3(xp, h) / xp.maximum(det3(xp, h), 1e-30)


def sigma_ratio(h: Any) -> Any:
    """sqrt(trace(h⁻¹)) (...) of positive definite (..., 3, 3): σ / σ₀."""
    xp = xp_of(h)
    return xp.sqrt(xp.maximum(trace_inv3(h), 0.0))


def dop_map(
    cfg: Config, est_m: Any, hist_tx_m: Any, hist_rx_m: Any, valid: Any, tool_m: Any, yaw: Any
) -> Any:
    """``DOP_MAP`` (K + 1,): the predicted σ (``sigma_ratio``) of a fit at the estimate after
    one more valid range from the tool moved by each of the K horizontal grid moves
    (``valid_map_offsets``, clipped to reach, the yaw kept), then with the ranges so far; as
    log2(σ / σ₀) / 6 over ``_DOP_CLIP``. The planner (``rfusion_jax.planner``) ranks moves by
    this σ plus λ · travel; the features' RF-DOP holds only the diagonal now."""

    xp = xp_of(est_m, hist_tx_m, tool_m)
    p = f32(xp, est_m)
    h = range_information(p, hist_tx_m, hist_rx_m, valid)
    probe = f32(xp, tool_m)[None, :] + xp.asarray(valid_map_offsets(cfg.env))
    probe = clip_to_reach(cfg, probe, probe[:, 2], xp)
    tx_c, rx_c = antenna_positions(probe, f32(xp, yaw), cfg.tool, xp)
    jc = round_trip_jacobian(p, tx_c, rx_c)  # (K, 3)
    h_c = h[None] + jc[:, :, None] * jc[:, None, :]
    s = xp.concat([sigma_ratio(h_c), xp.reshape(sigma_ratio(h), (1,))])
    lo, hi = _DOP_CLIP
    return xp.log2(xp.clip(s, lo, hi)) / 6.0


def bbox_extent(state: FusionState, cfg: Config) -> tuple[Any, Any]:
    """(ΔX, ΔY, ΔZ) (3,) m spanned by the candidate voxel centers (+ one voxel), and any ()."""
    xp = xp_of(state.vis)
    _, mask = candidates(state, cfg)
    lo, hi, anyc = candidate_bounds(mask, cfg)
    ext = hi - lo + cfg.fusion.voxel_m
    return xp.where(anyc, ext, xp.zeros_like(ext)), anyc


def displacement(gripper_m: Any, centers_m: Any, mask: Any) -> Any:
    """Eq. 6: mean over the masked cluster centers of (p_gripper − p_i) (3,). 0 if none."""
    xp = xp_of(gripper_m, centers_m, mask)
    w = xp.astype(xp.asarray(mask, dtype=xp.bool), xp.float32)
    n = xp.sum(w)
    mean = xp.sum(f32(xp, centers_m) * w[:, None], axis=0) / xp.maximum(n, 1.0)
    return xp.where(n > 0, f32(xp, gripper_m) - mean, xp.zeros((3,), dtype=xp.float32))


def encode_features(
    state: FusionState,
    clusters: Clusters,
    estimate: Estimate,
    tool_pos_m: Any,
    tool_yaw_rad: Any,
    ant_m: Any,
    range_m: Any,
    valid: Any,
    last_range_m: Any,
    last_valid: Any,
    n_distinct: Any,
    cfg: Config,
    rf_only: bool = False,
    prev_est_m: Any = None,
    prev_est_ok: Any = None,
    hist_tool_m: Any = None,
    taken: Any = None,
    hist_tx_m: Any = None,
    hist_rx_m: Any = None,
) -> Any:
    """The observation vector (F,) float32 in ``FEATURE_LAYOUT`` order. Never NaN/Inf.

    ant_m (T, 3) vantage antenna positions (tx/rx midpoints), range_m (T,), valid (T,): the
    measurement history (T = history capacity, used to normalize counts). ``estimate`` is the
    current localization (``locate_fused``, or ``locate`` for rf_only). ``rf_only`` is static.
    With ``env.stop_features`` (layout 2), ``prev_est_m`` / ``prev_est_ok`` are the previous
    vantage point's estimate (none yet: ok False). With ``env.valid_features``,
    ``hist_tool_m`` (T, 3) / ``taken`` (T,) are the vantage points' tool positions and which
    of them were visited (``valid`` their range flags). With ``env.dop_features``,
    ``hist_tx_m`` / ``hist_rx_m`` (T, 3) are the vantage points' antenna pairs. With
    ``env.noise_features``, the block ``noise`` reads the estimate's own noise estimate.
    """
    xp = xp_of(state.vis, tool_pos_m, ant_m, range_m, estimate.pos_m)
    fc = cfg.fusion
    t_cap = float(ant_m.shape[0])
    wlo, whi = workspace_bounds(cfg.world)
    size = f32(xp, whi - wlo)
    center = f32(xp, (wlo + whi) / 2)
    tool = f32(xp, tool_pos_m)
    est = f32(xp, estimate.pos_m)
    ext, anyc = bbox_extent(state, cfg)
    if rf_only:
        x_u = est
        disp = tool - est
    else:
        w = xp.astype(clusters.mask, xp.float32)
        n = xp.sum(w)
        mean_c = xp.sum(f32(xp, clusters.centers_m) * w[:, None], axis=0) / xp.maximum(n, 1.0)
        x_u = xp.where(n > 0, mean_c, est)
        disp = tool - x_u
    cap = float(fc.dop_cap)
    sig, dop_ok = rf_dop(ant_m, range_m, valid, x_u, cap)
    dop_f = xp.log10(xp.clip(sig, 0.01, cap)) / math.log10(max(cap, 1.0 + 1e-6))
    yaw = f32(xp, tool_yaw_rad)
    n_valid = xp.sum(xp.astype(xp.asarray(valid, dtype=xp.bool), xp.float32))
    lv = xp.asarray(last_valid, dtype=xp.bool) & xp.isfinite(f32(xp, last_range_m))
    last_d = xp.where(lv, f32(xp, last_range_m), 0.0)
    _, mask = candidates(state, cfg)
    frac = xp.sum(xp.astype(mask, xp.float32)) / float(mask.shape[0])
    eok = xp.asarray(estimate.ok, dtype=xp.bool)
    rms = xp.clip(f32(xp, estimate.rms_m) / float(fc.huber_m), 0.0, 5.0)
    b = lambda x: xp.astype(x, xp.float32)  # noqa: E731
    parts = {
        "rf_dop": dop_f,
        "bbox": ext / size,
        "displacement": disp / _REL_SCALE_M,
        "tool_pos": (tool - center) / (size / 2.0),
        "tool_yaw": xp.stack([xp.cos(yaw), xp.sin(yaw)]),
        "last_range": xp.stack([last_d, b(lv)]),
        "counts": xp.stack([n_valid / t_cap, f32(xp, n_distinct) / t_cap]),
        "estimate_rel": (est - tool) / _REL_SCALE_M,
        "estimate_quality": xp.stack([b(eok), rms]),
        "candidates": xp.stack([b(anyc), frac ** (1.0 / 3.0)]),
        "dop_ok": xp.reshape(b(dop_ok), (1,)),
    }
    layout = feature_layout(cfg)
    if _stop_features_on(cfg):
        if prev_est_m is None or prev_est_ok is None:
            raise ValueError("env.stop_features: encode_features needs prev_est_m, prev_est_ok")
        parts["stop_progress"] = stop_progress(
            estimate.sigma_m, est, eok, prev_est_m, prev_est_ok, n_valid, cfg.fusion
        )
    if _valid_features_on(cfg):
        if hist_tool_m is None or taken is None:
            raise ValueError("env.valid_features: encode_features needs hist_tool_m, taken")

        probe = tool[None, :] + xp.asarray(valid_map_offsets(cfg.env))
        parts[VALID_MAP] = valid_prob(cfg, est, hist_tool_m, valid, taken, yaw, probe)
    if _dop_features_on(cfg):
        if hist_tx_m is None or hist_rx_m is None:
            raise ValueError("env.dop_features: encode_features needs hist_tx_m, hist_rx_m")
        parts[DOP_MAP] = dop_map(cfg, est, hist_tx_m, hist_rx_m, valid, tool, yaw)
    if _noise_features_on(cfg):
        noise = NoiseEstimate(estimate.noise_sigma_m, estimate.noise_dof)
        parts["noise"] = noise_feature(noise, int(ant_m.shape[0]), cfg.rf)
    vec = xp.concat([f32(xp, xp.reshape(parts[name], (n,))) for name, n in layout])
    vec = xp.where(xp.isfinite(vec), vec, 0.0)
    if rf_only:
        vec = vec * f32(xp, rf_only_mask(cfg))
    return vec

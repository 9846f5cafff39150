"""The ranging noise the localization itself sees: an online estimate of the core σ (issue 44).

The calibration (``rf.noise_sigma_m``) says how noisy a range is in the cell it was fitted
in; the round-trip residuals of the valid ranges at the current estimate say how noisy they
are here. :func:`estimate_noise` turns those residuals into σ̂ in three steps, written once
against the Array API (the jitted env and the NumPy runtime run this same code):

1. **Start: a scaled median absolute residual.** s₀ = median |rᵢ| / q over the valid ranges,
   q the median of |error| / σ under the calibrated noise model. The median's breakdown point
   is 50 %: up to ⌈n/2⌉ − 1 arbitrarily bad residuals of n leave s₀ bounded (the fit, which
   absorbs 3 of the n degrees of freedom, is what gives way first in practice).
2. **Reweighting: the residuals within 2.5 s₀, their mean square.** The median alone has a
   Gaussian efficiency of 37 %: over the 3-10 residual degrees of freedom of an episode its
   σ̂ scatters ±50 %. Hard rejection beyond c·s₀ (c = 2.5) followed by the mean square of the
   m ranges kept recovers most of that efficiency and keeps the start's breakdown point (a
   rejected range weighs nothing, however far out it lies).
   σ²_data = Σ_kept rᵢ² / (κ · (m − 3)): m − 3 because the 3-D fit absorbs three degrees of
   freedom of the ranges it fits (Σ rᵢ² ≈ (m − 3) σ² at a least-squares fit, the small-sample
   correction that matters at 6-13 ranges), κ the mean square of an error within c σ over σ²
   (the truncation's consistency factor).
3. **Shrinkage toward the calibration**, a prior worth ``fusion.noise_prior_ranges`` residual
   degrees of freedom: σ̂² = (n₀ σ_cal² + ν σ²_data) / (n₀ + ν), ν = max(m − 3, 0), so σ̂ is the
   calibration itself until a fourth range is kept and the data's share grows as ν / (n₀ + ν).

Consistency. q and κ are those of the calibrated noise model (Gaussian core σ_cal + a fraction
``rf.outlier_rate`` of outliers uniform over ±``rf.outlier_halfwidth_m``, ``fusion.cloud``'s
reading of it), so σ̂ is unbiased for σ_cal in the world the calibration describes (the
outliers within 2.5 σ look like core errors and are paid for in κ); with no outliers in the
calibration they are the Gaussian 0.6745 and 0.911. Steps 1-2 are scale-equivariant (residuals
× λ give σ²_data × λ²).

Everything here is Python floats (the constants, per config) or Array-API arrays; it never
imports JAX.
"""

from __future__ import annotations

import functools
import math
from typing import Any, NamedTuple

from rfusion_jax.config import FusionConfig, RFConfig
from rfusion_jax.fusion._util import f32
from rfusion_jax.fusion.cloud import _noise_params
from rfusion_jax.xp import xp_of

NOISE_CUT = 2.5  # step 2 keeps |r| ≤ NOISE_CUT · s₀
FIT_DOF = 3  # degrees of freedom the 3-D position fit absorbs
_BIG = 1e9


class NoiseEstimate(NamedTuple):
    sigma_m: Any  # (...) σ̂ (m): the online core ranging σ, shrunk toward the calibration
    dof: Any  # (...) float32 ν: the residual degrees of freedom behind it (m − 3, ≥ 0)


def _mixture_cdf(x: float, rate: float, hw: float) -> float:
    """P(|error| ≤ x) in units of the core σ: Gaussian core + ``rate`` uniform over ±hw."""
    core = math.erf(x / math.sqrt(2.0))
    return (1.0 - rate) * core + rate * (min(x / hw, 1.0) if hw > 0 else 1.0)


@functools.lru_cache(maxsize=32)
def _constants(rate: float, hw_sigmas: float, cut: float) -> tuple[float, float]:
    lo, hi = 0.0, 50.0
    for _ in range(100):  # q: the median of |error| / σ (bisection)
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if _mixture_cdf(mid, rate, hw_sigmas) < 0.5 else (lo, mid)
    q = 0.5 * (lo + hi)
    # κ: E[e²; |e| ≤ cut] / P(|e| ≤ cut) of the mixture, σ = 1
    phi = math.exp(-0.5 * cut * cut) / math.sqrt(2.0 * math.pi)
    p_core, m2_core = math.erf(cut / math.sqrt(2.0)), math.erf(cut / math.sqrt(2.0)) - 2 * cut * phi
    u = min(cut, hw_sigmas) if hw_sigmas > 0 else 0.0
    p_out = u / hw_sigmas if hw_sigmas > 0 else 0.0
    m2_out = u**3 / (3.0 * hw_sigmas) if hw_sigmas > 0 else 0.0
    kappa = ((1 - rate) * m2_core + rate * m2_out) / ((1 - rate) * p_core + rate * p_out)
    return q, kappa


def noise_constants(rf_cfg: RFConfig) -> tuple[float, float, float]:
    """(σ_cal (m), q, κ): the calibrated core σ — ``rf.noise_sigma_m``, the one the stop
    rule's calibrated mode and the features use — and the consistency constants of steps 1
    and 2 under the calibrated noise model's shape (outlier rate, half-width / σ; module doc)."""
    rate, sigma, hw = _noise_params(rf_cfg)
    rate = min(max(float(rate), 0.0), 0.99)
    hw_s = float(hw) / float(sigma) if sigma > 0 else 0.0
    q, kappa = _constants(rate, hw_s, NOISE_CUT)
    return float(rf_cfg.noise_sigma_m), q, kappa


def _kth(xp: Any, sorted_a: Any, k: Any) -> Any:
    """sorted_a (..., T) at index k (...) (int), 0 where k is outside [0, T)."""
    ar = xp.arange(sorted_a.shape[-1], dtype=xp.int32)
    hit = ar == xp.asarray(k, dtype=xp.int32)[..., None]
    return xp.sum(xp.where(hit, sorted_a, xp.zeros_like(sorted_a)), axis=-1)


def estimate_noise(
    residuals_m: Any, valid: Any, rf_cfg: RFConfig, fusion_cfg: FusionConfig
) -> NoiseEstimate:
    """σ̂ and its degrees of freedom ν from round-trip residuals (module doc).

    residuals_m (..., T) m: range − predicted round trip at the current estimate; valid
    (..., T) bool: the ranges to read (non-finite residuals are skipped). Batched over the
    leading axes. With < 4 ranges kept (ν = 0) σ̂ is the calibration, σ_cal. Never NaN.
    """
    xp = xp_of(residuals_m, valid)
    sigma_cal, q, kappa = noise_constants(rf_cfg)
    n0 = float(fusion_cfg.noise_prior_ranges)
    r = f32(xp, residuals_m)
    m = xp.asarray(valid, dtype=xp.bool) & xp.isfinite(r)
    r = xp.where(m, r, xp.zeros_like(r))
    a = xp.abs(r)
    n = xp.sum(xp.astype(m, xp.int32), axis=-1)
    srt = xp.sort(xp.where(m, a, xp.full_like(a, _BIG)), axis=-1)
    med = 0.5 * (_kth(xp, srt, (n - 1) // 2) + _kth(xp, srt, n // 2))
    s0 = xp.where(n > 0, med, xp.zeros_like(med)) / q
    keep = m & (a <= NOISE_CUT * s0[..., None])
    nk = xp.sum(xp.astype(keep, xp.float32), axis=-1)
    ss = xp.sum(xp.where(keep, r * r, xp.zeros_like(r)), axis=-1)
    dof = xp.maximum(nk - float(FIT_DOF), 0.0)
    var_cal = sigma_cal * sigma_cal
    var = (n0 * var_cal + ss / kappa) / xp.maximum(n0 + dof, 1e-12)
    var = xp.where((dof > 0) & xp.isfinite(var), var, xp.full_like(var, var_cal))
    return NoiseEstimate(sigma_m=xp.sqrt(var), dof=dof)


def noise_feature(noise: NoiseEstimate, n_cap: int, rf_cfg: RFConfig) -> Any:
    """The ``noise`` feature block (2,) float32 of one estimate: log2(σ̂ / σ_cal) clipped to
    [−2, 2] (a world 4× calmer or noisier than the calibration, or more, reads ±2), and ν / T
    (the degrees of freedom behind σ̂ over the history capacity ``n_cap``)."""
    xp = xp_of(noise.sigma_m, noise.dof)
    sigma_cal = noise_constants(rf_cfg)[0]
    ratio = f32(xp, noise.sigma_m) / max(sigma_cal, 1e-12)
    lr = xp.clip(xp.log2(xp.maximum(ratio, 1e-6)), -2.0, 2.0)
    return xp.stack([lr, f32(xp, noise.dof) / float(max(n_cap, 1))])

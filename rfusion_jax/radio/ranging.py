"""Round-trip range from per-hop channel estimates. Array API (NumPy or ``jax.numpy``), no JAX
import: the simulator (``sensors/rf.py`` at fidelity 2) and the robot's BladeRF chain call the
same function.

Channel convention: a path of round-trip length d (tx → tag → rx) contributes
``a * exp(-2j*pi*f*d/c)`` to the estimate at frequency f. The estimator:

1. **Coarse**: a coherent matched filter over a distance grid ``[0, max_range_m]``,
   ``P(g) = |sum_k w_k h_k exp(+2j*pi*f_k*g/c)|^2``, and its arg-max. The grid step must be well
   inside the main lobe (width ≈ c / bandwidth); ``max_range_m`` must stay below the
   ambiguity ``c / hop_step`` (27 MHz steps: ≈ 11.1 m of round trip).
2. **Refine**: weighted least squares on the phase slope of the channel de-rotated by the
   current estimate, iterated: exact on a noiseless single path (the residual phases are then
   linear in f) and the maximum-likelihood slope for small phase noise.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from rfusion_jax.xp import xp_of

C_M_S = 299_792_458.0


def ambiguity_m(hop_step_hz: float) -> float:
    """Unambiguous round-trip range (m) of a hop plan with uniform step ``hop_step_hz``."""
    return C_M_S / float(hop_step_hz)


def _phasor(xp: Any, phase: Any) -> Any:
    return xp.cos(phase) + 1j * xp.sin(phase)


def estimate_range_m(
    h: Any,
    freqs_hz: Any,
    weights: Any = None,
    max_range_m: float = 6.0,
    grid_step_m: float = 0.02,
    refine_iters: int = 3,
) -> Any:
    """Round-trip distance (m) from channel estimates.

    h: (..., K) complex per-hop channel estimates; freqs_hz: (K,) hop frequencies (Hz);
    weights: (..., K) real ≥ 0 (0 drops a hop, e.g. the mask of hops ≥ 3 dB), default all 1.
    → (...) range (m), float. Always finite: with no usable hop it returns 0.
    """
    xp = xp_of(h, weights)
    rdt = xp.real(h).dtype
    f = xp.asarray(np.asarray(freqs_hz, dtype=np.float64) / C_M_S, dtype=rdt)  # cycles per m
    w = xp.ones(h.shape, dtype=rdt) if weights is None else xp.asarray(weights, dtype=rdt)
    w = w * xp.ones(h.shape, dtype=rdt)
    n_grid = int(math.floor(max_range_m / grid_step_m)) + 1
    grid = xp.asarray(np.arange(n_grid) * grid_step_m, dtype=rdt)
    steer = _phasor(xp, 2.0 * math.pi * f[:, None] * grid[None, :])  # (K, G)
    power = xp.abs(xp.matmul(w * h, steer)) ** 2  # (..., G)
    d = grid[xp.argmax(power, axis=-1)]

    # weighted least squares on the residual phase slope; weights ∝ |h|^2 (inverse phase var.)
    wa = w * xp.abs(h) ** 2
    wsum = xp.maximum(xp.sum(wa, axis=-1, keepdims=True), 1e-30)
    fbar = xp.sum(wa * f, axis=-1, keepdims=True) / wsum
    fc = f - fbar
    den = xp.maximum(xp.sum(wa * fc * fc, axis=-1), 1e-30)
    for _ in range(refine_iters):
        r = h * _phasor(xp, 2.0 * math.pi * f * d[..., None])
        ref = xp.sum(wa * r, axis=-1, keepdims=True)
        z = r * xp.conj(ref)
        phi = xp.arctan2(xp.imag(z), xp.real(z))
        slope = xp.sum(wa * fc * phi, axis=-1) / den  # rad per (cycle/m)
        d = d - slope / (2.0 * math.pi)
    return xp.where(xp.sum(w, axis=-1) > 0, d, xp.zeros_like(d))


def matched_filter_power(h: Any, freqs_hz: Any, grid_m: Any, weights: Any = None) -> Any:
    """Normalized coherent power over a distance grid: (..., K), (K,), (G,) → (..., G) in [0, 1].

    A diagnostic (range profile) for plots and the radio chain's logs.
    """
    xp = xp_of(h, weights, grid_m)
    rdt = xp.real(h).dtype
    f = xp.asarray(np.asarray(freqs_hz, dtype=np.float64) / C_M_S, dtype=rdt)
    w = xp.ones(h.shape, dtype=rdt) if weights is None else xp.asarray(weights, dtype=rdt)
    g = xp.asarray(grid_m, dtype=rdt)
    steer = _phasor(xp, 2.0 * math.pi * f[:, None] * g[None, :])
    p = xp.abs(xp.matmul(w * h, steer)) ** 2
    norm = xp.sum(w * xp.abs(h), axis=-1, keepdims=True) ** 2
    return p / xp.maximum(norm, 1e-30)

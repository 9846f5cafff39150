"""Radio chain shared by the simulator and the robot: frequency-hopping channel estimates and
round-trip ranging (§6.1). Array API (NumPy or ``jax.numpy``); never imports JAX."""

from rfusion_jax.radio.hopping import (
    ChannelDraws,
    channel_draws_numpy,
    channel_response,
    hop_freqs_hz,
    measure_channels,
    select_sweep,
    simulate_sweeps,
)
from rfusion_jax.radio.ranging import C_M_S, ambiguity_m, estimate_range_m, matched_filter_power

__all__ = [
    "C_M_S",
    "ChannelDraws",
    "ambiguity_m",
    "channel_draws_numpy",
    "channel_response",
    "estimate_range_m",
    "hop_freqs_hz",
    "matched_filter_power",
    "measure_channels",
    "select_sweep",
    "simulate_sweeps",
]

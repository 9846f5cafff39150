"""The world's true parameters, apart from what the system believes about them.

``rf``, ``tool``, ``camera`` and ``fusion`` are the calibration: what fusion, the stop rule,
the validity model, the planner and the runtime assume. ``truth`` says how the simulated world
departs from that calibration. Each scalar is a range ``(lo, hi)`` drawn uniformly per episode
(inside the jitted env; per trial in the NumPy twin); ``lo == hi`` is a fixed world. The
defaults are the calibration itself, so a config without a ``truth`` section simulates the
world it believes in. docs/calibration.md lists which reads are the world's and which the
system's.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from rfusion_jax.config.fields import ConfigError, setting
from rfusion_jax.config.sensing_schema import RFConfig

# Ranges whose value −1 means "the calibrated rf value": both ends −1, or both ≥ 0.
_CALIBRATED_SENTINEL = ("outlier_frac", "outlier_halfwidth_m")


@dataclass(frozen=True)
class TruthConfig:
    """What the simulated world really is, apart from what the system believes (rf, tool,
    camera, fusion are the calibration: the beliefs). Ranges are drawn per episode."""

    rf_sigma_scale: tuple = setting(
        (1.0, 1.0), "the world's core ranging σ = rf.noise_sigma_m × this (range)", 0.0, 20.0
    )
    outlier_frac: tuple = setting(
        (-1.0, -1.0),
        "the world's multipath outlier rate (range); −1: the calibrated rf.outlier_rate",
        -1.0,
        1.0,
    )
    outlier_halfwidth_m: tuple = setting(
        (-1.0, -1.0),
        "the world's outliers are uniform over ±this (m) (range); −1: the calibrated "
        "rf.outlier_halfwidth_m",
        -1.0,
        5.0,
    )
    snr_offset_db: tuple = setting(
        (0.0, 0.0),
        "the world's SNR validity threshold = rf.snr_threshold_db + this (dB) (range)",
        -40.0,
        40.0,
    )
    depth_noise_scale: tuple = setting(
        (1.0, 1.0), "the depth camera's noise (camera.depth_noise_*) × this (range)", 0.0, 100.0
    )
    camera_pos_err_m: tuple = setting(
        (0.0, 0.0),
        "the camera's true position is off its calibrated camera.camera_offset_m by this (m) "
        "(range), in a direction drawn per episode",
        0.0,
        0.5,
    )
    camera_rot_err_deg: tuple = setting(
        (0.0, 0.0),
        "the camera's true orientation is off its calibrated one by this angle (deg) (range), "
        "about an axis drawn per episode",
        0.0,
        45.0,
    )
    antenna_pos_err_m: tuple = setting(
        (0.0, 0.0),
        "each antenna's true phase center is off its calibrated tool.tx_offset_m / "
        "rx_offset_m by this (m) (range), directions drawn per episode",
        0.0,
        0.5,
    )
    tag_standoff_m: tuple = setting(
        (0.0, 0.0),
        "the tag sits this far off its item's surface, along the surface normal (m) (range)",
        0.0,
        0.5,
    )
    rf_fidelity: int = setting(
        -1, "the world's RF model level (fixed); −1: rf.fidelity", choices=(-1, 1, 2)
    )

    def validate(self) -> None:
        for name in _CALIBRATED_SENTINEL:
            lo, hi = getattr(self, name)
            if lo < 0 and (lo != -1.0 or hi != -1.0) or (lo >= 0 > hi):
                raise ConfigError(
                    f"truth.{name}={[lo, hi]}: use [-1, -1] (the calibrated rf value) or a "
                    "range with both ends ≥ 0"
                )

    def world_fidelity(self, rf_cfg: RFConfig) -> int:
        """The world's RF model level: ``rf_fidelity``, or the calibration's at −1."""
        return int(rf_cfg.fidelity) if self.rf_fidelity < 0 else int(self.rf_fidelity)

    def check_world(self, rf_cfg: RFConfig) -> None:
        """Raise a ``ConfigError`` for keys the world's RF level cannot apply: the level-1
        noise keys mean nothing to the channel level (it makes its own errors), and its SNR
        threshold is a Python number, so an SNR offset there must be fixed (low == high)."""
        if self.world_fidelity(rf_cfg) != 2:
            return
        d = TruthConfig()
        for name in ("rf_sigma_scale", "outlier_frac", "outlier_halfwidth_m"):
            if getattr(self, name) != getattr(d, name):
                raise ConfigError(
                    f"truth.{name} sets the level-1 ranging noise, but the world's RF model is "
                    "the channel level (rf.fidelity or truth.rf_fidelity = 2), which makes its "
                    "own errors; leave it at its default there"
                )
        lo, hi = self.snr_offset_db
        if lo != hi:
            raise ConfigError(
                f"truth.snr_offset_db={[lo, hi]}: at the channel level (RF fidelity 2) the "
                "world's SNR offset must be fixed (low == high)"
            )

    def is_calibrated(self) -> bool:
        """Whether the world is the calibration (every key at its default): no draw changes
        anything the simulator computes."""
        return self == TruthConfig()

    def ranges(self) -> dict[str, tuple[float, float]]:
        """``{key: (lo, hi)}`` for every drawn key (all but ``rf_fidelity``)."""
        return {
            f.name: tuple(float(x) for x in getattr(self, f.name))
            for f in dataclasses.fields(self)
            if isinstance(f.default, tuple)
        }

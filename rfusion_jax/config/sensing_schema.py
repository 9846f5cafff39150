"""The sensing sections: the RF model (ranging, link budget, hopping) and fusion."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from rfusion_jax.config.fields import ConfigError, setting


@dataclass(frozen=True)
class RFConfig:
    """RFID round-trip ranging (§3, §4.3, §6.1) and its noise model."""

    delta_m: float = setting(
        0.035, "δ: the p90 of |round-trip error| at default settings (m)", 0.001, 1.0
    )
    noise_sigma_m: float = setting(
        0.01259,
        "Gaussian core std of the round-trip error (m); "
        "calibrated so that p90 = δ, see data/rf_calibration.json",
        0.0,
        1.0,
    )
    outlier_rate: float = setting(
        0.2128, "probability a range is a multipath outlier (calibrated)", 0.0, 1.0
    )
    outlier_halfwidth_m: float = setting(
        0.06361, "outliers are uniform over ±this (m) (calibrated)", 0.0, 5.0
    )
    calibration_file: str = setting(
        "",
        "JSON with fitted noise parameters ('packaged': "
        "rfusion_jax/data/rf_calibration.json); empty: the values above, "
        "whose defaults are the packaged fit",
    )
    snr_ref_db: float = setting(
        7.5,
        "SNR (dB) of an aligned, unoccluded tag with both antennas at rf.ref_range_m; a few "
        "dB above rf.snr_threshold_db, so a strongly tilted tag needs a rotation (Table 1)",
        -20.0,
        60.0,
    )
    ref_range_m: float = setting(
        0.65,
        "reference one-way range for rf.snr_ref_db (m): the cell's typical antenna-tag standoff",
        0.05,
        5.0,
    )
    path_loss_exp: float = setting(
        2.0, "one-way path-loss exponent (backscatter: 2x in dB)", 1.0, 6.0
    )
    polarization_legs: int = setting(
        2,
        "links that pay the polarization mismatch: 2 = the backscatter link (the tag is "
        "powered through the mismatch on the downlink and re-radiates along its dipole on the "
        "uplink: cos^4 straight below, 12 dB at 60°); 1 = once (cos^2, 6 dB at 60°)",
        choices=(1, 2),
    )
    occlusion_db_per_obj: float = setting(
        0.3,
        "attenuation per object crossing an antenna-tag leg "
        "(dB): the paper's items (cloth, plastic, paper) are nearly "
        "transparent at 1 GHz; §9 localizes under piles",
        0.0,
        30.0,
    )
    snr_threshold_db: float = setting(
        3.0, "a measurement is valid at SNR ≥ this (dB) (§4.3)", -20.0, 40.0
    )
    fidelity: int = setting(
        1, "1: fast spheroid model with calibrated noise; 2: per-hop channels", choices=(1, 2)
    )
    band_mhz: tuple = setting((950.0, 1200.0), "hopping radio's band (MHz) (§6.1)", 1.0, 1e5)
    radio_band_mhz: tuple = setting((47.0, 6000.0), "what the radio can tune (BladeRF 2.0, MHz)")
    hop_step_mhz: float = setting(27.0, "hop step (MHz) (§6.1)", 0.1, 1000.0)
    low_hops_more_than: int = setting(
        5,
        "repeat the sweep if more than this many hops are low; must be < the number of hops "
        "(§6.1's 10 equals its plan's hop count, a rule that never fires)",
        0,
        1000,
    )
    max_repeats: int = setting(4, "sweep repeats before moving on (§6.1)", 0, 100)
    multipath_taps: int = setting(3, "multipath taps in the level-2 channel", 0, 32)
    multipath_excess_m: tuple = setting(
        (0.05, 1.5), "excess path length range of taps (m)", 0.0, 100.0
    )
    multipath_rel_amp: tuple = setting(
        (0.00127, 0.127),
        "tap amplitude relative to LOS, "
        "log-uniform; hi tuned by scripts/calibrate_rf.py so the "
        "level-2 p90 = δ",
        0.0,
        10.0,
    )
    integration_gain_db: float = setting(
        20.0,
        "level 2: processing gain of a per-hop channel estimate over the tag's reply samples (dB)",
        0.0,
        60.0,
    )
    hop_snr_jitter_db: float = setting(
        2.0,
        "level 2: per-sweep, per-hop SNR jitter (dB std): "
        "interference, tag power-up; why a repeated sweep can help",
        0.0,
        20.0,
    )
    min_good_hops: int = setting(
        3, "level 2: a sweep needs at least this many hops ≥ threshold", 2, 1000
    )
    max_range_m: float = setting(
        4.0,
        "level 2 estimator: round-trip search range (m); < the "
        "ambiguity c / hop_step (27 MHz: 11.1 m)",
        0.1,
        1000.0,
    )
    range_grid_m: float = setting(
        0.02,
        "level 2 estimator: coarse grid step (m); well inside the main lobe c / bandwidth",
        1e-4,
        10.0,
    )
    refine_iters: int = setting(3, "level 2 estimator: phase-slope refinement iterations", 0, 50)

    def validate(self) -> None:
        lo, hi = self.radio_band_mhz
        if self.band_mhz[0] < lo or self.band_mhz[1] > hi:
            raise ConfigError(
                f"rf.band_mhz={self.band_mhz} lies outside the radio's band "
                f"rf.radio_band_mhz={self.radio_band_mhz}"
            )
        if self.hop_step_mhz > self.band_mhz[1] - self.band_mhz[0]:
            raise ConfigError("rf.hop_step_mhz is wider than rf.band_mhz: fewer than 2 hops")
        n_hops = len(self.hops_mhz)
        if self.low_hops_more_than >= n_hops:
            raise ConfigError(
                f"rf.low_hops_more_than={self.low_hops_more_than} must be < the "
                f"number of hops ({n_hops}), else the repeat rule never fires"
            )
        if self.min_good_hops > n_hops:
            raise ConfigError(
                f"rf.min_good_hops={self.min_good_hops} exceeds the number of hops ({n_hops})"
            )
        c = 299_792_458.0
        ambiguity_m = c / (self.hop_step_mhz * 1e6)
        if self.max_range_m >= ambiguity_m:
            raise ConfigError(
                f"rf.max_range_m={self.max_range_m} must be < the hop plan's "
                f"ambiguity c / rf.hop_step_mhz = {ambiguity_m:.2f} m"
            )
        lobe_m = c / ((self.hops_mhz[-1] - self.hops_mhz[0]) * 1e6)
        if self.range_grid_m > lobe_m / 4:
            raise ConfigError(
                f"rf.range_grid_m={self.range_grid_m} must be ≤ a quarter of the "
                f"main lobe c / bandwidth = {lobe_m:.3f} m"
            )
        if self.calibration_file and self.calibration_file != "packaged":
            if not Path(self.calibration_file).exists():
                raise ConfigError(
                    f"rf.calibration_file={self.calibration_file!r} does not "
                    "exist; use '' (the rf.* values) or 'packaged'"
                )

    @property
    def hops_mhz(self) -> tuple:
        n = int((self.band_mhz[1] - self.band_mhz[0]) // self.hop_step_mhz) + 1
        return tuple(self.band_mhz[0] + i * self.hop_step_mhz for i in range(n))


@dataclass(frozen=True)
class FusionConfig:
    """Dense RF-visual fusion, clusters, features and localization (§3, §4.1, §4.3)."""

    ring_tol_m: float = setting(
        0.06,
        "tight ring tolerance (m): ≈4σ of the noise core, not δ; "
        "a candidate may disagree with a few rings at this width",
        0.001,
        1.0,
    )
    ring_tol_wide_m: float = setting(
        0.20,
        "wide ring tolerance (m): the noise model's outlier "
        "extent, so even one ring narrows candidates at keep_prob",
        0.001,
        2.0,
    )
    keep_prob: float = setting(
        0.99,
        "per-step probability, under the rf noise model, that the true "
        "tag survives the rings (sets the allowed disagreements)",
        0.5,
        0.9999,
    )
    max_disagree: int = setting(
        -1,
        "allowed disagreements per ring tier: -1 derives them from "
        "keep_prob and the rf noise model; ≥0 fixes them",
        -1,
        100,
    )
    unseen_height_m: float = setting(
        1.0,
        "out-of-view voxels up to this height above the table are "
        "candidates (one voxel: the paper's extended table plane; "
        "default: every unseen voxel, so raised out-of-view tags survive)",
        0.0,
        10.0,
    )
    carve_margin_m: float = setting(
        0.01,
        "free-space carving keeps this margin (m) in front of the "
        "observed surface, on top of half a voxel diagonal",
        0.0,
        0.5,
    )
    dop_cap: float = setting(
        30.0, "RF-DOP sigma cap: the value used while DOP is undefined", 1.0, 1e6
    )
    stop_same_point_m: float = setting(
        0.01, "vantage points closer than this (m) count as one", 0.0, 1.0
    )
    keep_frac: float = setting(
        0.4, "subsampling: fraction of dense points kept ('by 60%')", 0.01, 1.0
    )
    voxel_m: float = setting(0.02, "candidate grid resolution over the workspace (m)", 0.002, 0.2)
    n_clusters: int = setting(4, "k of k-means (footnote 2)", 1, 64)
    kmeans_iters: int = setting(8, "fixed k-means iterations", 1, 200)
    kmeans_points: int = setting(
        1024,
        "k-means runs on at most this many of the subsampled candidates, evenly spaced in grid "
        "order (0: all); bounds its cost on accelerators",
        0,
        32768,
    )
    irls_iters: int = setting(10, "robust least-squares iterations", 1, 200)
    huber_m: float = setting(0.02, "robust loss scale (m)", 1e-4, 1.0)
    outlier_m: float = setting(
        0.05, "residuals beyond this are rejected (m): ≈3.5σ of the noise core", 1e-3, 10.0
    )
    stop_move_m: float = setting(0.04, "stop rule X: estimates within X (m) (§8.2)", 0.0, 1.0)
    stop_consecutive: int = setting(2, "stop rule k: the last k estimates agree (§8.2)", 1, 20)
    stop_min_points: int = setting(
        3, "the stop rule fires only after this many distinct points", 1, 100
    )
    stop_min_valid: int = setting(
        6,
        "the stop rule fires only after this many valid ranges (0: no gate); a 3D fit needs "
        "4, and each one more lets the robust fit reject one outlier",
        0,
        100,
    )
    stop_max_sigma_m: float = setting(
        0.02,
        "the stop rule fires only once the estimate's predicted 3D std (noise core σ × the "
        "geometric dilution of its inlying ranges) is at most this (m; 0: no gate): close "
        "vantage points agree with each other long before they pin the tag down",
        0.0,
        1.0,
    )
    stop_sigma: str = setting(
        "calibrated",
        "the σ the stop rule's predicted σ is built on: calibrated (rf.noise_sigma_m) or online "
        "(estimated from the fit's own residuals, robust to its outliers: fusion/noise.py)",
        choices=("calibrated", "online"),
    )
    noise_prior_ranges: float = setting(
        4.0,
        "the online noise estimate's prior: the calibration counts as this many ranges "
        "(residual degrees of freedom) while few ranges exist",
        0.0,
        100.0,
    )

    def validate(self) -> None:
        if self.ring_tol_wide_m < self.ring_tol_m:
            raise ConfigError(
                f"fusion.ring_tol_wide_m={self.ring_tol_wide_m} must be ≥ "
                f"fusion.ring_tol_m={self.ring_tol_m}"
            )

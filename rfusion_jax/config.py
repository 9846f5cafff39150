"""Typed configuration: frozen dataclasses are the schema, YAML holds values.

Every stage reads one section (``cfg.world``, ``cfg.camera`` ...). Values come from, in order:
the dataclass defaults (the paper's numbers), a YAML file, and
dotted command-line overrides such as ``world.n_objects=20``.

Validation happens at load time: an unknown key fails with the list of valid keys at that
level; a wrong type or an out-of-range value fails naming the field and the allowed range.
Each field's ``metadata`` holds its help text and its range (``lo``/``hi``, inclusive) or
``choices``. Cross-field checks live in each section's ``validate`` method.

This module never imports JAX (the NumPy runtime uses it too).
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

SCHEMA_VERSION = 1


class ConfigError(ValueError):
    """A configuration value or file is wrong; the message says which field and what is allowed."""


def _f(
    default: Any,
    help: str,
    lo: float | None = None,
    hi: float | None = None,
    choices: tuple | None = None,
) -> Any:
    md = {"help": help, "lo": lo, "hi": hi, "choices": choices}
    if isinstance(default, (list, dict)):
        raise TypeError("use tuples for sequence defaults (configs are frozen)")
    return field(default=default, metadata=md)


# --------------------------------------------------------------------------------------------
# Sections
# --------------------------------------------------------------------------------------------


# Fields added after artifacts (policy files, banks) were written with their configs: what a
# config that lacks the field ran with, when that differs from the field's default.
PRE_FIELD_VALUES: dict[str, dict] = {
    "rf": {"polarization_legs": 1},
    "fusion": {"stop_min_valid": 0, "stop_max_sigma_m": 0.0},
    "eval": {
        "relocalize_check": "oracle",
        "relocalize_bare": False,
        "grasp_noise_floor_m": 0.0,
    },
    "world": {"mjx_convex_collision": "mjx"},
}


@dataclass(frozen=True)
class WorldConfig:
    """The cell, the object library and pile settling (paper §6.2, §7)."""

    n_slots: int = _f(
        35, "object slots in the model (fixed shape); inactive slots are parked", 1, 64
    )
    n_objects: int = _f(35, "active objects per training scene (≤ n_slots)", 1, 64)
    min_piles: int = _f(0, "fewest piles in a training scene", 0, 3)
    max_piles: int = _f(3, "most piles in a training scene", 0, 3)
    workspace_m: tuple = _f((0.7, 1.0, 0.3), "workspace size x, y, z (m), on the table (§7)")
    workspace_center_xy_m: tuple = _f((0.55, 0.0), "workspace center in the robot base frame (m)")
    table_height_m: float = _f(0.0, "table top height in the world frame (m)", -1.0, 1.0)
    pile_radius_m: float = _f(0.08, "std of drop positions around a pile center (m)", 0.0, 0.5)
    drop_height_m: tuple = _f((0.08, 0.35), "drop height range above the table (m)", 0.0, 2.0)
    size_scale: tuple = _f((0.8, 1.2), "per-object size scale range (uniform)", 0.1, 5.0)
    density_kg_m3: tuple = _f((150.0, 700.0), "per-object density range (kg/m^3)", 1.0, 2e4)
    timestep_s: float = _f(0.004, "physics timestep (s)", 1e-4, 0.02)
    contact_timeconst_s: float = _f(
        0.01,
        "contact stiffness: solref time constant (s) of every geom; MuJoCo's "
        "0.02 lets a fast small object tunnel into a thin one and a light one "
        "sink 5-30 mm under a heavy load; MuJoCo raises it to ≥ 2 x timestep",
        1e-3,
        1.0,
    )
    settle_steps: int = _f(
        800,
        "maximum physics steps of a drop-and-settle (rounded up to whole check intervals)",
        1,
        100000,
    )
    settle_check_every: int = _f(50, "steps between at-rest checks", 1, 10000)
    rest_speed_m_s: float = _f(
        0.03,
        "a scene is at rest when every object's mean speed over a "
        "check interval (displacement + rotation x bounding radius) is "
        "below this (m/s); soft contacts leave mm-scale creep",
        0.0,
        10.0,
    )
    solver_iterations: int = _f(4, "constraint solver iterations", 1, 100)
    ls_iterations: int = _f(4, "solver line-search iterations", 1, 100)
    # caps 64/128 (not 48/96): on 1024 piles (H200, MJX 4.1) the mean settled height moved
    # from 2.5 mm to 0.33 mm off MuJoCo C's and p90 from 5.9 to 0.17 mm, 98 % of scenes rest by
    # 2000 steps (92 %), a full settle runs 1.4x the scenes/s, for 8 % fewer world-steps/s
    # (bench/results/world-b1024-h200.json, its lever study)
    max_geom_pairs: int = _f(
        64,
        "MJX contact cap: geom pairs per collision function (geom-type pair), the pairs whose "
        "bounding spheres overlap most; a pair left out gets no contact at all (-1: none)",
        -1,
        100000,
    )
    max_contact_points: int = _f(
        128,
        "MJX contact cap: contacts kept per condim group, the deepest (every geom here has "
        "condim 3, so this caps the scene's contacts) (-1: none)",
        -1,
        100000,
    )
    mjx_convex_collision: str = _f(
        "exact",
        "MJX's sphere- and capsule-versus-box/mesh contacts: 'exact' (world/narrowphase.py: "
        "closest features found exactly) or 'mjx' (MJX 4.1's own, which misses overlaps of "
        "several mm at rims and corners)",
        choices=("exact", "mjx"),
    )
    backend: str = _f(
        "auto",
        "physics backend for banks: mjx, mujoco_c, or auto (by device)",
        choices=("auto", "mjx", "mujoco_c"),
    )
    batch_size: int = _f(256, "scenes settled at once", 1, 1 << 20)
    n_scenes: int = _f(200, "scenes in a training bank (§6.2 uses 200)", 1, 1 << 24)
    seed: int = _f(0, "bank seed", 0, 2**31 - 1)
    damping_tau_lin_s: float = _f(
        1.0,
        "free-body linear damping time constant (s): a light drag so piles come to rest",
        0.01,
        1e4,
    )
    damping_tau_ang_s: float = _f(
        0.15,
        "free-body angular damping time constant (s): stands in "
        "for rolling resistance (balls and capsules stop rolling)",
        0.01,
        1e4,
    )
    object_types: tuple = _f(
        ("all",),
        "object types in the slots, cycled (slot i gets type "
        "i mod len); 'all': the whole library (world/objects.py names)",
    )
    object_geoms: str = _f(
        "mesh",
        "how the tape roll and the plastic cup are built: 'mesh' (one convex mesh each) or "
        "'primitives' (capsules; MJX lets spheres and capsules sink into meshes)",
        choices=("mesh", "primitives"),
    )
    eval_distractors: tuple = _f((5, 15), "distractors per evaluation scene (§7: 5-15)", 0, 63)
    nlos_views: tuple = _f(
        (4, 5),
        "grid of downward views (x, y) over the workspace, at the "
        "lowest and highest tool height, that must not see an NLOS target",
    )
    nlos_retries: int = _f(
        20, "resampling rounds for scenes whose LOS/NLOS property fails", 0, 1000
    )

    def validate(self) -> None:
        if self.n_objects > self.n_slots:
            raise ConfigError(
                f"world.n_objects={self.n_objects} must be ≤ world.n_slots={self.n_slots}"
            )
        if self.min_piles > self.max_piles:
            raise ConfigError("world.min_piles must be ≤ world.max_piles")
        _check_len("world.workspace_m", self.workspace_m, 3, positive=True)
        _check_len("world.workspace_center_xy_m", self.workspace_center_xy_m, 2)
        _check_len("world.nlos_views", self.nlos_views, 2, positive=True)
        from rfusion_jax.world.objects import TYPE_NAMES  # NumPy only

        types = tuple(self.object_types)
        bad = [n for n in types if n not in TYPE_NAMES]
        if not types or (types != ("all",) and bad):
            raise ConfigError(
                f"world.object_types must be ['all'] or a non-empty list of type names from "
                f"{list(TYPE_NAMES)}, got {list(types)}"
            )


@dataclass(frozen=True)
class ToolConfig:
    """Wrist tool frame: camera and the two antennas, offsets in the tool frame (m).

    Tool frame: z points down the gripper's approach axis (towards the table when looking
    down), x along the gripper's closing direction at yaw 0.
    """

    camera_offset_m: tuple = _f((0.0, 0.06, 0.0), "camera origin in the tool frame (m)")
    tx_offset_m: tuple = _f((0.05, -0.04, 0.0), "tx antenna phase center in the tool frame (m)")
    rx_offset_m: tuple = _f((-0.05, -0.04, 0.0), "rx antenna phase center in the tool frame (m)")
    antenna_axis: tuple = _f((1.0, 0.0, 0.0), "linear polarization axis in the tool frame")
    height_range_m: tuple = _f((0.35, 0.65), "allowed tool height above the table (m)", 0.05, 2.0)

    def validate(self) -> None:
        for n in ("camera_offset_m", "tx_offset_m", "rx_offset_m", "antenna_axis"):
            _check_len(f"tool.{n}", getattr(self, n), 3)


@dataclass(frozen=True)
class CameraConfig:
    """Wrist depth camera proxy, RealSense D415-like (§6.1)."""

    width: int = _f(80, "depth image width in pixels (aspect follows the field of view)", 4, 1280)
    height: int = _f(48, "depth image height in pixels", 4, 720)
    fov_h_deg: float = _f(65.0, "horizontal field of view (deg)", 10.0, 120.0)
    fov_v_deg: float = _f(40.0, "vertical field of view (deg)", 10.0, 120.0)
    min_range_m: float = _f(0.16, "minimum depth (m); 0.16 in the D415's lowest-res mode", 0.0, 2.0)
    max_range_m: float = _f(3.0, "maximum depth (m); beyond is missing", 0.1, 20.0)
    noise: bool = _f(True, "apply the D415 noise model (off for parity tests)")
    noise_z2_coef: float = _f(0.0012, "depth noise std per z^2 (1/m): sigma = coef * z^2", 0.0, 0.1)
    grazing_cos: float = _f(
        0.15, "pixels whose |cos(incidence)| is below this go missing", 0.0, 1.0
    )
    edge_dropout: float = _f(0.3, "probability an object-edge pixel goes missing", 0.0, 1.0)
    cast: str = _f(
        "auto",
        "ray-cast form (the same image): broadcast (each type's geoms at once: accelerators), "
        "loop (one geom at a time: CPUs), auto (loop on a CPU backend)",
        choices=("auto", "broadcast", "loop"),
    )

    def validate(self) -> None:
        if self.min_range_m >= self.max_range_m:
            raise ConfigError("camera.min_range_m must be < camera.max_range_m")
        # square pixels: the grid's aspect must follow the field of view (DESIGN: 80 x 48)
        th = math.tan(math.radians(self.fov_h_deg) / 2)
        tv = math.tan(math.radians(self.fov_v_deg) / 2)
        px_aspect = (self.width / th) / (self.height / tv)  # fx / fy
        if not 0.85 <= px_aspect <= 1.0 / 0.85:
            w_fit = round(self.height * th / tv)
            raise ConfigError(
                f"camera.width={self.width} x camera.height={self.height} does not follow the "
                f"{self.fov_h_deg:g} x {self.fov_v_deg:g} deg field of view (pixel aspect fx/fy = "
                f"{px_aspect:.2f}, allowed 0.85..1.18); use camera.width={w_fit} for this height"
            )


@dataclass(frozen=True)
class RFConfig:
    """RFID round-trip ranging (§3, §4.3, §6.1) and its noise model."""

    delta_m: float = _f(
        0.035, "δ: the p90 of |round-trip error| at default settings (m)", 0.001, 1.0
    )
    noise_sigma_m: float = _f(
        0.01259,
        "Gaussian core std of the round-trip error (m); "
        "calibrated so that p90 = δ, see data/rf_calibration.json",
        0.0,
        1.0,
    )
    outlier_rate: float = _f(
        0.2128, "probability a range is a multipath outlier (calibrated)", 0.0, 1.0
    )
    outlier_halfwidth_m: float = _f(
        0.06361, "outliers are uniform over ±this (m) (calibrated)", 0.0, 5.0
    )
    calibration_file: str = _f(
        "",
        "JSON with fitted noise parameters ('packaged': "
        "rfusion_jax/data/rf_calibration.json); empty: the values above, "
        "whose defaults are the packaged fit",
    )
    tx_power_dbm: float = _f(
        0.0, "link budget reference: SNR of an aligned tag at ref range", -50.0, 50.0
    )
    snr_ref_db: float = _f(
        7.5,
        "SNR (dB) of an aligned, unoccluded tag with both antennas at "
        "ref_range_m: a few dB above threshold at typical standoff, so a tag "
        "at 30° stays valid and 60-120° fail without rotation (Table 1)",
        -20.0,
        60.0,
    )
    ref_range_m: float = _f(
        0.65,
        "reference one-way range for snr_ref_db (m): the typical "
        "standoff of this cell (the env keeps the tool 0.2 m above the pile "
        "top: antenna-tag distances have a median of ≈0.62-0.65 m)",
        0.05,
        5.0,
    )
    path_loss_exp: float = _f(2.0, "one-way path-loss exponent (backscatter: 2x in dB)", 1.0, 6.0)
    polarization_legs: int = _f(
        2,
        "links that pay the polarization mismatch: 2 = the backscatter link (the tag is "
        "powered through the mismatch on the downlink and re-radiates along its dipole on the "
        "uplink: cos^4 straight below, 12 dB at 60°); 1 = once (cos^2, 6 dB at 60°)",
        choices=(1, 2),
    )
    occlusion_db_per_obj: float = _f(
        0.3,
        "attenuation per object crossing an antenna-tag leg "
        "(dB): the paper's items (cloth, plastic, paper) are nearly "
        "transparent at 1 GHz; §9 localizes under piles",
        0.0,
        30.0,
    )
    snr_threshold_db: float = _f(
        3.0, "a measurement is valid at SNR ≥ this (dB) (§4.3)", -20.0, 40.0
    )
    fidelity: int = _f(
        1, "1: fast spheroid model with calibrated noise; 2: per-hop channels", choices=(1, 2)
    )
    band_mhz: tuple = _f((950.0, 1200.0), "hopping radio's band (MHz) (§6.1)", 1.0, 1e5)
    radio_band_mhz: tuple = _f((47.0, 6000.0), "what the radio can tune (BladeRF 2.0, MHz)")
    hop_step_mhz: float = _f(27.0, "hop step (MHz) (§6.1)", 0.1, 1000.0)
    low_hops_more_than: int = _f(
        5,
        "repeat the sweep if more than this many hops are low "
        "(§6.1 says 10, but its 950-1200 MHz / 27 MHz plan has 10 hops, "
        "so 'more than 10' never fires; 5 = half the hops keeps the rule "
        "live and leaves ≥ 5 hops, ≥ 108 MHz, for ranging); must be < "
        "the number of hops",
        0,
        1000,
    )
    max_repeats: int = _f(4, "sweep repeats before moving on (§6.1)", 0, 100)
    multipath_taps: int = _f(3, "multipath taps in the level-2 channel", 0, 32)
    multipath_excess_m: tuple = _f((0.05, 1.5), "excess path length range of taps (m)", 0.0, 100.0)
    multipath_rel_amp: tuple = _f(
        (0.00127, 0.127),
        "tap amplitude relative to LOS, "
        "log-uniform; hi tuned by scripts/calibrate_rf.py so the "
        "level-2 p90 = δ",
        0.0,
        10.0,
    )
    integration_gain_db: float = _f(
        20.0,
        "level 2: processing gain of a per-hop channel estimate over the tag's reply samples (dB)",
        0.0,
        60.0,
    )
    hop_snr_jitter_db: float = _f(
        2.0,
        "level 2: per-sweep, per-hop SNR jitter (dB std): "
        "interference, tag power-up; why a repeated sweep can help",
        0.0,
        20.0,
    )
    min_good_hops: int = _f(
        3, "level 2: a sweep needs at least this many hops ≥ threshold", 2, 1000
    )
    max_range_m: float = _f(
        4.0,
        "level 2 estimator: round-trip search range (m); < the "
        "ambiguity c / hop_step (27 MHz: 11.1 m)",
        0.1,
        1000.0,
    )
    range_grid_m: float = _f(
        0.02,
        "level 2 estimator: coarse grid step (m); well inside the main lobe c / bandwidth",
        1e-4,
        10.0,
    )
    refine_iters: int = _f(3, "level 2 estimator: phase-slope refinement iterations", 0, 50)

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

    ring_tol_m: float = _f(
        0.06,
        "tight ring tolerance (m): ≈4σ of the noise core, not δ; "
        "a candidate may disagree with a few rings at this width",
        0.001,
        1.0,
    )
    ring_tol_wide_m: float = _f(
        0.20,
        "wide ring tolerance (m): the noise model's outlier "
        "extent, so even one ring narrows candidates at keep_prob",
        0.001,
        2.0,
    )
    keep_prob: float = _f(
        0.99,
        "per-step probability, under the rf noise model, that the true "
        "tag survives the rings (sets the allowed disagreements)",
        0.5,
        0.9999,
    )
    max_disagree: int = _f(
        -1,
        "allowed disagreements per ring tier: -1 derives them from "
        "keep_prob and the rf noise model; ≥0 fixes them",
        -1,
        100,
    )
    unseen_height_m: float = _f(
        1.0,
        "out-of-view voxels up to this height above the table are "
        "candidates (one voxel: the paper's extended table plane; "
        "default: every unseen voxel, so raised out-of-view tags survive)",
        0.0,
        10.0,
    )
    carve_margin_m: float = _f(
        0.01,
        "free-space carving keeps this margin (m) in front of the "
        "observed surface, on top of half a voxel diagonal",
        0.0,
        0.5,
    )
    dop_cap: float = _f(30.0, "RF-DOP sigma cap: the value used while DOP is undefined", 1.0, 1e6)
    stop_same_point_m: float = _f(
        0.01, "vantage points closer than this (m) count as one", 0.0, 1.0
    )
    keep_frac: float = _f(0.4, "subsampling: fraction of dense points kept ('by 60%')", 0.01, 1.0)
    voxel_m: float = _f(0.02, "candidate grid resolution over the workspace (m)", 0.002, 0.2)
    n_clusters: int = _f(4, "k of k-means (footnote 2)", 1, 64)
    kmeans_iters: int = _f(8, "fixed k-means iterations", 1, 200)
    kmeans_points: int = _f(
        1024,
        "k-means runs on at most this many of the subsampled candidates, evenly spaced in grid "
        "order (0: all); bounds its cost on accelerators",
        0,
        32768,
    )
    irls_iters: int = _f(10, "robust least-squares iterations", 1, 200)
    huber_m: float = _f(0.02, "robust loss scale (m)", 1e-4, 1.0)
    outlier_m: float = _f(
        0.05, "residuals beyond this are rejected (m): ≈3.5σ of the noise core", 1e-3, 10.0
    )
    stop_move_m: float = _f(0.04, "stop rule X: estimates within X (m) (§8.2)", 0.0, 1.0)
    stop_consecutive: int = _f(2, "stop rule k: the last k estimates agree (§8.2)", 1, 20)
    stop_min_points: int = _f(3, "the stop rule fires only after this many distinct points", 1, 100)
    stop_min_valid: int = _f(
        6,
        "the stop rule fires only after this many valid ranges (0: no gate). With ~21 % "
        "outliers, 4 ranges leave one spare degree of freedom to reject one, and one of 4 is an "
        "outlier 62 % of the time; 6 leave three",
        0,
        100,
    )
    stop_max_sigma_m: float = _f(
        0.02,
        "the stop rule fires only once the estimate's predicted 3D std (noise core σ × the "
        "geometric dilution of its inlying ranges) is at most this (m; 0: no gate): close "
        "vantage points agree with each other long before they pin the tag down",
        0.0,
        1.0,
    )

    def validate(self) -> None:
        if self.ring_tol_wide_m < self.ring_tol_m:
            raise ConfigError(
                f"fusion.ring_tol_wide_m={self.ring_tol_wide_m} must be ≥ "
                f"fusion.ring_tol_m={self.ring_tol_m}"
            )


@dataclass(frozen=True)
class EnvConfig:
    """The retrieval RL problem (§4.2)."""

    action_extent_m: tuple = _f((0.40, 0.60, 0.05), "action grid extent x, y, z (m) (§4.2)")
    action_counts: tuple = _f((5, 5, 3), "grid points per axis (5x5x3 = 75 actions)")
    max_vantage_points: int = _f(13, "episode ends after this many vantage points (Fig. 8)", 1, 100)
    zeta: float = _f(5.0, "reward ζ for a grasp (§4.2)", -1e3, 1e3)
    beta: float = _f(1.0, "reward β per metre traveled", -1e3, 1e3)
    eta: float = _f(0.1, "reward η per vantage point", -1e3, 1e3)
    # "Grasped" (reward §4.2, footnote 8) is decided from the estimate alone: the grasp network
    # picks inside a 5 cm circular attention mask around it (§5, §6.3), so an estimate within
    # the mask radius of the tag puts the tag under the mask. Distance is to the closest point
    # of the tag rectangle, as the paper measures error (§7).
    grasp_tol_m: float = _f(
        0.05,
        "grasped if the estimate is within this of the tag (m): "
        "the 5 cm attention-mask radius (§6.3)",
        0.001,
        1.0,
    )
    pile_clearance_m: float = _f(
        0.20,
        "the tool stays this far above the top of the pile (m); "
        "≥ camera.min_range_m so the pile stays in depth range",
        0.0,
        1.0,
    )
    pregrasp_height_m: float = _f(0.15, "grasp point: estimate raised by this (m)", 0.0, 1.0)
    rotation_step_deg: float = _f(30.0, "orientation module rotation step (deg)", 1.0, 180.0)
    max_rotations: int = _f(6, "rotations per vantage point before moving on", 0, 36)
    reach: str = _f(
        "box",
        "where the tool may go: box (x, y over the workspace, tool.height_range_m above the "
        "table: the shipped policies were trained so) or ur5e (also within a downward-looking "
        "UR5e's reach, world/reach.py: a position out of reach is pulled toward the workspace "
        "center at its height; the box exceeds the arm's reach at its far, high corners)",
        choices=("box", "ur5e"),
    )
    rf_only: bool = _f(
        False,
        "localize from RF alone (trilateration over the workspace, no vision candidates): "
        "the RL-no-vision ablation (§9.2b); train it with train.feature_mask=rf_only",
    )
    stop_features: bool = _f(
        False,
        "show the policy how far the stop rule is from firing (feature layout 2: the latest "
        "estimate's predicted σ against fusion.stop_max_sigma_m, its move since the previous "
        "one against fusion.stop_move_m, valid ranges against fusion.stop_min_valid); "
        "layout 1 (off) is what the shipped policies were trained on",
    )
    valid_features: bool = _f(
        False,
        "show the policy which views will read the tag (feature valid_map, appended after the "
        "others: fusion.validity's chance of a valid range from each horizontal move of the "
        "action grid, the tag's dipole axis inferred from which past views were valid)",
    )
    dop_features: bool = _f(
        False,
        "show the policy what a range from each view would do to the fit (feature dop_map, "
        "appended last: the estimate's predicted σ after a range from each horizontal move "
        "of the action grid, and now, from the full JᵀJ of the valid ranges: the quantity "
        "the planner teacher ranks moves by)",
    )

    def validate(self) -> None:
        _check_len("env.action_extent_m", self.action_extent_m, 3)
        _check_len("env.action_counts", self.action_counts, 3)
        if any(int(c) < 1 for c in self.action_counts):
            raise ConfigError("env.action_counts entries must be ≥ 1")


@dataclass(frozen=True)
class TrainConfig:
    """Pure-JAX DQN (§4.2, §6.3)."""

    n_envs: int = _f(64, "parallel envs", 1, 1 << 22)
    total_steps: int = _f(20000, "env steps in total (all envs)", 1, 1 << 40)
    chunk_steps: int = _f(1000, "env steps per jitted chunk (logging, checkpoints)", 1, 1 << 30)
    buffer_size: int = _f(20000, "replay capacity (transitions)", 1, 1 << 30)
    min_buffer: int = _f(1000, "transitions before learning starts", 1, 1 << 30)
    batch_size: int = _f(128, "minibatch (§6.3)", 1, 1 << 20)
    lr: float = _f(1e-3, "Adam learning rate", 1e-7, 1.0)
    gamma: float = _f(0.9, "discount (§6.3)", 0.0, 1.0)
    eps_start: float = _f(1.0, "ε-greedy start", 0.0, 1.0)
    eps_end: float = _f(0.05, "ε-greedy end", 0.0, 1.0)
    eps_decay_frac: float = _f(0.5, "fraction of training over which ε decays", 0.0, 1.0)
    target_period: int = _f(250, "updates between target-network syncs", 1, 1 << 30)
    updates_per_step: int = _f(1, "gradient updates per vectorized env step", 1, 1000)
    hidden: tuple = _f((256, 256), "Q-network hidden sizes")
    double_dqn: bool = _f(True, "double-DQN targets")
    n_seeds: int = _f(1, "seeds trained at once (vmapped)", 1, 4096)
    seed: int = _f(0, "base seed", 0, 2**31 - 1)
    feature_mask: str = _f(
        "all", "features the policy sees: all or rf_only", choices=("all", "rf_only")
    )
    out_dir: str = _f("runs/default", "run folder (config, metrics, checkpoints, plots)")
    n_devices: int = _f(0, "devices the envs are sharded over (0: all local devices)", 0, 4096)
    max_grad_norm: float = _f(10.0, "gradient clipping by global norm", 1e-6, 1e6)
    checkpoint_every: int = _f(1, "chunks between checkpoints", 1, 1 << 30)
    eval_episodes: int = _f(
        256, "greedy episodes on held-out scenes at the end of a run", 0, 1 << 24
    )
    bank: str = _f(
        "",
        "pile bank of training scenes (.npz from `rfusion scenes`); empty: build "
        "world.n_scenes scenes (seed world.seed) into the run folder",
    )
    eval_bank: str = _f(
        "",
        "pile bank of held-out evaluation scenes (§7); empty: build "
        "train.eval_scenes scenes (seed eval.seed) into the run folder",
    )
    eval_scenes: int = _f(32, "evaluation scenes built when train.eval_bank is empty", 1, 1 << 20)
    teacher_frac: float = _f(
        0.0,
        "share of the ε-exploratory actions taken from the two-move geometry planner "
        "(agents/teacher.py) instead of uniformly at random; 0: plain ε-greedy",
        0.0,
        1.0,
    )
    teacher_lam: float = _f(
        0.05, "the teacher planner's λ: m of predicted σ per m of travel", 0.0, 10.0
    )
    teacher_togo: float = _f(
        0.0,
        "the teacher planner also charges λ · this · the distance left from its plan's end to "
        "the grasp point (d_total's last leg); 0: moves only",
        0.0,
        10.0,
    )
    teacher_pvalid: bool = _f(
        False,
        "the teacher planner ranks moves by their expected cost under its model of which "
        "views read the tag (agents/teacher.valid_prob) instead of assuming every range valid",
    )
    teacher_margin_w: float = _f(
        0.0,
        "weight of a large-margin loss (DQfD's J_E) that pulls the greedy action toward the "
        "planner's on every replayed state; the planner labels the states the agent itself "
        "visits, as DAgger does; 0: off",
        0.0,
        1e3,
    )
    teacher_margin: float = _f(
        0.8, "that loss's margin: how far (reward units) other actions must stay below", 0.0, 100.0
    )
    init_policy: str = _f(
        "",
        "policy .npz (from `rfusion train`) whose Q-network starts the online and target "
        "networks (fine-tuning, e.g. under other stop gates); empty: random initialization",
    )
    max_wall_s: float = _f(
        0.0,
        "stop after the chunk that passes this wall time (s), with a checkpoint and the "
        "policy so far exported (--resume continues); 0: no limit",
        0.0,
        1e9,
    )
    reset_frac: float = _f(
        1.0,
        "auto-reset budget: fraction of envs that can start a new "
        "episode per step without resetting all (BatchedAutoReset); 1: every "
        "env resets under a mask (AutoReset)",
        0.0,
        1.0,
    )

    def validate(self) -> None:
        if self.eps_end > self.eps_start:
            raise ConfigError(
                f"train.eps_end={self.eps_end} must be ≤ train.eps_start={self.eps_start}"
            )
        if self.min_buffer > self.buffer_size:
            raise ConfigError(
                f"train.min_buffer={self.min_buffer} exceeds train.buffer_size="
                f"{self.buffer_size}: learning would never start"
            )
        if self.buffer_size < self.n_envs:
            raise ConfigError(
                f"train.buffer_size={self.buffer_size} must be ≥ train.n_envs="
                f"{self.n_envs} (one replay row holds one step of every env)"
            )
        if not self.hidden or any(int(h) < 1 for h in self.hidden):
            raise ConfigError(f"train.hidden={self.hidden} must list positive layer widths")
        if self.reset_frac <= 0.0:
            raise ConfigError(f"train.reset_frac={self.reset_frac} must be > 0 (1: AutoReset)")


@dataclass(frozen=True)
class EvalConfig:
    """Evaluation of policies and the paper's experiments (§8, §9)."""

    n_trials: int = _f(1000, "trials per cell", 1, 1 << 24)
    seed: int = _f(1, "evaluation seed (scenes not seen in training)", 0, 2**31 - 1)
    policy: str = _f("", "policy file (.npz) or run folder; empty: the shipped checkpoint")
    out_dir: str = _f("reports/latest", "report folder")
    # Array baseline (§9.2a): the paper's 55 × 40 cm aperture; DESIGN puts the long side along
    # the workspace's long axis (world y: workspace_m = 0.7 × 1.0), so x spans 40, y spans 55.
    array_span_xy_m: tuple = _f((0.40, 0.55), "array baseline: 3x3 grid span in x, y (m)")
    array_height_m: float = _f(0.50, "array baseline: tool height above the table (m)", 0.0, 2.0)
    experiments: tuple = _f(
        ("fig8", "fig9", "fig10", "fig11", "fig12", "fig13", "fig14", "table1", "table2"),
        "experiments to run",
    )
    policy_rf_only: str = _f(
        "",
        "RL-no-vision policy (trained with train.feature_mask=rf_only): "
        ".npz or run folder; empty: that ablation is reported as missing",
    )
    bank: str = _f(
        "",
        "evaluation pile bank (.npz, §7 scenes); empty: build eval.n_scenes "
        "scenes (seed eval.seed) into the report folder",
    )
    n_scenes: int = _f(
        200,
        "evaluation scenes built when eval.bank is empty (cycled over the "
        "five scenario types; trials reuse them with new poses and noise)",
        5,
        1 << 24,
    )
    batch_size: int = _f(256, "trials per jitted batch", 1, 1 << 22)
    square_m: float = _f(0.6, "no-RL-vision: the paper's '0.6 m square' (§9.2b)", 0.01, 2.0)
    square_reading: str = _f(
        "diagonal",
        "square_m is the square's diagonal (it reproduces "
        "the paper's travel) or its side; the report shows both",
        choices=("diagonal", "side"),
    )
    stop_moves_cm: tuple = _f((1.0, 4.0, 6.0), "Fig. 9: stop-rule X values (cm)")
    stop_counts: tuple = _f((2, 3), "Fig. 9: stop-rule k values (consecutive estimates)")
    fig10_errors_cm: tuple = _f(
        (1.0, 2.0, 4.0, 8.0),
        "Fig. 10: injected localization errors (cm), in a random horizontal direction",
    )
    table1_angles_deg: tuple = _f(
        (0.0, 30.0, 60.0, 90.0, 120.0, 150.0), "Table 1: tag dipole angles from world x (deg)"
    )
    mask_radius_m: float = _f(
        0.05,
        "grasp attention mask radius around the estimate (m) "
        "(§6.3 '5 cm circular mask', read as a radius)",
        0.001,
        1.0,
    )
    finger_half_open_m: float = _f(
        0.04,
        "grasp quality: finger offset from the grasp center (m); Robotiq 2F-85 opens 8.5 cm",
        0.005,
        0.2,
    )
    grasp_clearance_m: float = _f(
        0.02,
        "grasp quality: height the center stands above both "
        "fingers' surface for full clearance (m)",
        0.001,
        0.5,
    )
    grasp_flat_m: float = _f(
        0.02, "grasp quality: 3x3 height range that scores 1/e (m)", 0.001, 0.5
    )
    grasp_noise_floor_m: float = _f(
        0.001,
        "grasp quality: clearance counts above this (m); under it is depth noise (the D415 "
        "model's σ is 0.15-0.3 mm at grasp-view range), which made bare table outscore the "
        "flat top of an item wider than the fingers",
        0.0,
        0.05,
    )
    # calibrated (DESIGN): retrieval from a paper-like estimate (true tag + 1.1 cm) over 100
    # §7 scenes of the five types aborts 3% of trials (paper: 2 of 50); 0.1/0.5 aborted 15%;
    # with grasp_noise_floor_m, reports/paper's 5000 such trials abort 2.7% (1.4 of 50)
    grasp_fail_min: float = _f(0.05, "chance a grasp of quality 1 holds nothing", 0.0, 1.0)
    grasp_fail_max: float = _f(0.3, "chance a grasp of quality 0 holds nothing", 0.0, 1.0)
    grasp_fail_power: float = _f(
        1.0, "fail chance = min + (max - min) (1 - quality)^power", 0.01, 100.0
    )
    abort_after: int = _f(
        3, "abort after this many consecutive grasps that hold nothing (§9.5)", 1, 100
    )
    max_picks: int = _f(15, "grasp attempts per trial before it counts as failed", 1, 1000)
    relocalize_check: str = _f(
        "range",
        "when a trial re-localizes (§5 'Recovering from errors'): 'range' = a new RF range at "
        "the grasp view before each re-attempt disagrees with the estimate by > check_tol_m; "
        "'oracle' = the true tag moved > moved_tol_m after a wrong pick",
        choices=("range", "oracle"),
    )
    check_tol_m: float = _f(
        0.06,
        "range check: re-localize when the view's round trip differs from the estimate's by "
        "more than this (m); the ring tolerance, ≈ 4σ of the noise core",
        0.0,
        1.0,
    )
    max_relocalizations: int = _f(
        3, "re-localizations per trial at most (range check and bare-mask check together)", 0, 100
    )
    relocalize_bare: bool = _f(
        True,
        "re-localize instead of grasping when the depth image shows bare table in the whole "
        "attention mask (grasping.bare_mask): the tag is on an item, so the estimate is wrong; "
        "a single range from above the estimate cannot see a horizontal error",
    )
    bare_table_m: float = _f(
        0.006,
        "bare-mask check: the mask's highest surface at most this far above the table (m); "
        "the thinnest item (the notebook) stands 16 mm, depth noise at 0.4 m is 0.2 mm",
        0.0,
        0.1,
    )
    moved_tol_m: float = _f(
        0.02,
        "oracle check: a target whose tag moved more than this after a pick is re-localized (m)",
        0.0,
        1.0,
    )
    resume: bool = _f(
        True,
        "reuse finished runs cached in eval.out_dir (run-*.npz) whose "
        "config and policy files match, so the suite can span several calls",
    )
    replot: bool = _f(
        False,
        "rebuild the report (tables, PNGs, REPORT.md) from eval.out_dir's "
        "results.npz and meta.json without running anything",
    )

    def validate(self) -> None:
        known = ("fig8", "fig9", "fig10", "fig11", "fig12", "fig13", "fig14", "table1", "table2")
        bad = [e for e in self.experiments if e not in known]
        if bad:
            raise ConfigError(f"eval.experiments has unknown {bad}; choose from {list(known)}")
        if self.grasp_fail_min > self.grasp_fail_max:
            raise ConfigError("eval.grasp_fail_min must be ≤ eval.grasp_fail_max")

        if not self.stop_moves_cm or not self.stop_counts or not self.fig10_errors_cm:
            raise ConfigError(
                "eval.stop_moves_cm, eval.stop_counts and eval.fig10_errors_cm must not be empty"
            )


@dataclass(frozen=True)
class Config:
    """The whole configuration; one section per stage."""

    world: WorldConfig = field(default_factory=WorldConfig)
    tool: ToolConfig = field(default_factory=ToolConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    rf: RFConfig = field(default_factory=RFConfig)
    fusion: FusionConfig = field(default_factory=FusionConfig)
    env: EnvConfig = field(default_factory=EnvConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    schema_version: int = _f(SCHEMA_VERSION, "config schema version", 1, None)

    def validate(self) -> None:
        if self.schema_version > SCHEMA_VERSION:
            raise ConfigError(
                f"schema_version={self.schema_version}: this rfusion_jax reads config schema "
                f"versions up to {SCHEMA_VERSION} (the file was written by a newer version)"
            )
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if dataclasses.is_dataclass(v) and hasattr(v, "validate"):
                v.validate()

    def to_dict(self) -> dict:
        return to_dict(self)

    def to_yaml(self) -> str:
        return yaml.safe_dump(self.to_dict(), sort_keys=False)

    def replace(self, **sections: Any) -> Config:
        return dataclasses.replace(self, **sections)


# --------------------------------------------------------------------------------------------
# Loading and validation
# --------------------------------------------------------------------------------------------


_SCI = re.compile(r"^[-+]?(\d+\.?\d*|\.\d+)[eE][-+]?\d+$")


def _yaml11_number(value: Any) -> Any:
    """YAML 1.1 (PyYAML) reads ``3e-4`` and ``1e6`` as strings (it wants ``3.0e-4``): take
    such a string as the number it spells, for number fields only."""
    if isinstance(value, str) and _SCI.match(value.strip()):
        return float(value)
    return value


def _check_len(name: str, v: Any, n: int, positive: bool = False) -> None:
    if len(v) != n:
        raise ConfigError(f"{name} must have {n} entries, got {len(v)}: {v}")
    if positive and any(float(x) <= 0 for x in v):
        raise ConfigError(f"{name} entries must be > 0, got {v}")


def _check_range_pair(name: str, v: Any, lo: float, hi: float) -> None:
    if len(v) != 2 or not (lo <= float(v[0]) <= float(v[1]) <= hi):
        raise ConfigError(
            f"{name} must be a pair (low, high) with {lo} ≤ low ≤ high ≤ {hi}, got {v}"
        )


def _type_of(cls: type, name: str) -> Any:
    hints = typing.get_type_hints(cls)
    return hints[name]


def _coerce(path: str, value: Any, typ: Any, f: dataclasses.Field) -> Any:
    """Check one leaf value against its declared type and range; return the stored form."""
    md = f.metadata
    if typ is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{path} must be true or false, got {value!r}")
    elif typ is int:
        value = _yaml11_number(value)
        if isinstance(value, bool) or not isinstance(value, int):
            if isinstance(value, float) and value.is_integer():
                value = int(value)
            else:
                raise ConfigError(f"{path} must be an integer, got {value!r}")
    elif typ is float:
        value = _yaml11_number(value)
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{path} must be a number, got {value!r}")
        value = float(value)
    elif typ is str:
        if not isinstance(value, str):
            raise ConfigError(f"{path} must be a string, got {value!r}")
    elif typ is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{path} must be a list, got {value!r}")
        value = tuple(value)
        default = f.default
        if isinstance(default, tuple) and default:
            kind = type(default[0])
            if kind in (int, float):
                value = tuple(_yaml11_number(x) for x in value)
            for x in value:
                if kind in (int, float) and (
                    isinstance(x, bool) or not isinstance(x, (int, float))
                ):
                    raise ConfigError(f"{path} must be a list of numbers, got {value!r}")
                if kind is str and not isinstance(x, str):
                    raise ConfigError(f"{path} must be a list of strings, got {value!r}")
            if kind is float:
                value = tuple(float(x) for x in value)
            elif kind is int:
                if any(isinstance(x, float) and not x.is_integer() for x in value):
                    raise ConfigError(f"{path} must be a list of integers, got {value!r}")
                value = tuple(int(x) for x in value)
    lo, hi, choices = md.get("lo"), md.get("hi"), md.get("choices")
    if choices is not None and value not in choices:
        raise ConfigError(f"{path}={value!r} is not allowed; choose one of {list(choices)}")
    if typ is tuple and lo is not None and hi is not None:  # a range: (low, high)
        _check_range_pair(path, value, lo, hi)
    if typ in (int, float) and (lo is not None or hi is not None):
        lo_ = -float("inf") if lo is None else lo
        hi_ = float("inf") if hi is None else hi
        if not (lo_ <= value <= hi_):
            raise ConfigError(f"{path}={value!r} is out of range; allowed [{lo}, {hi}]")
    return value


def from_dict(cls: type, data: dict | None, path: str = "") -> Any:
    """Build dataclass ``cls`` from a nested dict, validating every key and value."""
    data = {} if data is None else data
    if not isinstance(data, dict):
        raise ConfigError(f"{path or 'config'} must be a mapping, got {type(data).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        import difflib

        where = path or "the top level"
        near = {k: difflib.get_close_matches(str(k), list(fields), n=1) for k in unknown}
        hint = "".join(f" (did you mean {m[0]!r} for {k!r}?)" for k, m in near.items() if m)
        raise ConfigError(
            f"unknown key(s) {unknown} at {where}{hint}; valid keys: {sorted(fields)}"
        )
    kwargs = {}
    for name, value in data.items():
        f = fields[name]
        typ = _type_of(cls, name)
        sub = f"{path}.{name}" if path else name
        if dataclasses.is_dataclass(typ):
            kwargs[name] = from_dict(typ, value, sub)
        else:
            kwargs[name] = _coerce(sub, value, typ, f)
    obj = cls(**kwargs)
    return obj


def to_dict(obj: Any) -> Any:
    if dataclasses.is_dataclass(obj):
        return {f.name: to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, tuple):
        return [to_dict(x) for x in obj]
    return obj


def _parse_override(text: str) -> tuple[list[str], Any]:
    if "=" not in text:
        raise ConfigError(f"override {text!r} must look like section.key=value")
    key, raw = text.split("=", 1)
    parts = [p for p in key.strip().split(".") if p]
    if not parts:
        raise ConfigError(f"override {text!r} has an empty key")
    try:
        value = yaml.safe_load(raw) if raw.strip() else ""
    except yaml.YAMLError as e:
        raise ConfigError(f"override {text!r}: cannot parse value: {e}") from None
    return parts, value


def _merge(base: dict, upd: dict) -> dict:
    out = dict(base)
    for k, v in upd.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _merge(out[k], v)
        else:
            out[k] = v
    return out


def load_yaml(path: str | Path) -> dict:
    p = Path(path)
    if not p.exists():
        raise ConfigError(f"config file {p} does not exist")
    try:
        data = yaml.safe_load(p.read_text()) or {}
    except yaml.YAMLError as e:
        raise ConfigError(f"config file {p} is not valid YAML: {e}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"config file {p} must hold a mapping at the top level")
    base = data.pop("base", None)
    if base is not None:
        bp = (p.parent / base) if not Path(base).is_absolute() else Path(base)
        data = _merge(load_yaml(bp), data)
    return data


def load_config(
    path: str | Path | None = None, overrides: typing.Sequence[str] = (), data: dict | None = None
) -> Config:
    """Defaults ← YAML file (``base:`` key chains files) ← dict ← dotted overrides; validated."""
    merged: dict = {}
    if path is not None:
        merged = load_yaml(path)
    if data:
        merged = _merge(merged, data)
    for text in overrides:
        parts, value = _parse_override(text)
        d = merged
        for p in parts[:-1]:
            d = d.setdefault(p, {})
            if not isinstance(d, dict):
                raise ConfigError(f"override {text!r}: {p} is not a section")
        d[parts[-1]] = value
    cfg = from_dict(Config, merged)
    cfg.validate()
    return cfg


def with_pre_field_values(d: dict) -> dict:
    """A config dict stored in an artifact, with the fields it predates set to what it ran
    with (``PRE_FIELD_VALUES``) where that differs from today's default."""
    out = {k: dict(v) if isinstance(v, dict) else v for k, v in d.items()}
    for sec, vals in PRE_FIELD_VALUES.items():
        if isinstance(out.get(sec), dict):
            for k, v in vals.items():
                out[sec].setdefault(k, v)
    return out


def config_from_json(text: str) -> Config:
    """Rebuild a config stored in an artifact (checkpoint, bank manifest, policy file)."""
    return load_config(data=with_pre_field_values(json.loads(text)))


def describe(cfg: Any = Config, prefix: str = "") -> list[str]:
    """One line per key: dotted name, value, range and help (for ``rfusion config --keys``).

    ``cfg`` is a config (its values are listed, with the default beside any that differs) or a
    section class (its defaults)."""
    cls = cfg if isinstance(cfg, type) else type(cfg)
    lines = []
    for f in dataclasses.fields(cls):
        typ = _type_of(cls, f.name)
        name = f"{prefix}{f.name}"
        if dataclasses.is_dataclass(typ):
            lines += describe(typ if isinstance(cfg, type) else getattr(cfg, f.name), name + ".")
            continue
        md = f.metadata
        rng = ""
        if md.get("choices"):
            rng = f" one of {list(md['choices'])}"
        elif md.get("lo") is not None and md.get("hi") is not None:
            pair = typ is tuple and "a pair (low ≤ high)"
            rng = f" {pair or ''} in [{md['lo']}, {md['hi']}]".replace("  ", " ")
        elif md.get("lo") is not None or md.get("hi") is not None:
            rng = f" ≥ {md['lo']}" if md.get("lo") is not None else f" ≤ {md['hi']}"
        value = to_dict(f.default if isinstance(cfg, type) else getattr(cfg, f.name))
        default = to_dict(f.default)
        was = "" if value == default else f" (default {default!r})"
        lines.append(f"{name} = {value!r}{was}{rng}: {md.get('help', '')}")
    return lines


__all__ = [
    "SCHEMA_VERSION",
    "Config",
    "ConfigError",
    "WorldConfig",
    "ToolConfig",
    "CameraConfig",
    "RFConfig",
    "FusionConfig",
    "EnvConfig",
    "TrainConfig",
    "EvalConfig",
    "load_config",
    "load_yaml",
    "from_dict",
    "to_dict",
    "config_from_json",
    "with_pre_field_values",
    "describe",
]

_ = types  # keep import for annotations on older Pythons

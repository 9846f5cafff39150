"""RF round-trip ranging from the two wrist antennas (paper §3, §4.3, §6.1, footnote 11).

Level 1 (``cfg.rf.fidelity = 1``, the fast model the env uses):

* **Range**: tx and rx are separate antennas, so a measurement is the round trip
  ``d = |tag - tx| + |tag - rx|`` (a spheroid with foci tx, rx), plus noise.
* **Noise**: a heavy-tailed mixture, as multipath makes it: with probability
  ``outlier_rate`` a multipath outlier uniform over ``±outlier_halfwidth_m``, else a Gaussian core
  of std ``sigma_m``. Its parameters are fitted (``scripts/calibrate_rf.py``) from the channel
  level so that p90 |round-trip error| = δ at default settings, outliers included; the fit is
  stored in ``rfusion_jax/data/rf_calibration.json`` and copied into the ``cfg.rf`` defaults.
* **SNR** (dB): a link budget ``snr_ref_db`` for an aligned, unoccluded tag with both antennas
  at ``ref_range_m``; two-way path loss (falls with both |tag - tx| and |tag - rx|);
  polarization loss ``10 log10 |p_tag . p_ant|^2`` on each leg of the backscatter link (linear
  antennas: cos^4 psi in all straight below, ``polarization_legs``; it turns with the gripper's
  yaw); ``occlusion_db_per_obj`` per object whose bounding sphere cuts the
  tx-tag or tag-rx segment (the target itself excluded). Valid iff SNR >= ``snr_threshold_db``.
  An invalid measurement still carries a finite range (a multipath-outlier-like draw).

Level 2 (``fidelity = 2``): per-hop channel estimates over the hop plan with multipath and
thermal noise, the paper's hop rules and the Array-API estimator of ``rfusion_jax.radio``.

The world and the beliefs (docs/calibration.md): :func:`measure` takes the episode's drawn
world (``sensors.truth.WorldDraw``; None: the calibration), whose antenna positions, noise and
threshold make the reading, while the Measurement reports the calibrated antenna positions.

Everything here is Array API (NumPy or ``jax.numpy`` via ``xp_of``) and takes its random draws
as arguments; :func:`draw_noise` draws them from a ``numpy.random.Generator`` or a JAX ``key``
(JAX is imported lazily, only in that case). This module never imports JAX at import time: the
NumPy runtime's sim backend uses it.
"""

from __future__ import annotations

import functools
import json
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from rfusion_jax.config import Config, RFConfig, ToolConfig
from rfusion_jax.geometry import antenna_positions, tool_axis, tool_point
from rfusion_jax.radio.hopping import (
    ChannelDraws,
    channel_draw_spec,
    channel_draws_numpy,
    measure_channels,
)
from rfusion_jax.xp import xp_of

PACKAGED = "packaged"  # cfg.rf.calibration_file value naming the file shipped in the package
_POL_FLOOR = 1e-6  # cos^2 floor: -60 dB, so an orthogonal tag gives a finite SNR
_MIN_RANGE_M = 0.01  # path-loss distances are floored here (no log of zero)


class Measurement(NamedTuple):
    """One RF measurement per vantage point (a stable interface, docs/design.md).

    tx_m, rx_m: (..., 3) antenna phase centers (m); range_m: (...) measured round trip
    |tag - tx| + |tag - rx| (m), finite even when invalid; snr_db: (...) SNR (dB);
    valid: (...) bool, SNR >= threshold (and, at level 2, the sweep succeeded);
    channels: level 2 only, (..., K) complex per-hop channel estimates of the used sweep.
    """

    tx_m: Any
    rx_m: Any
    range_m: Any
    snr_db: Any
    valid: Any
    channels: Any = None


class NoiseParams(NamedTuple):
    """Level-1 round-trip noise: Gaussian core + uniform multipath outliers (m)."""

    sigma_m: float
    outlier_rate: float
    outlier_halfwidth_m: float


class Blockers(NamedTuple):
    """The objects that may occlude the tag: bounding spheres, which are in the scene, which
    one carries the tag (never counted as its own blocker).

    obj_center_m (..., N, 3), obj_radius_m (..., N), active (..., N) bool, target (...) int.
    """

    obj_center_m: Any
    obj_radius_m: Any
    active: Any
    target: Any


class RangeDraws(NamedTuple):
    """Random inputs of level 1. normal: (...) N(0, 1); uniform: (..., 2) U[0, 1)."""

    normal: Any
    uniform: Any


# --------------------------------------------------------------------------------------------
# Noise parameters and the calibration file
# --------------------------------------------------------------------------------------------


def packaged_calibration_path() -> Path:
    return Path(__file__).resolve().parents[1] / "data" / "rf_calibration.json"


def resolve_calibration_path(name: str) -> Path:
    """``"packaged"`` → the file shipped in ``rfusion_jax/data``; otherwise a path."""
    return packaged_calibration_path() if name == PACKAGED else Path(name)


@functools.lru_cache(maxsize=8)
def load_calibration(path: str) -> dict:
    """Read a calibration JSON written by ``scripts/calibrate_rf.py`` (cached per path)."""
    p = resolve_calibration_path(path)
    if not p.exists():
        raise FileNotFoundError(
            f"RF calibration file {p} does not exist; run "
            "scripts/calibrate_rf.py or set rf.calibration_file to ''"
        )
    try:
        doc = json.loads(p.read_text())
        lv1 = doc["level1"]
        NoiseParams(
            float(lv1["noise_sigma_m"]),
            float(lv1["outlier_rate"]),
            float(lv1["outlier_halfwidth_m"]),
        )
    except (ValueError, KeyError, TypeError) as e:
        raise ValueError(
            f"RF calibration file {p} is malformed ({e!r}); regenerate it with "
            "scripts/calibrate_rf.py"
        ) from None
    return doc


def noise_params(rf_cfg: RFConfig) -> NoiseParams:
    """Level-1 noise parameters: ``cfg.rf`` fields, or the calibration file when one is set.

    The ``cfg.rf`` defaults are the packaged calibration's values (a test holds them equal), so
    ``calibration_file = ''`` with default fields and ``calibration_file = 'packaged'`` agree.
    """
    if rf_cfg.calibration_file:
        lv1 = load_calibration(rf_cfg.calibration_file)["level1"]
        return NoiseParams(
            float(lv1["noise_sigma_m"]),
            float(lv1["outlier_rate"]),
            float(lv1["outlier_halfwidth_m"]),
        )
    return NoiseParams(
        float(rf_cfg.noise_sigma_m), float(rf_cfg.outlier_rate), float(rf_cfg.outlier_halfwidth_m)
    )


def error_cdf(x_m: Any, params: NoiseParams) -> Any:
    """P(|error| <= x) of the level-1 mixture, NumPy (for calibration and quantiles)."""
    from math import erf, sqrt

    x = np.asarray(x_m, dtype=np.float64)
    s, r, hw = params
    core = np.vectorize(lambda v: erf(v / (s * sqrt(2.0))) if s > 0 else float(v >= 0))(x)
    out = np.minimum(x / hw, 1.0) if hw > 0 else (x >= 0).astype(np.float64)
    return (1.0 - r) * core + r * out


def error_quantile_m(q: float, params: NoiseParams) -> float:
    """The q-quantile of |round-trip error| under the level-1 mixture (bisection)."""
    lo, hi = 0.0, max(10.0 * params.sigma_m, params.outlier_halfwidth_m, 1e-9)
    for _ in range(80):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if float(error_cdf(mid, params)) < q else (lo, mid)
    return 0.5 * (lo + hi)


# --------------------------------------------------------------------------------------------
# Deterministic parts
# --------------------------------------------------------------------------------------------


def _norm(xp: Any, v: Any) -> Any:
    return xp.sqrt(xp.sum(v * v, axis=-1))


def round_trip_m(tag_m: Any, tx_m: Any, rx_m: Any) -> Any:
    """True round trip |tag - tx| + |tag - rx| (m). tag, tx, rx: (..., 3) → (...)."""
    xp = xp_of(tag_m, tx_m, rx_m)
    return _norm(xp, tag_m - tx_m) + _norm(xp, tag_m - rx_m)


def _segment_hits(xp: Any, a: Any, b: Any, center: Any, radius: Any) -> Any:
    """Does the segment a→b (..., 3) cut the spheres center (..., N, 3), radius (..., N)?"""
    ab = (b - a)[..., None, :]
    ac = center - a[..., None, :]
    t = xp.sum(ac * ab, axis=-1) / xp.maximum(xp.sum(ab * ab, axis=-1), 1e-12)
    t = xp.clip(t, 0.0, 1.0)
    closest = a[..., None, :] + t[..., None] * ab
    return _norm(xp, closest - center) < radius


def count_blockers(
    tag_m: Any, tx_m: Any, rx_m: Any, obj_center_m: Any, obj_radius_m: Any, active: Any, target: Any
) -> Any:
    """Objects between the antennas and the tag, counted on both legs (tx→tag and tag→rx).

    tag, tx, rx: (..., 3); obj_center_m (..., N, 3), obj_radius_m (..., N) bounding spheres;
    active (..., N) bool; target (...) int index of the tagged object (never counted).
    → (...) int32 number of (object, leg) pairs whose sphere cuts the leg.
    """
    xp = xp_of(tag_m, tx_m, rx_m, obj_center_m, obj_radius_m, active, target)
    n = obj_radius_m.shape[-1]
    not_target = xp.arange(n) != xp.asarray(target)[..., None]
    keep = xp.asarray(active, dtype=bool) & not_target
    hits_tx = _segment_hits(xp, tx_m, tag_m, obj_center_m, obj_radius_m) & keep
    hits_rx = _segment_hits(xp, tag_m, rx_m, obj_center_m, obj_radius_m) & keep
    return (
        xp.sum(hits_tx.astype(xp.int32), axis=-1) + xp.sum(hits_rx.astype(xp.int32), axis=-1)
    ).astype(xp.int32)


def polarization_db(tag_axis: Any, ant_axis: Any) -> Any:
    """Polarization loss 10 log10 |p_tag . p_ant|^2 (dB, <= 0). Axes (..., 3), any length."""
    xp = xp_of(tag_axis, ant_axis)
    c = xp.sum(tag_axis * ant_axis, axis=-1) / xp.maximum(
        _norm(xp, tag_axis) * _norm(xp, ant_axis), 1e-12
    )
    return 10.0 * xp.log10(xp.maximum(c * c, _POL_FLOOR))


def snr_db(
    tag_m: Any,
    tag_axis: Any,
    tx_m: Any,
    rx_m: Any,
    ant_axis: Any,
    n_blockers: Any,
    rf_cfg: RFConfig,
) -> Any:
    """SNR (dB) of the tag's reply: link budget − two-way path loss − polarization − blockers.

    tag, tag_axis, tx, rx, ant_axis: (..., 3); n_blockers (...) (from :func:`count_blockers`).
    ``snr_ref_db`` holds for an aligned, unoccluded tag with |tag−tx| = |tag−rx| = ref_range_m;
    each leg loses ``10 * path_loss_exp * log10(d / ref_range_m)`` dB.
    """
    xp = xp_of(tag_m, tag_axis, tx_m, rx_m, ant_axis, n_blockers)
    d_tx = xp.maximum(_norm(xp, tag_m - tx_m), _MIN_RANGE_M)
    d_rx = xp.maximum(_norm(xp, tag_m - rx_m), _MIN_RANGE_M)
    ref = float(rf_cfg.ref_range_m)
    path_db = 10.0 * float(rf_cfg.path_loss_exp) * (xp.log10(d_tx / ref) + xp.log10(d_rx / ref))
    occ_db = float(rf_cfg.occlusion_db_per_obj) * xp.asarray(n_blockers, dtype=d_tx.dtype)
    # polarization: the antenna's field at the tag is its axis projected normal to the line of
    # sight (a linear antenna radiates no field along its propagation direction). A backscatter
    # link pays the mismatch twice: the tag is powered through it on the downlink (tx leg) and
    # re-radiates along its dipole on the uplink (rx leg), so straight below the antennas an
    # angle psi costs cos^4(psi) (polarization_legs = 2); polarization_legs = 1 averages the
    # two legs' losses instead (cos^2(psi))
    pol_db = (
        0.5
        * float(rf_cfg.polarization_legs)
        * (
            polarization_db(tag_axis, field_axis(ant_axis, tx_m, tag_m))
            + polarization_db(tag_axis, field_axis(ant_axis, rx_m, tag_m))
        )
    )
    return float(rf_cfg.snr_ref_db) - path_db + pol_db - occ_db


def field_axis(ant_axis: Any, ant_m: Any, tag_m: Any) -> Any:
    """Direction (..., 3) of a linear antenna's field at the tag: ``ant_axis`` with its
    component along the antenna→tag line of sight removed (unit length; the axis itself when
    the tag lies on the axis, where no field reaches it anyway)."""
    xp = xp_of(ant_axis, ant_m, tag_m)
    k = tag_m - ant_m
    k = k / xp.maximum(_norm(xp, k), 1e-9)[..., None]
    a = ant_axis / xp.maximum(_norm(xp, ant_axis), 1e-12)[..., None]
    e = a - xp.sum(a * k, axis=-1)[..., None] * k
    n = _norm(xp, e)
    return xp.where((n > 1e-6)[..., None], e / xp.maximum(n, 1e-6)[..., None], a)


def range_noise_m(draws: RangeDraws, params: NoiseParams) -> Any:
    """Round-trip error (m) from the draws: outlier (uniform ±hw) w.p. rate, else N(0, σ²)."""
    xp = xp_of(draws.normal, draws.uniform)
    sigma, rate, hw = params
    outlier = draws.uniform[..., 0] < rate
    return xp.where(outlier, hw * (2.0 * draws.uniform[..., 1] - 1.0), sigma * draws.normal)


def link(
    tag_m: Any,
    tag_axis: Any,
    tool_pos_m: Any,
    yaw_rad: Any,
    blockers: Blockers,
    cfg: Config,
    world: Any = None,
) -> tuple:
    """Deterministic geometry of a measurement: (tx (...,3), rx (...,3), true range (...),
    SNR dB (...)), from the antennas' TRUE positions. Same arguments as :func:`measure`
    without the draws."""
    return _link(tag_m, tag_axis, tool_pos_m, yaw_rad, blockers, cfg, world)[:4]


def true_antenna_positions(
    tool_pos_m: Any, yaw_rad: Any, tool_cfg: ToolConfig, world: Any, xp: Any
) -> tuple:
    """(tx, rx) world positions (..., 3) of the antennas' TRUE phase centers: the world's
    (``sensors.truth.WorldDraw`` offsets), or the calibrated ones when ``world`` is None."""
    if world is None:
        return antenna_positions(tool_pos_m, yaw_rad, tool_cfg, xp)
    return (
        tool_point(tool_pos_m, yaw_rad, world.tx_offset_m, xp),
        tool_point(tool_pos_m, yaw_rad, world.rx_offset_m, xp),
    )


def _link(
    tag_m: Any,
    tag_axis: Any,
    tool_pos_m: Any,
    yaw_rad: Any,
    blockers: Blockers,
    cfg: Config,
    world: Any = None,
) -> tuple:
    xp = xp_of(tag_m, tag_axis, tool_pos_m, yaw_rad, blockers.obj_center_m, blockers.obj_radius_m)
    tx, rx = true_antenna_positions(tool_pos_m, yaw_rad, cfg.tool, world, xp)
    ant_axis = tool_axis(yaw_rad, cfg.tool.antenna_axis, xp)
    n_blk = count_blockers(tag_m, tx, rx, *blockers)
    snr = snr_db(tag_m, tag_axis, tx, rx, ant_axis, n_blk, cfg.rf)
    return tx, rx, round_trip_m(tag_m, tx, rx), snr, n_blk


def measure(
    tag_m: Any,
    tag_axis: Any,
    tool_pos_m: Any,
    yaw_rad: Any,
    blockers: Blockers,
    draws: Any,
    cfg: Config,
    world: Any = None,
) -> Measurement:
    """One round-trip measurement per batch element.

    tag_m (..., 3) tag position; tag_axis (..., 3) dipole (long side) direction; tool_pos_m
    (..., 3) and yaw_rad (...) the tool pose (see ``geometry``); ``blockers`` the objects'
    bounding spheres and the tagged one (:class:`Blockers`); draws from :func:`draw_noise`
    (``RangeDraws`` at level 1, ``radio.hopping.ChannelDraws`` at level 2); cfg the full
    config (``cfg.tool``, ``cfg.rf``; the simulator passes ``sensors.truth.world_config``'s).
    ``world``: the drawn world (``sensors.truth.WorldDraw``; None: the calibrated one). The
    range, SNR and validity come from the world (the antennas' true positions, its noise and
    threshold); the returned tx_m, rx_m are the CALIBRATED antenna positions, which is what
    the system believes it measured from.
    """
    tx, rx, true_m, snr, n_blk = _link(tag_m, tag_axis, tool_pos_m, yaw_rad, blockers, cfg, world)
    if world is not None:  # the system knows only its calibrated antenna offsets
        tx, rx = antenna_positions(tool_pos_m, yaw_rad, cfg.tool, xp_of(tx, rx))
    if int(cfg.rf.fidelity) == 2:
        loss_db = float(cfg.rf.occlusion_db_per_obj) * n_blk.astype(true_m.dtype)
        return Measurement(tx, rx, *measure_channels(true_m, snr, draws, cfg.rf, loss_db))
    xp = xp_of(true_m, draws.normal)
    if world is None:
        params = noise_params(cfg.rf)
        valid = snr >= float(cfg.rf.snr_threshold_db)
        junk_hw = max(params.outlier_halfwidth_m, 3.0 * params.sigma_m)
    else:
        params = NoiseParams(world.sigma_m, world.outlier_rate, world.outlier_halfwidth_m)
        valid = snr >= world.snr_threshold_db
        junk_hw = xp.maximum(params.outlier_halfwidth_m, 3.0 * params.sigma_m)
    err = range_noise_m(draws, params)
    junk = junk_hw * (2.0 * draws.uniform[..., 1] - 1.0)
    range_m = xp.maximum(true_m + xp.where(valid, err, junk), 0.0)
    return Measurement(tx, rx, range_m.astype(true_m.dtype), snr, valid)


# --------------------------------------------------------------------------------------------
# Random draws
# --------------------------------------------------------------------------------------------


def draw_noise(key_or_rng: Any, shape: tuple = (), cfg: Config | None = None) -> Any:
    """Random inputs of :func:`measure` for a batch of ``shape``.

    ``key_or_rng``: a ``numpy.random.Generator`` (NumPy arrays) or a JAX PRNG key (JAX arrays,
    float32; JAX is imported here, lazily). ``cfg``: the full config; at ``rf.fidelity = 2``
    the draws are the channel level's ``ChannelDraws``; otherwise (or ``cfg=None``)
    ``RangeDraws``.
    """
    shape = tuple(shape)
    if cfg is not None and int(cfg.rf.fidelity) == 2:
        return _draw_channels(key_or_rng, shape, cfg.rf)
    if isinstance(key_or_rng, np.random.Generator):
        return RangeDraws(key_or_rng.standard_normal(shape), key_or_rng.random(shape + (2,)))
    import jax

    k_n, k_u = jax.random.split(key_or_rng)
    return RangeDraws(jax.random.normal(k_n, shape), jax.random.uniform(k_u, shape + (2,)))


def _draw_channels(key_or_rng: Any, shape: tuple, rf_cfg: RFConfig) -> Any:
    if isinstance(key_or_rng, np.random.Generator):
        return channel_draws_numpy(key_or_rng, shape, rf_cfg)
    import jax

    spec = channel_draw_spec(shape, rf_cfg)

    keys = jax.random.split(key_or_rng, len(spec))
    return ChannelDraws(
        **{
            name: (jax.random.normal(k, s) if kind == "normal" else jax.random.uniform(k, s))
            for k, (name, (s, kind)) in zip(keys, spec.items(), strict=True)
        }
    )


def measure_key(
    key: Any,
    tag_m: Any,
    tag_axis: Any,
    tool_pos_m: Any,
    yaw_rad: Any,
    blockers: Blockers,
    cfg: Config,
) -> Measurement:
    """JAX convenience: draw with ``key`` (batch shape from ``yaw_rad``) and :func:`measure`."""
    import jax.numpy as jnp

    draws = draw_noise(key, jnp.shape(yaw_rad), cfg)
    return measure(tag_m, tag_axis, tool_pos_m, yaw_rad, blockers, draws, cfg)


def measure_tag(
    cfg: Config,
    rng: Any,
    tag_m: Any,
    tag_axis: Any,
    tool_m: Any,
    yaw_rad: float,
    blockers: Blockers | None = None,
    world: Any = None,
) -> Measurement:
    """One reading of the RF model (:func:`measure` on NumPy draws from ``rng``, a Generator)
    of a tag at ``tag_m`` (3,) with its dipole along ``tag_axis`` (3,), from the tool at
    ``tool_m`` (3,), ``yaw_rad``. ``blockers``: the objects that may occlude it, unbatched
    (obj_center_m (N, 3), obj_radius_m (N,), active (N,), the tag's slot); None: nothing does.
    ``world``: the drawn world (``sensors.truth.WorldDraw``, NumPy; None: the calibrated one),
    with ``cfg`` the simulator's (``sensors.truth.world_config``)."""
    if blockers is None:
        blockers = Blockers(np.zeros((1, 3)), np.zeros(1), np.zeros(1, bool), 0)
    obj_pos, obj_radius, active, slot = blockers
    m = measure(
        np.asarray(tag_m, np.float32)[None],
        np.asarray(tag_axis, np.float32)[None],
        np.asarray(tool_m, np.float32)[None],
        np.array([yaw_rad], np.float32),
        Blockers(
            np.asarray(obj_pos, np.float32)[None],
            np.asarray(obj_radius, np.float32)[None],
            np.asarray(active, bool)[None],
            np.array([int(slot)]),
        ),
        draw_noise(rng, (1,), cfg),
        cfg,
        world,
    )
    return Measurement(
        np.asarray(m.tx_m[0], np.float32),
        np.asarray(m.rx_m[0], np.float32),
        np.float32(m.range_m[0]),
        float(m.snr_db[0]),
        bool(m.valid[0]),
    )

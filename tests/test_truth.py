"""The world apart from the beliefs (``cfg.truth``, ``sensors.truth``): a world-only
perturbation leaves every belief unchanged while the simulated measurements change the way its
key says; draws stay in their ranges; the defaults reproduce HEAD's numbers exactly.

NumPy paths only (the RF model, the CPU reference's MuJoCo C renderer, the twin): no JAX
compile. ``tests/data/truth_defaults.npz`` was written by the code before ``truth`` existed
(commit 9163328: the CPU reference's env steps, the twin's readings and depth images, level-2
readings, at the defaults), from the same calls as :func:`default_outputs`.
"""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

import numpy as np
import pytest

from rfusion_jax.config import Config, ConfigError, TruthConfig, load_config, to_dict
from rfusion_jax.env.core import assimilate, world_scene
from rfusion_jax.env.cpu_reference import CpuReferenceEnv
from rfusion_jax.fusion.validity import best_yaw_snr_db
from rfusion_jax.geometry import antenna_positions
from rfusion_jax.runtime.backends.sim import Twin
from rfusion_jax.sensors.rf import (
    Blockers,
    RangeDraws,
    measure,
    measure_tag,
    round_trip_m,
    true_antenna_positions,
)
from rfusion_jax.sensors.truth import (
    draw_world,
    tag_normal,
    world_config,
    world_from_uniforms,
)

ROOT = Path(__file__).resolve().parents[1]
SNAPSHOT = Path(__file__).parent / "data" / "truth_defaults.npz"
SMALL_IMAGE = ("camera.width=32", "camera.height=20", "fusion.voxel_m=0.05")
# every drawn key perturbed: a world far from the calibration
STRESS = (
    "truth.rf_sigma_scale=[0.5, 2.0]",
    "truth.outlier_frac=[0.05, 0.35]",
    "truth.outlier_halfwidth_m=[0.15, 0.25]",
    "truth.snr_offset_db=[-3, 3]",
    "truth.depth_noise_scale=[1, 3]",
    "truth.camera_pos_err_m=[0.005, 0.01]",
    "truth.camera_rot_err_deg=[1, 2]",
    "truth.antenna_pos_err_m=[0.005, 0.01]",
    "truth.tag_standoff_m=[0.0, 0.02]",
)
TAG, AXIS, TOOL = np.array([0.55, 0.0, 0.05]), np.array([1.0, 0.0, 0.0]), np.array([0.5, 0.02, 0.5])


@pytest.fixture(scope="module")
def cfg(small_cfg):
    return load_config(data=to_dict(small_cfg), overrides=list(SMALL_IMAGE))


def with_truth(cfg: Config, *overrides: str) -> Config:
    return load_config(data=to_dict(cfg), overrides=list(overrides))


def fixed_world(cfg: Config, direction=(0.0, 0.0, 1.0)):
    """The world of ``cfg.truth`` with every drawn direction ``direction`` and u = 0.5."""
    normals = np.tile(np.asarray(direction, np.float64), (4, 1))
    return world_from_uniforms(cfg, np.full(10, 0.5), normals)


def default_outputs(cfg: Config, bank, cell) -> dict:
    """The simulator's outputs that tests/data/truth_defaults.npz holds (same calls)."""
    out = {"bank_obj_pos": bank.obj_pos, "bank_target": bank.target}
    ref = CpuReferenceEnv(cfg, bank, cell, n_threads=1)
    rng = np.random.default_rng(2)
    data, obs, *_ = ref.reset(rng)
    out["cpu_obs0"] = obs
    for t in range(2):
        data, obs, *_ = ref.move(data, 11 + 13 * t, ref.draws(rng))
        out[f"cpu_obs{t + 1}"] = obs
    out["cpu_range"], out["cpu_valid"] = data.hist_range_m, data.hist_valid
    out["cpu_est"] = data.estimate_m
    tw = Twin(cfg, bank, scene=1, seed=3, cell=cell)
    for i, p in enumerate([[0.5, 0.0, 0.5], [0.6, 0.1, 0.45]]):
        tw.move_to(np.asarray(p, np.float32), 0.3 * i)
        m = tw.measure()
        out[f"twin_m{i}"] = np.array([*m.tx_m, *m.rx_m, m.range_m, m.snr_db, m.valid], np.float64)
        out[f"twin_depth{i}"] = tw.depth()
    cfg2 = cfg.replace(rf=dataclasses.replace(cfg.rf, fidelity=2))
    r2 = np.random.default_rng(4)
    out["level2"] = np.array(
        [[float(x) for x in measure_tag(cfg2, r2, TAG, AXIS, TOOL, 0.2 * i)[2:5]] for i in range(3)]
    )
    return out


# ------------------------------------------------------------------------- the defaults


def test_defaults_reproduce_the_calibrated_world_exactly(cfg, small_bank, small_cell):
    assert cfg.truth == TruthConfig() and cfg.truth.is_calibrated()
    assert draw_world(cfg, np.random.default_rng(0)) is None  # nothing drawn, nothing applied
    assert world_config(cfg) is cfg
    want = np.load(SNAPSHOT)
    have = default_outputs(cfg, small_bank, small_cell)
    assert np.array_equal(want["bank_obj_pos"], have["bank_obj_pos"]), "the bank itself changed"
    assert set(want.files) == set(have)
    diff = [k for k in want.files if not np.array_equal(want[k], have[k])]
    assert not diff, f"the simulator's default outputs changed: {diff}"


# ------------------------------------------------------------------------- the beliefs


def test_a_world_only_perturbation_leaves_every_belief_unchanged(cfg, small_bank, small_cell):
    """Every section but ``truth`` is equal, the system-side code never reads ``truth``, and
    the system's computations (fusion, features, localization, the stop rule, the validity
    model) give equal outputs on equal measurements."""
    pert = with_truth(cfg, *STRESS)
    for f in dataclasses.fields(Config):
        if f.name != "truth":
            assert getattr(pert, f.name) == getattr(cfg, f.name), f.name
    belief_code = [*(ROOT / "rfusion_jax" / "fusion").glob("*.py")]
    belief_code += [*(ROOT / "rfusion_jax" / "planner").glob("*.py")]
    belief_code += [ROOT / "rfusion_jax" / p for p in ("grasping.py", "runtime/loop.py")]
    readers = [p.name for p in belief_code if re.search(r"\.truth\b|sensors\.truth", p.read_text())]
    assert not readers, f"system-side code reads the world's truth: {readers}"
    # the same measurements through the system's side of a vantage point, both configs
    ref = CpuReferenceEnv(cfg, small_bank, small_cell, n_threads=1)
    data, *_ = ref.reset(np.random.default_rng(5))
    pos, yaw = data.tool_pos_m, data.tool_yaw_rad
    tx, rx = antenna_positions(pos, yaw, cfg.tool, np)
    depth = ref.render(np.random.default_rng(6), data.scene, pos, yaw)
    km = np.random.default_rng(7).random(int(cfg.fusion.n_clusters)).astype(np.float32)
    args = (data, pos, yaw, 0, tx, rx, np.float32(0.8), np.bool_(True), depth, km, np)
    d0, obs0, done0 = assimilate(cfg, *args)
    d1, obs1, done1 = assimilate(pert, *args)
    assert np.array_equal(obs0, obs1) and bool(done0) == bool(done1)
    assert np.array_equal(d0.estimate_m, d1.estimate_m)
    axes = np.eye(3, dtype=np.float32)
    snr = [
        best_yaw_snr_db(c, TAG.astype(np.float32), axes, TOOL, np.float32(0.0)) for c in (cfg, pert)
    ]
    assert np.array_equal(*snr)


# ------------------------------------------------------------------------- the draws


def test_draws_stay_in_their_ranges_and_a_zero_width_range_is_fixed(cfg):
    pert = with_truth(cfg, *STRESS)
    r = pert.truth.ranges()
    sigma0 = cfg.rf.noise_sigma_m
    for seed in range(20):
        w = draw_world(pert, np.random.default_rng(seed))
        assert r["rf_sigma_scale"][0] * sigma0 <= w.sigma_m * (1 + 1e-6)
        assert w.sigma_m <= r["rf_sigma_scale"][1] * sigma0 * (1 + 1e-6)
        assert r["outlier_frac"][0] <= w.outlier_rate <= r["outlier_frac"][1]
        thr = w.snr_threshold_db - cfg.rf.snr_threshold_db
        assert r["snr_offset_db"][0] - 1e-5 <= thr <= r["snr_offset_db"][1] + 1e-5
        for name, base, key in (
            ("camera_offset_m", cfg.tool.camera_offset_m, "camera_pos_err_m"),
            ("tx_offset_m", cfg.tool.tx_offset_m, "antenna_pos_err_m"),
            ("rx_offset_m", cfg.tool.rx_offset_m, "antenna_pos_err_m"),
        ):
            err = np.linalg.norm(getattr(w, name) - np.asarray(base))
            assert r[key][0] - 1e-6 <= err <= r[key][1] + 1e-6, name
        rot = np.asarray(w.camera_rot, np.float64)
        assert np.allclose(rot @ rot.T, np.eye(3), atol=1e-6)
        angle = np.degrees(np.arccos(np.clip((np.trace(rot) - 1) / 2, -1, 1)))
        assert r["camera_rot_err_deg"][0] - 1e-3 <= angle <= r["camera_rot_err_deg"][1] + 1e-3
    # zero-width ranges: the same world from any seed
    fixed = with_truth(cfg, "truth.rf_sigma_scale=[1.5, 1.5]", "truth.camera_rot_err_deg=[0, 0]")
    a, b = (draw_world(fixed, np.random.default_rng(s)) for s in (1, 2))
    assert np.float32(a.sigma_m) == np.float32(b.sigma_m) == np.float32(sigma0) * np.float32(1.5)
    assert np.array_equal(a.camera_rot, np.eye(3)) and np.array_equal(a.tx_offset_m, b.tx_offset_m)
    assert np.array_equal(a.tx_offset_m, np.float32(cfg.tool.tx_offset_m))
    assert a.outlier_rate == np.float32(cfg.rf.outlier_rate)  # −1: the calibrated value


def test_truth_keys_are_checked(cfg):
    with pytest.raises(ConfigError, match="truth.outlier_frac"):
        with_truth(cfg, "truth.outlier_frac=[-1, 0.3]")
    with pytest.raises(ConfigError, match="level-1"):
        with_truth(cfg, "truth.rf_fidelity=2", "truth.rf_sigma_scale=[2, 2]")
    with pytest.raises(ConfigError, match="fixed"):
        with_truth(cfg, "rf.fidelity=2", "truth.snr_offset_db=[-3, 3]")
    lv2 = with_truth(cfg, "truth.rf_fidelity=2", "truth.snr_offset_db=[3, 3]")
    sim = world_config(lv2)  # the world's level and threshold, for the simulator only
    assert (sim.rf.fidelity, sim.rf.snr_threshold_db) == (2, cfg.rf.snr_threshold_db + 3)
    assert (lv2.rf.fidelity, lv2.rf.snr_threshold_db) == (1, cfg.rf.snr_threshold_db)


# ------------------------------------------------------------------------- the measurements


def _ranges(cfg: Config, world, n: int = 2000, seed: int = 0):
    rng = np.random.default_rng(seed)
    draws = RangeDraws(rng.standard_normal(n), rng.random((n, 2)))
    b = Blockers(np.zeros((n, 1, 3)), np.zeros((n, 1)), np.zeros((n, 1), bool), np.zeros(n, int))
    tile = lambda v: np.tile(np.asarray(v, np.float32), (n, 1))  # noqa: E731
    return measure(tile(TAG), tile(AXIS), tile(TOOL), np.zeros(n, np.float32), b, draws, cfg, world)


def test_rf_noise_keys_scale_the_simulated_errors(cfg):
    clean = ("truth.outlier_frac=[0, 0]",)
    base = _ranges(cfg, fixed_world(with_truth(cfg, *clean)))
    true_m = float(round_trip_m(TAG, *antenna_positions(TOOL, 0.0, cfg.tool, np)))
    assert bool(base.valid.all())
    e1 = base.range_m - true_m
    e2 = _ranges(cfg, fixed_world(with_truth(cfg, *clean, "truth.rf_sigma_scale=[2, 2]"))).range_m
    np.testing.assert_allclose(e2 - true_m, 2.0 * e1, atol=2e-6)  # the same draws, σ × 2
    assert abs(np.std(e1) / cfg.rf.noise_sigma_m - 1.0) < 0.06
    wide = ("truth.outlier_frac=[0.35, 0.35]", "truth.outlier_halfwidth_m=[0.25, 0.25]")
    out = _ranges(cfg, fixed_world(with_truth(cfg, *wide)))
    far = 5 * cfg.rf.noise_sigma_m  # beyond 5σ: the outliers past it, uniform over ±25 cm
    share = np.mean(np.abs(out.range_m - true_m) > far)
    assert abs(share - 0.35 * (1 - far / 0.25)) < 0.03
    # the SNR threshold: +40 dB leaves no range valid, the calibration's reading all valid
    strict = _ranges(cfg, fixed_world(with_truth(cfg, "truth.snr_offset_db=[40, 40]")), n=10)
    assert not strict.valid.any() and bool(_ranges(cfg, None, n=10).valid.all())


def test_antenna_offsets_move_the_round_trip_but_not_the_reported_antennas(cfg):
    exact = ("truth.rf_sigma_scale=[0, 0]", "truth.outlier_frac=[0, 0]")
    world = fixed_world(with_truth(cfg, *exact, "truth.antenna_pos_err_m=[0.01, 0.01]"))
    m = measure_tag(cfg, np.random.default_rng(0), TAG, AXIS, TOOL, 0.0, None, world)
    m0 = measure_tag(cfg, np.random.default_rng(0), TAG, AXIS, TOOL, 0.0)
    tx, rx = antenna_positions(TOOL, 0.0, cfg.tool, np)
    np.testing.assert_array_equal(m.tx_m, m0.tx_m)  # the system believes the calibration
    np.testing.assert_allclose(m.tx_m, tx, atol=1e-6)
    np.testing.assert_allclose(m.rx_m, rx, atol=1e-6)
    ttx, trx = true_antenna_positions(TOOL, np.float32(0.0), cfg.tool, world, np)
    np.testing.assert_allclose(np.linalg.norm(ttx - tx), 0.01, atol=1e-6)
    np.testing.assert_allclose(m.range_m, round_trip_m(TAG, ttx, trx), atol=1e-6)
    assert abs(m.range_m - round_trip_m(TAG, tx, rx)) > 1e-3  # the world's round trip


def test_camera_errors_move_the_rendered_depth(cfg, small_bank, small_cell):
    quiet = with_truth(cfg, "camera.noise=false")
    ref = CpuReferenceEnv(quiet, small_bank, small_cell, n_threads=1)
    scene = ref.reset(np.random.default_rng(1))[0].scene
    pos, yaw = np.array([0.55, 0.0, 0.5], np.float32), np.float32(0.0)
    d0 = ref.render(None, scene, pos, yaw)
    # 1 cm along the optical axis (camera z: down): every surface 1 cm nearer
    shift = fixed_world(with_truth(quiet, "truth.camera_pos_err_m=[0.01, 0.01]"))
    d1 = ref.render(None, scene, pos, yaw, shift)
    both = (d0 > 0) & (d1 > 0)
    assert both.mean() > 0.9
    np.testing.assert_allclose(np.median((d0 - d1)[both]), 0.01, atol=1e-3)
    tilt = fixed_world(with_truth(quiet, "truth.camera_rot_err_deg=[2, 2]"), (1.0, 0.0, 0.0))
    d2 = ref.render(None, scene, pos, yaw, tilt)
    assert np.abs(d2 - d0)[(d0 > 0) & (d2 > 0)].max() > 1e-3  # tilted: the image moves
    assert np.array_equal(ref.render(None, scene, pos, yaw, fixed_world(quiet)), d0)
    # the depth noise scale: 3x the z² noise on the same draws
    noisy = CpuReferenceEnv(cfg, small_bank, small_cell, n_threads=1)
    n1 = noisy.render(np.random.default_rng(3), scene, pos, yaw, fixed_world(cfg))
    n3 = noisy.render(
        np.random.default_rng(3),
        scene,
        pos,
        yaw,
        fixed_world(with_truth(cfg, "truth.depth_noise_scale=[3, 3]")),
    )
    ok = (n1 > 0) & (n3 > 0) & (d0 > 0)
    np.testing.assert_allclose((n3 - d0)[ok], 3.0 * (n1 - d0)[ok], atol=2e-5)


def test_the_tag_standoff_moves_the_true_tag_along_its_normal(cfg, small_bank, small_cell):
    ref = CpuReferenceEnv(cfg, small_bank, small_cell, n_threads=1)
    scene = ref.reset(np.random.default_rng(1))[0].scene
    world = fixed_world(with_truth(cfg, "truth.tag_standoff_m=[0.02, 0.02]"))
    moved = world_scene(scene, world)
    d = np.asarray(moved.tag_pos_m) - np.asarray(scene.tag_pos_m)
    np.testing.assert_allclose(np.linalg.norm(d), 0.02, atol=1e-6)
    assert abs(float(np.dot(d, scene.tag_axis))) < 1e-6
    n = tag_normal(scene.tag_axis, scene.tag_width_axis)
    assert float(np.dot(d, n)) > 0.0199  # along the normal
    # outward: away from the target item's center (its body origin), not into it
    center = np.asarray(scene.obj_pos)[int(scene.target)]
    before = np.linalg.norm(np.asarray(scene.tag_pos_m) - center)
    after = np.linalg.norm(np.asarray(moved.tag_pos_m) - center)
    assert after > before + 0.005
    assert world_scene(scene, None) is scene
    # the twin draws its world once per trial, from its seed, and measures the moved tag
    tw = Twin(with_truth(cfg, *STRESS), small_bank, scene=1, seed=3, cell=small_cell)
    same = Twin(with_truth(cfg, *STRESS), small_bank, scene=1, seed=3, cell=small_cell)
    assert np.array_equal(tw.world.tx_offset_m, same.world.tx_offset_m)
    plain = Twin(cfg, small_bank, scene=1, seed=3, cell=small_cell)
    assert plain.world is None
    off = np.linalg.norm(tw.scene.tag_pos_m - plain.scene.tag_pos_m)
    np.testing.assert_allclose(off, float(tw.world.tag_standoff_m), atol=1e-6)
    m, m0 = tw.measure(), plain.measure()
    np.testing.assert_array_equal(m.tx_m, m0.tx_m)
    assert m.range_m != m0.range_m


def test_the_randomized_recipe_draws_a_world_per_episode_in_jax():
    """configs/train/rfusion-randomized.yaml through the JAX draw the jitted env uses
    (``draw_world`` on an episode key folded with ``WORLD_STREAM``): each episode's world lies
    in the config's ranges, and episodes differ."""
    import jax

    from rfusion_jax.sensors.truth import WORLD_STREAM

    root = Path(__file__).resolve().parents[1]
    rc = load_config(root / "configs/train/rfusion-randomized.yaml")
    r = rc.truth.ranges()
    keys = jax.random.split(jax.random.PRNGKey(0), 64)
    w = jax.vmap(lambda k: draw_world(rc, jax.random.fold_in(k, WORLD_STREAM)))(keys)
    scale = np.asarray(w.sigma_m) / rc.rf.noise_sigma_m
    assert (
        r["rf_sigma_scale"][0] - 1e-5 <= scale.min()
        and scale.max() <= r["rf_sigma_scale"][1] + 1e-5
    )
    assert scale.std() > 0.2  # a range, not a fixed world
    rate = np.asarray(w.outlier_rate)
    assert r["outlier_frac"][0] - 1e-6 <= rate.min() and rate.max() <= r["outlier_frac"][1] + 1e-6
    err = np.linalg.norm(np.asarray(w.tx_offset_m) - np.asarray(rc.tool.tx_offset_m), axis=-1)
    assert err.max() <= r["antenna_pos_err_m"][1] + 1e-6 and np.unique(np.round(err, 6)).size > 32

"""Real-resolution depth → training grid (NumPy): what the robot sees matches the proxy."""

import mujoco
import numpy as np
import pytest

from rfusion_jax import geometry as geo
from rfusion_jax.config import load_config
from rfusion_jax.sensors import testmodel
from rfusion_jax.sensors.downsample import make_downsampler

REAL_HW = (720, 1280)
REAL_FOV = (69.0, 42.0)  # a D415 depth stream sees a little more than the training grid


def _mj_depth(m, d, cam_pos, cam_rot, rays):
    vec = rays.reshape(-1, 3).astype(np.float64) @ cam_rot.T
    gid = np.zeros(len(vec), np.int32)
    dist = np.zeros(len(vec))
    mujoco.mj_multiRay(m, d, cam_pos, vec.ravel(), None, 1, -1, gid, dist, None, len(vec), 10.0)
    return np.where(dist >= 0, dist * rays.reshape(-1, 3)[:, 2], 0.0).reshape(rays.shape[:2])


@pytest.fixture(scope="module")
def frames():
    cfg = load_config()
    m, _ = testmodel.pile_model(12, seed=2)
    rng = np.random.default_rng(1)
    d, *_ = testmodel.scene_arrays(m, testmodel.random_qpos(m, rng, spread_m=0.05))
    cp, cr = geo.camera_pose(np.array([0.55, 0.0, 0.5]), 0.4, cfg.tool)
    real_rays = geo.pixel_rays(REAL_HW[1], REAL_HW[0], *REAL_FOV, normalize=True)
    real = _mj_depth(m, d, cp, cr, real_rays)
    train = _mj_depth(m, d, cp, cr, geo.pixel_rays_of(cfg.camera, normalize=True))
    K = geo.intrinsics(REAL_HW[1], REAL_HW[0], *REAL_FOV)
    return cfg, real, train, K


def test_median_matches_the_proxy_grid(frames):
    cfg, real, train, K = frames
    down = make_downsampler(K, REAL_HW, cfg.camera)
    out = down(real)
    assert out.shape == (cfg.camera.height, cfg.camera.width) and down.coverage == 1.0
    both = (out > 0) & (train > 0)
    assert np.mean((out > 0) == (train > 0)) > 0.97
    assert np.mean(np.abs(out - train)[both] < 0.005) > 0.95  # edges differ, surfaces agree
    assert (train > 0).mean() > 0.9 and np.median(train[train > 0]) > 0.3


def test_uint16_millimetres_and_min_mode(frames):
    cfg, real, _, K = frames
    mm = np.round(real * 1000).astype(np.uint16)
    a = make_downsampler(K, REAL_HW, cfg.camera)(real)
    b = make_downsampler(K, REAL_HW, cfg.camera)(mm)
    assert np.all(np.abs(a - b) <= 1e-3)
    nearest = make_downsampler(K, REAL_HW, cfg.camera, mode="min")(real)
    ok = (a > 0) & (nearest > 0)
    assert np.all(nearest[ok] <= a[ok] + 1e-6)


def test_missing_blocks_and_crop(frames):
    cfg, real, _, K = frames
    holes = real.copy()
    holes[:, :640] = 0  # left half of the real frame missing
    out = make_downsampler(K, REAL_HW, cfg.camera)(holes)
    assert np.all(out[:, : cfg.camera.width // 2 - 2] == 0) and (out[:, -10:] > 0).all()
    # a real view narrower than the training grid: the uncovered border is missing
    narrow = geo.intrinsics(REAL_HW[1], REAL_HW[0], 55.0, 35.0)
    d2 = make_downsampler(narrow, REAL_HW, cfg.camera)
    assert d2.coverage < 0.9 and np.all(d2(real)[:, 0] == 0)
    with pytest.raises(ValueError, match="coarser"):
        make_downsampler(geo.intrinsics(40, 24, 69.0, 42.0), (24, 40), cfg.camera)
    with pytest.raises(ValueError, match="expects"):
        make_downsampler(K, REAL_HW, cfg.camera)(real[:100])

"""Test session setup: 4 virtual CPU devices (sharding tests), a persistent JAX compilation
cache, no progress bars. Must run before anything imports JAX."""

import os
from pathlib import Path

os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=4")
if "--xla_force_host_platform_device_count" not in os.environ["XLA_FLAGS"]:
    os.environ["XLA_FLAGS"] += " --xla_force_host_platform_device_count=4"
os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("RFUSION_NO_PROGRESS", "1")
os.environ.setdefault("RFUSION_JAX_CACHE", str(Path(__file__).resolve().parents[1] / ".jax_cache"))

from rfusion_jax.common import enable_compilation_cache  # noqa: E402

enable_compilation_cache()


# ---------------------------------------------------------------------------------------------
# World fixtures shared by every stage's tests (cheap: MuJoCo C backend, no MJX compile).
# ---------------------------------------------------------------------------------------------

import pytest  # noqa: E402

SMALL_WORLD = (
    "world.n_slots=10",
    "world.n_objects=10",
    "world.settle_steps=1000",
    "world.settle_check_every=50",
    "world.batch_size=16",
    "world.backend=mujoco_c",
    "world.eval_distractors=[4, 8]",
    "world.nlos_views=[3, 4]",
    "world.seed=0",
)


@pytest.fixture(scope="session")
def small_cfg():
    """A Config with a tiny world: 10 slots, all active in training scenes (one of each of the
    first 10 object types), settling bounded at 1000 steps on MuJoCo C, 4-8 distractors per
    evaluation scene. Everything else is the default config."""
    from rfusion_jax.config import load_config

    return load_config(overrides=list(SMALL_WORLD))


@pytest.fixture(scope="session")
def small_cell(small_cfg):
    """The compiled cell (``world.scene.Cell``) of ``small_cfg``: MjModel + index arrays."""
    from rfusion_jax.world.scene import build_cell

    return build_cell(small_cfg)


@pytest.fixture(scope="session")
def small_bank(small_cfg, small_cell):
    """8 settled training scenes (``world.bank.PileBank``) of ``small_cell``, seed 0."""
    from rfusion_jax.world.build import build_bank

    return build_bank(small_cfg, 8, seed=0, progress=False, cell=small_cell)


@pytest.fixture(scope="session")
def small_eval_bank(small_cfg, small_cell):
    """5 settled evaluation scenes of ``small_cell``, one per scenario type 0..4 (in order:
    los_scattered, los_1_pile, nlos_1_pile, nlos_2_piles, nlos_big_small_pile), LOS/NLOS
    checked by ray casting; ``bank.target`` holds each scene's target slot."""
    from rfusion_jax.world.build import build_bank

    return build_bank(small_cfg, 5, seed=0, eval=True, progress=False, cell=small_cell)


@pytest.fixture
def cell(monkeypatch):
    """A fake robot cell (``hw_fakes.FakeCell``) with its fake vendor modules installed."""
    from hw_fakes import FakeCell, install

    c = FakeCell()
    install(c, monkeypatch.setitem)
    return c

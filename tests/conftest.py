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

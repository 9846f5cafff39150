"""The kernel profile helper of the benchmarks (``rfusion bench env`` with RFUSION_ENV_PROFILE)."""

import jax
import jax.numpy as jnp

from rfusion_jax.bench.profile import kernel_profile


def test_kernel_profile_sums_events_by_name_heaviest_first():
    f = jax.jit(lambda x: jnp.sin(x @ x).sum())
    x = jnp.ones((256, 256))
    dev = kernel_profile(f, x)  # a CPU backend has no device planes
    assert set(dev) == {"lines"}
    if jax.default_backend() == "cpu":
        assert dev["lines"] == {}
    host = kernel_profile(f, x, planes="/host:")
    assert host["lines"], "the host threads' events are in the trace"
    for v in host["lines"].values():
        us = [row[1] for row in v["top"]]
        assert us == sorted(us, reverse=True)
        assert sum(row[2] for row in v["top"]) <= v["events"]
        assert sum(us) <= v["total_us"] * (1 + 1e-9) + 1e-6

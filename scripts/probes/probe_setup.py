"""What the GPU probes share: a timing table saved after every entry, and a batch of
mid-episode env states (the env bench's bank and policy-sized MLP, 4 auto-reset steps in)."""

import json
import os
import time

import jax
import jax.numpy as jnp

from rfusion_jax.bench.env import _mlp_params, _q, bench_bank, initial_states
from rfusion_jax.common import enable_compilation_cache
from rfusion_jax.config import load_config
from rfusion_jax.env import make_env
from rfusion_jax.env.wrappers import BatchedAutoReset


class Probe:
    """Results of one probe, written to $OUT/NAME.json after every timing."""

    def __init__(self, name: str, n_envs: int, **sections):
        self.path = f"{os.environ.get('OUT', '/tmp/out')}/{name}.json"
        self.n_envs = n_envs
        self.res = {"device": str(jax.devices()[0].device_kind), "B": n_envs, "times_ms": {}}
        self.res.update(sections)

    def save(self):
        with open(self.path, "w") as f:
            json.dump(self.res, f, indent=1, default=str)

    def timeit(self, name, fn, *args, reps=5):
        """Seconds per call of compiled ``fn`` over ``reps`` calls (first call timed apart)."""
        t0 = time.perf_counter()
        out = fn(*args)
        jax.block_until_ready(out)
        first = time.perf_counter() - t0
        t0 = time.perf_counter()
        for _ in range(reps):
            r = fn(*args)
        jax.block_until_ready(r)
        dt = (time.perf_counter() - t0) / reps
        us = dt * 1e6 / self.n_envs
        self.res["times_ms"][name] = {"ms": dt * 1e3, "us_per_env": us, "first_s": first}
        print(f"{name:32s} {dt * 1e3:9.3f} ms  {us:7.3f} us/env  (first {first:.1f} s)", flush=True)
        self.save()
        return out


def mid_episode(n_envs: int, cfg=None):
    """(cfg, bank, env, rollout4, states): ``n_envs`` states 4 greedy MLP steps after reset, and
    the jitted 4-step rollout (auto-reset as the trainer runs it) that made them."""
    enable_compilation_cache()
    cfg = load_config() if cfg is None else cfg
    bank = bench_bank(cfg, 64, False)
    env = make_env(cfg, bank)
    reset = jax.jit(jax.vmap(env.reset))
    base = reset(jax.random.split(jax.random.PRNGKey(0), min(n_envs, 1024)))
    st = initial_states(env, n_envs, base)
    hidden = [int(h) for h in cfg.train.hidden]
    params = _mlp_params(jax.random.PRNGKey(0), [env.obs_size, *hidden, env.num_actions])
    auto = BatchedAutoReset(env, reset_frac=0.25)

    def run(s, n=4):
        def body(s, _):
            a = jnp.argmax(_q(params, s.obs), axis=-1).astype(jnp.int32)
            return auto.step(s, a), None

        return jax.lax.scan(body, s, None, length=n)[0]

    runj = jax.jit(run)
    st = runj(st)
    jax.block_until_ready(st)
    return cfg, bank, env, runj, st

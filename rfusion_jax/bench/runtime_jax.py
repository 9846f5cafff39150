"""The JAX reference of ``rfusion bench runtime`` (:mod:`rfusion_jax.bench.runtime`, which
imports this module only after the NumPy runtime was timed, so that JAX's objects are not in
the heap the runtime's garbage collector walks then).

The jitted retrieval env's ``step`` with the policy's greedy action from its Q network in JAX
(one whole simulated vantage point: RF with the orientation module, render, fuse, k-means,
locate, features, stop rule), one env at a time (blocked on every step; an episode that ends
starts over), and ``jit(vmap(step))`` over a batch (per env), on JAX's CPU device. Compile
times are reported apart. The first state is an episode's empty data (a drawn scene and start
pose) stepped once, so no reset is compiled.
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp

from rfusion_jax.common import enable_compilation_cache
from rfusion_jax.config import Config
from rfusion_jax.env.core import METRIC_NAMES, empty_data
from rfusion_jax.env.retrieval import RetrievalEnv, State, make_env
from rfusion_jax.policy_file import LAYER_NORM_EPS
from rfusion_jax.runtime.policy import Policy, mlp_q
from rfusion_jax.world.bank import PileBank
from rfusion_jax.world.scene import Cell


def _start_state(env: RetrievalEnv, key: jax.Array) -> State:
    """An episode before its first vantage point: a drawn scene and start pose, nothing
    measured (``step`` from here takes the first vantage point, as ``reset`` would)."""
    k_scene, k_pos, k_ep = jax.random.split(key, 3)
    scene = env.draw_scene(k_scene)
    pos, z_min = env.initial_pose(k_pos, scene.pile_top_m)
    obs = jnp.zeros((env.obs_size,), jnp.float32)
    zero = jnp.zeros((), jnp.float32)
    return State(
        data=empty_data(env.cfg, jnp, k_ep, scene, pos, z_min),
        obs=obs,
        reward=zero,
        done=jnp.zeros((), bool),
        metrics={k: zero for k in METRIC_NAMES},
        info={"terminal_obs": obs},
    )


def jax_reference(
    cfg: Config, policy: Policy, bank: PileBank, n_steps: int, batch: int, cell: Cell | None = None
) -> dict:
    """The jitted env's step with the policy's greedy action on JAX's CPU device: per-step
    seconds one env at a time (``step_s``), per env over ``batch`` vmapped envs
    (``batched_s_per_env``; ``batch`` 0: skipped), and the compile times."""
    enable_compilation_cache()
    out: dict = {}
    with jax.default_device(jax.devices("cpu")[0]):
        env = make_env(cfg, bank, cell)
        weights = jax.tree_util.tree_map(jnp.asarray, policy.weights)
        mask = None if policy.obs_mask is None else jnp.asarray(policy.obs_mask)
        eps = float(policy.meta.get("layer_norm_eps") or LAYER_NORM_EPS)

        def act_step(s: State) -> State:
            x = s.obs if mask is None else s.obs * mask
            a = jnp.argmax(mlp_q(weights, x, jnp, eps), axis=-1).astype(jnp.int32)
            return env.step(s, a)

        t0 = time.perf_counter()
        start = jax.jit(_start_state, static_argnums=0)
        s0 = jax.block_until_ready(start(env, jax.random.PRNGKey(0)))
        out["start_compile_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        step = jax.jit(act_step).lower(s0).compile()  # refuses a state of another structure
        out["step_compile_s"] = time.perf_counter() - t0
        s = s0 = jax.block_until_ready(step(s0))  # the first vantage point: a fresh episode
        s = jax.block_until_ready(step(s))  # warm-up
        times = []
        for _ in range(int(n_steps)):
            t0 = time.perf_counter()
            s = jax.block_until_ready(step(s))
            times.append(time.perf_counter() - t0)
            if bool(s.done):
                s = s0
        out["step_s"] = times
        if batch:
            keys = jax.random.split(jax.random.PRNGKey(1), int(batch))
            sb = jax.block_until_ready(
                jax.jit(jax.vmap(start, in_axes=(None, 0)), static_argnums=0)(env, keys)
            )
            t0 = time.perf_counter()
            bstep = jax.jit(jax.vmap(act_step)).lower(sb).compile()
            out["batched_compile_s"] = time.perf_counter() - t0
            sb = jax.block_until_ready(bstep(bstep(sb)))  # first vantage point, warm-up
            reps = max(2, int(n_steps) // 10)
            t0 = time.perf_counter()
            for _ in range(reps):
                sb = bstep(sb)
            jax.block_until_ready(sb)
            out["batched_s_per_env"] = (time.perf_counter() - t0) / (reps * int(batch))
            out["batch"] = int(batch)
            out["batched_reps"] = reps
    return out


__all__ = ["jax_reference"]

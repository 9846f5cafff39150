"""Per-agent hyperparameters as data, agent keys, the ε schedule and the §4.2 reward.

Everything here is a pytree of per-agent scalars or a pure function of one, so one program
trains many agents: ``jax.vmap`` over the leading agent axis of :class:`HParams`.
"""

from __future__ import annotations

import flax.struct
import jax
import jax.numpy as jnp

from rfusion_jax.config import Config

#: episode metrics that the reward is rebuilt from (the env's §4.2 terminal reward)
REWARD_METRICS = ("success", "travel_m", "vantage_points")


@flax.struct.dataclass
class HParams:
    """Per-agent hyperparameters as data (each a scalar per agent; vmappable)."""

    lr: jax.Array  # Adam step size
    gamma: jax.Array  # discount
    eps_start: jax.Array  # ε at step 0
    eps_end: jax.Array  # ε after the decay
    eps_decay_steps: jax.Array  # vectorized env steps over which ε decays linearly
    target_period: jax.Array  # int32: gradient updates between target syncs
    zeta: jax.Array  # reward for a grasp (§4.2)
    beta: jax.Array  # reward cost per metre traveled
    eta: jax.Array  # reward cost per vantage point


def default_hparams(cfg: Config, n_agents: int, total_vec_steps: int) -> HParams:
    """The config's hyperparameters broadcast to ``n_agents`` agents (edit per agent for sweeps)."""
    tc, ec = cfg.train, cfg.env
    f = lambda v: jnp.full((n_agents,), v, jnp.float32)  # noqa: E731
    return HParams(
        lr=f(tc.lr),
        gamma=f(tc.gamma),
        eps_start=f(tc.eps_start),
        eps_end=f(tc.eps_end),
        eps_decay_steps=f(max(1.0, tc.eps_decay_frac * total_vec_steps)),
        target_period=jnp.full((n_agents,), tc.target_period, jnp.int32),
        zeta=f(ec.zeta),
        beta=f(tc.travel_cost if tc.travel_cost >= 0.0 else ec.beta),
        eta=f(ec.eta),
    )


def stack_hparams(cfgs: list[Config], total_vec_steps: int) -> HParams:
    """One agent per config (sweep variants that differ only in vmappable keys): ``HParams``."""
    per = [default_hparams(c, 1, total_vec_steps) for c in cfgs]
    return jax.tree.map(lambda *xs: jnp.concatenate(xs), *per)


def agent_keys(seed: int, n_agents: int, first: int = 0) -> jax.Array:
    """Key of agent ``i`` = ``fold_in(PRNGKey(seed), first + i)``: ``(n_agents, 2) uint32``."""
    base = jax.random.PRNGKey(seed)
    return jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.arange(first, first + n_agents))


def epsilon(hp: HParams, step: jax.Array) -> jax.Array:
    """Linear ε schedule over vectorized env steps."""
    frac = jnp.clip(step.astype(jnp.float32) / hp.eps_decay_steps, 0.0, 1.0)
    return hp.eps_start + frac * (hp.eps_end - hp.eps_start)


def episode_reward(env_reward: jax.Array, done: jax.Array, metrics: dict, hp: HParams) -> jax.Array:
    """The §4.2 reward with this agent's ζ, β, η: ``success·(ζ − β·travel − η·N)`` at episode end.

    Rebuilt from the env's per-episode metrics when it reports them (so reward weights are
    per-agent data); otherwise the env's own reward.
    """
    if not all(k in metrics for k in REWARD_METRICS):
        return env_reward.astype(jnp.float32)
    r = metrics["success"] * (
        hp.zeta - hp.beta * metrics["travel_m"] - hp.eta * metrics["vantage_points"]
    )
    return jnp.where(done, r, 0.0).astype(jnp.float32)

"""PQN as one jitted program: ``make_train(cfg, env)`` → ``init`` / ``run_chunk`` / ``train``.

Parallelised Q-learning (Gallici et al., ICLR 2025, "Simplifying Deep Temporal Difference
Learning"): ``train.n_envs`` envs step together for ``train.rollout_steps`` steps under an
ε-greedy policy; Q(λ) targets are computed backwards over that rollout from the Q-values the
acting pass already computed; then ``train.epochs`` passes of minibatch SGD (``train.batch_size``
each) regress Q(s, a) on them. No replay buffer and no target network: the targets of a rollout
are fixed while its epochs run, the data is as fresh as it can be, and LayerNorm in the
Q-network (``train.layer_norm``) is what keeps TD without a target network stable.

Why here: the retrieval reward comes only at the end of an episode (§4.2), 5–14 steps after the
moves that earned it. One-step targets (the DQN's) move that credit back one step per target
sync; Q(λ) carries it through the whole rollout in one update, and thousands of envs make the
rollout's data decorrelated without a buffer.

The optional planner teacher is kept as a bootstrap: ``train.teacher_frac`` takes that share of
the exploratory actions from the two-move planner, and ``train.teacher_margin_w`` adds DQfD's
large-margin loss toward the planner's action on every state of the rollout (labelled while the
rollout runs, on the states the agent itself visits).

The interface is the DQN's: both trainers are a :class:`rfusion_jax.agents.program.QProgram`
(the mesh, the ε-greedy acting step, the jit wiring are that module's): sizes, ``init(keys,
hparams)``, ``run_chunk(state) -> (state, metrics)`` with metrics that
``dqn.summarize_chunk`` reads, ``train(keys, hparams)``, ``q_values``; so ``rfusion train``
with ``train.algo=pqn`` logs, checkpoints, resumes and exports through the same code. This file
holds what is PQN's: its hyperparameters, sizes and state, the rollout and the Q(λ) epochs. A
chunk is a whole number of rollouts. Many agents at once as in the DQN: a leading agent axis,
per-agent :class:`PQNHParams` (λ among them, so λ variants train in one program).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp

from rfusion_jax.agents import program
from rfusion_jax.agents.networks import QNetwork, init_params, make_network
from rfusion_jax.agents.program import ChunkSizes, margin_loss, params_finite
from rfusion_jax.config import Config, TrainConfig


@flax.struct.dataclass
class PQNHParams:
    """Per-agent hyperparameters as data (each a scalar per agent; vmappable)."""

    lr: jax.Array  # Adam step size at step 0
    lr_decay: jax.Array  # the step size falls linearly by this fraction over training
    gamma: jax.Array  # discount
    lam: jax.Array  # λ of the Q(λ) targets
    eps_start: jax.Array
    eps_end: jax.Array
    eps_decay_steps: jax.Array  # vectorized env steps over which ε decays linearly
    total_steps: jax.Array  # vectorized env steps of the whole run (the lr schedule's end)
    zeta: jax.Array  # reward for a grasp (§4.2)
    beta: jax.Array  # reward cost per metre traveled
    eta: jax.Array  # reward cost per vantage point
    margin_w: jax.Array  # weight of the planner margin loss at step 0 (with a teacher)
    margin_decay: jax.Array  # ... falling linearly to 0 at this training fraction (0: constant)


def default_hparams(cfg: Config, n_agents: int, total_vec_steps: int) -> PQNHParams:
    """The config's hyperparameters broadcast to ``n_agents`` agents (edit per agent)."""
    tc, ec = cfg.train, cfg.env
    f = lambda v: jnp.full((n_agents,), v, jnp.float32)  # noqa: E731
    return PQNHParams(
        lr=f(tc.lr),
        lr_decay=f(tc.lr_decay),
        gamma=f(tc.gamma),
        lam=f(tc.lam),
        eps_start=f(tc.eps_start),
        eps_end=f(tc.eps_end),
        eps_decay_steps=f(max(1.0, tc.eps_decay_frac * total_vec_steps)),
        total_steps=f(max(1, total_vec_steps)),
        zeta=f(ec.zeta),
        beta=f(tc.travel_cost if tc.travel_cost >= 0.0 else ec.beta),
        eta=f(ec.eta),
        margin_w=f(tc.teacher_margin_w),
        margin_decay=f(tc.teacher_margin_decay),
    )


def lambda_returns(
    reward: jax.Array, done: jax.Array, q_next: jax.Array, gamma: Any, lam: Any
) -> jax.Array:
    """Peng's Q(λ) targets over a rollout, computed backwards: ``(T, ...)`` arrays in and out.

    ``reward[t]``, ``done[t]`` (bool) of the transition from state t; ``q_next[t]`` =
    ``max_a Q(s_{t+1}, a)``. ``G[T-1] = r + γ (1 − d) q_next[T-1]`` and
    ``G[t] = r[t] + γ (1 − d[t]) ((1 − λ) q_next[t] + λ G[t+1])``: λ = 0 gives one-step
    Q-learning targets, λ = 1 the discounted return to the episode's end (bootstrapped from
    ``q_next[T-1]`` where the rollout cuts an episode). A done cuts the bootstrap.
    """
    keep = 1.0 - done.astype(jnp.float32)

    def back(g_next: jax.Array, x: tuple) -> tuple:
        r, k, q = x
        g = r + gamma * k * ((1.0 - lam) * q + lam * g_next)
        return g, g

    # at T-1 the carry is q_next[T-1] itself: (1 − λ) q + λ q = q, the one-step bootstrap
    _, g = jax.lax.scan(back, q_next[-1], (reward, keep, q_next), reverse=True)
    return g


@flax.struct.dataclass
class Rollout:
    """One rollout, leaves ``(T, n_envs, ...)``."""

    obs: jax.Array  # float32 (obs_size,)
    action: jax.Array  # int32
    reward: jax.Array  # float32: the §4.2 reward with the agent's ζ, β, η
    done: jax.Array  # bool
    q_max: jax.Array  # float32: max_a Q(s_t, a) at acting time
    expert: Any = None  # int32: the teacher's action on s_t (only with the margin loss)


@flax.struct.dataclass
class PQNState:
    """Everything a run needs to continue bit-exactly (checkpointed whole)."""

    params: Any
    opt_state: Any
    env_state: Any  # leaves (n_envs, ...)
    ep_return: jax.Array  # (n_envs,) float32
    ep_len: jax.Array  # (n_envs,) int32
    key: jax.Array  # (2,) uint32
    step: jax.Array  # () int32: vectorized env steps done
    n_updates: jax.Array  # () int32: gradient updates done
    hp: PQNHParams


@dataclasses.dataclass(frozen=True)
class PQNSizes(ChunkSizes):
    """Derived sizes, checked up front (the DQN's ``Sizes`` properties, plus the rollout's)."""

    n_envs: int
    rollout_len: int  # T: vectorized steps per rollout
    rollouts_per_chunk: int
    n_chunks: int
    n_minibatches: int  # per epoch: n_envs · T / batch_size
    n_devices: int

    @property
    def chunk_len(self) -> int:
        return self.rollouts_per_chunk * self.rollout_len


def derive_sizes(train_cfg: TrainConfig, n_devices: int) -> PQNSizes:
    """Rollout, chunk and minibatch sizes from ``cfg.train``; ValueError names the field."""
    n, t, b = train_cfg.n_envs, train_cfg.rollout_steps, train_cfg.batch_size
    program.check_env_split(train_cfg, n_devices)
    if (n * t) % b:
        raise ValueError(
            f"train.batch_size={b} must divide a rollout's train.n_envs · train.rollout_steps "
            f"= {n * t} transitions (PQN takes whole minibatches of every rollout)"
        )
    program.check_batch_split(train_cfg, n_devices)
    per_chunk = max(1, train_cfg.chunk_steps // (n * t))
    n_chunks = max(1, -(-train_cfg.total_steps // (per_chunk * n * t)))
    return PQNSizes(
        n_envs=n,
        rollout_len=t,
        rollouts_per_chunk=per_chunk,
        n_chunks=n_chunks,
        n_minibatches=(n * t) // b,
        n_devices=n_devices,
    )


def margin_weight(weight: Any, frac: jax.Array, decay: Any) -> jax.Array:
    """The planner margin loss's weight at training fraction ``frac`` in [0, 1]: ``weight``
    falling linearly to 0 at ``frac = decay`` (``train.teacher_margin_decay``); constant for
    ``decay`` 0. Both may be per-agent data (traced), so fades train as one vmapped program."""
    decay = jnp.asarray(decay, jnp.float32)
    fade = jnp.clip(1.0 - frac / jnp.maximum(decay, 1e-9), 0.0, 1.0)
    return jnp.asarray(weight, jnp.float32) * jnp.where(decay > 0.0, fade, 1.0)


class PQNTrainer(program.QProgram):
    """What :func:`make_train` returns: sizes, jitted ``init`` / ``run_chunk`` / ``train``.

    Arrays of the state carry a leading agent axis of length ``n_agents``; the env axis of the
    env state and the episode statistics is sharded over the mesh.
    """

    hparams_fn = staticmethod(default_hparams)

    def _check_config(self, train_cfg: TrainConfig) -> None:
        if train_cfg.init_policy:
            raise ValueError(
                f"train.init_policy={train_cfg.init_policy}: warm starts are the DQN's "
                "(train.algo=dqn); PQN trains from random initialization"
            )

    def _derive_sizes(self, train_cfg: TrainConfig, n_devices: int) -> PQNSizes:
        return derive_sizes(train_cfg, n_devices)

    def _make_net(self) -> QNetwork:
        tc = self.cfg.train
        return make_network(tc.hidden, self.env.num_actions, tc.layer_norm)

    # ---------------------------------------------------------------- init
    def _init_one(self, key: jax.Array, hp: PQNHParams) -> PQNState:
        n = self.sizes.n_envs
        key, k_net, k_env = jax.random.split(key, 3)
        params = init_params(self.net, k_net, self.obs_size)
        return PQNState(
            params=params,
            opt_state=self.optimizer.init(params),
            env_state=self.reset_batch(jax.random.split(k_env, n)),
            ep_return=jnp.zeros((n,), jnp.float32),
            ep_len=jnp.zeros((n,), jnp.int32),
            key=key,
            step=jnp.zeros((), jnp.int32),
            n_updates=jnp.zeros((), jnp.int32),
            hp=hp,
        )

    # ---------------------------------------------------------------- one chunk
    def _make_single_chunk(self) -> Callable:
        tc, sizes = self.cfg.train, self.sizes
        n_mb, epochs = sizes.n_minibatches, int(tc.epochs)
        margin_w, margin = self.margin_w, tc.teacher_margin

        def env_step(ts: PQNState, _: Any) -> tuple[PQNState, tuple]:
            key, k_rand, k_explore = jax.random.split(ts.key, 3)
            q = self.q_values(ts.params, ts.env_state.obs)
            ts, s = self._act(ts, q, key, k_rand, k_explore)
            row = Rollout(
                obs=s.obs,
                action=s.action,
                reward=s.reward,
                done=s.done,
                q_max=jnp.max(q, axis=-1),
                expert=s.teach if margin_w > 0.0 else None,
            )
            return ts, (row, s.metrics)

        def loss_fn(
            params: Any, batch: Rollout, target: jax.Array, frac: jax.Array, hp: PQNHParams
        ) -> tuple:
            q = self.q_values(params, batch.obs)
            q_a = jnp.take_along_axis(q, batch.action[:, None], axis=-1)[:, 0]
            loss = 0.5 * jnp.mean((q_a - target) ** 2)
            if margin_w > 0.0:
                w = margin_weight(hp.margin_w, frac, hp.margin_decay)
                loss = loss + w * jnp.mean(margin_loss(q, batch.expert, margin))
            return loss, jnp.mean(q_a)

        def sgd_step(ts: PQNState, mb: tuple) -> tuple[PQNState, tuple]:
            batch, target = self._split_batch(mb)
            frac = jnp.clip(ts.step.astype(jnp.float32) / ts.hp.total_steps, 0.0, 1.0)
            (loss, q_mean), grads = jax.value_and_grad(loss_fn, has_aux=True)(
                ts.params, batch, target, frac, ts.hp
            )
            lr = ts.hp.lr * (1.0 - ts.hp.lr_decay * frac)
            params, opt_state = self._apply_grads(ts, grads, lr)
            ts = ts.replace(params=params, opt_state=opt_state, n_updates=ts.n_updates + 1)
            return ts, (loss, q_mean, ts.n_updates)

        def epoch(carry: tuple, key: jax.Array) -> tuple[tuple, tuple]:
            ts, flat, target = carry
            perm = jax.random.permutation(key, target.shape[0])
            shuffled = jax.tree.map(
                lambda x: x[perm].reshape((n_mb, -1) + x.shape[1:]), (flat, target)
            )
            ts, out = jax.lax.scan(sgd_step, ts, shuffled)
            return (ts, flat, target), out

        def rollout_and_learn(ts: PQNState, _: Any) -> tuple[PQNState, dict]:
            ts, (roll, m) = jax.lax.scan(env_step, ts, None, length=sizes.rollout_len)
            q_last = jnp.max(self.q_values(ts.params, ts.env_state.obs), axis=-1)
            q_next = jnp.concatenate([roll.q_max[1:], q_last[None]], axis=0)
            target = lambda_returns(roll.reward, roll.done, q_next, ts.hp.gamma, ts.hp.lam)
            flat = jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), roll)
            key, k_epochs = jax.random.split(ts.key)
            ts = ts.replace(key=key)
            (ts, _, _), (loss, q_mean, n_upd) = jax.lax.scan(
                epoch, (ts, flat, target.reshape(-1)), jax.random.split(k_epochs, epochs)
            )
            m["loss"], m["q_mean"], m["n_updates"] = loss, q_mean, n_upd
            m["finite"] = jnp.isfinite(loss).all()
            return ts, m

        def chunk(ts: PQNState) -> tuple[PQNState, dict]:
            ts, m = jax.lax.scan(rollout_and_learn, ts, None, length=sizes.rollouts_per_chunk)
            m = {k: v.reshape(-1) for k, v in m.items()}  # (rollouts · T) or (rollouts · updates)
            m["params_finite"] = params_finite(ts.params)
            return ts, m

        return chunk


#: ``make_train(cfg, env, n_agents=None, n_devices=None, obs_mask=None, teacher=None)
#: -> PQNTrainer``: the jitted PQN program for ``env`` under ``cfg.train`` (arguments as
#: :func:`rfusion_jax.agents.dqn.make_train`).
make_train = PQNTrainer.make

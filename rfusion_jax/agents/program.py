"""What the DQN and PQN programs share: the device mesh, the acting step, the jit wiring.

A learner subclasses :class:`QProgram` (its ``make_train`` is the subclass's ``make``) and
supplies its sizes (``_derive_sizes``), its network (``_make_net``), its hyperparameters
(``hparams_fn``), one agent's initial state (``_init_one``) and one agent's chunk
(``_make_single_chunk``); the base builds the rest the same way for both: the optimizer, the
planner teacher, the state's shardings, and ``init`` / ``run_chunk`` (vmapped over agents, the
state donated) / ``train`` (the whole run in one program) jitted over the mesh.

The state of either learner has the fields the base reads and writes: ``params``,
``opt_state``, ``env_state``, ``ep_return``, ``ep_len``, ``key``, ``step``, ``n_updates``,
``hp``. Inside a chunk, :meth:`QProgram._act` takes one ε-greedy step of all envs (exploratory
actions partly from the teacher), keeps the episode statistics and returns the step's
:class:`EnvStep` with the per-step metrics that ``dqn.summarize_chunk`` reads.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple, Self

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from rfusion_jax.agents.hparams import episode_reward, epsilon
from rfusion_jax.agents.networks import QNetwork
from rfusion_jax.agents.teacher import planner_teacher
from rfusion_jax.config import Config, TrainConfig
from rfusion_jax.env.wrappers import BatchedAutoReset, VmapWrapper
from rfusion_jax.fusion.features import rf_only_mask
from rfusion_jax.planner import compiler_options

MESH_AXIS = "data"


class ChunkSizes:
    """The env steps of a chunk and of the run, from ``n_envs``, ``chunk_len`` and ``n_chunks``
    (fields or properties of the learner's frozen sizes dataclass)."""

    n_envs: int
    chunk_len: int
    n_chunks: int

    @property
    def env_steps_per_chunk(self) -> int:
        return self.chunk_len * self.n_envs

    @property
    def total_env_steps(self) -> int:
        return self.n_chunks * self.env_steps_per_chunk


def check_env_split(train_cfg: TrainConfig, n_devices: int) -> None:
    """``train.n_envs`` must divide over the devices (the env axis is sharded)."""
    n = train_cfg.n_envs
    if n % n_devices:
        raise ValueError(
            f"train.n_envs={n} must divide evenly over {n_devices} devices "
            f"(set train.n_envs to a multiple of {n_devices} or train.n_devices)"
        )


def check_batch_split(train_cfg: TrainConfig, n_devices: int) -> None:
    """``train.batch_size`` must divide over the devices (each takes its slice of a minibatch)."""
    if train_cfg.batch_size % n_devices:
        raise ValueError(
            f"train.batch_size={train_cfg.batch_size} must divide evenly over {n_devices} devices "
            "(each device takes its slice of every minibatch)"
        )


def batched_env_fns(env: Any) -> tuple[Callable, Callable]:
    """``reset(keys (B, 2))`` and ``step(states, actions (B,))`` over a batch of envs.

    A single-env ``env`` (e.g. ``AutoReset``) is vmapped; an env that is batched already
    (``VmapWrapper``, ``BatchedAutoReset``: it resets only the envs that finished) is used as is.
    """
    batched = isinstance(env, (BatchedAutoReset, VmapWrapper))
    if batched:
        return env.reset, env.step
    return jax.vmap(env.reset), jax.vmap(env.step)


def make_mesh(n_devices: int = 0) -> Mesh:
    """1-D mesh over the first ``n_devices`` local devices (0: all)."""
    devs = jax.local_devices()
    n = len(devs) if n_devices <= 0 else n_devices
    if n > len(devs):
        raise ValueError(f"train.n_devices={n_devices} but only {len(devs)} local devices exist")
    return Mesh(np.array(devs[:n]), (MESH_AXIS,))


def margin_loss(q: jax.Array, expert: jax.Array, margin: Any) -> jax.Array:
    """DQfD's large-margin loss per row: ``max_a [Q(s, a) + margin·(a ≠ a_E)] − Q(s, a_E)``.

    ``q`` (B, A), ``expert`` (B,) int. Zero once the expert's action leads every other by the
    margin; its gradient raises Q(s, a_E) and lowers the action that beats it.
    """
    q_e = jnp.take_along_axis(q, expert[:, None], axis=-1)[:, 0]
    other = jnp.arange(q.shape[-1])[None] != expert[:, None]
    return jnp.max(q + margin * other.astype(q.dtype), axis=-1) - q_e


def params_finite(params: Any) -> jax.Array:
    """() bool: every parameter is finite."""
    leaves = jax.tree.leaves(params)
    return jnp.all(jnp.stack([jnp.isfinite(x).all() for x in leaves]))


class EnvStep(NamedTuple):
    """One ε-greedy step of all envs, as :meth:`QProgram._act` returns it."""

    obs: jax.Array  # (n_envs, obs_size): the observation acted on
    action: jax.Array  # (n_envs,) int32
    reward: jax.Array  # (n_envs,) float32: the §4.2 reward with the agent's ζ, β, η
    done: jax.Array  # (n_envs,) bool
    next: Any  # the env state after the step
    teach: jax.Array | None  # (n_envs,) int32: the teacher's action on ``obs`` (with a teacher)
    metrics: dict  # per-step metrics: ε, finished episodes' sums, teacher agreement


class QProgram:
    """A Q-learner's jitted ``init`` / ``run_chunk`` / ``train`` over a 1-D device mesh.

    Arrays of the state carry a leading agent axis of length ``n_agents``. Subclasses set
    ``hparams_fn`` (a staticmethod ``(cfg, n_agents, total_vec_steps) -> hparams``) and
    ``ENV_AXIS`` (the state fields whose env axis is sharded, and which axis of an agent's leaf
    it is).
    """

    hparams_fn: Callable[[Config, int, int], Any]
    ENV_AXIS: dict[str, int] = {".env_state": 1, ".ep_return": 1, ".ep_len": 1}

    def __init__(
        self,
        cfg: Config,
        env: Any,
        n_agents: int,
        mesh: Mesh,
        obs_mask: jax.Array | None = None,
        teacher: Callable | None = None,
    ):
        tc = cfg.train
        self._check_config(tc)
        self.cfg, self.env, self.n_agents, self.mesh = cfg, env, int(n_agents), mesh
        self.margin_w = float(tc.teacher_margin_w)
        if teacher is None and (tc.teacher_frac > 0.0 or self.margin_w > 0.0):
            teacher = planner_teacher(
                env, float(tc.teacher_lam), float(tc.teacher_togo), bool(tc.teacher_pvalid)
            )
        self.teacher = teacher
        self.sizes = self._derive_sizes(tc, mesh.devices.size)
        self.net: QNetwork = self._make_net()
        self.obs_size, self.num_actions = int(env.obs_size), int(env.num_actions)
        self.obs_mask = None if obs_mask is None else jnp.asarray(obs_mask, jnp.float32)
        self.reset_batch, self.step_batch = batched_env_fns(env)
        self.optimizer = optax.chain(
            optax.clip_by_global_norm(tc.max_grad_norm), optax.scale_by_adam()
        )
        self._batch_sharding = NamedSharding(mesh, P(MESH_AXIS))
        self._single_chunk = self._make_single_chunk()
        abstract = jax.eval_shape(
            self._batched_init, jnp.zeros((self.n_agents, 2), jnp.uint32), self.default_hparams()
        )
        self.state_sharding = self.shardings_for(abstract)
        rep = NamedSharding(mesh, P())
        self.init = jax.jit(self._batched_init, out_shardings=self.state_sharding)
        # with the planner as teacher: XLA's autotuner off on a GPU (planner.compiler_options)
        xla = compiler_options() if teacher is not None else None
        self.run_chunk = jax.jit(
            jax.vmap(self._single_chunk),
            in_shardings=(self.state_sharding,),
            out_shardings=(self.state_sharding, rep),
            donate_argnums=0,
            compiler_options=xla,
        )
        self.train = jax.jit(
            self._train_all, out_shardings=(self.state_sharding, rep), compiler_options=xla
        )

    @classmethod
    def make(
        cls,
        cfg: Config,
        env: Any,
        n_agents: int | None = None,
        n_devices: int | None = None,
        obs_mask: Any = None,
        teacher: Callable | None = None,
    ) -> Self:
        """Build the jitted training program for ``env`` under ``cfg.train``.

        ``n_agents`` defaults to ``train.n_seeds``; ``n_devices`` to ``train.n_devices`` (0: all
        local devices). ``obs_mask`` (obs_size,) multiplies observations (feature masking; by
        default ``train.feature_mask``'s). ``teacher`` (``env_state -> (n_envs,)`` actions)
        serves ``train.teacher_frac`` and ``train.teacher_margin_w``; by default the geometry
        planner (:func:`rfusion_jax.agents.teacher.planner_teacher`). Use
        ``t.init(agent_keys(seed, n), t.default_hparams())`` then ``t.run_chunk(state)``
        repeatedly, or ``t.train(keys, hparams)`` for the whole run in one call.
        """
        n_agents = cfg.train.n_seeds if n_agents is None else n_agents
        if obs_mask is None and cfg.train.feature_mask == "rf_only":
            obs_mask = rf_only_mask(cfg)
            if obs_mask.shape != (int(env.obs_size),):
                raise ValueError(
                    f"train.feature_mask=rf_only: the fusion feature mask has "
                    f"{obs_mask.size} entries but the env's obs_size is {env.obs_size}"
                )
        n_devices = cfg.train.n_devices if n_devices is None else n_devices
        return cls(cfg, env, n_agents, make_mesh(n_devices), obs_mask=obs_mask, teacher=teacher)

    # ---------------------------------------------------------------- what a learner supplies
    def _check_config(self, train_cfg: TrainConfig) -> None:
        """Refuse settings the learner does not support (before anything is built)."""

    def _derive_sizes(self, train_cfg: TrainConfig, n_devices: int) -> Any:
        raise NotImplementedError

    def _make_net(self) -> QNetwork:
        raise NotImplementedError

    def _init_one(self, key: jax.Array, hp: Any) -> Any:
        raise NotImplementedError

    def _make_single_chunk(self) -> Callable:
        raise NotImplementedError

    # ---------------------------------------------------------------- sizes and layout
    @property
    def total_vec_steps(self) -> int:
        return self.sizes.n_chunks * self.sizes.chunk_len

    def default_hparams(self) -> Any:
        return self.hparams_fn(self.cfg, self.n_agents, self.total_vec_steps)

    def shardings_for(self, state: Any) -> Any:
        """NamedShardings: the env axis of the ``ENV_AXIS`` fields sharded; rest replicated.

        Agent axis 0 is never sharded (agents are vmapped on every device).
        """

        def spec(path: tuple, leaf: Any) -> NamedSharding:
            axis = self.ENV_AXIS.get(jax.tree_util.keystr(path[:1]))
            if axis is not None and len(leaf.shape) >= axis + 1:
                return NamedSharding(self.mesh, P(*([None] * axis), MESH_AXIS))
            return NamedSharding(self.mesh, P())

        return jax.tree_util.tree_map_with_path(spec, state)

    def q_values(self, params: Any, obs: jax.Array) -> jax.Array:
        """``obs (..., obs_size) -> (..., num_actions)``, with the feature mask applied."""
        if self.obs_mask is not None:
            obs = obs * self.obs_mask
        return self.net.apply(params, obs)

    # ---------------------------------------------------------------- pieces of a chunk
    def _act(
        self, ts: Any, q: jax.Array, key: jax.Array, k_rand: jax.Array, k_explore: jax.Array
    ) -> tuple[Any, EnvStep]:
        """One ε-greedy step of all envs on ``q`` (the Q-values of ``ts.env_state.obs``).

        Returns the state with the env stepped, ``key`` stored, the step counted and the episode
        statistics kept (reset where an episode ended), and the step's :class:`EnvStep`.
        """
        n_envs, teacher_frac = self.sizes.n_envs, float(self.cfg.train.teacher_frac)
        obs = ts.env_state.obs
        greedy = jnp.argmax(q, axis=-1).astype(jnp.int32)
        rand_a = jax.random.randint(k_rand, (n_envs,), 0, self.num_actions, jnp.int32)
        eps = epsilon(ts.hp, ts.step)
        teach = None if self.teacher is None else self.teacher(ts.env_state)
        if teacher_frac > 0.0:  # some exploratory actions from the geometry planner
            k_explore, k_teach = jax.random.split(k_explore)
            use = jax.random.uniform(k_teach, (n_envs,)) < teacher_frac
            rand_a = jnp.where(use, teach, rand_a)
        action = jnp.where(jax.random.uniform(k_explore, (n_envs,)) < eps, rand_a, greedy)
        nxt = self.step_batch(ts.env_state, action)
        done = nxt.done.astype(bool)
        reward = episode_reward(nxt.reward, done, nxt.metrics, ts.hp)
        ep_return, ep_len = ts.ep_return + reward, ts.ep_len + 1
        d = done.astype(jnp.float32)
        m = {
            "epsilon": eps,
            "episodes": jnp.sum(d),
            "return_sum": jnp.sum(d * ep_return),
            "length_sum": jnp.sum(d * ep_len),
        }
        if teach is not None:  # how often the greedy action is the teacher's
            m["teacher_agree"] = jnp.mean((greedy == teach).astype(jnp.float32))
        for name, v in nxt.metrics.items():  # the env's per-episode metrics; ours win
            m.setdefault(f"{name}_sum", jnp.sum(d * v.astype(jnp.float32)))
        ts = ts.replace(
            env_state=nxt,
            key=key,
            step=ts.step + 1,
            ep_return=jnp.where(done, 0.0, ep_return),
            ep_len=jnp.where(done, 0, ep_len),
        )
        return ts, EnvStep(obs, action, reward, done, nxt, teach, m)

    def _split_batch(self, batch: Any) -> Any:
        """With several devices, each takes its slice of the minibatch (grads all-reduced)."""
        if self.sizes.n_devices <= 1:
            return batch
        return jax.tree.map(
            lambda x: jax.lax.with_sharding_constraint(x, self._batch_sharding), batch
        )

    def _apply_grads(self, ts: Any, grads: Any, lr: jax.Array) -> tuple[Any, Any]:
        """Clipped Adam directions scaled by ``-lr``: the new ``(params, opt_state)``."""
        updates, opt_state = self.optimizer.update(grads, ts.opt_state, ts.params)
        params = optax.apply_updates(ts.params, jax.tree.map(lambda u: -lr * u, updates))
        return params, opt_state

    # ---------------------------------------------------------------- init and the whole run
    def _batched_init(self, keys: jax.Array, hp: Any) -> Any:
        return jax.vmap(self._init_one)(keys, hp)

    def _train_all(self, keys: jax.Array, hp: Any = None) -> tuple[Any, dict]:
        """The whole run in one program: init, then ``n_chunks`` chunks under ``lax.scan``.

        ``keys`` (n_agents, 2) (see :func:`rfusion_jax.agents.hparams.agent_keys`); ``hp``
        defaults to the config's. Returns the final state and metrics stacked
        ``(n_chunks, n_agents, chunk_len)``.
        """
        hp = self.default_hparams() if hp is None else hp
        ts = self._batched_init(keys, hp)
        chunk = jax.vmap(self._single_chunk)
        return jax.lax.scan(lambda s, _: chunk(s), ts, None, length=self.sizes.n_chunks)

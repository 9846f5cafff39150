"""The evaluated policies (§9.2), all stepping the same batched env through ``env.step_to``.

One jitted localization rollout serves every policy: each trial carries a policy ``kind``
(traced), every kind's next target is computed and the trial's own is selected, so RFusion,
the baselines and the ablations share one compiled program per env config (compilation, not
stepping, dominates on a CPU). Kinds:

* ``rfusion``: the trained DQN, greedy over the 5 × 5 × 3 move grid, stop rule on.
* ``array``: the 9-point antenna-array baseline (§9.2a, :mod:`rfusion_jax.eval.baselines`):
  the serpentine over the 3 × 3 grid, stop rule off, the episode ends on the 9th point.
* ``no_rl_vision``: fusion at the initial pose, then the 4 corners of a square centered on the
  mean of the candidate clusters (the 5th measurement ends the episode). The paper's "0.6 m
  square" is read as the square's diagonal by default (docs/design.md); ``half_side_m`` per trial
  lets both readings run in the same program.
* ``rl_no_vision``: 2 more random vantage points after the random initial one (3 in all), then
  a Q-network that sees only the RF features (trained with ``train.feature_mask=rf_only``).

Q-networks are evaluated in JAX from the NumPy policy file (``runtime.policy.load_policy``):
the weights and the file's observation mask are plain arrays in :class:`PolicyParams`.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, NamedTuple

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from rfusion_jax import fusion
from rfusion_jax.actions import apply_action, clip_to_reach, min_tool_height, tool_box
from rfusion_jax.config import Config
from rfusion_jax.env.core import pick_scene
from rfusion_jax.eval.baselines import N_ARRAY_POINTS, array_target
from rfusion_jax.eval.policy_match import resolve_policy_file
from rfusion_jax.runtime.policy import extend_policy, load_policy, mlp_q

KINDS = ("rfusion", "array", "no_rl_vision", "rl_no_vision")
KIND_ID = {k: i for i, k in enumerate(KINDS)}
N_RANDOM_POINTS = 3  # RL-no-vision: random vantage points before the RF-only policy (§9.2b)
N_SQUARE_CORNERS = 4  # no-RL-vision: corners after the initial fusion; stop after the 5th


@flax.struct.dataclass
class PolicyParams:
    """Q-networks of the learned kinds: ((kernel (in, out), bias (out,)), ...) and (F,) masks."""

    q_rfusion: tuple
    mask_rfusion: Any
    q_rf_only: tuple
    mask_rf_only: Any


class Trials(NamedTuple):
    """What sets up each trial of a localization batch, every field (B, ...): the policy
    ``kind`` (int, an index of ``KINDS``), ``allow_stop`` (bool: the stop rule may end the
    episode), the no-RL-vision square's ``half_side_m``, and a start pose ``init_pos_m``
    (B, 3) m used where ``use_init`` (bool; elsewhere a random initial pose). Left None (in
    :func:`run_localize`), ``init_pos_m`` and ``use_init`` mean random initial poses."""

    kind: Any
    allow_stop: Any
    half_side_m: Any
    init_pos_m: Any = None
    use_init: Any = None
    world_key: Any = None  # (B,) keys the trials' worlds are drawn from (None: their own keys)


@flax.struct.dataclass
class Carry:
    """Per-trial policy state: kind () int32; allow_stop () bool (off for Fig. 8 runs);
    half_side_m () square half side; center_m (3,) square center (set after the first
    measurement); random_m (2, 3) RL-no-vision's random vantage points 2 and 3."""

    kind: Any
    allow_stop: Any
    half_side_m: Any
    center_m: Any
    random_m: Any


def load_q(path: str | Path, env: Any) -> tuple[tuple, np.ndarray, dict]:
    """Weights, observation mask (F,) and metadata of a policy file, checked against ``env``.

    A policy whose feature layout is a leading part of the env's (layout 1 in an env with
    ``env.stop_features`` or ``env.valid_features``) reads the features it knows
    (``runtime.policy.extend_policy``).
    """
    pol = load_policy(resolve_policy_file(path))
    fit = extend_policy(pol, env.feature_layout) if pol.obs_size < env.obs_size else pol
    if fit is None or fit.obs_size != env.obs_size or pol.num_actions != env.num_actions:
        raise ValueError(
            f"policy {path} maps {pol.obs_size} features to {pol.num_actions} actions; the env "
            f"has {env.obs_size} and {env.num_actions}: it was trained for another layout"
        )
    mask = np.ones(fit.obs_size, np.float32) if fit.obs_mask is None else fit.obs_mask
    return fit.weights, mask.astype(np.float32), pol.meta


def make_params(rfusion: tuple | None, rf_only: tuple | None, env: Any) -> PolicyParams:
    """PolicyParams from ``load_q`` results; a missing network is replaced by a zero network
    of the env's size (its kind is then not run: the caller checks availability)."""
    zero = (
        (
            np.zeros((env.obs_size, env.num_actions), np.float32),
            np.zeros((env.num_actions,), np.float32),
        ),
    )
    ones = np.ones(env.obs_size, np.float32)
    q1, m1 = (rfusion[0], rfusion[1]) if rfusion is not None else (zero, ones)
    q2, m2 = (rf_only[0], rf_only[1]) if rf_only is not None else (zero, ones)
    m2 = np.asarray(m2, np.float32) * fusion.rf_only_mask(env.cfg)  # RL-no-vision never sees vision
    tj = lambda w: tuple(tuple(jnp.asarray(a) for a in layer) for layer in w)  # noqa: E731
    return PolicyParams(tj(q1), jnp.asarray(m1), tj(q2), jnp.asarray(m2))


def q_forward(weights: tuple, mask: jax.Array, obs: jax.Array) -> jax.Array:
    """Q-values (..., A) of a ReLU MLP (LayerNorm-ed where its layers carry norms) on masked
    observations (..., F): ``runtime.policy.mlp_q`` in JAX."""
    return mlp_q(weights, obs * mask, jnp)


def square_half_side(square_m: float, reading: str) -> float:
    """Half side (m) of the no-RL-vision square: ``square_m`` is its diagonal or its side."""
    if reading == "diagonal":
        return square_m / (2.0 * math.sqrt(2.0))
    if reading == "side":
        return square_m / 2.0
    raise ValueError(f"square reading must be 'diagonal' or 'side', got {reading!r}")


def init_carry(
    cfg: Config,
    key: jax.Array,
    kind: Any,
    pile_top_m: Any,
    allow_stop: Any = True,
    half_side_m: Any = 0.0,
) -> Carry:
    """One trial's policy state; ``key`` draws RL-no-vision's random points (uniform in the
    reachable box above the pile, like the env's initial pose)."""
    lo, hi = tool_box(cfg)
    z_min = min_tool_height(cfg, pile_top_m, jnp)
    u = jax.random.uniform(key, (N_RANDOM_POINTS - 1, 3))
    xy = jnp.asarray(lo[:2]) + u[:, :2] * jnp.asarray(hi[:2] - lo[:2])
    z = z_min + u[:, 2] * (hi[2] - z_min)
    return Carry(
        kind=jnp.asarray(kind, jnp.int32),
        allow_stop=jnp.asarray(allow_stop, bool),
        half_side_m=jnp.asarray(half_side_m, jnp.float32),
        center_m=jnp.zeros((3,), jnp.float32),
        random_m=jnp.concatenate([xy, z[:, None]], -1),
    )


def square_corners(center_m: jax.Array, half_side_m: jax.Array, start_m: jax.Array) -> jax.Array:
    """(4, 2) corners of the square around ``center_m`` (xy), counter-clockwise, starting at
    the corner nearest ``start_m`` (xy): the perimeter from there is the shortest tour."""
    sgn = jnp.asarray([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]], jnp.float32)
    c = center_m[:2] + half_side_m * sgn
    first = jnp.argmin(jnp.sum((c - start_m[:2]) ** 2, -1))
    return c[(first + jnp.arange(N_SQUARE_CORNERS)) % N_SQUARE_CORNERS]


def act(
    cfg: Config, env: Any, params: PolicyParams, state: Any, carry: Carry, key: jax.Array
) -> tuple:
    """One trial's next move: (target_pos_m (3,), allow_stop (), force_stop (), carry).

    ``state`` is the env state after ``n`` ≥ 1 vantage points (the reset took the first).
    """
    d = state.data
    n = d.n_vantage
    k = carry.kind
    # RFusion: greedy Q over the move grid
    a_rf = jnp.argmax(q_forward(params.q_rfusion, params.mask_rfusion, state.obs)).astype(jnp.int32)
    t_rf = apply_action(cfg, d.tool_pos_m, a_rf, d.z_min_m, env.offsets, jnp)
    # Array baseline
    t_ar = array_target(cfg, d.init_pos_m, n - 1, d.scene.pile_top_m, jnp)
    stop_ar = n - 1 >= N_ARRAY_POINTS - 1
    # No-RL-vision: center from the candidate clusters after the first fusion
    cl = fusion.cluster_candidates(
        d.fusion, cfg, jax.random.uniform(key, (int(cfg.fusion.n_clusters),))
    )
    w = cl.mask.astype(jnp.float32)
    mean_c = jnp.sum(cl.centers_m * w[:, None], 0) / jnp.maximum(jnp.sum(w), 1.0)
    mean_c = jnp.where(jnp.sum(w) > 0, mean_c, d.estimate_m)
    center = jnp.where(n == 1, mean_c, carry.center_m)
    corners = square_corners(center, carry.half_side_m, d.init_pos_m)
    j = jnp.clip(n - 1, 0, N_SQUARE_CORNERS - 1)
    t_sq = jnp.concatenate([corners[j], d.init_pos_m[2:]])
    t_sq = clip_to_reach(cfg, t_sq, d.z_min_m, jnp)
    stop_sq = n - 1 >= N_SQUARE_CORNERS - 1
    # RL-no-vision: random points 2..3, then the RF-only Q-network
    a_ro = jnp.argmax(q_forward(params.q_rf_only, params.mask_rf_only, state.obs)).astype(jnp.int32)
    t_ro_q = apply_action(cfg, d.tool_pos_m, a_ro, d.z_min_m, env.offsets, jnp)
    t_ro_r = clip_to_reach(
        cfg, carry.random_m[jnp.clip(n - 1, 0, N_RANDOM_POINTS - 2)], d.z_min_m, jnp
    )
    rand_phase = n < N_RANDOM_POINTS
    t_ro = jnp.where(rand_phase, t_ro_r, t_ro_q)

    targets = jnp.stack([t_rf, t_ar, t_sq, t_ro])
    allow = jnp.stack([carry.allow_stop, False, False, carry.allow_stop])
    force = jnp.stack([False, stop_ar, stop_sq, False])
    return targets[k], allow[k], force[k], carry.replace(center_m=center)


# ------------------------------------------------------------------------------------------
# Scenes and the shared localization rollout
# ------------------------------------------------------------------------------------------


def gather_scenes(tables: dict, idx: np.ndarray, target: np.ndarray) -> Any:
    """A batch (B,) of env ``Scene``s (NumPy leaves) of bank-table rows ``idx`` with tagged
    slots ``target`` (B,) (``env.core.bank_tables`` of any bank): the env's own
    :func:`~rfusion_jax.env.core.pick_scene`, row by row, stacked."""
    rows = [
        pick_scene(tables, int(i), int(t), np)
        for i, t in zip(np.asarray(idx).ravel(), np.asarray(target).ravel(), strict=True)
    ]
    return jax.tree_util.tree_map(lambda *x: np.stack([np.asarray(a) for a in x]), *rows)


SAVED = (
    "estimate_m",
    "estimate_ok",
    "tool_pos_m",
    "hist_tool_m",
    "hist_est_m",
    "hist_est_ok",
    "hist_tx_m",
    "hist_rx_m",
    "hist_range_m",
    "hist_valid",
    "n_vantage",
    "n_distinct",
)


def make_localize(env: Any, act_fn: Any = None, compiler_options: dict | None = None) -> Any:
    """Jitted ``localize(params, scenes (B,), keys (B,), trials) -> dict`` of (B, ...) arrays,
    ``trials`` a :class:`Trials` of (B, ...) arrays, every field set.

    ``act_fn``: the policy step, with :func:`act`'s signature and return (default ``act``;
    ``params`` is handed to it as given, so another policy may pass any pytree).
    ``compiler_options``: XLA options for this program alone (``jax.jit``'s).

    Each trial starts at ``trials.init_pos_m`` where ``trials.use_init`` (re-localization from
    the current pose), else at a random initial pose drawn from its key like the env's reset;
    the same key gives every policy the same initial pose and sensor draws. Returned: the env's
    metrics at the episode end, the end state's estimate, tool pose and histories (``SAVED``),
    and ``finished``.
    """
    cfg = env.cfg
    n_steps = int(env.max_episode_steps)
    act_fn = act if act_fn is None else act_fn

    def one_start(key: jax.Array, scene: Any, trial: Trials) -> tuple[Any, Carry]:
        k_pos, k_reset, k_carry = jax.random.split(key, 3)
        pos0, _ = env.initial_pose(k_pos, scene.pile_top_m)
        pos = jnp.where(trial.use_init, trial.init_pos_m, pos0)
        state = env.reset_to(k_reset, scene, pos, trial.world_key)
        carry = init_carry(
            cfg, k_carry, trial.kind, scene.pile_top_m, trial.allow_stop, trial.half_side_m
        )
        return state, carry

    def one_step(params, state, carry, key):
        tgt, allow, force, carry = act_fn(cfg, env, params, state, carry, key)
        return env.step_to(state, tgt, allow, force), carry

    step_b = jax.vmap(one_step, in_axes=(None, 0, 0, 0))

    def localize(params: Any, scenes: Any, keys: jax.Array, trials: Trials) -> dict:
        state, carry = jax.vmap(one_start)(keys, scenes, trials)
        b = trials.kind.shape[0]
        pick = lambda s: {"metrics": s.metrics, **{f: getattr(s.data, f) for f in SAVED}}  # noqa: E731
        done0 = state.done
        saved0 = pick(state)
        k_act = jax.vmap(lambda k: jax.random.fold_in(k, 7))(keys)

        def body(c, t):
            state, carry, finished, saved = c
            ks = jax.vmap(lambda k: jax.random.fold_in(k, t))(k_act)
            nxt, carry = step_b(params, state, carry, ks)
            first = nxt.done & ~finished
            cur = pick(nxt)
            saved = jax.tree_util.tree_map(
                lambda new, old: jnp.where(first.reshape((b,) + (1,) * (new.ndim - 1)), new, old),
                cur,
                saved,
            )
            state = jax.tree_util.tree_map(
                lambda new, old: jnp.where(
                    finished.reshape((b,) + (1,) * (new.ndim - 1)), old, new
                ),
                nxt,
                state,
            )
            return (state, carry, finished | nxt.done, saved), None

        (state, _, finished, saved), _ = jax.lax.scan(
            body, (state, carry, done0, saved0), jnp.arange(n_steps)
        )
        out = {f: saved[f] for f in SAVED}
        out.update({k: v.astype(jnp.float32) for k, v in saved["metrics"].items()})
        out["finished"] = finished.astype(jnp.float32)
        return out

    return jax.jit(localize, compiler_options=compiler_options)


def run_localize(fn: Any, params: PolicyParams, scenes: Any, keys: Any, trials: Trials) -> dict:
    """Call a ``make_localize`` function on NumPy inputs (``trials`` of NumPy arrays; its
    ``init_pos_m`` / ``use_init`` may be None); returns NumPy outputs."""
    b = int(np.asarray(trials.kind).shape[0])
    init = np.zeros((b, 3), np.float32) if trials.init_pos_m is None else trials.init_pos_m
    use = np.zeros((b,), bool) if trials.use_init is None else trials.use_init
    to_j = lambda x: jax.tree_util.tree_map(jnp.asarray, x)  # noqa: E731
    trials_j = Trials(
        kind=jnp.asarray(trials.kind, jnp.int32),
        allow_stop=jnp.asarray(trials.allow_stop, bool),
        half_side_m=jnp.asarray(trials.half_side_m, jnp.float32),
        init_pos_m=jnp.asarray(init, jnp.float32),
        use_init=jnp.asarray(use, bool),
        world_key=keys if trials.world_key is None else trials.world_key,
    )
    out = fn(params, to_j(scenes), keys, trials_j)
    return {k: np.asarray(v) for k, v in jax.device_get(out).items()}


__all__ = [
    "KINDS",
    "KIND_ID",
    "N_RANDOM_POINTS",
    "N_SQUARE_CORNERS",
    "PolicyParams",
    "Trials",
    "Carry",
    "load_q",
    "make_params",
    "q_forward",
    "square_half_side",
    "init_carry",
    "square_corners",
    "act",
    "gather_scenes",
    "make_localize",
    "run_localize",
    "SAVED",
]

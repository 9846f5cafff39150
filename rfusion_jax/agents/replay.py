"""A uniform replay ring buffer in pure JAX: ``init / insert / sample`` over a pytree.

Why our own and not flashbax or brax's buffers: it is ~60 lines with no extra dependency; its
state is a plain pytree, so it vmaps over agents (one buffer per seed/hyperparameter variant)
and is saved whole in checkpoints; and its layout is sharding-friendly. Transitions are stored
as ``(rows, n_envs, ...)``: one insert writes one row holding every env's transition, so the env
axis of the buffer lines up with the env axis of the env state and both shard over the same mesh
axis (each device keeps its envs' transitions). flashbax's flat buffers put all envs on one time
axis, which the compiler cannot split by env.

Capacity is ``rows * n_envs`` transitions; the oldest row is overwritten first.
"""

from __future__ import annotations

from typing import Any

import flax.struct
import jax
import jax.numpy as jnp


@flax.struct.dataclass
class ReplayState:
    """``data``: pytree of ``(rows, n_envs, ...)`` arrays; ``pos``: next row to write;
    ``rows_filled``: rows holding data (≤ rows)."""

    data: Any
    pos: jax.Array
    rows_filled: jax.Array


def replay_rows(capacity: int, n_envs: int) -> int:
    """Rows of the ring for a capacity in transitions (at least one row)."""
    return max(1, int(capacity) // int(n_envs))


def init(example: Any, rows: int, n_envs: int) -> ReplayState:
    """An empty buffer shaped after ``example`` (one transition, unbatched)."""
    data = jax.tree.map(
        lambda x: jnp.zeros((rows, n_envs) + jnp.shape(x), jnp.asarray(x).dtype), example
    )
    return ReplayState(
        data=data, pos=jnp.zeros((), jnp.int32), rows_filled=jnp.zeros((), jnp.int32)
    )


def insert(state: ReplayState, batch: Any) -> ReplayState:
    """Write one row: ``batch`` leaves are ``(n_envs, ...)``."""
    rows = jax.tree.leaves(state.data)[0].shape[0]
    data = jax.tree.map(
        lambda buf, x: buf.at[state.pos].set(x.astype(buf.dtype)), state.data, batch
    )
    return ReplayState(
        data=data, pos=(state.pos + 1) % rows, rows_filled=jnp.minimum(state.rows_filled + 1, rows)
    )


def size(state: ReplayState) -> jax.Array:
    """Transitions stored: ``rows_filled * n_envs`` (int32 scalar)."""
    n_envs = jax.tree.leaves(state.data)[0].shape[1]
    return state.rows_filled * n_envs


def sample(state: ReplayState, key: jax.Array, batch_size: int) -> Any:
    """``batch_size`` transitions drawn uniformly with replacement from the filled rows.

    Returns a pytree of ``(batch_size, ...)`` arrays. On an empty buffer it returns row 0
    (zeros); callers gate learning on :func:`size`.
    """
    rows, n_envs = jax.tree.leaves(state.data)[0].shape[:2]
    k_row, k_env = jax.random.split(key)
    hi = jnp.maximum(state.rows_filled, 1)
    row = jax.random.randint(k_row, (batch_size,), 0, hi)
    env = jax.random.randint(k_env, (batch_size,), 0, n_envs)
    return jax.tree.map(lambda buf: buf[row, env], state.data)

"""Small Array-API helpers shared by the fusion modules. Never imports JAX.

``fori`` is ``jax.lax.fori_loop`` when the namespace is ``jax.numpy`` (looked up in
``sys.modules``, so JAX is only used when the caller already imported it and passed JAX
arrays) and a plain Python loop under NumPy: fixed iteration counts compile once instead of
being unrolled.
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from typing import Any

import numpy as np

from rfusion_jax.xp import is_jax_namespace

EPS = 1e-9


def fori(xp: Any, n: int, body: Callable[[Any, Any], Any], init: Any) -> Any:
    """``for i in range(n): carry = body(i, carry)``; ``lax.fori_loop`` under JAX."""
    if is_jax_namespace(xp):
        return sys.modules["jax"].lax.fori_loop(0, int(n), body, init)
    carry = init
    for i in range(int(n)):
        carry = body(i, carry)
    return carry


def _xla_cpu(xp: Any) -> Any:
    """The ``jax`` module when ``xp`` is JAX's namespace on a CPU backend, else None: where
    :func:`unfused` and :func:`prefix_sum` take their CPU forms."""
    if not is_jax_namespace(xp):
        return None
    jax = sys.modules["jax"]
    return jax if jax.default_backend() == "cpu" else None


def unfused(xp: Any, a: Any) -> Any:
    """``a`` (..., n) float32, computed once where XLA would recompute it: on a CPU backend
    XLA fuses an elementwise producer into a gather that reads it, so the producer runs again
    for every gathered element (``lax.optimization_barrier`` does not stop that there). An
    identity matmul at full precision is exact (every other term is 0 · finite) and is not
    fused. Identity in NumPy and on accelerators. ``a`` must be finite."""
    jax = _xla_cpu(xp)
    if jax is None:
        return a
    eye = np.eye(a.shape[-1], dtype=np.float32)
    return jax.numpy.matmul(a, eye, precision=jax.lax.Precision.HIGHEST)


_PREFIX_BLOCK = 64  # prefix_sum's block: 4x faster than cumsum on 10499 values (2-core CPU)


def prefix_sum(xp: Any, a: Any, max_value: int) -> Any:
    """Inclusive prefix sum of the non-negative integers ``a`` (N,), each ≤ ``max_value``:
    ``xp.cumsum``, except under JAX on a CPU backend, where XLA's cumsum is slow (a
    reduce-window): there blocks of 64 are summed by a matmul with a triangular matrix of ones
    and offset by the blocks' totals, in float32 at full precision, exact while
    N · ``max_value`` < 2²⁴ (else cumsum). Returns int32 there, cumsum's dtype elsewhere."""
    n = int(a.shape[-1])
    jax = _xla_cpu(xp)
    if jax is None or n * int(max_value) >= 2**24:
        return xp.cumsum(a)
    jnp, hi = jax.numpy, jax.lax.Precision.HIGHEST
    bs = _PREFIX_BLOCK
    nb = -(-n // bs)
    x = jnp.pad(jnp.asarray(a, jnp.float32), (0, nb * bs - n)).reshape(nb, bs)
    within = jnp.matmul(x, np.triu(np.ones((bs, bs), np.float32)), precision=hi)
    offset = jnp.matmul(np.tril(np.ones((nb, nb), np.float32), -1), within[:, -1], precision=hi)
    return (within + offset[:, None]).reshape(-1)[:n].astype(jnp.int32)


def searchsorted_right(xp: Any, a: Any, v: Any) -> Any:
    """``xp.searchsorted(a, v, side="right")``; under JAX the binary search unrolled
    (``method="scan_unrolled"``: the same indices, without a while loop's per-iteration
    kernels and loop-state copies on an accelerator)."""
    if is_jax_namespace(xp):
        return sys.modules["jax"].numpy.searchsorted(a, v, side="right", method="scan_unrolled")
    return xp.searchsorted(a, v, side="right")


def f32(xp: Any, a: Any) -> Any:
    return xp.asarray(a, dtype=xp.float32)


def norm(xp: Any, v: Any, axis: int = -1) -> Any:
    """Euclidean norm with a finite gradient at 0."""
    return xp.sqrt(xp.sum(v * v, axis=axis) + EPS * EPS)


def xyz(a: Any) -> tuple:
    """The coordinate arrays (x, y, z) of points (..., 3): hot loops run on these rather than
    on stride-3 rows (several times faster under XLA on a CPU)."""
    return a[..., 0], a[..., 1], a[..., 2]


def norm_xyz(xp: Any, v: tuple) -> Any:
    """:func:`norm` of a vector given as coordinate arrays (x, y, z), each (...,)."""
    return xp.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2] + EPS * EPS)


def det3(xp: Any, m: Any) -> Any:
    """Determinant of (..., 3, 3)."""
    return (
        m[..., 0, 0] * (m[..., 1, 1] * m[..., 2, 2] - m[..., 1, 2] * m[..., 2, 1])
        - m[..., 0, 1] * (m[..., 1, 0] * m[..., 2, 2] - m[..., 1, 2] * m[..., 2, 0])
        + m[..., 0, 2] * (m[..., 1, 0] * m[..., 2, 1] - m[..., 1, 1] * m[..., 2, 0])
    )


def trace_adj3(xp: Any, m: Any) -> Any:
    """trace(adj3(m)) of (..., 3, 3), the sum of the principal 2 × 2 minors:
    ``trace(inv(m)) = trace_adj3(m) / det3(m)`` without the off-diagonal entries."""
    # grouped as adj3's diagonal entries, so the sum rounds exactly as their sum did
    return (
        (m[..., 1, 1] * m[..., 2, 2] - m[..., 1, 2] * m[..., 2, 1])
        + (m[..., 0, 0] * m[..., 2, 2] - m[..., 0, 2] * m[..., 2, 0])
        + (m[..., 0, 0] * m[..., 1, 1] - m[..., 0, 1] * m[..., 1, 0])
    )


def adj3(xp: Any, m: Any) -> Any:
    """Adjugate of (..., 3, 3): ``inv(m) = adj3(m) / det3(m)``."""
    a, b, c = m[..., 0, 0], m[..., 0, 1], m[..., 0, 2]
    d, e, f = m[..., 1, 0], m[..., 1, 1], m[..., 1, 2]
    g, h, i = m[..., 2, 0], m[..., 2, 1], m[..., 2, 2]
    rows = [
        xp.stack([e * i - f * h, c * h - b * i, b * f - c * e], -1),
        xp.stack([f * g - d * i, a * i - c * g, c * d - a * f], -1),
        xp.stack([d * h - e * g, b * g - a * h, a * e - b * d], -1),
    ]
    return xp.stack(rows, -2)


def solve3(xp: Any, m: Any, b: Any) -> tuple[Any, Any]:
    """Solve (..., 3, 3) x = (..., 3) by the adjugate. Returns (x, ok); x = 0 where singular."""
    det = det3(xp, m)
    scale = xp.max(xp.abs(m), axis=(-2, -1)) + EPS
    ok = xp.abs(det) > 1e-7 * scale**3
    safe = xp.where(ok, det, xp.ones_like(det))
    x = xp.einsum("...ij,...j->...i", adj3(xp, m), b) / safe[..., None]
    return xp.where(ok[..., None], x, xp.zeros_like(x)), ok


def take_rows(xp: Any, a: Any, idx: Any) -> Any:
    """``a[..., idx, :]`` for a traced integer index array (clipped into range)."""
    n = a.shape[-2]
    idx = xp.clip(idx, 0, n - 1)
    return xp.take(a, idx, axis=-2) if a.ndim == 2 else a[..., idx, :]


def pick_index(xp: Any, weights_int: Any, u: Any, max_weight: int) -> Any:
    """Index drawn from integer weights (N,), each in [0, ``max_weight``], by a uniform draw
    ``u`` in [0, 1). ``max_weight`` has no default: :func:`prefix_sum`'s exactness bound
    rests on it, so each caller states its weights' range.

    The cumulative sum is integer, so NumPy and JAX pick the same index. 0 if all weights are 0.
    """
    c = prefix_sum(xp, weights_int, max_weight)
    total = c[-1]
    target = xp.astype(
        xp.floor(xp.asarray(u, dtype=xp.float32) * xp.astype(total, xp.float32)), c.dtype
    )
    target = xp.clip(target, 0, xp.maximum(total - 1, 0))
    if target.ndim == 0:  # searchsorted(c, target, side="right") of a non-decreasing c as
        # one count: a single reduction instead of a binary search's loop of gathers
        i = xp.sum(xp.astype(c <= target, xp.int32))
    else:
        i = searchsorted_right(xp, c, target)
    return xp.clip(i, 0, weights_int.shape[0] - 1)

"""Array-API dispatch without importing JAX.

Shared algorithms (fusion, ranging, camera geometry) take arrays and find their namespace
with :func:`xp_of`: ``jax.numpy`` for JAX arrays (and tracers), ``numpy`` otherwise. JAX is
only touched when a JAX array is passed in, so NumPy callers never import it.
"""

from __future__ import annotations

import sys
from typing import Any

import numpy as np


def _is_jax(a: Any) -> bool:
    mod = type(a).__module__ or ""
    return mod.startswith("jax") or mod.startswith("jaxlib")


def xp_of(*arrays: Any) -> Any:
    """``jax.numpy`` if any argument is a JAX array or tracer, else ``numpy``."""
    for a in arrays:
        if _is_jax(a):
            return sys.modules["jax.numpy"]
    return np


def is_jax_namespace(xp: Any) -> bool:
    return getattr(xp, "__name__", "").startswith("jax")


def at_set(xp: Any, a: Any, idx: Any, value: Any) -> Any:
    """Functional ``a[idx] = value`` for both namespaces (JAX: ``.at[].set``; NumPy: copy)."""
    if is_jax_namespace(xp):
        return a.at[idx].set(value)
    out = np.array(a, copy=True)
    out[idx] = value
    return out


def at_add(xp: Any, a: Any, idx: Any, value: Any) -> Any:
    """Functional ``a[idx] += value`` (scatter-add; repeated indices accumulate)."""
    if is_jax_namespace(xp):
        return a.at[idx].add(value)
    out = np.array(a, copy=True)
    np.add.at(out, idx, value)
    return out

"""Export a trained Q-network to the policy file the NumPy runtime loads.

A policy is one ``.npz``: the network's arrays under flattened paths (``Dense_0/kernel``,
``Dense_0/bias`` … in layer order) and ``__meta__``, a JSON document with the schema name and
version, the network layout (obs size, actions, hidden widths, activation), the env's feature
layout (named slices of the observation, and its version), the feature mask, the action grid,
the resolved config and ``artifact_meta`` (code version, commit, date). The same JSON is also
written next to it as ``.json`` for people to read. The loader is
:mod:`rfusion_jax.runtime.policy` (NumPy only); it rejects other schema versions and
missing or mis-shaped arrays.
"""

from __future__ import annotations

import io
import json
from pathlib import Path
from typing import Any

import numpy as np

from rfusion_jax.common import artifact_meta, atomic_write

SCHEMA = "rfusion_jax.policy"
SCHEMA_VERSION = 1


def layout_json(layout: Any) -> Any:
    """The env's feature layout as JSON (slices become ``[start, stop]``; the rest as given)."""
    if layout is None:
        return None
    if hasattr(layout, "to_json"):
        return layout.to_json()
    if isinstance(layout, dict):
        layout = {
            str(k): [int(v.start or 0), int(v.stop)] if isinstance(v, slice) else v
            for k, v in layout.items()
        }
    return json.loads(json.dumps(layout, default=str))


def flatten_params(params: Any) -> dict[str, np.ndarray]:
    """Flax parameters ``{'params': {'Dense_0': {'kernel', 'bias'}, ...}}`` → flat arrays."""
    tree = params.get("params", params)
    out = {}
    layers = sorted(tree, key=lambda n: int(n.rsplit("_", 1)[1]))
    for layer in layers:
        for leaf in ("kernel", "bias"):
            out[f"{layer}/{leaf}"] = np.asarray(tree[layer][leaf], np.float32)
    return out


def export_policy(
    path: str | Path, params: Any, cfg: Any, env: Any, obs_mask: Any = None, **extra: Any
) -> Path:
    """Write the policy ``.npz`` (and a ``.json`` copy of its metadata); returns the npz path.

    ``params``: one agent's flax parameters (no agent axis). ``env`` provides ``obs_size``,
    ``num_actions`` and, when it has them, ``feature_layout`` / ``feature_layout_version``.
    """
    import jax

    params = jax.device_get(params)
    arrays = flatten_params(params)
    names = list(arrays)
    hidden = [int(arrays[n].shape[1]) for n in names if n.endswith("/kernel")][:-1]
    obs_size, num_actions = int(env.obs_size), int(env.num_actions)
    first, last = arrays[names[0]], arrays[names[-2]]
    if first.shape[0] != obs_size or last.shape[1] != num_actions:
        raise ValueError(
            f"params map {first.shape[0]} → {last.shape[1]} but the env has "
            f"obs_size={obs_size}, num_actions={num_actions}"
        )
    layout = layout_json(getattr(env, "feature_layout", None))
    mask = None if obs_mask is None else [float(x) for x in np.asarray(obs_mask).ravel()]
    meta = artifact_meta(
        cfg,
        schema=SCHEMA,
        schema_version=SCHEMA_VERSION,
        obs_size=obs_size,
        num_actions=num_actions,
        hidden=hidden,
        activation="relu",
        layers=names,
        arrays={n: {"shape": list(a.shape), "dtype": str(a.dtype)} for n, a in arrays.items()},
        feature_layout=layout,
        feature_layout_version=getattr(env, "feature_layout_version", None)
        or (layout.get("version") if isinstance(layout, dict) else None),
        feature_mask=getattr(cfg.train, "feature_mask", "all") if cfg is not None else "all",
        obs_mask=mask,
        action_grid={
            "extent_m": list(cfg.env.action_extent_m),
            "counts": list(cfg.env.action_counts),
        }
        if cfg is not None
        else None,
        **extra,
    )
    text = json.dumps(meta, indent=1, default=str)
    buf = io.BytesIO()
    np.savez(buf, __meta__=np.frombuffer(text.encode(), np.uint8), **arrays)
    path = Path(path)
    atomic_write(path, buf.getvalue())
    atomic_write(path.with_suffix(".json"), text + "\n")
    return path

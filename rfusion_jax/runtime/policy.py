"""Load an exported policy and evaluate its Q-network with NumPy only (no JAX import).

The file format is written by :mod:`rfusion_jax.export`: an ``.npz`` of ``Dense_i/kernel`` and
``Dense_i/bias`` arrays plus ``__meta__`` (JSON). Loading checks the schema name and version and
every array's presence and shape, and fails with a message that says what is wrong.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

SCHEMA = "rfusion_jax.policy"
SCHEMA_VERSION = 1


class PolicyFileError(ValueError):
    """The policy file is missing, of another schema version, or has wrong arrays."""


@dataclass(frozen=True)
class Policy:
    """A loaded Q-network: ``q(obs (..., obs_size)) -> (..., num_actions)``; ``act`` = argmax."""

    weights: tuple  # ((kernel (in, out), bias (out,)), ...) float32
    meta: dict
    obs_mask: np.ndarray | None

    @property
    def obs_size(self) -> int:
        return int(self.meta["obs_size"])

    @property
    def num_actions(self) -> int:
        return int(self.meta["num_actions"])

    @property
    def feature_layout(self) -> Any:
        return self.meta.get("feature_layout")

    def q(self, obs: np.ndarray) -> np.ndarray:
        x = np.asarray(obs, np.float32)
        if x.shape[-1] != self.obs_size:
            version = self.meta.get("feature_layout_version")
            raise ValueError(
                f"observation has {x.shape[-1]} features; the policy expects "
                f"{self.obs_size} (feature layout version {version})"
            )
        if self.obs_mask is not None:
            x = x * self.obs_mask
        for i, (w, b) in enumerate(self.weights):
            x = x @ w + b
            if i < len(self.weights) - 1:
                x = np.maximum(x, 0.0)
        return x

    def act(self, obs: np.ndarray) -> np.ndarray:
        """Greedy action index (int64) for each observation."""
        return np.argmax(self.q(obs), axis=-1)


def _layout_names(layout: Any) -> list | None:
    if not isinstance(layout, dict) or "layout" not in layout:
        return None
    return [tuple(x) for x in layout["layout"]]


def extend_policy(pol: Policy, layout: Any) -> Policy | None:
    """``pol`` reading a feature layout (``fusion.layout_meta``) that extends its own (its
    layout followed by more features, e.g. ``env.stop_features``/``env.valid_features``): its
    first kernel gets zero rows, its mask zeros, for the rest, so it acts as before. ``pol``
    itself on its own layout; None on any other."""
    mine, want = _layout_names(pol.feature_layout), _layout_names(layout)
    if mine is None or want is None or want[: len(mine)] != mine:
        return None
    extra = int(layout["size"]) - pol.obs_size
    if extra == 0:
        return pol
    mask = np.ones(pol.obs_size, np.float32) if pol.obs_mask is None else pol.obs_mask
    (k0, b0), rest = pol.weights[0], tuple(pol.weights[1:])
    k0 = np.concatenate([k0, np.zeros((extra, k0.shape[1]), k0.dtype)], axis=0)
    meta = dict(pol.meta, obs_size=int(layout["size"]), feature_layout=layout)
    return Policy(
        weights=((k0, b0), *rest),
        meta=meta,
        obs_mask=np.concatenate([mask, np.zeros(extra, np.float32)]),
    )


def load_policy(path: str | Path) -> Policy:
    """Read and check a policy ``.npz`` written by ``rfusion_jax.export.export_policy``."""
    p = Path(path)
    if not p.exists():
        raise PolicyFileError(f"policy file {p} does not exist (train one with `rfusion train`)")
    try:
        z = np.load(p, allow_pickle=False)
    except (OSError, ValueError) as e:
        raise PolicyFileError(f"{p} is not a readable .npz policy file: {e}") from None
    with z:
        if "__meta__" not in z.files:
            raise PolicyFileError(f"{p} has no __meta__ entry: not an rfusion_jax policy file")
        meta = json.loads(bytes(z["__meta__"]).decode())
        if meta.get("schema") != SCHEMA:
            raise PolicyFileError(f"{p} has schema {meta.get('schema')!r}, expected {SCHEMA!r}")
        if meta.get("schema_version") != SCHEMA_VERSION:
            raise PolicyFileError(
                f"{p} is policy schema v{meta.get('schema_version')}; this "
                f"runtime reads v{SCHEMA_VERSION}: re-export it with the "
                "matching rfusion_jax version"
            )
        sizes = (
            [int(meta["obs_size"])] + [int(h) for h in meta["hidden"]] + [int(meta["num_actions"])]
        )
        weights = []
        for i in range(len(sizes) - 1):
            pair = []
            for leaf, shape in (("kernel", (sizes[i], sizes[i + 1])), ("bias", (sizes[i + 1],))):
                name = f"Dense_{i}/{leaf}"
                if name not in z.files:
                    raise PolicyFileError(f"{p} is missing array {name}")
                a = np.asarray(z[name], np.float32)
                if a.shape != shape:
                    raise PolicyFileError(f"{p}: {name} has shape {a.shape}, expected {shape}")
                pair.append(a)
            weights.append(tuple(pair))
    mask = meta.get("obs_mask")
    mask = None if mask is None else np.asarray(mask, np.float32)
    if mask is not None and mask.shape != (sizes[0],):
        raise PolicyFileError(f"{p}: obs_mask has {mask.size} entries, expected {sizes[0]}")
    return Policy(weights=tuple(weights), meta=meta, obs_mask=mask)

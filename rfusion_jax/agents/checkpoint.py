"""Checkpoints of the whole train state: one ``.npz`` of flattened leaves + JSON metadata.

Why not orbax: a checkpoint here must be bit-exact, self-describing and readable anywhere. A
flat ``.npz`` keyed by pytree path (``.params['params']['Dense_0']['kernel']``) written through
a temp file and an atomic rename is one file that NumPy opens, that never half-exists after a
crash, and that does not couple the run folder to orbax's on-disk layout and async-save API,
which have changed across the releases paired with jax 0.10 and 0.11. The state is small (the
replay buffer dominates: ~2·obs_size·4 bytes a transition) and is gathered to the host to save.

The metadata (``__meta__``, JSON) holds the resolved config, ``artifact_meta`` (code version,
commit, date), the step, the leaf paths with shapes and dtypes, and which leaves are typed PRNG
keys (saved as their ``key_data``), and the sha256 of the config keys that shape the train
state (:func:`state_keys`: all but :data:`RESUME_FREE`). Restoring checks every leaf against a
template state; :func:`resume_changes` names the state-shaping keys a config changes.

A damaged file (empty, truncated, bytes flipped: the zip's CRC-32 catches them) raises
:class:`CheckpointError` naming the file and the damage; :func:`restore_newest` falls back to
the newest intact checkpoint of a folder and says which it skipped.
"""

from __future__ import annotations

import hashlib
import io
import json
import re
import zipfile
import zlib
from pathlib import Path
from typing import Any

import jax
import numpy as np

from rfusion_jax.common import artifact_meta, atomic_write, changed_keys, flat_keys
from rfusion_jax.config import Config, with_pre_field_values

FORMAT = "rfusion_jax.train_state"
FORMAT_VERSION = 1
_NAME = re.compile(r"ckpt-(\d{10})\.npz$")
#: config keys a resumed run may change: where it writes, how long and how often it runs,
#: the final evaluation, the devices, the banks' paths (the banks carry their own
#: fingerprints) and the warm start (read only at the start). Every other key shapes the state.
RESUME_FREE = (
    "schema_version",
    "train.out_dir",
    "train.total_steps",
    "train.max_wall_s",
    "train.tensorboard",
    "train.checkpoint_every",
    "train.eval_episodes",
    "train.n_devices",
    "train.init_policy",
    "train.bank",
    "train.eval_bank",
    "train.eval_scenes",
    "eval.",
)
_DAMAGE = (OSError, KeyError, ValueError, EOFError, zipfile.BadZipFile, zlib.error)


class CheckpointError(ValueError):
    """A checkpoint is missing, of another format, or does not match the run's state."""


class CheckpointDamaged(CheckpointError):
    """A checkpoint file is empty, truncated or has bytes changed (fails to read)."""


def _is_key(x: Any) -> bool:
    return hasattr(x, "dtype") and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key)


def _flatten(state: Any) -> tuple[list[str], list[Any]]:
    flat, _ = jax.tree_util.tree_flatten_with_path(state)
    return [jax.tree_util.keystr(p) for p, _ in flat], [x for _, x in flat]


def state_keys(config: dict) -> dict:
    """The dotted keys of a config dict that shape the train state (all but
    :data:`RESUME_FREE`)."""
    return {
        k: v
        for k, v in flat_keys(config).items()
        if not any(k == f or (f.endswith(".") and k.startswith(f)) for f in RESUME_FREE)
    }


def state_fingerprint(cfg: Config) -> str:
    """sha256 of :func:`state_keys` of ``cfg``."""
    return hashlib.sha256(
        json.dumps(state_keys(cfg.to_dict()), sort_keys=True).encode()
    ).hexdigest()


def resume_changes(meta: dict, cfg: Config) -> list[str]:
    """``key=checkpoint→config`` for each state-shaping key where ``cfg`` differs from the
    config a checkpoint was saved under (keys added to the schema since are read at the value
    that code ran with, ``with_pre_field_values``)."""
    stored = meta.get("config")
    if not isinstance(stored, dict):
        return []
    if meta.get("fingerprint") == state_fingerprint(cfg):
        return []
    return changed_keys(state_keys(with_pre_field_values(stored)), state_keys(cfg.to_dict()))


def _damage(path: Path, e: BaseException) -> str:
    """What is wrong with a checkpoint file that failed to read, in words."""
    size = path.stat().st_size if path.exists() else -1
    if size == 0:
        return "empty (0 bytes)"
    msg = str(e)
    if isinstance(e, zipfile.BadZipFile) and "CRC" in msg:
        return f"checksum mismatch, bytes changed on disk ({msg})"
    if isinstance(e, EOFError) or "not a zip file" in msg:
        return f"truncated or not a zip archive ({size} bytes; {type(e).__name__}: {msg})"
    if isinstance(e, (zipfile.BadZipFile, zlib.error)):
        return f"corrupt zip archive ({type(e).__name__}: {msg})"
    return f"unreadable ({type(e).__name__}: {msg})"


def save(
    path: str | Path, state: Any, cfg: Config | None = None, step: int = 0, **extra: Any
) -> Path:
    """Write ``state`` (any pytree of arrays) to ``path`` atomically; returns the path."""
    names, leaves = _flatten(state)
    arrays, keys = {}, {}
    for i, (name, x) in enumerate(zip(names, leaves, strict=True)):
        if _is_key(x):
            keys[name] = str(jax.random.key_impl(x))
            x = jax.random.key_data(x)
        arrays[f"a{i:05d}"] = np.asarray(jax.device_get(x))
    meta = artifact_meta(
        cfg,
        format=FORMAT,
        format_version=FORMAT_VERSION,
        step=int(step),
        leaves=[
            {"path": n, "shape": list(a.shape), "dtype": str(a.dtype)}
            for n, a in zip(names, arrays.values(), strict=True)
        ],
        prng_keys=keys,
        fingerprint=state_fingerprint(cfg) if cfg is not None else None,
        **extra,
    )
    arrays["__meta__"] = np.frombuffer(json.dumps(meta).encode(), np.uint8)
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    atomic_write(path, buf.getvalue())
    return Path(path)


def read_meta(path: str | Path) -> dict:
    """The JSON metadata of a checkpoint (config, step, leaves)."""
    p = Path(path)
    if not p.exists():
        raise CheckpointError(f"checkpoint {p} does not exist")
    try:
        with np.load(p) as z:
            meta = json.loads(bytes(z["__meta__"]).decode())
    except _DAMAGE as e:
        raise CheckpointDamaged(f"checkpoint {p} is damaged: {_damage(p, e)}") from None
    if not isinstance(meta, dict):
        raise CheckpointDamaged(f"checkpoint {p} is damaged: its metadata is not a JSON object")
    if meta.get("format") != FORMAT or meta.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(
            f"{p} has format {meta.get('format')!r} v"
            f"{meta.get('format_version')}; this code reads {FORMAT!r} v"
            f"{FORMAT_VERSION}"
        )
    return meta


def restore(path: str | Path, template: Any, shardings: Any = None) -> tuple[Any, dict]:
    """Load a checkpoint into the structure of ``template`` (a state or its ``eval_shape``).

    Every leaf path, shape and dtype must match the template, else :class:`CheckpointError`
    says which one differs (e.g. a config change that altered shapes). ``shardings``: optional
    pytree of shardings to place the leaves with. Returns ``(state, meta)``.
    """
    meta = read_meta(path)
    names, tleaves = _flatten(template)
    stored = [leaf["path"] for leaf in meta["leaves"]]
    if stored != names:
        missing = sorted(set(names) - set(stored))[:5]
        extra = sorted(set(stored) - set(names))[:5]
        raise CheckpointError(
            f"{path} holds a different state structure (missing {missing}, "
            f"unexpected {extra}); was it written with another config?"
        )
    shard_leaves = jax.tree.leaves(shardings) if shardings is not None else [None] * len(tleaves)
    out = []
    try:
        with np.load(path) as z:
            for i, (name, t) in enumerate(zip(names, tleaves, strict=True)):
                a = z[f"a{i:05d}"]
                key_impl = meta["prng_keys"].get(name)
                tshape, tdtype = tuple(t.shape), str(t.dtype)
                ok = (
                    tuple(a.shape[: len(tshape)]) == tshape
                    if key_impl
                    else tuple(a.shape) == tshape and str(a.dtype) == tdtype
                )
                if not ok:
                    raise CheckpointError(
                        f"{path}: leaf {name} is {a.dtype}{list(a.shape)}, the run "
                        f"expects {tdtype}{list(tshape)} (config changed?)"
                    )
                x = jax.random.wrap_key_data(a, impl=key_impl) if key_impl else a
                s = shard_leaves[i]
                out.append(jax.device_put(x, s) if s is not None else jax.numpy.asarray(x))
    except CheckpointError:
        raise
    except _DAMAGE as e:
        raise CheckpointDamaged(f"checkpoint {path} is damaged: {_damage(Path(path), e)}") from None
    treedef = jax.tree.structure(template)
    return jax.tree.unflatten(treedef, out), meta


def checkpoint_path(folder: str | Path, step: int) -> Path:
    return Path(folder) / f"ckpt-{int(step):010d}.npz"


def list_checkpoints(folder: str | Path) -> list[Path]:
    """Checkpoints in ``folder``, oldest first."""
    p = Path(folder)
    if not p.is_dir():
        return []
    return sorted(q for q in p.iterdir() if _NAME.search(q.name))


def latest(folder: str | Path) -> Path | None:
    found = list_checkpoints(folder)
    return found[-1] if found else None


def newest_meta(folder: str | Path) -> tuple[Path | None, dict, list[str]]:
    """The newest checkpoint of ``folder`` whose metadata reads, its metadata, and a line for
    each newer one that does not (``(None, {}, lines)`` if none reads)."""
    skipped = []
    for p in reversed(list_checkpoints(folder)):
        try:
            return p, read_meta(p), skipped
        except CheckpointDamaged as e:
            skipped.append(str(e))
    return None, {}, skipped


def restore_newest(
    folder: str | Path, template: Any, shardings: Any = None
) -> tuple[Any, dict, Path, list[str]]:
    """Restore the newest intact checkpoint of ``folder``: ``(state, meta, path, skipped)``,
    ``skipped`` a line for each newer checkpoint that is damaged. Raises
    :class:`CheckpointError` when none is intact (naming each), or when one reads but does not
    fit ``template``."""
    skipped = []
    for p in reversed(list_checkpoints(folder)):
        try:
            state, meta = restore(p, template, shardings)
        except CheckpointDamaged as e:
            skipped.append(str(e))
            continue
        return state, meta, p, skipped
    raise CheckpointError(
        f"no intact checkpoint in {folder}"
        + (": " + "; ".join(skipped) if skipped else "")
        + "; start the run anew without --resume (into another train.out_dir)"
    )


def prune(folder: str | Path, keep: int = 2) -> None:
    """Delete all but the newest ``keep`` checkpoints."""
    for p in list_checkpoints(folder)[:-keep]:
        p.unlink(missing_ok=True)

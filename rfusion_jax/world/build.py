"""Building pile banks: sample initial scenes, settle them in batches on a backend, check the
evaluation scenes' LOS/NLOS property (resampling the failures), collect a :class:`PileBank`.

Backends: ``mjx`` (``piles.settle_mjx``, jit + vmap), ``mujoco_c`` (``settle_c``, rollout
threads); ``auto`` takes MJX when JAX sees an accelerator, else MuJoCo C. JAX is imported only
to look for an accelerator (``auto``) or to run MJX.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from rfusion_jax.common import progress as bar
from rfusion_jax.config import Config, WorldConfig
from rfusion_jax.geometry import over_workspace
from rfusion_jax.world.bank import PileBank, bank_tag_pose, make_bank
from rfusion_jax.world.nlos import target_visibility
from rfusion_jax.world.sampling import (
    NLOS_SCENARIOS,
    SCENARIOS,
    InitialScenes,
    eval_scenes,
    fix_tag_orientation,
    training_scenes,
)
from rfusion_jax.world.scene import Cell, build_cell, scene_geom_size, scene_model_fields
from rfusion_jax.world.settle_c import SettleResult, settle_c


def _threads() -> int:
    import os

    return os.cpu_count() or 1


def resolve_backend(world_cfg: WorldConfig) -> str:
    """``mjx`` or ``mujoco_c`` for ``world.backend`` (auto: MJX only on a GPU/TPU)."""
    if world_cfg.backend != "auto":
        return world_cfg.backend
    try:
        import jax

        return "mjx" if jax.default_backend() in ("gpu", "cuda", "rocm", "tpu") else "mujoco_c"
    except ImportError:
        return "mujoco_c"


def rng_from(seed: int | None = None, key: Any = None) -> np.random.Generator:
    """A NumPy Generator from an int seed or a JAX PRNG key (its raw bits seed the Generator)."""
    if key is not None:
        import jax

        data = (
            jax.random.key_data(key)
            if jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key)
            else key
        )
        return np.random.default_rng(np.asarray(data, np.uint32).ravel().tolist())
    return np.random.default_rng(0 if seed is None else seed)


def initial_qpos(cell: Cell, obj_pos: np.ndarray, obj_quat: np.ndarray) -> np.ndarray:
    """qpos (S, nq) from body poses (S, N, 3)/(S, N, 4)."""
    S = obj_pos.shape[0]
    q = np.tile(np.asarray(cell.model.qpos0, np.float64), (S, 1))
    for i, a in enumerate(cell.slot_qpos_adr):
        q[:, a : a + 3] = obj_pos[:, i]
        q[:, a + 3 : a + 7] = obj_quat[:, i]
    return q


def poses_from_qpos(cell: Cell, qpos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Body poses (S, N, 3) and unit quaternions (S, N, 4) from qpos (S, nq)."""
    idx = cell.slot_qpos_adr[:, None] + np.arange(7)
    x = np.asarray(qpos)[:, idx]
    q = x[..., 3:]
    return x[..., :3], q / np.linalg.norm(q, axis=-1, keepdims=True)


def settle(
    cell: Cell,
    init: InitialScenes,
    world_cfg: WorldConfig,
    backend: str | None = None,
    fields: dict | None = None,
    qpos0: np.ndarray | None = None,
) -> SettleResult:
    """Drop-and-settle the scenes of ``init`` on ``backend`` (default: ``resolve_backend``)."""
    backend = backend or resolve_backend(world_cfg)
    if fields is None:
        fields = scene_model_fields(cell, init.obj_scale, init.obj_density, init.active)
    if qpos0 is None:
        qpos0 = initial_qpos(cell, init.obj_pos, init.obj_quat)
    if backend == "mjx":
        from rfusion_jax.world.piles import settle_mjx

        return settle_mjx(cell, fields, qpos0, init.active, init.obj_scale, world_cfg)
    return settle_c(cell, fields, qpos0, init.active, init.obj_scale, world_cfg)


def _bank_arrays(cell: Cell, init: InitialScenes, res: SettleResult) -> dict:
    pos, quat = poses_from_qpos(cell, res.qpos)
    park = ~init.active
    pos = np.where(park[..., None], cell.parked_pos, pos)
    quat = np.where(park[..., None], cell.parked_quat, quat)
    return dict(
        obj_pos=pos,
        obj_quat=quat,
        obj_type=cell.slot_type,
        obj_scale=init.obj_scale,
        obj_density=init.obj_density,
        active=init.active,
        geom_size=scene_geom_size(cell, init.obj_scale),
        tag_pos_local=init.tag_pos_local,
        tag_axis_local=init.tag_axis_local,
        tag_width_local=init.tag_width_local,
        target=init.target,
        scenario=init.scenario,
        tag_angle_deg=np.full(len(init.target), np.nan),
        settle_steps=res.steps,
        at_rest=res.at_rest,
        max_speed_m_s=res.max_speed_m_s,
        max_penetration_m=res.max_penetration_m,
        contacts_per_object=res.contacts_per_object,
    )


def _concat(parts: list[dict]) -> dict:
    return {
        k: (parts[0][k] if k == "obj_type" else np.concatenate([p[k] for p in parts]))
        for k in parts[0]
    }


def _take(a: dict, idx: np.ndarray) -> dict:
    return {k: (v if k == "obj_type" else v[idx]) for k, v in a.items()}


def build_bank(
    cfg: Config,
    n: int | None = None,
    *,
    seed: int | None = None,
    key: Any = None,
    eval: bool = False,
    progress: bool = True,
    backend: str | None = None,
    scenarios: Any = None,
    target_xy_m: Any = None,
    tag_angle_deg: Any = None,
    cell: Cell | None = None,
    n_piles: int | None = None,
) -> PileBank:
    """A bank of ``n`` settled scenes (default ``world.n_scenes``), batched by
    ``world.batch_size``.

    eval: the five scenario types of §7 (``scenarios`` (n,) ids, default cycling 0..4); each
    scene's LOS/NLOS property is checked by ray casting and failing scenes are resampled up to
    ``world.nlos_retries`` rounds (then :class:`RuntimeError`). ``target_xy_m`` (2,) or (n, 2):
    put the target there. ``tag_angle_deg`` scalar or (n,): fix the target tag's dipole to
    this horizontal angle from world x after settling (Table 1). ``n_piles``: every evaluation
    scene in this many piles (``eval.scene_piles``); None: each scenario type's own.
    """
    w = cfg.world
    n = w.n_scenes if n is None else int(n)
    cell = cell or build_cell(cfg)
    rng = rng_from(w.seed if seed is None else seed, key)
    backend = backend or resolve_backend(w)
    if eval:
        sc = (
            np.arange(n) % len(SCENARIOS)
            if scenarios is None
            else np.broadcast_to(np.asarray(scenarios, np.int32), (n,))
        )
    parts = []
    # MJX wants big batches; MuJoCo C only needs a few scenes per thread, so its batches are
    # small enough for the progress bar to move
    step = w.batch_size if backend == "mjx" else min(w.batch_size, max(16, 4 * _threads()))
    starts = range(0, n, step)
    for b0 in bar(
        starts, total=len(starts), desc=f"settle ({backend})", disable=not progress or None
    ):
        m = min(step, n - b0)
        if not eval:
            init = training_scenes(cell, cfg, rng, m)
            parts.append(_bank_arrays(cell, init, settle(cell, init, cfg.world, backend)))
            continue
        parts.append(
            _eval_batch(
                cell,
                cfg,
                rng,
                sc[b0 : b0 + m],
                backend,
                None
                if target_xy_m is None
                else np.broadcast_to(np.asarray(target_xy_m), (n, 2))[b0 : b0 + m],
                n_piles,
            )
        )
    a = _concat(parts)
    if tag_angle_deg is not None:
        ang = np.broadcast_to(np.asarray(tag_angle_deg, np.float64), (n,))
        tgt = a["target"]
        s = np.arange(n)
        for i in range(n):
            if tgt[i] < 0:
                continue
            _, ax, wd = fix_tag_orientation(
                a["obj_quat"][i, tgt[i]],
                a["tag_pos_local"][i, tgt[i]],
                a["tag_axis_local"][i, tgt[i]],
                a["tag_width_local"][i, tgt[i]],
                np.radians(ang[i]),
            )
            a["tag_axis_local"][i, tgt[i]], a["tag_width_local"][i, tgt[i]] = ax, wd
        a["tag_angle_deg"] = ang[s]
    return make_bank(**a)


def _eval_batch(
    cell: Cell,
    cfg: Config,
    rng: np.random.Generator,
    sc: np.ndarray,
    backend: str,
    target_xy: np.ndarray | None,
    n_piles: int | None = None,
) -> dict:
    """Settle evaluation scenes; resample those whose LOS/NLOS property fails or whose target
    tag rolled off the workspace footprint in settling (the action space and the fusion grid
    span the workspace, so such a target could be neither reached nor localized; training
    draws its targets the same way, ``env.core.targetable``)."""
    out: dict | None = None
    todo = np.arange(len(sc))
    for _ in range(cfg.world.nlos_retries + 1):
        xy = None if target_xy is None else target_xy[todo]
        init = eval_scenes(cell, cfg, rng, sc[todo], xy, n_piles)
        fields = scene_model_fields(cell, init.obj_scale, init.obj_density, init.active)
        res = settle(cell, init, cfg.world, backend, fields=fields)
        a = _bank_arrays(cell, init, res)
        vis = target_visibility(cell, cfg, fields, res.qpos, init.target)
        want_hidden = np.isin(sc[todo], NLOS_SCENARIOS)
        tag, _, _ = bank_tag_pose(make_bank(**a), np.arange(len(todo)), init.target)
        ok = np.where(want_hidden, vis == 0, vis > 0) & over_workspace(cfg.world, tag)
        if out is None:
            out = {
                k: (v if k == "obj_type" else np.zeros((len(sc),) + v.shape[1:], v.dtype))
                for k, v in a.items()
            }
        for k, v in a.items():
            if k != "obj_type":
                out[k][todo[ok]] = v[ok]
        todo = todo[~ok]
        if todo.size == 0:
            return out
    raise RuntimeError(
        f"{todo.size} evaluation scene(s) of types "
        f"{sorted({SCENARIOS[i] for i in sc[todo]})} failed their LOS/NLOS or "
        "target-over-the-workspace check "
        f"after {cfg.world.nlos_retries} resampling rounds; raise "
        "world.nlos_retries or use more distractors (world.eval_distractors)"
    )


def declutter(
    cfg: Config,
    bank: PileBank,
    scene: Any,
    slot: Any,
    cell: Cell | None = None,
    backend: str | None = None,
) -> PileBank:
    """Pick ``slot`` (B,) out of scenes ``scene`` (B,) of ``bank`` and re-settle the rest.

    The picked object is parked (inactive); the others start from their settled poses at rest
    and may move (the target too). Returns a bank of the B re-settled scenes (same order),
    settle diagnostics refreshed; a picked slot that was already inactive is an error.
    """
    cell = cell or build_cell(cfg)
    scene = np.atleast_1d(np.asarray(scene, np.int64))
    slot = np.broadcast_to(np.atleast_1d(np.asarray(slot, np.int64)), scene.shape)
    sub = bank.take(scene)
    rows = np.arange(len(scene))
    if not sub.active[rows, slot].all():
        bad = scene[~sub.active[rows, slot]]
        raise ValueError(f"declutter: slot(s) already inactive in scene(s) {bad.tolist()}")
    active = sub.active.copy()
    active[rows, slot] = False
    pos, quat = sub.obj_pos.copy(), sub.obj_quat.copy()
    pos[rows, slot], quat[rows, slot] = cell.parked_pos[slot], cell.parked_quat[slot]
    init = InitialScenes(
        pos.astype(np.float64),
        quat.astype(np.float64),
        sub.obj_scale,
        sub.obj_density,
        active,
        sub.tag_pos_local,
        sub.tag_axis_local,
        sub.tag_width_local,
        sub.target,
        sub.scenario,
    )
    res = settle(cell, init, cfg.world, backend)
    a = _bank_arrays(cell, init, res)
    a["tag_angle_deg"] = sub.tag_angle_deg
    return make_bank(**a)

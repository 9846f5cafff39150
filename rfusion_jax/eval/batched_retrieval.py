"""Retrieval trials in batches (§5, §8.3, §9.3, §9.5): grasp, pick, declutter, verify,
re-localize.

A batch of B trials, each with its own live scene (one row of a ``PileBank``), its target
slot and its current estimate. Each round, every unfinished trial grasps once
(:mod:`rfusion_jax.eval.grasp_view`: depth-only quality inside the attention mask):

* the grasp holds nothing (it closed on the table, or the quality-dependent failure draw
  says so): a *failed grasp*; ``eval.abort_after`` consecutive ones abort the trial (§9.5);
* it holds the target (the RFID check, §5): success;
* it holds another item: a *wrong-item pick* (a pick, not a failure). The item is set aside
  and the pile re-settles (``world.build.declutter``, batched over the trials of the round:
  MJX on an accelerator, MuJoCo C threads on a CPU).

Re-localization (§5 "Recovering from errors"), per ``eval.relocalize_check``:

* ``range`` (default): before every grasp attempt but the first, the grasp view takes a new RF
  range measurement; if it is valid and differs from the round trip the current estimate
  predicts by more than ``eval.check_tol_m``, the target has moved (or the estimate was wrong)
  and the trial re-localizes from the view (``relocalize``) instead of grasping this round —
  at most ``eval.max_relocalizations`` times per trial. The robot only knows what it measures.
* ``oracle``: after a wrong-item pick, re-localize when the true tag moved more than
  ``eval.moved_tol_m`` (what the simulation knows; the behaviour before the range check).

With ``eval.relocalize_bare``, any attempt (the first too) whose depth image shows bare table
in the whole attention mask (:func:`rfusion_jax.grasping.bare_mask`) re-localizes instead of
closing the gripper on the table: the tag is on an item, so that estimate is wrong, and a range
taken from above the estimate cannot see a horizontal error (it changes the round trip by only
≈ d²/h). Both checks share ``eval.max_relocalizations``; once it is spent the trial grasps.

Picks are counted as §8.3 and §9.3 do: only grasps that held *an* item (wrong or target)
count; failed grasps are counted apart. A trial still running after ``eval.max_picks``
attempts counts as failed (not aborted). ``last_empty_type`` is the object type the trial's
last empty grasp closed on (-1 the table, -2 none was empty): for an aborted trial, the item
it could not lift.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import jax
import numpy as np

from rfusion_jax.config import Config
from rfusion_jax.env.core import bank_tables
from rfusion_jax.eval.grasp_view import run_grasp
from rfusion_jax.eval.policies import gather_scenes
from rfusion_jax.grasping import fail_probability, wants_relocalization
from rfusion_jax.world.bank import PileBank, bank_tag_pose
from rfusion_jax.world.build import declutter, resolve_backend
from rfusion_jax.world.scene import Cell

OUTCOMES = (
    "success",
    "aborted",
    "picks",
    "wrong_picks",
    "failed_grasps",
    "attempts",
    "relocalizations",
    "last_empty_type",
)


def set_rows(bank: PileBank, idx: np.ndarray, sub: PileBank) -> PileBank:
    """A copy of ``bank`` whose scenes ``idx`` are replaced by the scenes of ``sub``."""
    out = {}
    for f in dataclasses.fields(bank):
        v = getattr(bank, f.name)
        if f.name == "obj_type":
            out[f.name] = v
            continue
        v = v.copy()
        v[idx] = getattr(sub, f.name)
        out[f.name] = v
    return PileBank(**out)


def declutter_rows(
    cfg: Config,
    cell: Cell,
    bank: PileBank,
    idx: np.ndarray,
    slot: np.ndarray,
    pad_to: int | None = None,
) -> PileBank:
    """Pick ``slot`` out of scenes ``idx`` of ``bank`` and re-settle them; returns the whole
    bank with those rows replaced. ``pad_to``: settle fixed-size chunks of this many scenes
    (the last padded with duplicates of its first row), so MJX compiles one shape."""
    idx = np.asarray(idx, np.int64)
    slot = np.asarray(slot, np.int64)
    step = idx.size if pad_to is None else int(pad_to)
    for s in range(0, idx.size, step):
        ci, cs = idx[s : s + step], slot[s : s + step]
        n = ci.size
        if pad_to is not None and n < pad_to:
            ci_p = np.concatenate([ci, np.full(pad_to - n, ci[0])])
            cs_p = np.concatenate([cs, np.full(pad_to - n, cs[0])])
        else:
            ci_p, cs_p = ci, cs
        new = declutter(cfg, bank, ci_p, cs_p, cell=cell)
        bank = set_rows(bank, ci, new.take(np.arange(n)))
    return bank


def target_tags(bank: PileBank, target: np.ndarray) -> np.ndarray:
    """World tag centers (B, 3) of each row's target slot."""
    rows = np.arange(bank.n_scenes)
    return np.asarray(bank_tag_pose(bank, rows, np.asarray(target, np.int64))[0], np.float32)


def retrieve(
    cfg: Config,
    cell: Cell,
    grasp_fn: Any,
    bank: PileBank,
    target: np.ndarray,
    estimate_m: np.ndarray,
    seed: int,
    relocalize: Callable[[PileBank, np.ndarray, np.ndarray], np.ndarray],
    world_keys: Any = None,
) -> dict:
    """Run the retrieval of B trials (module docstring) to the end. ``world_keys`` (B,): the
    keys the trials' worlds are drawn from (``eval.grasp_view.run_grasp``).

    bank: B live scenes (row i = trial i); target (B,) slots; estimate_m (B, 3) the
    localization result; ``relocalize(bank, view_m (B, 3), need (B,) bool) -> (B, 3)``
    estimates (only rows ``need`` are used). Returns per-trial ``OUTCOMES`` (B,) arrays.
    """
    ec = cfg.eval
    b = bank.n_scenes
    rng = np.random.default_rng([int(seed), 0x9A5B])
    keys = jax.random.split(jax.random.key(int(seed)), int(ec.max_picks))
    target = np.asarray(target, np.int64)
    est = np.asarray(estimate_m, np.float32).copy()
    live = bank
    z = lambda dt=np.int32: np.zeros(b, dt)  # noqa: E731
    done, success, aborted = z(bool), z(bool), z(bool)
    picks, wrong, nothing, consec, reloc = z(), z(), z(), z(), z()
    last_empty = np.full(b, -2, np.int32)  # object type the last empty grasp closed on
    obj_type = np.asarray(bank.obj_type, np.int32)
    pad = min(b, int(cfg.world.batch_size)) if resolve_backend(cfg.world) == "mjx" else None
    by_range = str(ec.relocalize_check) == "range"
    for r in range(int(ec.max_picks)):
        if done.all():
            break
        scenes = gather_scenes(bank_tables(cfg, live, cell), np.arange(b), target)
        g = run_grasp(grasp_fn, scenes, est, jax.random.split(keys[r], b), world_keys)
        holds = (g["slot"] >= 0) & (rng.uniform(size=b) >= fail_probability(g["quality"], cfg.eval))
        act = ~done
        need = wants_relocalization(
            cfg,
            r,
            g["check_valid"].astype(bool),
            g["check_range_m"],
            g["check_expected_m"],
            g["mask_top_m"],
        )
        need &= act & (reloc < int(ec.max_relocalizations))
        if need.any():
            new = relocalize(live, g["view_m"], need)
            est = np.where(need[:, None], new, est).astype(np.float32)
            reloc += need
            act = act & ~need  # this round went to re-localizing; grasp next round
        got_t = act & holds & (g["slot"] == target)
        got_w = act & holds & (g["slot"] != target)
        none = act & ~holds
        picks += got_t | got_w
        wrong += got_w
        nothing += none
        slot_type = np.where(g["slot"] >= 0, obj_type[np.maximum(g["slot"], 0)], -1)
        last_empty = np.where(none, slot_type, last_empty).astype(np.int32)
        consec = np.where(act & holds, 0, consec + none)
        success |= got_t
        ab = act & (consec >= int(ec.abort_after))
        aborted |= ab
        done |= got_t | ab
        if got_w.any():
            idx = np.flatnonzero(got_w)
            if by_range:  # the range check decides, before the next attempt
                live = declutter_rows(cfg, cell, live, idx, g["slot"][idx], pad)
                continue
            before = target_tags(live, target)
            live = declutter_rows(cfg, cell, live, idx, g["slot"][idx], pad)
            moved = np.linalg.norm(target_tags(live, target) - before, axis=-1) > ec.moved_tol_m
            need = got_w & moved
            if need.any():
                new = relocalize(live, g["view_m"], need)
                est = np.where(need[:, None], new, est).astype(np.float32)
                reloc += need
    return {
        "success": success,
        "aborted": aborted,
        "picks": picks,
        "wrong_picks": wrong,
        "failed_grasps": nothing,
        "attempts": picks + nothing,
        "relocalizations": reloc,
        "last_empty_type": last_empty,
    }


__all__ = ["OUTCOMES", "set_rows", "declutter_rows", "target_tags", "retrieve"]

"""The paper's experiments (§8, §9) in simulation, as runs over batched trials.

A *trial* is (evaluation scene, key): the key fixes the initial pose and every sensor draw, so
all policies of a run face the same initial conditions (§9.2a: "each experimental trial
mirroring the same initial conditions"). Runs (``run_suite``):

* ``main``: RFusion, the array baseline, no-RL-vision (diagonal and side readings of the
  0.6 m square) and RL-no-vision on ``eval.n_trials`` trials per scenario type
  (Fig. 11, 12, 13; retrieval after RFusion's localization: Fig. 14, Table 2);
* ``planner``: the two-move ``pvalid`` geometry planner at each λ of ``eval.planner_lams`` on
  the main trials (same keys: same initial poses and sensor draws), beside RFusion and the
  array (:mod:`rfusion_jax.eval.planner_rows`);
* ``fixed13``: RFusion with the stop rule off for 13 vantage points; Fig. 8 reads every prefix
  and Fig. 9 applies the six stop rules to the prefixes (:mod:`rfusion_jax.eval.prefixes`: the
  policy never sees the stop rule, so a stopped episode is a prefix of this one);
* ``table1``: RFusion with and without the orientation module (``env.max_rotations=0``) on
  scenes whose target tag is turned to 0-150°;
* ``fig10``: retrieval on LOS scenes from the true tag plus an injected error of 1-8 cm.
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from rfusion_jax.common import atomic_write, device_name, git_commit, progress
from rfusion_jax.config import Config, EnvConfig
from rfusion_jax.env import make_env
from rfusion_jax.env.core import bank_tables
from rfusion_jax.eval import policies as P
from rfusion_jax.eval.batched_retrieval import OUTCOMES, retrieve, target_tags
from rfusion_jax.eval.grasp_view import make_grasp
from rfusion_jax.eval.paper import paper_results
from rfusion_jax.eval.planner_rows import (
    compiler_options,
    planner_act,
    planner_params,
    row_name,
)
from rfusion_jax.eval.results import load_raw, save_raw
from rfusion_jax.world.bank import PileBank, bank_tag_pose
from rfusion_jax.world.sampling import SCENARIOS, fix_tag_orientation
from rfusion_jax.world.scene import Cell

MAIN_RUNS = ("rfusion", "array", "no_rl_vision", "no_rl_vision_side", "rl_no_vision")


@dataclass
class Context:
    """What every experiment needs: config, cell, evaluation bank, envs, jitted functions and
    the policies' parameters (``have``: which learned kinds have a policy file)."""

    cfg: Config
    cell: Cell
    bank: PileBank
    env: Any
    params: Any
    have: dict
    notes: list = field(default_factory=list)
    _fns: dict = field(default_factory=dict)

    def env_for(self, name: str) -> Any:
        """``default`` or ``no_rotation`` (the orientation module off: ``env.max_rotations=0``)."""
        if name == "default" or (name == "rf_only" and not has_rf_only_env(self.cfg.env)):
            return self.env
        if name not in self._fns:
            change = {"no_rotation": {"max_rotations": 0}, "rf_only": {"rf_only": True}}[name]
            cfg = dataclasses.replace(self.cfg, env=dataclasses.replace(self.cfg.env, **change))
            self._fns[name] = make_env(cfg, self.bank, self.cell)
        return self._fns[name]

    def localize_fn(self, name: str = "default") -> Any:
        k = f"loc/{name}"
        if k not in self._fns:
            self._fns[k] = P.make_localize(self.env_for(name))
        return self._fns[k]

    def planner(self, lam: float) -> Context:
        """A Context whose default policy is the planner at ``lam``
        (:mod:`rfusion_jax.eval.planner_rows`): one compiled rollout for every λ."""
        if "loc/planner" not in self._fns:
            self._fns["loc/planner"] = P.make_localize(self.env, planner_act, compiler_options())
        fns = {"loc/default": self._fns["loc/planner"]}
        return dataclasses.replace(
            self, params=planner_params(lam, self.cfg.eval.planner_togo), _fns=fns
        )

    def grasp_fn(self) -> Any:
        if "grasp" not in self._fns:
            self._fns["grasp"] = make_grasp(self.env)
        return self._fns["grasp"]


def has_rf_only_env(env_cfg: EnvConfig) -> bool:
    """Whether the env can localize from RF alone (``env.rf_only``) for RL-no-vision."""
    return hasattr(env_cfg, "rf_only")


def trial_keys(seed: int, tag: int, n: int) -> jax.Array:
    """``n`` trial keys of run ``tag`` (runs with the same tag share initial conditions)."""
    return jax.random.split(jax.random.fold_in(jax.random.key(int(seed)), int(tag)), n)


def take_keys(keys: jax.Array, rows: np.ndarray) -> jax.Array:
    """``keys[rows]`` gathered on the host: a device gather would compile anew for every
    number of rows (re-localizations vary from pick to pick)."""
    data = np.asarray(jax.random.key_data(keys))[np.asarray(rows, np.int64)]
    return jax.random.wrap_key_data(jnp.asarray(data), impl=jax.random.key_impl(keys))


def _tables(ctx: Context, bank: PileBank) -> dict:
    return bank_tables(ctx.cfg, bank, ctx.cell)


def localize(
    ctx: Context,
    tables: dict,
    idx: np.ndarray,
    target: np.ndarray,
    keys: jax.Array,
    kind: str,
    allow_stop: bool = True,
    half_side_m: float = 0.0,
    env_name: str = "default",
    init_pos_m: np.ndarray | None = None,
    use_init: np.ndarray | None = None,
    desc: str = "",
    keep_hist: bool = False,
    batch_size: int | None = None,
    world_keys: jax.Array | None = None,
) -> dict:
    """Localize trials (scene rows ``idx`` of ``tables``, targets, keys) with one policy kind,
    in batches of ``eval.batch_size`` (the last one padded); returns (n, ...) arrays plus the
    scene's tag pose (``tag_pos_m``, ``tag_axis``, ``tag_width_axis``) and ``scenario``.
    The per-vantage-point histories (``hist_*``, (n, T, ...)) only with ``keep_hist``.
    ``batch_size``: rows per jitted call (default ``eval.batch_size``; one compile per size).
    ``world_keys`` (n,): the keys the trials' worlds (``cfg.truth``) are drawn from (default:
    ``keys``), so a re-localization meets the world its trial started in."""
    fn = ctx.localize_fn(env_name)
    n = int(np.asarray(idx).size)
    b = int(ctx.cfg.eval.batch_size if batch_size is None else batch_size)
    parts = []
    starts = list(range(0, n, b))
    for s in progress(starts, total=len(starts), desc=desc or f"localize {kind}"):
        ix = np.arange(s, min(s + b, n))
        ix = np.concatenate([ix, np.full(b - ix.size, ix[0])]) if ix.size < b else ix
        scenes = P.gather_scenes(tables, np.asarray(idx)[ix], np.asarray(target)[ix])
        trials = P.Trials(
            kind=np.full(b, P.KIND_ID[kind]),
            allow_stop=np.full(b, allow_stop),
            half_side_m=np.full(b, half_side_m, np.float32),
            init_pos_m=None if init_pos_m is None else init_pos_m[ix],
            use_init=None if use_init is None else use_init[ix],
            world_key=None if world_keys is None else world_keys[jnp.asarray(ix)],
        )
        out = P.run_localize(fn, ctx.params, scenes, keys[jnp.asarray(ix)], trials)
        out.update(
            tag_pos_m=scenes.tag_pos_m,
            tag_axis=scenes.tag_axis,
            tag_width_axis=scenes.tag_width_axis,
            scenario_id=scenes.scenario,
        )
        parts.append({k: v[: min(b, n - s)] for k, v in out.items()})
    keys_out = [k for k in parts[0] if keep_hist or not k.startswith("hist_")]
    return {k: np.concatenate([p[k] for p in parts]) for k in keys_out}


def target_tilt_deg(bank: PileBank) -> np.ndarray:
    """(S,) each scene's target tag dipole tilt from the table plane (deg, 0-90) at rest; NaN
    for a scene without a target."""
    rows = np.arange(bank.n_scenes)
    _, axis, _ = bank_tag_pose(bank, rows, np.maximum(bank.target, 0).astype(np.int64))
    ax = np.asarray(axis, np.float64)
    sin = np.clip(np.abs(ax[:, 2]) / np.linalg.norm(ax, axis=1), 0.0, 1.0)
    return np.where(bank.target >= 0, np.degrees(np.arcsin(sin)), np.nan)


def main_trials(ctx: Context) -> tuple[np.ndarray, np.ndarray]:
    """Scene index and target of the main run: ``eval.n_trials`` per scenario type present in
    the bank (scenes of each type cycled); with ``eval.target_min_tilt_deg`` > 0 only the
    scenes whose target tag tilts at least that far (a type with none is left out)."""
    sc = ctx.bank.scenario
    keep = np.ones(sc.shape, bool)
    min_tilt = float(ctx.cfg.eval.target_min_tilt_deg)
    if min_tilt > 0:
        keep = target_tilt_deg(ctx.bank) >= min_tilt
    idx = []
    for s in range(len(SCENARIOS)):
        rows = np.flatnonzero((sc == s) & keep)
        if rows.size:
            idx.append(rows[np.arange(int(ctx.cfg.eval.n_trials)) % rows.size])
    if not idx:
        tilt = f" whose target tilts ≥ {min_tilt:g}° (eval.target_min_tilt_deg)"
        raise ValueError(
            "the evaluation bank has no §7 scenario scenes (scenario ids 0-4)"
            + (tilt if min_tilt > 0 else "")
            + "; build it with `rfusion scenes --eval`"
        )
    idx = np.concatenate(idx)
    return idx, ctx.bank.target[idx]


def run_main(ctx: Context) -> dict:
    """The ``main`` runs (module docstring); a kind without its policy is skipped with a note."""
    ec = ctx.cfg.eval
    idx, tgt = main_trials(ctx)
    keys = trial_keys(ec.seed, 1, idx.size)
    tables = _tables(ctx, ctx.bank)
    hs = {
        "no_rl_vision": P.square_half_side(ec.square_m, ec.square_reading),
        "no_rl_vision_side": P.square_half_side(ec.square_m, "side"),
    }
    if ec.square_reading == "side":
        hs["no_rl_vision_side"] = P.square_half_side(ec.square_m, "diagonal")
    runs = {}
    for name in MAIN_RUNS:
        kind = "no_rl_vision" if name.startswith("no_rl_vision") else name
        if kind in ("rfusion", "rl_no_vision") and not ctx.have[kind]:
            key = "eval.policy" if kind == "rfusion" else "eval.policy_rf_only"
            ctx.notes.append(f"{name}: no policy file ({key}); not run")
            continue
        env_name = "rf_only" if kind == "rl_no_vision" else "default"
        runs[name] = localize(
            ctx,
            tables,
            idx,
            tgt,
            keys,
            kind,
            half_side_m=hs.get(name, 0.0),
            env_name=env_name,
            desc=f"main: {name}",
        )
        runs[name]["scene_idx"] = idx
    return runs


def run_planner(ctx: Context) -> dict:
    """The planner's rows (module docstring): {``lam_λ``: localize output} on the main trials."""
    ec = ctx.cfg.eval
    idx, tgt = main_trials(ctx)
    keys = trial_keys(ec.seed, 1, idx.size)  # the main run's keys
    tables = _tables(ctx, ctx.bank)
    runs = {}
    for lam in ec.planner_lams:
        name = row_name(lam)
        runs[name] = localize(
            ctx.planner(lam), tables, idx, tgt, keys, "rfusion", desc=f"planner: {name}"
        )
        runs[name]["scene_idx"] = idx
    return runs


def run_fixed13(ctx: Context) -> dict:
    """RFusion with the stop rule off (Fig. 8, 9): the same trials as ``main``."""
    idx, tgt = main_trials(ctx)
    out = localize(
        ctx,
        _tables(ctx, ctx.bank),
        idx,
        tgt,
        trial_keys(ctx.cfg.eval.seed, 1, idx.size),
        "rfusion",
        allow_stop=False,
        desc="fig8: 13 vantage points",
        keep_hist=True,
    )
    return out


def tag_turned_bank(bank: PileBank, angle_deg: float) -> PileBank:
    """A copy of ``bank`` whose target tags lie horizontal at ``angle_deg`` from world x."""
    ax, wd = bank.tag_axis_local.copy(), bank.tag_width_local.copy()
    rows = np.flatnonzero(bank.target >= 0)
    t = bank.target[rows]
    _, a, w = fix_tag_orientation(
        bank.obj_quat[rows, t],
        bank.tag_pos_local[rows, t],
        bank.tag_axis_local[rows, t],
        bank.tag_width_local[rows, t],
        np.radians(angle_deg),
    )
    ax[rows, t], wd[rows, t] = a, w
    ang = np.full(bank.n_scenes, np.float32(angle_deg))
    return dataclasses.replace(bank, tag_axis_local=ax, tag_width_local=wd, tag_angle_deg=ang)


def run_table1(ctx: Context) -> dict:
    """RFusion with/without rotation per tag angle: {variant: {angle: localize output}}."""
    ec = ctx.cfg.eval
    n = int(ec.n_trials)
    idx = np.arange(n) % ctx.bank.n_scenes
    out: dict = {"rfusion": {}, "without_rotation": {}}
    for j, ang in enumerate(ec.table1_angles_deg):
        bank = tag_turned_bank(ctx.bank, ang)
        tables = _tables(ctx, bank)
        keys = trial_keys(ec.seed, 100 + j, n)
        for var, env_name in (("rfusion", "default"), ("without_rotation", "no_rotation")):
            out[var][f"{ang:g}"] = localize(
                ctx,
                tables,
                idx,
                bank.target[idx],
                keys,
                "rfusion",
                env_name=env_name,
                desc=f"table1: {var} {ang:g}°",
            )
    return out


RELOC_BATCH = 64  # re-localizations per jitted call: a pick moves few targets at a time


def retrieval_trials(
    ctx: Context,
    idx: np.ndarray,
    estimate_m: np.ndarray,
    tag: int,
    inject_m: float | None = None,
    desc: str = "retrieval",
    kind: str = "rfusion",
    world_keys: jax.Array | None = None,
) -> dict:
    """Retrieval (``eval.batched_retrieval.retrieve``) of trials on scenes ``idx`` from
    ``estimate_m`` (n, 3), in batches. ``inject_m``: Fig. 10 mode, the estimate (and every
    re-localization) is the true tag plus an error of this size in a random horizontal
    direction; otherwise a moved target is re-localized from the current pose by the policy
    ``kind`` (of ``policies.KINDS``; with ``ctx.planner(λ)``, ``rfusion`` is the planner).
    ``world_keys`` (n,): the keys of the localizations the estimates came from; each trial's
    grasp views and re-localizations then meet the world (``cfg.truth``) it was localized in
    (default: a world drawn per view from its own key)."""
    cfg = ctx.cfg
    b = int(cfg.eval.batch_size)
    n = idx.size
    grasp = ctx.grasp_fn()
    rng = np.random.default_rng([int(cfg.eval.seed), tag, 17])
    res = {k: [] for k in OUTCOMES}
    starts = list(range(0, n, b))
    for s in progress(starts, total=len(starts), desc=desc):
        m = min(s + b, n) - s
        ix = np.arange(s, s + b) % n  # padded to b rows (one compiled shape)
        ix[m:] = ix[0]
        bank = ctx.bank.take(idx[ix])
        tgt = bank.target.astype(np.int64)
        wk = None if world_keys is None else take_keys(world_keys, ix)

        def reloc(live, view_m, need, _tgt=tgt, _s=s, _wk=wk):
            if inject_m is not None:
                return target_tags(live, _tgt) + horizontal_error(rng, _tgt.size, inject_m)
            rows = np.flatnonzero(need)  # only the moved targets, in small batches
            loc = localize(
                ctx,
                _tables(ctx, live),
                rows,
                _tgt[rows],
                take_keys(trial_keys(cfg.eval.seed, tag * 1000 + _s, _tgt.size), rows),
                kind,
                init_pos_m=view_m[rows].astype(np.float32),
                use_init=np.ones(rows.size, bool),
                desc="re-localize",
                batch_size=min(b, RELOC_BATCH),
                world_keys=None if _wk is None else take_keys(_wk, rows),
            )
            est = np.zeros((_tgt.size, 3), np.float32)
            est[rows] = loc["estimate_m"]
            return est

        out = retrieve(
            cfg,
            ctx.cell,
            grasp,
            bank,
            tgt,
            estimate_m[ix],
            cfg.eval.seed * 7919 + tag * 104729 + s,
            reloc,
            world_keys=wk,
        )
        for k in OUTCOMES:
            res[k].append(out[k][:m])
    return {k: np.concatenate(v) for k, v in res.items()}


def horizontal_error(rng: np.random.Generator, n: int, size_m: float) -> np.ndarray:
    """(n, 3) offsets of length ``size_m`` in uniformly random horizontal directions."""
    phi = rng.uniform(0, 2 * np.pi, n)
    return (size_m * np.stack([np.cos(phi), np.sin(phi), np.zeros(n)], -1)).astype(np.float32)


def injected_retrieval(
    ctx: Context, idx: np.ndarray, error_m: float, rng: np.random.Generator, tag: int, desc: str
) -> dict:
    """Retrieval of scenes ``idx`` (their bank targets) from the true tag plus ``error_m`` in a
    random horizontal direction (``rng``), every re-localization likewise (Fig. 10, Table 2's
    ceiling)."""
    tags = target_tags(ctx.bank.take(idx), ctx.bank.target[idx])
    est = tags + horizontal_error(rng, idx.size, error_m)
    return retrieval_trials(ctx, idx, est, tag, inject_m=error_m, desc=desc)


def run_fig10(ctx: Context) -> dict:
    """Retrieval efficiency vs injected error on LOS scenes (scenario types 0 and 1)."""
    ec = ctx.cfg.eval
    los = np.flatnonzero(np.isin(ctx.bank.scenario, (0, 1)))
    if los.size == 0:
        raise ValueError("Fig. 10 needs LOS scenes (scenario 0 or 1) in the evaluation bank")
    idx = los[np.arange(int(ec.n_trials)) % los.size]
    out = {}
    for j, e_cm in enumerate(ec.fig10_errors_cm):
        rng = np.random.default_rng([int(ec.seed), 10, j])
        out[f"{e_cm:g}"] = injected_retrieval(
            ctx, idx, e_cm / 100.0, rng, 200 + j, f"fig10: {e_cm:g} cm"
        )
    return out


def ceiling_error_m() -> float:
    """The paper-like estimate error of the grasp-limited ceiling: the paper's median RFusion
    error (§9.2b, Fig. 13; ``paper_results.json``), the estimate the grasp-failure model was
    calibrated from (true tag + 1.1 cm: about 2 of 50 trials abort, docs/design.md)."""
    return float(paper_results()["fig13_ablations"]["median_error_cm"]["rfusion"]) / 100.0


def run_ceiling(ctx: Context) -> dict:
    """Table 2's grasp-limited ceiling: the retrieval of the ``main`` trials (same scenes and
    targets) from the true tag plus :func:`ceiling_error_m` in a random horizontal direction,
    each re-localization likewise. What the grasp and pick model allows a near-perfect
    localizer, per scenario type."""
    idx, _ = main_trials(ctx)
    e = ceiling_error_m()
    rng = np.random.default_rng([int(ctx.cfg.eval.seed), 11])
    out = injected_retrieval(ctx, idx, e, rng, 400, f"table2: ceiling ({e:.3f} m)")
    out["scenario_id"] = ctx.bank.scenario[idx].astype(np.int32)
    return out


def cached_run(cache_dir: Any, name: str, fingerprint: str, fn: Any) -> tuple:
    """``fn()`` (nested per-trial arrays) as run ``name``: reused from ``cache_dir``'s
    ``run-NAME.npz`` (+ ``.json``) when its fingerprint matches, else run and saved there
    (no cache when ``cache_dir`` is None). Returns (arrays, wall s, device, commit)."""
    if cache_dir is not None:
        npz, man = Path(cache_dir) / f"run-{name}.npz", Path(cache_dir) / f"run-{name}.json"
        if npz.exists() and man.exists():
            doc = json.loads(man.read_text())
            if doc.get("fingerprint") == fingerprint:
                return (
                    load_raw(npz)[name],
                    float(doc.get("wall_s", 0.0)),
                    str(doc.get("device", "unknown")),
                    str(doc.get("commit", "unknown")),
                )
    t0 = time.perf_counter()
    out = fn()
    wall, where, made = time.perf_counter() - t0, device_name(), git_commit()
    if cache_dir is not None:
        Path(cache_dir).mkdir(parents=True, exist_ok=True)
        save_raw(npz, {"raw": {name: out}})
        doc = {"fingerprint": fingerprint, "wall_s": wall, "device": where, "commit": made}
        atomic_write(man, json.dumps(doc))
    return out, wall, where, made


def run_suite(
    ctx: Context, experiments: tuple, cache_dir: Any = None, fingerprint: str | dict = ""
) -> dict:
    """Run what ``experiments`` need; returns {run name: per-trial arrays} and wall times.

    ``cache_dir``: each finished run is saved there as ``run-NAME.npz`` (+ ``.json`` with
    ``fingerprint`` and its wall time) and reused by a later call with the same fingerprint,
    so a long suite can span several shorter calls (``eval.resume``), also on other machines:
    each run keeps the device and commit it ran on (``device``, ``commit``: {run name: ...}).
    ``fingerprint`` may be {run name: fingerprint} with ``"*"`` for the rest
    (``eval.pipeline.run_fingerprints``: localization runs do not key on the retrieval
    settings)."""
    exps = set(experiments)
    raw: dict = {}
    wall: dict = {}
    where: dict = {}
    made: dict = {}

    def fp_of(name: str) -> str:
        if isinstance(fingerprint, dict):
            return str(fingerprint.get(name, fingerprint.get("*", "")))
        return fingerprint

    def timed(name, fn):
        out = cached_run(cache_dir, name, fp_of(name), lambda: fn(ctx))
        raw[name], wall[name], where[name], made[name] = out

    if exps & {"fig11", "fig12", "fig13", "fig14", "table2"}:
        timed("main", run_main)
    if "fig12" in exps and ctx.cfg.eval.planner_lams:
        timed("planner", run_planner)
    if exps & {"fig8", "fig9"}:
        if ctx.have["rfusion"]:
            timed("fixed13", run_fixed13)
    if "table1" in exps and ctx.have["rfusion"]:
        timed("table1", run_table1)
    if "fig10" in exps:
        timed("fig10", run_fig10)
    if exps & {"fig14", "table2"} and "rfusion" in raw.get("main", {}):
        m = raw["main"]["rfusion"]

        def _ret(c):
            return retrieval_trials(
                c,
                m["scene_idx"],
                m["estimate_m"],
                300,
                desc="table2",
                world_keys=trial_keys(c.cfg.eval.seed, 1, m["scene_idx"].size),
            )

        timed("retrieval", _ret)
    if "table2" in exps:
        timed("ceiling", run_ceiling)
    return {"raw": raw, "wall_s": wall, "device": where, "commit": made}


__all__ = [
    "MAIN_RUNS",
    "has_rf_only_env",
    "Context",
    "trial_keys",
    "take_keys",
    "localize",
    "target_tilt_deg",
    "main_trials",
    "run_main",
    "run_planner",
    "run_fixed13",
    "tag_turned_bank",
    "run_table1",
    "retrieval_trials",
    "ceiling_error_m",
    "run_ceiling",
    "horizontal_error",
    "injected_retrieval",
    "run_fig10",
    "cached_run",
    "run_suite",
]

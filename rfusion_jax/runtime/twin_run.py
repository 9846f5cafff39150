"""``rfusion run`` on the MuJoCo digital twin: an exported policy retrieves, trial after trial,
with the NumPy runtime (:func:`rfusion_jax.runtime.loop.retrieve`) on a
:class:`~rfusion_jax.runtime.backends.sim.Twin`.

The scenes are ``--bank``, else the evaluation bank beside the policy (``bank-eval.npz``,
which ``rfusion train`` writes), else ``--trials`` new §7 evaluation scenes built for the
policy's world with MuJoCo C (saved in the output folder). Each trial takes one scene of the
bank (in order) and a random start pose. The output folder gets ``log.mcap`` (Foxglove-native,
with every backend call recorded for replay: :class:`~rfusion_jax.runtime.log.RunLog`,
:class:`~rfusion_jax.runtime.backends.record.Recorder`) and ``log.jsonl`` (the loop's
events), both written as the run goes; ``summary.json`` (per-trial results and totals, with
the config), rewritten after every trial; and ``paths.png``. The twin
knows the truth, so the summary holds the localization error and how often the RFID check
judged right. No JAX import anywhere on this path.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

from rfusion_jax.actions import tool_box
from rfusion_jax.common import artifact_meta, atomic_write, progress
from rfusion_jax.config import Config
from rfusion_jax.env.core import tag_offset
from rfusion_jax.runtime.backends.record import Recorder
from rfusion_jax.runtime.backends.sim import Twin
from rfusion_jax.runtime.log import RunLog, jsonable
from rfusion_jax.runtime.loop import retrieve
from rfusion_jax.runtime.path_plot import plot_paths
from rfusion_jax.runtime.policy import Policy
from rfusion_jax.runtime.run_options import RunOptions
from rfusion_jax.world.bank import PileBank, load_bank, save_bank
from rfusion_jax.world.build import build_bank
from rfusion_jax.world.ur5e import base_position, reachable


def twin_bank(cfg: Config, opts: RunOptions, out: Path) -> tuple[PileBank, Path]:
    """The twin's scenes and where they are: ``opts.bank``, else ``bank-eval.npz`` beside the
    policy, else ``opts.trials`` new §7 evaluation scenes settled in MuJoCo C (saved in
    ``out``)."""
    beside = Path(opts.policy_path).parent / "bank-eval.npz"
    if opts.bank:
        bank_path = Path(opts.bank)
        if not bank_path.exists():
            raise FileNotFoundError(f"no pile bank at {bank_path} (`rfusion scenes --eval`)")
        return load_bank(bank_path, cfg)[0], bank_path
    if beside.exists():
        return load_bank(beside, cfg)[0], beside
    n = int(opts.trials)
    print(f"rfusion run: no bank beside {opts.policy_path}: building {n} evaluation scenes")
    bank = build_bank(cfg, n, seed=int(opts.seed) + 1, eval=True, progress=True)
    return bank, save_bank(out / "bank-eval", bank, cfg)


def _row(t: int, tw: Twin, r: dict) -> dict:
    """Trial ``t``'s line of ``summary.json``."""
    return {
        "trial": t,
        "scenario": int(tw.scene_start.scenario),
        "outcome": r["outcome"],
        "error_m": r["error_m"],
        "vantage_points": r["localizations"][0]["vantage_points"],
        "travel_m": r["localizations"][0]["travel_m"],
        "picks": r["picks"],
        "failed_grasps": r["failed_grasps"],
        "relocalizations": r["relocalizations"],
        "rfid_checks": r["rfid_checks"],
        "rfid_checks_right": r["rfid_checks_right"],
        "clipped_moves": tw.clipped_moves,
        "unreachable_grasps": tw.unreachable_grasps,
        "wall_s": r["wall_s"],
    }


def _pile(tw: Twin) -> tuple:
    """What the log draws of the twin's pile: the items in it (not the one held)."""
    s = tw.scene
    active = np.array(s.active, copy=True)
    if tw.held is not None:
        active[tw.held] = False
    return s.obj_pos, s.obj_radius_m, active, tw.target


def _summary(cfg: Config, opts: RunOptions, bank_path: Path, rows: list[dict]) -> dict:
    """``summary.json``: the config, the run, every trial so far and the rates."""
    return artifact_meta(
        cfg,
        policy=str(opts.policy_path),
        bank=str(bank_path),
        backend="twin",
        reach=opts.reach,
        trials=rows,
        success_rate=float(np.mean([r["outcome"] == "success" for r in rows])) if rows else 0.0,
        median_error_m=float(np.median([r["error_m"] for r in rows])) if rows else None,
        rfid_check_accuracy=float(
            sum(r["rfid_checks_right"] for r in rows) / max(1, sum(r["rfid_checks"] for r in rows))
        ),
        clipped_moves=int(sum(r["clipped_moves"] for r in rows)),
        unreachable_grasps=int(sum(r["unreachable_grasps"] for r in rows)),
    )


def run_on_twin(cfg: Config, policy: Policy, opts: RunOptions, out: Path) -> int:
    """``opts.trials`` retrievals on the twin (module docstring) into ``out``; 0 when done,
    130 when interrupted (Ctrl-C: the trials finished so far are kept, and the log up to the
    interruption)."""
    cfg = cfg.replace(world=dataclasses.replace(cfg.world, backend="mujoco_c"))
    out.mkdir(parents=True, exist_ok=True)
    bank, bank_path = twin_bank(cfg, opts, out)
    twins, results, rows = [], [], []
    rng = np.random.default_rng([int(opts.seed), 0xC0DE])
    lo, hi = tool_box(cfg)

    def start_pose() -> np.ndarray:  # uniform in the tool box (and in the arm's reach)
        while True:
            p = (lo + rng.random(3) * (hi - lo)).astype(np.float32)
            if opts.reach == "box" or reachable(p, 0.0, base_position(cfg)):
                return p

    meta = {
        "command": " ".join(["rfusion", *sys.argv[1:]]),
        "policy": str(opts.policy_path),
        "bank": str(bank_path),
        "backend": "twin",
        "reach": opts.reach,
        "seed": int(opts.seed),
        "trials": int(opts.trials),
    }
    interrupted = False
    with RunLog(out, cfg, meta=meta) as runlog:
        try:
            for t in progress(range(int(opts.trials)), total=int(opts.trials), desc="retrieve"):
                seed = int(opts.seed) * 1000 + t
                start = start_pose()
                tw = Twin(
                    cfg, bank, scene=t % bank.n_scenes, seed=seed, start_m=start, reach=opts.reach
                )
                robot = Recorder(tw, runlog, pile=lambda tw=tw: _pile(tw))
                robot.begin(t, seed, start, 0.0, scene=t % bank.n_scenes)
                judged: list[bool] = []

                def log(e: dict, t: int = t, judged: list = judged) -> None:
                    if e["event"] == "rfid_check":
                        judged.append(bool(e["target"]))
                    runlog.event({"trial": t, "time_ns": time.time_ns(), **e})

                res = retrieve(cfg, policy, robot, seed=seed, log=log)
                robot.end(res["outcome"])
                s = tw.scene_start
                est = res["localizations"][0]["estimate_m"]
                off = tag_offset(est, s.tag_pos_m, s.tag_axis, s.tag_width_axis, np)
                res["error_m"] = float(np.linalg.norm(off))
                # the twin knows what each set-aside item was: how often the RFID check was right
                res["rfid_checks_right"] = int(
                    sum(j == truth for j, truth in zip(judged, tw.set_aside_targets, strict=True))
                )
                res["rfid_checks"] = len(judged)
                twins.append(tw)
                results.append(res)
                rows.append(_row(t, tw, res))
                runlog.flush()  # the trial's messages are on disk
                summary = _summary(cfg, opts, bank_path, rows)
                atomic_write(out / "summary.json", json.dumps(jsonable(summary), indent=1))
        except KeyboardInterrupt:
            interrupted = True
            print(f"\nrfusion run: interrupted after {len(rows)} of {opts.trials} trials")
    summary = _summary(cfg, opts, bank_path, rows)
    atomic_write(out / "summary.json", json.dumps(jsonable(summary), indent=1))
    if results:
        plot_paths(cfg.world, results, out / "paths.png", [tw.scene_start for tw in twins])
    for r in rows:
        print(
            f"trial {r['trial']}: {r['outcome']:8s} error {100 * r['error_m']:5.2f} cm, "
            f"{r['vantage_points']} vantage points, {r['travel_m']:.2f} m, "
            f"{r['picks']} picks, {r['failed_grasps']} empty grasps ({r['wall_s']:.1f} s)"
        )
    if rows:
        print(
            f"success {summary['success_rate']:.0%}, median error "
            f"{100 * summary['median_error_m']:.2f} cm, RFID checks right "
            f"{summary['rfid_check_accuracy']:.0%}, {summary['clipped_moves']} moves stopped at "
            f"the reach limit ({opts.reach}); log, summary and paths.png in {out}/"
        )
    return 130 if interrupted else 0


__all__ = ["twin_bank", "run_on_twin"]

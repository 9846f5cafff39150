"""``rfusion run``: an exported policy on the MuJoCo digital twin, with the NumPy runtime.

``rfusion run --policy runs/default/policy.npz [--bank FILE] [--trials N] [--out DIR]``

The config is the policy's own (from its metadata), with the command line's dotted overrides
on top; the scenes are ``--bank``, else the evaluation bank beside the policy
(``bank-eval.npz``, which ``rfusion train`` writes), else ``--trials`` new §7 evaluation scenes
built for the policy's world with MuJoCo C (saved in the output folder). Each trial takes one
scene of the bank (in order), a random start pose and runs
:func:`rfusion_jax.runtime.loop.retrieve`.
The output folder gets ``log.jsonl`` and ``log.mcap`` (every vantage point, grasp and RFID
check, one MCAP channel per kind),
``summary.json`` (per-trial results and totals, with the config) and ``paths.png``. No JAX
import anywhere on this path.

``rfusion run --policy P --robot configs/robot/ur5e.yaml [--trials N] [--yes]`` runs the same
loop on the real cell instead (no bank, no twin: :mod:`rfusion_jax.runtime.robot_run`).
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from rfusion_jax.common import artifact_meta, atomic_write, progress
from rfusion_jax.config import ConfigError, load_config


def add_args(p: Any) -> None:
    p.add_argument("--policy", default="runs/default/policy.npz", help="exported policy (.npz)")
    p.add_argument(
        "--bank",
        default=None,
        help="pile bank (none: bank-eval.npz beside the policy, else --trials new §7 scenes)",
    )
    p.add_argument("--trials", type=int, default=4, help="retrievals to run (one per scene)")
    p.add_argument("--seed", type=int, default=0, help="start poses and sensor noise")
    p.add_argument(
        "--out",
        default=None,
        help="output folder (none: <policy dir>/runtime, or runtime-robot with --robot)",
    )
    p.add_argument(
        "--robot",
        default=None,
        metavar="YAML",
        help="run on the real cell this file describes (configs/robot/ur5e.yaml) instead of "
        "the twin: a UR5e, a RealSense, a Robotiq gripper and an RFID ranger",
    )
    p.add_argument(
        "--yes", action="store_true", help="with --robot: do not ask before the arm moves"
    )
    p.add_argument(
        "--reach",
        choices=("ur5e", "box"),
        default="ur5e",
        help="the twin's arm (not with --robot, whose YAML sets arm.on_unreachable): ur5e (moves "
        "stop at the UR5e's reach limit, grasps out of reach hold nothing, as on the real arm) "
        "or box (the env's tool box only)",
    )


def plot_paths(cfg: Any, results: list, path: Path, scenes: list | None = None) -> None:
    """Top view of the first trials: the vantage points in order (one line per localization)
    and the estimates (x) over the workspace; with ``scenes`` (the twin's, at the start) also
    the objects and the true tag (*) and the error in the title (the real cell has neither)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from rfusion_jax.geometry import workspace_bounds

    n = min(len(results), 8)  # the first 8 trials, 4 to a row
    cols = min(n, 4)
    rows = -(-n // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 3.4 * rows), squeeze=False)
    for ax in axes.ravel()[n:]:
        ax.set_visible(False)
    lo, hi = workspace_bounds(cfg.world)
    for i, (ax, res) in enumerate(zip(axes.ravel()[:n], results[:n], strict=True)):
        ax.add_patch(plt.Rectangle(lo[:2], *(hi - lo)[:2], fill=False, ls="--", color="0.6"))
        s = scenes[i] if scenes else None
        if s is not None:
            act = np.asarray(s.active, bool)
            ax.scatter(*np.asarray(s.obj_pos)[act, :2].T, s=8, c="0.75", label="objects")
        for loc in res["localizations"]:
            p = loc["path_m"]
            ax.plot(p[:, 0], p[:, 1], "-o", ms=3, lw=1)
            ax.plot(*loc["estimate_m"][:2], "x", c="C3", ms=8, mew=2)
        title = f"{res['outcome']}: {res['localizations'][0]['vantage_points']} VP"
        if s is not None:
            ax.plot(*np.asarray(s.tag_pos_m)[:2], "*", c="k", ms=10, label="tag")
            title += f", {100 * res['error_m']:.1f} cm"
        ax.set_title(title, fontsize=9)
        ax.set_aspect("equal")
        ax.set_xlabel("x (m)")
    for ax in axes[:, 0]:
        ax.set_ylabel("y (m)")
    if scenes:
        axes[0, 0].legend(fontsize=7, loc="lower left")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(cfg: Any, args: Any) -> int:
    from rfusion_jax.runtime.policy import load_policy

    if getattr(args, "config", None):
        raise ConfigError(
            "rfusion run takes its config from the policy file (the one it was trained "
            "with); change single keys with dotted overrides (KEY=VALUE) instead of --config"
        )
    policy = load_policy(args.policy)
    if "config" not in policy.meta:
        raise ConfigError(f"{args.policy} carries no config: re-export it with `rfusion train`")
    cfg = load_config(data=policy.meta["config"], overrides=list(args.overrides or []))
    if getattr(args, "robot", None):
        from rfusion_jax.runtime.robot_run import run_on_robot

        out = Path(args.out) if args.out else Path(args.policy).parent / "runtime-robot"
        return run_on_robot(cfg, policy, args, out)
    from rfusion_jax.env.core import tag_offset
    from rfusion_jax.runtime.backends.sim import Twin
    from rfusion_jax.runtime.log import jsonable, write_mcap
    from rfusion_jax.runtime.loop import retrieve
    from rfusion_jax.world.bank import load_bank

    cfg = cfg.replace(world=dataclasses.replace(cfg.world, backend="mujoco_c"))
    out = Path(args.out) if args.out else Path(args.policy).parent / "runtime"
    out.mkdir(parents=True, exist_ok=True)
    beside = Path(args.policy).parent / "bank-eval.npz"
    if args.bank:
        bank_path = Path(args.bank)
        if not bank_path.exists():
            raise FileNotFoundError(f"no pile bank at {bank_path} (`rfusion scenes --eval`)")
        bank, _ = load_bank(bank_path, cfg)
    elif beside.exists():
        bank_path = beside
        bank, _ = load_bank(bank_path, cfg)
    else:  # §7 evaluation scenes for this policy's world, settled in MuJoCo C
        from rfusion_jax.world.bank import save_bank
        from rfusion_jax.world.build import build_bank

        n = int(args.trials)
        print(f"rfusion run: no bank beside {args.policy}: building {n} evaluation scenes")
        bank = build_bank(cfg, n, seed=int(args.seed) + 1, eval=True, progress=True)
        bank_path = save_bank(out / "bank-eval", bank, cfg)
    events: list[dict] = []  # JSON-ready: the log lines
    twins, results = [], []
    rng = np.random.default_rng([int(args.seed), 0xC0DE])
    from rfusion_jax.env.actions import tool_box

    lo, hi = tool_box(cfg)
    from rfusion_jax.world.ur5e import base_position, reachable

    def start_pose() -> np.ndarray:  # uniform in the tool box (and in the arm's reach)
        while True:
            p = (lo + rng.random(3) * (hi - lo)).astype(np.float32)
            if args.reach == "box" or reachable(p, 0.0, base_position(cfg)):
                return p

    for t in progress(range(int(args.trials)), total=int(args.trials), desc="retrieve"):
        tw = Twin(
            cfg,
            bank,
            scene=t % bank.n_scenes,
            seed=int(args.seed) * 1000 + t,
            start_m=start_pose(),
            reach=args.reach,
        )

        def log(e: dict, t: int = t) -> None:
            events.append(jsonable({"trial": t, "time_ns": time.time_ns(), **e}))

        res = retrieve(cfg, policy, tw, seed=int(args.seed) * 1000 + t, log=log)
        s = tw.scene_start
        est = res["localizations"][0]["estimate_m"]
        off = tag_offset(est, s.tag_pos_m, s.tag_axis, s.tag_width_axis, np)
        res["error_m"] = float(np.linalg.norm(off))
        # the twin knows what each set-aside item was: how often the RFID check was right
        judged = [e["target"] for e in events if e["event"] == "rfid_check" and e["trial"] == t]
        res["rfid_checks_right"] = int(
            sum(j == truth for j, truth in zip(judged, tw.set_aside_targets, strict=True))
        )
        res["rfid_checks"] = len(judged)
        twins.append(tw)
        results.append(res)
    atomic_write(out / "log.jsonl", "".join(json.dumps(e) + "\n" for e in events))
    write_mcap(out / "log.mcap", events)
    rows = [
        {
            "trial": i,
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
        for i, (tw, r) in enumerate(zip(twins, results, strict=True))
    ]
    summary = artifact_meta(
        cfg,
        policy=str(args.policy),
        bank=str(bank_path),
        backend="twin",
        reach=args.reach,
        trials=rows,
        success_rate=float(np.mean([r["outcome"] == "success" for r in rows])),
        median_error_m=float(np.median([r["error_m"] for r in rows])),
        rfid_check_accuracy=float(
            sum(r["rfid_checks_right"] for r in rows) / max(1, sum(r["rfid_checks"] for r in rows))
        ),
        clipped_moves=int(sum(r["clipped_moves"] for r in rows)),
        unreachable_grasps=int(sum(r["unreachable_grasps"] for r in rows)),
    )
    atomic_write(out / "summary.json", json.dumps(jsonable(summary), indent=1))
    plot_paths(cfg, results, out / "paths.png", [tw.scene_start for tw in twins])
    for r in rows:
        print(
            f"trial {r['trial']}: {r['outcome']:8s} error {100 * r['error_m']:5.2f} cm, "
            f"{r['vantage_points']} vantage points, {r['travel_m']:.2f} m, "
            f"{r['picks']} picks, {r['failed_grasps']} empty grasps ({r['wall_s']:.1f} s)"
        )
    print(
        f"success {summary['success_rate']:.0%}, median error "
        f"{100 * summary['median_error_m']:.2f} cm, RFID checks right "
        f"{summary['rfid_check_accuracy']:.0%}, {summary['clipped_moves']} moves stopped at "
        f"the reach limit ({args.reach}); log, summary and paths.png in {out}/"
    )
    return 0

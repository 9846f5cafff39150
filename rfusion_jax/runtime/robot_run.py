"""``rfusion run --robot configs/robot/ur5e.yaml``: the exported policy on the real cell.

Each of ``--trials`` retrievals starts with the tool over the workspace center at the top of
its reach and runs :func:`rfusion_jax.runtime.loop.retrieve` on the
:class:`~rfusion_jax.runtime.backends.robot.Robot` the YAML describes, every backend call
recorded (:class:`~rfusion_jax.runtime.backends.record.Recorder`); the target is whatever tag
the ranger reads. There is no ground truth on the real cell, so the summary holds what the
robot knows: the outcome by its own RFID check, vantage points, travel, picks and the
estimates. A real arm moves: the command asks first unless ``--yes``, and between trials it
waits for the operator to reset the pile.

A safe stop: Ctrl-C (exit 130), an exception, a move's timeout or a lost connection ends the
run in this order: the arm is stopped (``stopL`` with ``arm.stop_decel_m_s2``; the arm's move
watch has already sent it when the stop came during a move), the log is finished
(``RunLog.close``, the interrupted trial's events and calls included) with ``summary.json``,
then the devices are released, the arm's control script and connection last. A second Ctrl-C
meanwhile is ignored. The output folder gets ``log.mcap`` and ``log.jsonl`` (written as the
run goes), ``summary.json`` (rewritten after every trial) and ``paths.png``. No JAX import.
"""

from __future__ import annotations

import json
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from rfusion_jax.actions import tool_box
from rfusion_jax.common import artifact_meta, atomic_write
from rfusion_jax.config import Config, ConfigError
from rfusion_jax.runtime.backends.record import Recorder
from rfusion_jax.runtime.backends.robot import Robot, load_robot_spec, robot_from_yaml
from rfusion_jax.runtime.log import RunLog, jsonable
from rfusion_jax.runtime.loop import retrieve
from rfusion_jax.runtime.path_plot import plot_paths
from rfusion_jax.runtime.policy import Policy
from rfusion_jax.runtime.run_options import RunOptions

_ERR = "rfusion run --robot:"


def _ask(question: str) -> str:
    return input(question)


def _interactive() -> bool:
    return sys.stdin.isatty()


def confirm(spec: dict, cfg: Config, trials: int) -> bool:
    """Ask the operator before anything connects (the gripper's activation already moves)."""
    if not _interactive():
        print("rfusion run --robot: a real arm will move; pass --yes to run without a terminal")
        return False
    lo, hi = tool_box(cfg)
    a = spec["arm"]
    print(
        f"rfusion run --robot: the UR5e at {a['host']} will move at up to "
        f"{a.get('speed_m_s', 0.1)} m/s over x {lo[0]:.2f}..{hi[0]:.2f}, y {lo[1]:.2f}.."
        f"{hi[1]:.2f} m, tool z {lo[2]:.2f}..{hi[2]:.2f} m, grasp down to the pile and drop "
        f"items at {spec['gripper']['drop_m']} ({trials} trial(s), ranger "
        f"{spec['ranger']['kind']}). Keep the emergency stop at hand."
    )
    return _ask("Continue? [y/N] ").strip().lower() in ("y", "yes")


def _row(t: int, r: dict) -> dict:
    loc = r["localizations"][0]
    return {
        "trial": t,
        "outcome": r["outcome"],  # by the robot's own RFID check
        "vantage_points": loc["vantage_points"],
        "travel_m": loc["travel_m"],
        "rotations": loc["rotations"],
        "valid_measurements": loc["valid_measurements"],
        "stopped": loc["stopped"],
        "estimate_m": r["localizations"][-1]["estimate_m"],
        "picks": r["picks"],
        "wrong_picks": r["wrong_picks"],
        "failed_grasps": r["failed_grasps"],
        "relocalizations": r["relocalizations"],
        "wall_s": r["wall_s"],
    }


@contextmanager
def _sigint_ignored() -> Iterator[None]:
    """While the run shuts down: a second Ctrl-C says to wait instead of cutting it short."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.getsignal(signal.SIGINT)
    signal.signal(signal.SIGINT, lambda *_: print(f"{_ERR} stopping safely, wait", file=sys.stderr))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


def shut_down(robot: Robot, runlog: RunLog, save: Callable[[], None], reason: str | None) -> bool:
    """The safe stop's order: stop the arm (stopL), finish the log and the summary, release
    the devices (the arm's control script and connection last). True when stopL was sent
    (or not needed); the problems it meets are printed, not raised."""
    with _sigint_ignored():
        stopped = robot.stop()
        if reason is not None:
            err = getattr(robot.arm, "stop_error", None)
            stop = {"reason": reason, "stopl_sent": stopped, "error": None if stopped else str(err)}
            try:
                runlog.record("/robot/safe_stop", stop)
            except Exception as e:  # noqa: BLE001 - the log must still be closed
                print(f"{_ERR} could not log the stop: {e}", file=sys.stderr)
        try:
            runlog.close()
        finally:
            save()
        try:
            robot.disconnect()
        except Exception as e:  # noqa: BLE001 - reported; the run is over either way
            print(f"{_ERR} while releasing the devices: {e}", file=sys.stderr)
    if not stopped:
        print(
            f"{_ERR} stopL could not be sent ({getattr(robot.arm, 'stop_error', None)}): "
            "press the emergency stop and check the pendant",
            file=sys.stderr,
        )
    return stopped


def run_on_robot(cfg: Config, policy: Policy, opts: RunOptions, out: Path) -> int:
    """``opts.trials`` retrievals on the cell of ``opts.robot``; 0 when all ran, 1 if the
    operator declined or the hardware failed (the message says what to check), 130 when
    interrupted (Ctrl-C); every way out stops the arm first (module docstring)."""
    spec = load_robot_spec(opts.robot)
    trials = int(opts.trials)
    if not opts.yes and not confirm(spec, cfg, trials):
        print(f"{_ERR} not started")
        return 1
    out.mkdir(parents=True, exist_ok=True)
    lo, hi = tool_box(cfg)
    start = np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, hi[2]], np.float32)
    results: list[dict] = []
    rows: list[dict] = []
    try:
        robot = robot_from_yaml(cfg, opts.robot)
    except (ImportError, RuntimeError, OSError, ValueError, ConfigError) as e:
        print(f"{_ERR} {e}", file=sys.stderr)
        return 1

    def save() -> None:
        summary = artifact_meta(
            cfg,
            policy=str(opts.policy_path),
            robot=str(opts.robot),
            robot_spec=spec,
            backend="robot",
            trials=rows,
            success_rate=float(np.mean([r["outcome"] == "success" for r in rows])) if rows else 0.0,
            note="outcomes by the robot's own RFID check; no ground truth on the real cell",
            clipped_moves=int(getattr(robot.arm, "clipped_moves", 0)),
            unreachable_grasps=int(getattr(robot.gripper, "unreachable_grasps", 0)),
        )
        atomic_write(out / "summary.json", json.dumps(jsonable(summary), indent=1))

    meta = {
        "command": " ".join(["rfusion", *sys.argv[1:]]),
        "policy": str(opts.policy_path),
        "robot": str(opts.robot),
        "backend": "robot",
        "seed": int(opts.seed),
        "trials": trials,
    }
    failure: BaseException | None = None
    try:
        runlog = RunLog(out, cfg, meta=meta)
    except BaseException:
        robot.disconnect()
        raise
    try:
        for t in range(trials):
            if t and not opts.yes:
                _ask(f"trial {t - 1} done: reset the pile and the tagged item, then press Enter ")
            robot.move_to(start, 0.0)
            seed = int(opts.seed) * 1000 + t
            rec = Recorder(robot, runlog)
            rec.begin(t, seed, start, 0.0)

            def log(e: dict, t: int = t) -> None:
                runlog.event({"trial": t, "time_ns": time.time_ns(), **e})

            res = retrieve(cfg, policy, rec, seed=seed, log=log)
            rec.end(res["outcome"])
            results.append(res)
            rows.append(_row(t, res))
            runlog.flush()  # the trial's messages are on disk
            save()
            r = rows[-1]
            print(
                f"trial {t}: {r['outcome']:8s} {r['vantage_points']} vantage points, "
                f"{r['travel_m']:.2f} m, {r['picks']} picks, {r['failed_grasps']} empty grasps, "
                f"estimate {np.round(r['estimate_m'], 3).tolist()} m ({r['wall_s']:.1f} s)"
            )
    except BaseException as e:  # noqa: BLE001 - every way out stops the arm first
        failure = e
    reason = None if failure is None else f"{type(failure).__name__}: {failure}"
    shut_down(robot, runlog, save, reason)
    if results:
        plot_paths(cfg.world, results, out / "paths.png")
    if isinstance(failure, KeyboardInterrupt):
        print(
            f"\n{_ERR} interrupted in trial {len(rows)}: the arm was stopped, the log keeps "
            f"that trial's events; {len(rows)} trial(s) done, in {out}/",
            file=sys.stderr,
        )
        return 130
    if isinstance(failure, (RuntimeError, OSError, ValueError)):
        print(f"{_ERR} stopped in trial {len(rows)}: {failure}", file=sys.stderr)
        return 1
    if failure is not None:
        raise failure
    ok = sum(r["outcome"] == "success" for r in rows)
    print(f"{ok}/{len(rows)} retrieved (by the RFID check); log, summary and paths.png in {out}/")
    return 0


__all__ = ["run_on_robot", "confirm", "shut_down"]

"""The safe stop of the real-cell backend (issue 45, item 0) against the strict ur_rtde fake
(tests/hw_fakes.py): SIGINT or Ctrl-C during an async move ends in stopL within one control
period; a timeout, a lost connection or a protective stop end in stopL; a bad robot or safety
mode refuses to start; a straight path that leaves the reach is refused (or stopped where it
leaves it) though its end pose is fine; ``rfusion run --robot`` interrupted mid-trial stops
the arm first, then finishes a readable log, then releases the devices. No hardware, no JAX."""

import os
import signal
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from hw_fakes import (
    SHIPPED_POLICY,
    FakeRobotiq,
    LimitViolation,
)

from rfusion_jax.cli import main
from rfusion_jax.config import load_config
from rfusion_jax.runtime import robot_run
from rfusion_jax.runtime.backends.rtde import UR5eArm
from rfusion_jax.runtime.log import read_log
from rfusion_jax.world.ur5e import base_position, reachable

ROOT = Path(__file__).resolve().parents[1]
POLICY = SHIPPED_POLICY


@pytest.fixture(scope="module")
def cfg():
    return load_config()


def _arm(cfg, **kw):
    return UR5eArm(cfg, "10.0.0.1", **kw)


def _after(cell, t, name):
    """The first call named ``name`` at or after time ``t``, as (time, name, args)."""
    return next(c for c in cell.calls if c[0] >= t and c[1] == name)


def test_sigint_during_a_move_sends_stopl_within_one_control_period(cfg, cell):
    period = 0.05
    arm = _arm(cfg, control_period_s=period)
    cell.speed_up = 0.5  # the fake arm at half real time: 0.2 m at 0.1 m/s takes about 4.6 s
    moving, sent = threading.Event(), []
    cell.on_poll = lambda c: moving.set()

    def interrupt():
        # on a loaded CI machine the first poll and this thread's wake-ups can be late: wait
        # for the move itself (a sixth of its path: well into it, far from its end)
        if not moving.wait(60.0):
            return
        t_end, seen = time.monotonic() + 30.0, False
        while time.monotonic() < t_end:
            m = cell.motion
            if m is None and seen:
                return  # over before the signal: the test says so below
            if m is not None:
                seen = True
                if cell._progress(m)[0] >= 1 / 6:
                    break
            time.sleep(0.005)
        sent.append(time.monotonic())
        os.kill(os.getpid(), signal.SIGINT)

    # Ctrl-C as a terminal delivers it, whatever handler the test process holds (a test
    # runner's worker, or a library imported by an earlier test, may have replaced Python's)
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    killer = threading.Thread(target=interrupt)
    killer.start()
    try:
        with pytest.raises(KeyboardInterrupt):
            arm.move_to(np.array([0.55, 0.2, 0.5]), 0.0)
    finally:
        killer.join()
        signal.signal(signal.SIGINT, previous)
    assert sent, "the move ended (or never polled) before the test could interrupt it"
    t_stop, _, (decel, _) = _after(cell, sent[0], "stopL")
    print(f"\nSIGINT -> stopL in {1e3 * (t_stop - sent[0]):.1f} ms (control period 50 ms)")
    assert t_stop - sent[0] <= period
    assert decel == arm.stop_decel_m_s2
    assert cell.names()[-1] == "stopL" and cell.names().count("moveL") == 1
    pos, _ = arm.pose()  # stopped on the way: past the start, short of the target
    assert 0.01 < pos[1] < 0.19 and cell.motion is None


@pytest.mark.parametrize("toggles", [True, False])
def test_a_move_over_before_the_first_poll_ends_without_a_timeout(cfg, cell, toggles):
    """The move is done before the first poll (speed_up None: at once). ur_rtde toggles the
    idle progress value (-1/-2) per operation; a binding that does not is caught by the tool
    being at its target. Neither waits for the timeout, and nothing is stopped."""
    cell.idle_toggles = toggles
    arm = _arm(cfg, control_period_s=0.05, timeout_margin_s=5.0)
    t0 = time.monotonic()
    arm.move_to(np.array([0.55, 0.1, 0.5]), 0.0)
    assert time.monotonic() - t0 < 1.0 and "stopL" not in cell.names()
    np.testing.assert_allclose(arm.pose()[0], [0.55, 0.1, 0.5], atol=1e-3)


def test_ctrl_c_from_the_poll_a_timeout_and_a_lost_connection_end_in_stopl(cfg, cell):
    arm = _arm(cfg, speed_m_s=0.5, accel_m_s2=2.0, control_period_s=0.005, timeout_margin_s=0.05)
    target = np.array([0.55, 0.05, 0.5])

    def raise_at_poll(c):
        if c.motion is not None:  # in the move's watch
            raise KeyboardInterrupt

    cell.on_poll, cell.speed_up = raise_at_poll, 1.0
    with pytest.raises(KeyboardInterrupt):
        arm.move_to(target, 0.0)
    assert cell.names()[-2:] == ["getAsyncOperationProgress", "stopL"]
    # a move that never ends: stopped at its timeout (1.5 x its nominal time + the margin)
    cell.on_poll, cell.stall = None, True
    nearby = arm.pose()[0] + [0.0, 0.01, 0.0]
    timeout = arm.move_timeout_s(cell.tcp, arm.tcp_pose(nearby, 0.0))
    t0 = time.monotonic()
    with pytest.raises(TimeoutError, match="did not end within"):
        arm.move_to(nearby, 0.0)
    assert timeout <= time.monotonic() - t0 < timeout + 0.5 and cell.names()[-1] == "stopL"
    # the connection drops on the second poll of a move
    cell.stall, polls = False, []

    def drop(c):
        polls.append(1)
        c.connected = len(polls) < 2

    cell.on_poll = drop
    with pytest.raises(ConnectionError, match="lost the RTDE connection"):
        arm.move_to(target, 0.0)
    assert cell.names()[-1] == "stopL"
    # a protective stop during a move
    cell.connected, cell.on_poll = True, lambda c: setattr(c, "safety_mode", 3)
    with pytest.raises(RuntimeError, match=r"safety mode 3 \(protective stop\)"):
        arm.move_to(target + [0.0, 0.1, 0.0], 0.0)
    assert cell.names()[-1] == "stopL"
    assert cell.names().count("stopL") == 4 and cell.violations == []


@pytest.mark.parametrize(
    ("attr", "value", "message"),
    [
        ("robot_mode", 5, r"robot mode 5 \(idle\)"),
        ("safety_mode", 7, r"safety mode 7 \(robot emergency stop\)"),
        ("program_running", False, "control script is not running"),
    ],
)
def test_a_robot_not_ready_refuses_to_start(cfg, cell, attr, value, message):
    setattr(cell, attr, value)
    with pytest.raises(RuntimeError, match=message):
        _arm(cfg)
    assert "moveL" not in cell.names() and "disconnect" in cell.names()
    # the same check runs before every move
    setattr(cell, attr, {"robot_mode": 7, "safety_mode": 1, "program_running": True}[attr])
    arm = _arm(cfg)
    setattr(cell, attr, value)
    with pytest.raises(RuntimeError, match=message):
        arm.move_to(np.array([0.55, 0.0, 0.45]), 0.0)
    assert "moveL" not in cell.names()


def test_a_path_through_the_base_column_is_refused_though_both_ends_are_reachable(cfg, cell):
    wide = [[-0.8, -0.8, 0.15], [0.8, 0.8, 0.65]]  # a box that lets the arm go round the base
    cell._tcp = [0.25, 0.1, 0.4, np.pi, 0.0, 0.0]
    far = np.array([-0.25, -0.1, 0.4])
    here = np.array([0.25, 0.1, 0.4])
    assert reachable(here, 0.0, base_position(cfg)) and reachable(far, 0.0, base_position(cfg))
    arm = _arm(cfg, box_m=wide, on_unreachable="raise")
    with pytest.raises(ValueError, match="leaves the UR5e's reach"):
        arm.move_to(far, 0.0)
    assert cell.movel == []
    # the fake controller would have refused that path too
    with pytest.raises(LimitViolation, match="out of the UR5e's reach"):
        arm.control.moveL(arm.tcp_pose(far, 0.0), 0.1, 0.3, True)
    cell.violations.clear()
    # clip: the move ends where the path leaves the reach, on the straight line
    arm = _arm(cfg, box_m=wide)
    arm.move_to(far, 0.0)
    got, _ = arm.pose()
    d = far - here
    s = float(np.dot(got - here, d) / np.dot(d, d))
    assert arm.clipped_moves == 1 and 0.1 < s < 0.5, s
    assert np.linalg.norm(here + s * d - got) < 1e-3
    assert not reachable(here + (s + 0.02) * d, 0.0, base_position(cfg))
    # out of the box: refused whatever the reach says
    arm = _arm(cfg)
    with pytest.raises(ValueError, match="outside the cell's box"):
        arm.move_to(np.array([0.55, 0.0, 0.7]), 0.0)
    assert len(cell.movel) == 1 and cell.violations == []


def test_the_fake_controller_enforces_the_limits(cfg, cell):
    arm = _arm(cfg)
    pose = arm.tcp_pose(np.array([0.55, 0.0, 0.45]), 0.0)
    for speed, accel in ((1.5, 0.3), (0.1, 4.0), (0.0, 0.3)):
        with pytest.raises(LimitViolation):
            arm.control.moveL(pose, speed, accel, True)
    with pytest.raises(LimitViolation, match="stopL deceleration"):
        arm.control.stopL(50.0)
    with pytest.raises(ValueError, match="stop_decel_m_s2"):
        _arm(cfg, stop_decel_m_s2=20.0)
    assert len(cell.violations) == 4 and cell.movel == []


def _yaml(tmp_path, port):
    import json

    spec = {
        "arm": {"host": "10.0.0.1", "speed_m_s": 0.1, "accel_m_s2": 0.3},
        "camera": {"width": 848, "height": 480, "fps": 30},
        "gripper": {"host": "127.0.0.1", "port": port, "drop_m": [0.05, -0.45, 0.35]},
        "ranger": {"kind": "twin-rf", "tag_m": [0.45, 0.1, 0.05]},
    }
    path = tmp_path / "robot.yaml"
    path.write_text(json.dumps(spec))
    return path


def test_run_robot_interrupted_mid_trial_stops_then_logs_then_releases(
    cell, tmp_path, monkeypatch, capsys
):
    server = FakeRobotiq()
    order = cell.calls
    close = robot_run.RunLog.close

    def traced_close(self):
        order.append((time.monotonic(), "RunLog.close", ()))
        close(self)

    monkeypatch.setattr(robot_run.RunLog, "close", traced_close)
    moves = []

    def interrupt(c):  # Ctrl-C lands in the fourth move's watch
        if c.motion is not None and c.movel[-1] is not (moves[-1] if moves else None):
            moves.append(c.movel[-1])
            if len(moves) == 4:
                raise KeyboardInterrupt

    cell.on_poll = interrupt
    cell.speed_up = 200.0
    out = tmp_path / "out"
    try:
        rc = main(["run", "--policy", str(POLICY), "--robot", str(_yaml(tmp_path, server.port)),
                   "--trials", "2", "--yes", "--out", str(out)])  # fmt: skip
    finally:
        server.close()
    assert rc == 130 and "interrupted in trial 0" in capsys.readouterr().err
    names = cell.names()
    i_stop = names.index("stopL")
    assert names[i_stop - 1] == "getAsyncOperationProgress"  # the poll Ctrl-C landed in
    assert names.count("moveL") == 4 and "moveL" not in names[i_stop:]
    # the order of a safe stop: the arm, then the log, then the devices, the arm's last
    assert i_stop < names.index("RunLog.close") < names.index("pipeline.stop")
    assert names.index("pipeline.stop") < names.index("stopScript") < names.index("disconnect")
    log = read_log(out / "log.mcap")
    assert not log.truncated
    topics = [t for t, _ in log.messages]
    vps = [m for t, m in log.messages if t == "/vantage_point"]
    assert len(vps) >= 1 and all(m["trial"] == 0 for m in vps)
    stop = [m for t, m in log.messages if t == "/robot/safe_stop"]
    assert stop and stop[0]["reason"].startswith("KeyboardInterrupt") and stop[0]["stopl_sent"]
    assert "/backend/move_to" in topics and "/backend/measure" in topics
    lines = (out / "log.jsonl").read_text().splitlines()
    assert len(lines) == len([t for t in topics if t in ("/vantage_point", "/grasp")])
    assert cell.violations == []

"""runtime/backends: the real-cell backends (UR5e over ur_rtde, Robotiq URCap socket, RealSense,
the Robot and its YAML) against fakes of the vendor APIs (tests/hw_fakes.py), and the robot
loop and ``rfusion run --robot`` end to end on those fakes. No hardware, no JAX."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hw_fakes import SHIPPED_POLICY, FakeRobotiq
from scipy.spatial.transform import Rotation

from rfusion_jax.cli import main
from rfusion_jax.config import ConfigError, load_config
from rfusion_jax.geometry import pixel_rays_of, tool_rotation
from rfusion_jax.grasping import Grasp
from rfusion_jax.runtime import robot_run
from rfusion_jax.runtime.backends import FINGERTIP_M
from rfusion_jax.runtime.backends.bladerf import BladeRFRanger
from rfusion_jax.runtime.backends.realsense import RealSenseCamera
from rfusion_jax.runtime.backends.robot import (
    Robot,
    TwinRFRanger,
    load_robot_spec,
    make_ranger,
    robot_from_yaml,
)
from rfusion_jax.runtime.backends.rtde import ArmGripper, RobotiqGripper, UR5eArm
from rfusion_jax.runtime.loop import retrieve
from rfusion_jax.runtime.policy import load_policy
from rfusion_jax.world.ur5e import base_position, reachable

ROOT = Path(__file__).resolve().parents[1]
POLICY = SHIPPED_POLICY


@pytest.fixture(scope="module")
def cfg():
    return load_config()


@pytest.fixture
def robotiq():
    server = FakeRobotiq()
    yield server
    server.close()


def _arm(cfg, **kw):
    return UR5eArm(cfg, "10.0.0.1", **kw)


def test_pose_round_trip_world_tcp_world(cfg, cell):
    yaws = [0.0, 0.7, -2.5, np.pi / 2, np.pi - 1e-7, -np.pi + 1e-7, np.pi, 3.0, -3.1]
    for kw in ({}, {"base_m": (0.1, -0.2, 0.05), "tcp_from_tool": (0.01, 0.0, -0.15, 0, 0, 0.3)}):
        arm = _arm(cfg, **kw)
        for yaw in yaws:
            pos = np.array([0.5, -0.1, 0.45], np.float32)
            tcp = arm.tcp_pose(pos, yaw)
            for sign in (
                1.0,
                -1.0,
            ):  # a rotation vector of angle pi means the same with either sign
                back, yaw_back = arm.tool_pose([*tcp[:3], *(sign * np.asarray(tcp[3:]))])
                np.testing.assert_allclose(back, pos, atol=1e-6)
                assert abs(np.angle(np.exp(1j * (yaw_back - yaw)))) < 1e-6, (yaw, yaw_back)
            # the commanded TCP orientation composes back to the downward tool frame
            R_tcp = Rotation.from_rotvec(tcp[3:]).as_matrix()
            R_tool = R_tcp @ arm.tcp_from_tool[:3, :3]
            np.testing.assert_allclose(R_tool, tool_rotation(np.float64(yaw), np), atol=1e-9)


def test_movel_receives_the_hand_checked_base_frame_pose(cfg, cell):
    cfg2 = load_config(overrides=["world.table_height_m=0.1"])  # the base 0.1 m above the origin
    arm = _arm(cfg2, speed_m_s=0.05, accel_m_s2=0.2)
    arm.move_to(np.array([0.5, 0.1, 0.4]), 0.0)
    pose, speed, accel = cell.movel[-1]
    # yaw 0 looking down: tool x = world x, tool z = -world z: rotation pi about x
    np.testing.assert_allclose(pose[:3], [0.5, 0.1, 0.3], atol=1e-9)
    np.testing.assert_allclose(np.abs(pose[3:]), [np.pi, 0.0, 0.0], atol=1e-9)
    assert (speed, accel) == (0.05, 0.2)
    # yaw pi/2: tool x = world y: rotation pi about (x + y)/sqrt(2)
    arm.move_to(np.array([0.5, 0.1, 0.4]), np.pi / 2)
    r = np.asarray(cell.movel[-1][0][3:])
    np.testing.assert_allclose(np.abs(r), [np.pi / np.sqrt(2)] * 2 + [0.0], atol=1e-9)
    assert r[0] * r[1] > 0
    cell.flip_rotvec = True  # the controller reports the other sign: the same pose
    pos, yaw = arm.pose()
    np.testing.assert_allclose(pos, [0.5, 0.1, 0.4], atol=1e-6)
    assert abs(yaw - np.pi / 2) < 1e-6


def test_unreachable_or_below_table_pose_raises_and_sends_nothing(cfg, cell):
    arm = _arm(cfg, on_unreachable="raise")
    with pytest.raises(ValueError, match="out of the UR5e's reach"):
        arm.move_to(np.array([1.3, 0.0, 0.4]), 0.0)
    with pytest.raises(ValueError, match="below the table"):
        arm.move_to(np.array([0.5, 0.0, FINGERTIP_M - 0.01]), 0.0)
    with pytest.raises(ValueError, match="not a finite pose"):
        arm.move_to(np.array([0.5, np.nan, 0.4]), 0.0)
    assert cell.movel == []
    cell.movel_ok = False  # a protective stop: moveL returns False
    with pytest.raises(RuntimeError, match="protective stop"):
        arm.move_to(np.array([0.5, 0.0, 0.4]), 0.0)


def test_missing_vendor_packages_say_how_to_install(cfg, monkeypatch):
    for name in ("rtde_control", "pyrealsense2"):
        monkeypatch.setitem(sys.modules, name, None)  # import fails
    with pytest.raises(ImportError, match=r"pip install 'rfusion_jax\[robot\]'"):
        _arm(cfg)
    with pytest.raises(ImportError, match="pyrealsense2"):
        RealSenseCamera(cfg.camera)


def test_robotiq_activates_and_reads_the_object_status(robotiq):
    present = [True]
    robotiq.object_present = lambda: present[0]
    g = RobotiqGripper("127.0.0.1", robotiq.port, speed=200, force=50, poll_s=0.001)
    # not active: reset, then activate and wait for STA 3
    assert robotiq.lines[:4] == ["GET STA", "SET ACT 0", "SET ATR 0", "GET STA"]
    assert "SET ACT 1" in robotiq.lines and robotiq.lines[-1] == "GET STA"
    assert robotiq.vars["STA"] == 3
    n = len(robotiq.lines)
    assert g.close() is True  # OBJ 2: stopped on an object while closing
    assert robotiq.lines[n] == "SET POS 255 SPE 200 FOR 50 GTO 1"
    assert robotiq.lines[n + 1] == "GET PRE" and robotiq.lines[-1] == "GET OBJ"
    assert robotiq.lines.count("GET OBJ") >= robotiq.settle_polls
    g.open()
    assert robotiq.vars["PRE"] == 0 and robotiq.vars["OBJ"] == 3
    present[0] = False
    assert g.close() is False  # OBJ 3: closed all the way, nothing between the fingers
    robotiq.vars["OBJ"], robotiq._moving = 0, 1
    robotiq.object_present = lambda: True
    assert g.move(255) == 2
    robotiq.garbage = True
    with pytest.raises(RuntimeError, match="unexpected Robotiq URCap reply"):
        g.get("OBJ")
    g.disconnect()


def _plane_depth(n_cam, d_m):
    """z (H, W) of the plane n . X = d in the camera frame, at librealsense pixel centers."""

    def fn(intr):
        u, v = np.meshgrid(np.arange(intr.width), np.arange(intr.height))
        rays = np.stack([(u - intr.ppx) / intr.fx, (v - intr.ppy) / intr.fy, np.ones(u.shape)], -1)
        return d_m / (rays @ n_cam)

    return fn


def test_realsense_resamples_a_tilted_plane_to_the_configured_pinhole(cfg, cell):
    n = np.array([0.35, -0.25, 1.0])
    n /= np.linalg.norm(n)
    cell.depth_fn = _plane_depth(n, 0.45)
    cell.depth_scale_m = 0.0005
    cam = RealSenseCamera(cfg.camera, serial="123", width=848, height=480, fps=30)
    assert cell.rs_config.device == "123"
    assert cell.rs_config.streams == [("stream.depth", 848, 480, "format.z16", 30)]
    assert cam.coverage == 1.0
    z = cam.depth()
    rays = pixel_rays_of(cfg.camera)  # (H, W, 3), z = 1
    want = 0.45 / (rays @ n)
    assert z.shape == (cfg.camera.height, cfg.camera.width) and z.dtype == np.float32
    assert np.all(z > 0)
    np.testing.assert_allclose(z, want, atol=0.003)  # nearest sample + 0.5 mm quantization
    # a narrower stream: the configured edge pixels fall outside it and read missing
    cell.intrinsics.width, cell.intrinsics.height = 640, 480
    cell.intrinsics.fx = cell.intrinsics.fy = 700.0
    cell.intrinsics.ppx, cell.intrinsics.ppy = 319.5, 239.5
    with pytest.warns(UserWarning, match="covers"):
        narrow = RealSenseCamera(cfg.camera, width=640, height=480)
    z = narrow.depth()
    assert 0.5 < narrow.coverage < 1.0
    np.testing.assert_array_equal(z > 0, narrow.inside)
    np.testing.assert_allclose(z[z > 0], want[z > 0], atol=0.003)
    # beyond camera.max_range_m reads missing, as in simulation
    cell.depth_fn = _plane_depth(np.array([0.0, 0.0, 1.0]), cfg.camera.max_range_m + 0.5)
    assert np.all(narrow.depth() == 0)


def _yaml(tmp_path, port, **ranger):
    ranger = ranger or {"kind": "twin-rf", "tag_m": [0.45, 0.1, 0.05]}
    spec = {
        "arm": {"host": "10.0.0.1", "speed_m_s": 0.1, "accel_m_s2": 0.3, "base_m": None},
        "camera": {"serial": None, "width": 848, "height": 480, "fps": 30},
        "gripper": {"host": "127.0.0.1", "port": port, "drop_m": [0.05, -0.45, 0.35]},
        "ranger": ranger,
    }
    path = tmp_path / "robot.yaml"
    path.write_text(json.dumps(spec))  # JSON is YAML
    return path, spec


def test_robot_from_yaml_builds_a_robot_and_checks_its_keys(cfg, cell, robotiq, tmp_path):
    path, spec = _yaml(tmp_path, robotiq.port)
    robot = robot_from_yaml(cfg, path)
    assert isinstance(robot, Robot) and isinstance(robot.arm, UR5eArm)
    assert isinstance(robot.gripper, ArmGripper) and isinstance(robot.gripper.hand, RobotiqGripper)
    assert robot.depth().shape == (cfg.camera.height, cfg.camera.width)
    m = robot.measure()
    assert m.valid and 0.5 < float(m.range_m) < 2.0
    robot.disconnect()
    assert cell.stopped  # the RTDE control script was stopped
    spec["arm"]["speed"] = 1.0
    path.write_text(json.dumps(spec))
    with pytest.raises(ConfigError, match=r"unknown key\(s\) \['speed'\] in 'arm:'"):
        robot_from_yaml(cfg, path)
    # the shipped file parses, every key is known, and its drop pose is reachable
    shipped = load_robot_spec(ROOT / "configs" / "robot" / "ur5e.yaml")
    assert shipped["ranger"]["kind"] == "bladerf"
    drop = np.asarray(shipped["gripper"]["drop_m"])
    assert reachable(drop, 0.0) and reachable([*drop[:2], 0.65], 0.0)


def test_retrieve_runs_on_a_robot_of_fakes(cfg, cell, robotiq, tmp_path):
    """The whole loop on fakes: the RF of a virtual tag on a box, a rendered depth of the box
    and table, and a gripper that holds something when the fingertips come down near the tag
    (the tag then rides in the gripper). It localizes, picks once and the RFID check agrees."""
    policy = load_policy(POLICY)
    cfg = load_config(data=policy.meta["config"])
    tag = np.array([0.45, 0.1, 0.05], np.float32)
    path, _ = _yaml(tmp_path, robotiq.port)
    robot = robot_from_yaml(cfg, path)

    def near_tag() -> bool:
        tool, _ = robot.arm.pose()
        return bool(np.linalg.norm(tool[:2] - tag[:2]) < 0.06 and tool[2] - FINGERTIP_M < 0.1)

    robotiq.object_present = near_tag

    class RidingTag(TwinRFRanger):
        def measure(self):
            held = robotiq.closed_on_object()
            tool, _ = self.pose_fn()
            self.tag_m = tool - [0, 0, FINGERTIP_M] if held else tag
            return super().measure()

    robot.ranger = RidingTag(cfg, robot.arm.pose, tag)
    cell.speed_up = 1000.0  # async moves take time (0.1 m at 0.1 m/s: 1.3 ms) and are watched
    robot.move_to(np.array([0.55, 0.0, 0.65], np.float32), 0.0)
    res = retrieve(cfg, policy, robot, seed=0)
    robot.disconnect()
    loc = res["localizations"][0]
    assert np.linalg.norm(loc["estimate_m"][:2] - tag[:2]) < 0.05, loc["estimate_m"]
    assert res["outcome"] == "success" and res["picks"] == 1, res
    assert 2 <= loc["vantage_points"] <= cfg.env.max_vantage_points
    poses = np.array([p for p, _, _ in cell.movel])
    assert poses[:, 2].min() >= FINGERTIP_M - 1e-6  # never below the table (base on it)
    # no recorded call ever left the limits: every moveL async within the speed and
    # acceleration caps, its whole path in reach (the fake checks it and refuses otherwise),
    # every target inside the cell's box; the run ended with one stopL, then the script stopped
    lo, hi = robot.arm.box
    moves = [args for _, name, args in cell.calls if name == "moveL"]
    assert len(moves) == len(cell.movel) > 10 and cell.violations == []
    start = [0.55, 0.0, 0.5, np.pi, 0.0, 0.0]
    before = [start] + [m[0] for m in moves[:-1]]  # each move starts where the last one ended
    for (pose, speed, accel, asynchronous), prev in zip(moves, before, strict=True):
        assert asynchronous is True and 0 < speed <= 1.0 and 0 < accel <= 3.0
        assert cell.path_violation(prev, pose) is None
        tool, _ = robot.arm.tool_pose(pose)
        assert np.all(tool >= lo - 1e-6) and np.all(tool <= hi + 1e-6), tool
    names = cell.names()
    assert names.count("stopL") == 1 and names.index("stopL") < names.index("stopScript")
    assert all(0 < args[0] <= 10.0 for _, name, args in cell.calls if name == "stopL")
    assert "SET POS 255 SPE 255 FOR 100 GTO 1" in robotiq.lines  # closed
    assert robotiq.vars["PRE"] == 0  # and opened again at the drop


def test_run_cli_on_a_robot_of_fakes_writes_a_summary_and_imports_no_jax(tmp_path, robotiq):
    path, _ = _yaml(tmp_path, robotiq.port)
    out = tmp_path / "out"
    code = (
        "import sys\n"
        f"sys.path.insert(0, {str(ROOT / 'tests')!r})\n"
        "from hw_fakes import FakeCell, install\n"
        "install(FakeCell())\n"
        "from rfusion_jax.cli import main\n"
        f"rc = main(['run', '--policy', {str(POLICY)!r}, '--robot', {str(path)!r}, "
        f"'--trials', '1', '--yes', '--out', {str(out)!r}, 'eval.max_picks=2'])\n"
        "assert 'jax' not in sys.modules, 'the robot runtime imported JAX'\n"
        "sys.exit(rc)\n"
    )
    env = {**os.environ, "RFUSION_NO_PROGRESS": "1"}
    r = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=300, env=env
    )
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
    s = json.loads((out / "summary.json").read_text())
    assert s["backend"] == "robot" and len(s["trials"]) == 1
    assert s["robot_spec"]["ranger"]["kind"] == "twin-rf"
    t = s["trials"][0]
    # the fake gripper closes on an item at every grasp, but the twin-rf tag stays where the
    # YAML puts it (it never rides in the gripper): the RFID check calls every pick a wrong
    # item, and the trial fails once eval.max_picks=2 picks are spent
    assert t["outcome"] == "failed" and s["success_rate"] == 0.0, t
    assert t["picks"] == t["wrong_picks"] == 2 and t["failed_grasps"] == 0, t
    tag = np.asarray(s["robot_spec"]["ranger"]["tag_m"])
    assert np.linalg.norm(np.asarray(t["estimate_m"])[:2] - tag[:2]) < 0.05, t["estimate_m"]
    assert 2 <= t["vantage_points"] <= s["config"]["env"]["max_vantage_points"]
    events = [json.loads(x) for x in (out / "log.jsonl").read_text().splitlines()]
    by = lambda kind: [e for e in events if e["event"] == kind]  # noqa: E731
    assert len(by("vantage_point")) == t["vantage_points"]
    assert by("vantage_point")[-1]["estimate_m"] == t["estimate_m"]
    assert [e["held"] for e in by("grasp")] == [True, True]
    assert [e["target"] for e in by("rfid_check")] == [False, False]
    assert (out / "paths.png").stat().st_size > 3000


def test_run_cli_robot_asks_before_moving(monkeypatch, tmp_path, capsys):
    path, spec = _yaml(tmp_path, 1)
    monkeypatch.setattr(robot_run, "_interactive", lambda: True)
    monkeypatch.setattr(robot_run, "_ask", lambda q: "n")

    # no fake vendor modules here: had it connected, ur_rtde's absence would have said so
    rc = main(["run", "--policy", str(POLICY), "--robot", str(path), "--out", str(tmp_path)])
    assert rc == 1 and "not started" in capsys.readouterr().out
    assert not (tmp_path / "summary.json").exists()


def test_out_of_reach_move_stops_at_the_reach_limit_on_its_straight_line(cfg, cell):
    arm = _arm(cfg)
    start = np.array([0.55, 0.0, 0.45])
    arm.move_to(start, 0.0)
    far = np.array([0.95, 0.5, 0.6])
    assert not reachable(far, 0.0, base_position(cfg))
    arm.move_to(far, 0.0)
    got, _ = arm.pose()
    assert arm.clipped_moves == 1
    assert reachable(got, 0.0, base_position(cfg))
    # on the segment start -> far, short of far, and no more than 1 cm inside the limit
    d = far - start
    s = float(np.dot(got - start, d) / np.dot(d, d))
    assert 0.1 < s < 1.0 and np.linalg.norm(start + s * d - got) < 1e-3
    assert not reachable(start + (s + 0.02) * d, 0.0, base_position(cfg))


def test_a_grasp_out_of_reach_holds_nothing_and_moves_nothing(cfg, cell):
    class Hand:
        calls: list = []

        def open(self):
            self.calls.append("open")

        def close(self):
            self.calls.append("close")
            return True

    arm = _arm(cfg)
    arm.move_to(np.array([0.55, 0.0, 0.45]), 0.0)
    sent = len(cell.movel)
    g = ArmGripper(cfg.world, arm, Hand(), drop_m=(0.05, -0.45, 0.35))
    far = np.array([0.9, 0.5, 0.05], np.float32)  # fingertips there: tool at 0.2 m, out of reach
    assert not g.pick(Grasp(0, 1.0, far, 1), np.array([0.55, 0.0, 0.6], np.float32))
    assert g.unreachable_grasps == 1 and len(cell.movel) == sent and Hand.calls == []


def test_ranger_options_are_checked_and_every_part_is_released(cfg):
    with pytest.raises(ConfigError, match=r"bladerf takes .* not \['sample_rate'\]"):
        make_ranger(cfg, {"kind": "bladerf", "sample_rate": 4e6}, lambda: (np.zeros(3), 0.0))

    class Part:
        def __init__(self):
            self.released = False

        def disconnect(self):
            self.released = True

    ranger = BladeRFRanger.__new__(BladeRFRanger)  # no radios: only its release is checked
    ranger.dev = Part()
    ranger.dev.close = ranger.dev.disconnect
    arm, camera, hand = Part(), Part(), Part()
    Robot(arm, camera, ranger, hand).disconnect()
    assert ranger.dev.released and arm.released and camera.released and hand.released

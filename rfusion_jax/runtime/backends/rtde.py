"""A real UR5e and a Robotiq 2F gripper behind the runtime's ``Arm`` and ``Gripper`` Protocols.

* :class:`UR5eArm`: straight-line tool moves with ``ur_rtde``, sent asynchronously
  (``RTDEControlInterface.moveL(..., asynchronous=True)``) and watched every
  ``control_period_s`` (``getAsyncOperationProgress``, the connection, the safety mode) until
  they end or their timeout (from the move's length, speed and acceleration) passes; any
  exception there, Ctrl-C included, sends ``stopL(stop_decel_m_s2)`` before it goes on. The
  controller's robot mode and safety mode are checked before every move, and the whole
  straight path is checked before it is sent (``ur_safety``: IK along it, the table, the
  cell's box). The world frame is the robot's base frame translated to
  ``world.ur5e.base_position`` (no rotation); the tool looks down (``geometry.tool_rotation``).
* :class:`RobotiqGripper`: the Robotiq URCap's ASCII socket server on the controller (port
  63352: ``SET POS 255 SPE 255 FOR 100 GTO 1`` → ``ack``, ``GET OBJ`` → ``OBJ 2``).
* :class:`ArmGripper`: the ``Gripper`` of the loop (pick, set aside) from the two.

Install with ``pip install -e '.[robot]'``; these are tested against fakes of the vendor APIs
(``tests/test_backends_hw.py``, ``tests/test_safe_stop.py``), not on hardware. No JAX import.
"""

from __future__ import annotations

import math
import socket
import time
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from rfusion_jax.config import Config, WorldConfig
from rfusion_jax.runtime.backends import FINGERTIP_M
from rfusion_jax.runtime.backends import ur_safety as us
from rfusion_jax.world.ur5e import base_position, down_pose, limit_to_reach, reachable

_INSTALL = "pip install 'rfusion_jax[robot]' (or pip install -e '.[robot]' in a checkout)"
ARRIVED_M = 0.0005  # a move is over once the tool is this close to its target (the fallback)


def _as_transform(pose6: Any, name: str) -> np.ndarray:
    """(4, 4) from a UR pose [x, y, z, rx, ry, rz] (m, rotation vector rad)."""
    p = np.asarray(pose6, np.float64).reshape(-1)
    if p.shape != (6,) or not np.all(np.isfinite(p)):
        raise ValueError(f"{name} must be 6 finite numbers [x, y, z, rx, ry, rz], got {pose6!r}")
    return us.tcp_transform(p)


def _as_pose6(T: np.ndarray) -> list[float]:
    """UR pose [x, y, z, rx, ry, rz] from (4, 4); scipy's rotation vector is robust at angle
    pi, where every downward tool pose lies (trace of ``tool_rotation`` = -1)."""
    rv = Rotation.from_matrix(T[:3, :3]).as_rotvec()
    return [float(v) for v in (*T[:3, 3], *rv)]


def _in_range(name: str, v: float, hi: float, hint: str = "") -> float:
    if not 0.0 < float(v) <= hi:
        raise ValueError(f"{name}={v} must be in (0, {hi:g}]{hint}")
    return float(v)


class UR5eArm:
    """A UR5e over RTDE as an ``Arm``.

    ``host``: the controller's IP address (the robot in Remote Control mode on e-Series).
    ``speed_m_s``, ``accel_m_s2``: moveL tool speed and acceleration. ``base_m`` (3,): the base
    in the world frame (default ``world.ur5e.base_position(cfg)``). ``tcp_from_tool``: the
    project's tool frame (camera and antenna offsets are given in it, ``world.ur5e``: the
    flange) as a pose [x, y, z, rx, ry, rz] in the controller's active TCP frame; zero when
    the TCP offset on the pendant is zero. Example: a pendant TCP 0.15 m out at the fingertips
    gives ``tcp_from_tool = [0, 0, -0.15, 0, 0, 0]``. ``on_unreachable``: a move whose straight
    path leaves the reach either ends where it leaves it (``clip``, as the twin does: the loop
    reads the pose the arm reached) or raises (``raise``) before anything is sent.
    ``stop_decel_m_s2``: the stopL deceleration of a safe stop. ``control_period_s``: how often
    a running move is watched. ``timeout_margin_s``: added to 1.5 × a move's nominal duration
    for its timeout. ``box_m``: [[lo], [hi]] world m the tool stays in (default
    ``ur_safety.cell_box``: the workspace, down to the fingertips on the table).
    ``path_step_m``: the path check's sample spacing.
    """

    def __init__(
        self,
        cfg: Config,
        host: str,
        speed_m_s: float = 0.1,
        accel_m_s2: float = 0.3,
        base_m: Any = None,
        tcp_from_tool: Any = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
        on_unreachable: str = "clip",
        stop_decel_m_s2: float = 3.0,
        control_period_s: float = 0.008,
        timeout_margin_s: float = 2.0,
        box_m: Any = None,
        path_step_m: float = 0.01,
    ):
        if on_unreachable not in ("clip", "raise"):
            raise ValueError(f"on_unreachable={on_unreachable!r} must be 'clip' or 'raise'")
        self.on_unreachable = on_unreachable
        self.clipped_moves = 0  # moves stopped short at the reach limit
        self.speed_m_s = _in_range("speed_m_s", speed_m_s, us.MAX_SPEED_M_S, " m/s (0.1 is safe)")
        self.accel_m_s2 = _in_range("accel_m_s2", accel_m_s2, us.MAX_ACCEL_M_S2, " m/s^2")
        self.stop_decel_m_s2 = _in_range(
            "stop_decel_m_s2", stop_decel_m_s2, us.MAX_STOP_DECEL_M_S2, " m/s^2"
        )
        self.control_period_s = _in_range("control_period_s", control_period_s, 0.1, " s")
        self.timeout_margin_s = _in_range("timeout_margin_s", timeout_margin_s, 60.0, " s")
        self.path_step_m = _in_range("path_step_m", path_step_m, 0.05, " m")
        self.cfg, self.host = cfg, str(host)
        self.base_m = base_position(cfg) if base_m is None else np.asarray(base_m, np.float64)
        if self.base_m.shape != (3,):
            raise ValueError(f"base_m must be 3 numbers (m, world frame), got {base_m!r}")
        self.box = us.cell_box(cfg) if box_m is None else us.as_box(box_m)
        self.tcp_from_tool = _as_transform(tcp_from_tool, "tcp_from_tool")
        self.tool_from_tcp = np.linalg.inv(self.tcp_from_tool)
        self.table_z_m = float(cfg.world.table_height_m)
        # the fingertips never go below the table top
        self.min_tool_z_m = self.table_z_m + FINGERTIP_M
        self.stopped = True  # no move sent since the last stopL
        self.stop_error: Exception | None = None  # why the last stopL failed, if it did
        try:
            import rtde_control
            import rtde_receive
        except ImportError as e:
            raise ImportError(f"UR5eArm needs the ur_rtde package: {_INSTALL}") from e
        try:
            self.control = rtde_control.RTDEControlInterface(self.host)
            self.receive = rtde_receive.RTDEReceiveInterface(self.host)
        except RuntimeError as e:
            raise RuntimeError(
                f"could not connect to the UR controller at {self.host} over RTDE ({e}): check "
                "the IP address, that the arm is powered on with brakes released and, on "
                "e-Series, in Remote Control mode"
            ) from e
        try:
            self.check_ready()  # before anything else moves (the gripper's activation does)
        except BaseException:
            for fn in (self.control.disconnect, self.receive.disconnect):
                try:
                    fn()
                except Exception:  # noqa: BLE001, S110 - report why it would not start
                    pass
            raise

    # ------------------------------------------------------------ pose conversion
    def tcp_pose(self, pos_m: Any, yaw_rad: float) -> list[float]:
        """Base-frame TCP pose [x, y, z, rx, ry, rz] (m, rad) of the tool at world ``pos_m``
        (3,) looking down at ``yaw_rad``."""
        return _as_pose6(down_pose(pos_m, yaw_rad, self.base_m) @ self.tool_from_tcp)

    def tool_pose(self, tcp: Any) -> tuple[np.ndarray, float]:
        """World tool (position (3,) m, yaw rad) of a base-frame TCP pose; the yaw is the tool
        x axis projected on the table plane."""
        T = _as_transform(tcp, "the controller's TCP pose") @ self.tcp_from_tool
        pos = (T[:3, 3] + self.base_m).astype(np.float32)
        return pos, float(math.atan2(T[1, 0], T[0, 0]))

    # ------------------------------------------------------------------------ Arm
    def _tcp_now(self) -> list[float]:
        tcp = list(self.receive.getActualTCPPose())
        if len(tcp) != 6:
            raise RuntimeError(
                f"the UR controller at {self.host} sent no TCP pose ({tcp!r}): is the RTDE "
                "receive interface still connected?"
            )
        return tcp

    def pose(self) -> tuple[np.ndarray, float]:
        return self.tool_pose(self._tcp_now())

    def check_ready(self) -> None:
        """RuntimeError, with what to do on the pendant, unless the controller runs (robot
        mode 7), its safety mode is normal or reduced and the RTDE control script runs."""
        mode = int(self.receive.getRobotMode())
        if mode != us.ROBOT_MODE_RUNNING:
            raise RuntimeError(
                f"the UR5e at {self.host} is in robot mode {us.mode_name(us.ROBOT_MODES, mode)},"
                " not 7 (running): power it on and release the brakes on the pendant (e-Series: "
                "Remote Control mode), then start again; nothing was sent to the arm"
            )
        safety = int(self.receive.getSafetyMode())
        if safety not in us.SAFETY_OK:
            raise RuntimeError(
                f"the UR5e at {self.host} is in safety mode "
                f"{us.mode_name(us.SAFETY_MODES, safety)}: clear it on the pendant (release "
                "the emergency stop, unlock the protective stop) and start again; nothing was "
                "sent to the arm"
            )
        if not self.control.isProgramRunning():
            raise RuntimeError(
                f"the RTDE control script is not running on the UR5e at {self.host} (stopped "
                "from the pendant or by a protective stop): restart the run; nothing was sent"
            )

    def check_reach(self, pos_m: Any, yaw_rad: float, reach: bool = True) -> np.ndarray:
        """``pos_m`` as (3,) float64 if it is a finite pose with the fingertips above the
        table, inside the cell's box and (``reach``) within the UR5e's reach; ValueError naming
        it if not."""
        pos = np.asarray(pos_m, np.float64).reshape(-1)
        if pos.shape != (3,) or not np.all(np.isfinite(pos)) or not math.isfinite(yaw_rad):
            raise ValueError(f"tool target {pos_m!r}, yaw {yaw_rad!r} is not a finite pose")
        where = f"tool target {np.round(pos, 4).tolist()} m, yaw {float(yaw_rad):.3f} rad"
        if pos[2] < self.min_tool_z_m - 1e-6:
            raise ValueError(
                f"{where} puts the fingertips below the table (tool z >= {self.min_tool_z_m:.3f}"
                " m): nothing was sent to the arm"
            )
        if reach and not reachable(pos, float(yaw_rad), self.base_m):
            raise ValueError(
                f"{where} is out of the UR5e's reach (base at {self.base_m.round(3).tolist()} "
                "m): nothing was sent to the arm; move the workspace "
                "(world.workspace_center_xy_m) or the base (arm.base_m) closer"
            )
        lo, hi = self.box
        if np.any(pos < lo - 1e-6) or np.any(pos > hi + 1e-6):
            raise ValueError(
                f"{where} is outside the cell's box {np.round(lo, 3).tolist()}.."
                f"{np.round(hi, 3).tolist()} m (arm.box_m): nothing was sent to the arm"
            )
        return pos

    def check_path(self, tcp_from: Any, tcp_to: Any) -> tuple[list[float] | None, bool]:
        """The TCP target to send for the straight move ``tcp_from`` → ``tcp_to`` and whether it
        was cut short: every ``path_step_m`` of the path is checked (``ur_safety``); a path
        that leaves the reach ends where it leaves it (``clip``; None: not even a step) or
        raises (``raise``); one that goes below the table or out of the box raises."""
        T, s = us.tool_path(tcp_from, tcp_to, self.tcp_from_tool, self.path_step_m)
        problem = us.path_problem(T, self.base_m, self.table_z_m, self.box)
        if problem is None:
            return list(tcp_to), False
        kind, i = problem
        pos, _ = self.tool_pose(tcp_to)
        at = np.round(T[i, :3, 3] + self.base_m, 4).tolist()
        where = f"the straight move to {np.round(pos, 4).tolist()} m"
        if kind == "reach" and i == 0:
            raise ValueError(
                f"the arm's current tool pose {at} m is outside the UR5e's reach model (an IK "
                "branch with the elbow up, clear of the base column): jog it over the "
                "workspace, tool down, and start again; nothing was sent"
            )
        if kind != "reach" or self.on_unreachable == "raise":
            what = {
                "reach": "leaves the UR5e's reach",
                "table": "takes the fingertips below the table",
                "box": "leaves the cell's box (arm.box_m)",
            }[kind]
            raise ValueError(f"{where} {what} at {at} m: nothing was sent to the arm")
        s_end = us.last_reachable_s(tcp_from, tcp_to, self.tcp_from_tool, s[i - 1], s[i])
        if s_end <= 0.0:
            return None, True
        Ts, _ = us.tool_path(tcp_from, tcp_to, self.tcp_from_tool, 1.0, [s_end])
        _, yaw = self.tool_pose(tcp_to)
        cut = self.tcp_pose(Ts[0, :3, 3] + self.base_m, yaw)  # the target yaw, stopped short
        T2, _ = us.tool_path(tcp_from, cut, self.tcp_from_tool, self.path_step_m)
        if us.path_problem(T2, self.base_m, self.table_z_m, self.box) is not None:
            raise ValueError(f"{where} leaves the UR5e's reach at {at} m: nothing was sent")
        return cut, True

    def move_to(self, pos_m: Any, yaw_rad: float) -> None:
        """Check, send and watch one straight move (blocking until it ends)."""
        # an end out of reach raises here, naming it, unless the move is to be clipped
        pos = self.check_reach(pos_m, float(yaw_rad), reach=self.on_unreachable == "raise")
        self.check_ready()
        here = self._tcp_now()
        target, clipped = self.check_path(here, self.tcp_pose(pos, float(yaw_rad)))
        self.clipped_moves += int(clipped)
        if target is not None:
            self._send(here, target)

    def move_timeout_s(self, tcp_from: Any, tcp_to: Any) -> float:
        """1.5 × the move's nominal duration at the controller's speed scaling, plus
        ``timeout_margin_s``."""
        length, angle = us.move_extent(tcp_from, tcp_to)
        scaling = max(float(self.receive.getSpeedScaling()), 0.05)  # the pendant's slider
        t = us.move_time_s(length, angle, self.speed_m_s * scaling, self.accel_m_s2)
        return 1.5 * t + self.timeout_margin_s

    def _send(self, here: list[float], target: list[float]) -> None:
        timeout = self.move_timeout_s(here, target)
        before = int(self.control.getAsyncOperationProgress())
        t0 = time.monotonic()
        try:
            self.stopped = False
            ok = self.control.moveL(target, self.speed_m_s, self.accel_m_s2, True)
            if ok is False:
                raise RuntimeError(
                    f"the UR controller refused moveL to {np.round(target, 4).tolist()}: check "
                    "the pendant for a protective stop or a safety limit, then restart"
                )
            self._watch(before, t0, timeout, target)
        except BaseException:  # Ctrl-C, a timeout, a lost connection, anything: stop first
            self.stop()
            raise

    def _watch(self, before: int, t0: float, timeout_s: float, target: list[float]) -> None:
        """Poll every ``control_period_s`` until the controller reports the async move done
        (``getAsyncOperationProgress`` < 0 and toggled, or seen running); raise on a lost
        connection, a safety mode other than normal/reduced, or the timeout."""
        running = False
        while True:
            if not (self.control.isConnected() and self.receive.isConnected()):
                raise ConnectionError(
                    f"lost the RTDE connection to the UR5e at {self.host} during a move: check "
                    "the network cable and the pendant"
                )
            progress = int(self.control.getAsyncOperationProgress())
            if progress >= 0:
                running = True
            elif running or progress != before or self._at(target, ARRIVED_M):
                # done: seen running, or the idle value toggled (ur_rtde toggles -1/-2 per
                # operation, so a move shorter than a poll is seen too), or — for a binding
                # that does not toggle — the tool already at the target
                break
            safety = int(self.receive.getSafetyMode())
            if safety not in us.SAFETY_OK:
                raise RuntimeError(
                    f"the UR5e went into safety mode {us.mode_name(us.SAFETY_MODES, safety)} "
                    "during a move: clear it on the pendant, then restart the run"
                )
            if time.monotonic() - t0 > timeout_s:
                raise TimeoutError(
                    f"moveL to {np.round(target, 4).tolist()} did not end within {timeout_s:.1f}"
                    " s: the arm was stopped (stopL); check the pendant for what held it"
                )
            time.sleep(self.control_period_s)
        if not self._at(target, 0.005):
            got = np.asarray(self._tcp_now()[:3])
            raise RuntimeError(
                f"the move ended at {np.round(got, 4).tolist()}, not at its target "
                f"{np.round(target[:3], 4).tolist()} (base frame): check the pendant"
            )

    def _at(self, target: list[float], tol_m: float) -> bool:
        """The tool's reported TCP within ``tol_m`` of ``target``'s position (base frame)."""
        got = np.asarray(self._tcp_now()[:3])
        return bool(np.linalg.norm(got - np.asarray(target[:3])) <= tol_m)

    def stop(self) -> bool:
        """``stopL(stop_decel_m_s2)``: bring the tool to rest (unless nothing was sent since
        the last stop). False when the controller could not be told (``stop_error`` says
        why): use the emergency stop."""
        if self.stopped:
            return True
        try:
            self.control.stopL(self.stop_decel_m_s2)
        except Exception as e:  # noqa: BLE001 - the caller goes on releasing, and reports it
            self.stop_error = e
            return False
        self.stopped = True
        return True

    def disconnect(self) -> None:
        """Stop the tool (stopL) unless it is stopped, stop the RTDE control script on the
        controller and close both interfaces (each is tried; the first error is raised)."""
        errors: list[Exception] = []
        if not self.stop() and self.stop_error is not None:
            errors.append(self.stop_error)
        for fn in (self.control.stopScript, self.control.disconnect, self.receive.disconnect):
            try:
                fn()
            except Exception as e:  # noqa: BLE001 - the rest must still be released
                errors.append(e)
        if errors:
            raise errors[0]


# Robotiq URCap object status (GET OBJ): 0 moving, 1 stopped on an object while opening,
# 2 stopped on an object while closing, 3 at the requested position (no object).
OBJ_MOVING, OBJ_OPENING_CONTACT, OBJ_CLOSING_CONTACT, OBJ_AT_POSITION = 0, 1, 2, 3


class RobotiqGripper:
    """A Robotiq 2F gripper through the URCap's socket server on the UR controller.

    ``speed``, ``force``: 0..255 (the gripper's units). ``timeout_s``: for one reply and for a
    finger move. Activation (``activate=True``, when the gripper is not active yet) runs the
    gripper's own calibration stroke: the fingers open and close once.
    """

    def __init__(
        self,
        host: str,
        port: int = 63352,
        speed: int = 255,
        force: int = 100,
        timeout_s: float = 5.0,
        activate: bool = True,
        poll_s: float = 0.01,
    ):
        for name, v in (("speed", speed), ("force", force)):
            if not 0 <= int(v) <= 255:
                raise ValueError(f"gripper {name}={v} must be in 0..255 (the gripper's units)")
        self.host, self.port = str(host), int(port)
        self.speed, self.force = int(speed), int(force)
        self.timeout_s, self.poll_s = float(timeout_s), float(poll_s)
        try:
            self.sock = socket.create_connection((self.host, self.port), timeout=self.timeout_s)
        except OSError as e:
            raise ConnectionError(
                f"no Robotiq URCap server at {self.host}:{self.port} ({e}): install the Robotiq "
                "gripper URCap on the pendant, check the gripper is on and the port is 63352"
            ) from e
        if activate and self.get("STA") != 3:
            self.activate()

    def _ask(self, line: str) -> str:
        self.sock.sendall((line + "\n").encode("ascii"))
        try:
            reply = self.sock.recv(1024)
        except TimeoutError as e:
            raise TimeoutError(f"the Robotiq URCap sent no reply to {line!r}") from e
        if not reply:
            raise ConnectionError(f"the Robotiq URCap closed the connection after {line!r}")
        return reply.decode("ascii", "replace").strip()

    def set(self, **values: int) -> None:
        """``SET NAME value [NAME value ...]``; the server answers ``ack``."""
        line = "SET " + " ".join(f"{k} {int(v)}" for k, v in values.items())
        reply = self._ask(line)
        if reply != "ack":
            raise RuntimeError(f"the Robotiq URCap answered {reply!r} to {line!r} (not 'ack')")

    def get(self, name: str) -> int:
        """``GET NAME``; the server answers ``NAME value``."""
        reply = self._ask(f"GET {name}")
        parts = reply.split()
        if len(parts) != 2 or parts[0] != name or not parts[1].lstrip("-").isdigit():
            raise RuntimeError(f"unexpected Robotiq URCap reply {reply!r} to 'GET {name}'")
        return int(parts[1])

    def _wait(self, done: Any, what: str) -> int:
        t0 = time.monotonic()
        while True:
            v = done()
            if v is not None:
                return v
            if time.monotonic() - t0 > self.timeout_s:
                fault = self.get("FLT")
                raise TimeoutError(
                    f"the Robotiq gripper did not {what} in {self.timeout_s:g} s (fault code "
                    f"FLT {fault}): check it on the pendant's gripper dashboard"
                )
            time.sleep(self.poll_s)

    def activate(self) -> None:
        """Reset, then activate and wait until the gripper reports active (STA 3)."""
        self.set(ACT=0)
        self.set(ATR=0)
        self._wait(lambda: 0 if self.get("STA") == 0 else None, "reset")
        self.set(ACT=1)
        self._wait(lambda: 3 if self.get("STA") == 3 else None, "activate")

    def move(self, position: int) -> int:
        """Move the fingers to ``position`` (0 open .. 255 closed) and wait; the object
        status (``OBJ_*``) where they stopped."""
        position = int(np.clip(position, 0, 255))
        self.set(POS=position, SPE=self.speed, FOR=self.force, GTO=1)
        # the request is taken once the gripper echoes it (PRE), then OBJ leaves 0 on arrival
        self._wait(lambda: 1 if self.get("PRE") == position else None, "take the request")
        return self._wait(lambda: o if (o := self.get("OBJ")) != OBJ_MOVING else None, "stop")

    def close(self) -> bool:
        """Close the fingers; True if they stopped on an object."""
        return self.move(255) in (OBJ_OPENING_CONTACT, OBJ_CLOSING_CONTACT)

    def open(self) -> None:
        self.move(0)

    def disconnect(self) -> None:
        self.sock.close()


class ArmGripper:
    """The loop's ``Gripper`` from an ``Arm`` and a gripper with ``open()`` / ``close() ->
    bool``: a pick goes over the grasp point at the current height, descends straight down
    to put the fingertips there (never below ``floor_clearance_m`` above the table), closes
    and lifts (a grasp out of the arm's reach holds nothing: no move, ``unreachable_grasps``
    counts them); ``set_aside`` drops the item at ``drop_m`` (3,) world (outside the
    workspace, e.g. over a bin) and comes back to where it started, above the workspace."""

    def __init__(
        self,
        world_cfg: WorldConfig,
        arm: Any,
        hand: Any,
        drop_m: Any,
        drop_yaw_rad: float = 0.0,
        floor_clearance_m: float = 0.005,
    ):
        self.arm, self.hand = arm, hand
        self.drop_m = np.asarray(drop_m, np.float32).reshape(-1)
        if self.drop_m.shape != (3,):
            raise ValueError(f"drop_m must be 3 numbers (m, world frame), got {drop_m!r}")
        self.drop_yaw_rad = float(drop_yaw_rad)
        self.floor_z_m = float(world_cfg.table_height_m) + float(floor_clearance_m)
        self.unreachable_grasps = 0  # picks refused before moving: the grasp is out of reach

    def pick(self, grasp: Any, lift_to_m: Any) -> bool:
        g = np.asarray(grasp.grasp_m, np.float32)
        pos, yaw = self.arm.pose()
        grasp_tool = np.array([g[0], g[1], max(float(g[2]), self.floor_z_m) + FINGERTIP_M])
        above = np.array([g[0], g[1], max(float(pos[2]), float(grasp_tool[2]))], np.float32)
        # a grasp out of reach is an empty grasp, before anything moves (the twin's rule: the
        # fingertip pose decides); the approach from above then starts as high over it as the
        # arm reaches, and the lift only goes up, so it may stop at the reach limit like any move
        check = getattr(self.arm, "check_reach", None)
        if check is not None:
            try:
                check(grasp_tool, float(yaw))
            except ValueError:
                self.unreachable_grasps += 1
                return False
            base = getattr(self.arm, "base_m", None)
            above, _ = limit_to_reach(above, float(yaw), grasp_tool, base)
            above = above.astype(np.float32)
        self.hand.open()
        self.arm.move_to(above, yaw)
        self.arm.move_to(grasp_tool.astype(np.float32), yaw)
        held = bool(self.hand.close())
        self.arm.move_to(np.asarray(lift_to_m, np.float32), yaw)
        return held

    def set_aside(self) -> None:
        back, yaw = self.arm.pose()
        over = np.array([*self.drop_m[:2], max(float(back[2]), float(self.drop_m[2]))], np.float32)
        self.arm.move_to(over, self.drop_yaw_rad)
        self.arm.move_to(self.drop_m, self.drop_yaw_rad)
        self.hand.open()
        self.arm.move_to(over, self.drop_yaw_rad)
        self.arm.move_to(back, yaw)


__all__ = ["UR5eArm", "RobotiqGripper", "ArmGripper"]

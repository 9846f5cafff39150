"""Fakes of the vendor APIs the real-cell backends use, for tests/test_backends_hw.py,
tests/test_safe_stop.py and tests/test_bladerf.py: ``rtde_control`` / ``rtde_receive``
(ur_rtde), ``pyrealsense2``, the Robotiq URCap's socket server (a thread on localhost) and
libbladeRF's Python binding. A :class:`FakeCell` ties the first three together: an async moveL
moves the pose the receive interface reports over time, and the camera renders a table and one
box from that pose.

The fakes are strict: they have only the methods (and argument names) of the real bindings,
so a misspelt call raises AttributeError or TypeError; the ur_rtde fake enforces the UR5e's
reach along every moveL's path (the project's IK, ``world.reach``), the tool looking down with
the fingertips above the table, and the speed and acceleration limits below, and records every
call with its arguments and time. Checked against the vendors' sources and documentation, not
against hardware. No JAX import.
"""

from __future__ import annotations

import enum
import math
import socket
import sys
import threading
import time
import types
from pathlib import Path
from types import SimpleNamespace

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from rfusion_jax.world import reach

# the limits the fake controller enforces (the UR5e's rated 1 m/s tool speed; the project's
# caps on acceleration and on the stopL deceleration)
SPEED_MAX_M_S = 1.0
ACCEL_MAX_M_S2 = 3.0
STOP_DECEL_MAX_M_S2 = 10.0
FINGERTIP_M = 0.15  # as runtime.backends.FINGERTIP_M: the fake's gripper


class LimitViolation(ValueError):
    """A call the fake controller refuses (a real one would raise or protective-stop)."""


def _trapezoid(d: float, v: float, a: float) -> tuple[float, float, float]:
    """(duration s, cruise speed, accel time) of a trapezoidal move over d."""
    if d <= 0:
        return 0.0, 0.0, 0.0
    if d >= v * v / a:
        return d / v + v / a, v, v / a
    ta = math.sqrt(d / a)
    return 2 * ta, a * ta, ta


def _along(d: float, v: float, a: float, t: float) -> tuple[float, float]:
    """(distance covered, speed) at time t of the trapezoidal move over d."""
    T, vc, ta = _trapezoid(d, v, a)
    if t >= T:
        return d, 0.0
    if t < ta:
        return 0.5 * a * t * t, a * t
    if t > T - ta:
        r = T - t
        return d - 0.5 * a * r * r, a * r
    return 0.5 * a * ta * ta + vc * (t - ta), vc


class FakeCell:
    """The controller's TCP pose (base frame), its calls and a depth scene.

    ``speed_up``: None: a moveL ends at the first poll after it; a number: the simulated
    motion runs that many times faster than the wall clock. ``stall``: moves never end (a
    timeout). ``on_poll``: called with the cell at every ``getAsyncOperationProgress`` (to
    raise Ctrl-C there or to cut the connection). ``flip_rotvec``: report the rotation vector
    negated when its angle is pi (the same rotation, as a real controller may). ``scene``:
    (table_z_m, box_lo (3,), box_hi (3,)) in the world frame; ``base_m`` (3,): the arm base in
    the world frame."""

    def __init__(self, tcp=(0.55, 0.0, 0.5, np.pi, 0.0, 0.0), base_m=(0.0, 0.0, 0.0)):
        self._tcp = list(map(float, tcp))
        self.base_m = np.asarray(base_m, np.float64)
        self.calls: list = []  # (time.monotonic(), name, args) of every rtde call
        self.movel: list = []  # (pose, speed, acceleration) of every moveL
        self.violations: list[str] = []
        self.movel_ok = True
        self.flip_rotvec = False
        self.stopped = False  # stopScript was called
        self.speed_up: float | None = None
        self.stall = False
        self.on_poll = None
        self.connected = True
        self.robot_mode, self.safety_mode, self.program_running = 7, 1, True
        self.speed_scaling = 1.0
        self.motion: dict | None = None
        self._idle = -1  # getAsyncOperationProgress between operations: toggles -1 / -2
        self.idle_toggles = True  # False: an older binding that always reads -1 when idle
        self.scene = (0.0, np.array([0.4, 0.05, 0.0]), np.array([0.5, 0.15, 0.05]))
        self.depth_fn = None  # (intrinsics) -> (H, W) float64 m; default: render the scene
        self.depth_scale_m = 0.001
        self.intrinsics = SimpleNamespace(
            width=848,
            height=480,
            fx=600.0,
            fy=640.0,
            ppx=430.2,
            ppy=236.9,
            model="distortion.brown_conrady",
            coeffs=[0.0] * 5,
        )
        self.camera_offset_m = np.array([0.0, 0.06, 0.0])  # the default tool.camera_offset_m

    # ------------------------------------------------------------- the motion
    def _pose_at(self, m: dict, frac: float) -> list:
        p = np.asarray(m["from"][:3]) + frac * (np.asarray(m["to"][:3]) - m["from"][:3])
        r = Slerp([0.0, 1.0], Rotation.from_rotvec([m["from"][3:], m["to"][3:]]))([frac])
        return [*map(float, p), *map(float, r.as_rotvec()[0])]

    def _progress(self, m: dict) -> tuple[float, float, bool]:
        """(fraction of the path, speed along it, done) of the running move now."""
        if self.stall:
            return 0.0, 0.0, False
        if self.speed_up is None:
            return 1.0, 0.0, True
        t = (time.monotonic() - m["t0"]) * self.speed_up
        d, v = _along(m["d"], m["v"], m["a"], t)
        return (d / m["d"] if m["d"] > 0 else 1.0), v, d >= m["d"]

    def _next_idle(self) -> int:
        """getAsyncOperationProgress's value after an operation ends (-1 <-> -2, or -1)."""
        return -3 - self._idle if self.idle_toggles else -1

    def _advance(self) -> None:
        m = self.motion
        if m is None:
            return
        frac, _, done = self._progress(m)
        self._tcp = self._pose_at(m, frac)
        if done:
            self.motion, self._idle = None, self._next_idle()  # -1 <-> -2

    @property
    def tcp(self) -> list:
        self._advance()
        return list(self._tcp)

    def reported_tcp(self) -> list:
        p = self.tcp
        if self.flip_rotvec and abs(np.linalg.norm(p[3:]) - np.pi) < 1e-6:
            p[3:] = [-v for v in p[3:]]
        return p

    def _refuse(self, why: str) -> None:
        self.violations.append(why)
        raise LimitViolation(why)

    def path_violation(self, tcp_from, tcp_to, step_m: float = 0.005) -> str | None:
        """What is wrong along the straight TCP path (reach, tool not down, fingertips below
        the table), or None; the fake's TCP is the flange, the project's tool frame."""
        a, b = np.asarray(tcp_from, np.float64), np.asarray(tcp_to, np.float64)
        n = max(2, int(np.linalg.norm(b[:3] - a[:3]) / step_m) + 2)
        s = np.linspace(0, 1, n)
        rots = Slerp([0.0, 1.0], Rotation.from_rotvec([a[3:], b[3:]]))(s).as_matrix()
        T = np.zeros((n, 4, 4))
        T[:, :3, :3], T[:, :3, 3], T[:, 3, 3] = rots, a[:3] + s[:, None] * (b[:3] - a[:3]), 1
        q, ok = reach.ik_branches(T)
        p = T[:, :3, 3]
        ok = np.any(ok & reach.elbow_up(q), -1) & (np.hypot(p[:, 0], p[:, 1]) >= reach.MIN_RADIUS_M)
        down = rots[:, 2, 2] < -np.cos(np.radians(1.0))  # tool z along world -z
        tips = p[:, 2] + self.base_m[2] + FINGERTIP_M * rots[:, 2, 2]  # along the tool z
        checks = (
            (~ok, "out of the UR5e's reach"),
            (~down, "the tool not looking down"),
            (tips < self.scene[0] - 1e-6, "the fingertips below the table"),
        )
        for bad, what in checks:
            if bad.any():
                return f"moveL path {what} at {np.round(p[int(np.argmax(bad))], 4).tolist()}"
        return None

    # ----------------------------------------------------------------- rtde fakes
    def modules(self) -> dict:
        cell = self

        def rec(name, *args):
            cell.calls.append((time.monotonic(), name, args))

        class RTDEControlInterface:
            def __init__(self, hostname, frequency=-1.0, flags=0, ur_cap_port=50002,
                         rt_priority=0):  # fmt: skip
                self.host = hostname

            def moveL(self, pose, speed=0.25, acceleration=1.2, asynchronous=False):
                rec("moveL", list(pose), speed, acceleration, asynchronous)
                cell._advance()
                pose = [float(v) for v in pose]
                if len(pose) != 6 or not np.all(np.isfinite(pose)):
                    cell._refuse(f"moveL pose {pose!r} is not 6 finite numbers")
                if not 0 < speed <= SPEED_MAX_M_S:
                    cell._refuse(f"moveL speed {speed} outside (0, {SPEED_MAX_M_S}] m/s")
                if not 0 < acceleration <= ACCEL_MAX_M_S2:
                    cell._refuse(f"moveL acceleration {acceleration} outside (0, {ACCEL_MAX_M_S2}]")
                if cell.motion is not None:
                    cell._refuse("moveL sent while another move runs")
                why = cell.path_violation(cell._tcp, pose)
                if why:
                    cell._refuse(why)
                cell.movel.append((pose, speed, acceleration))
                if not cell.movel_ok:
                    return False
                d = max(np.linalg.norm(np.subtract(pose[:3], cell._tcp[:3])),
                        (Rotation.from_rotvec(cell._tcp[3:]).inv()
                         * Rotation.from_rotvec(pose[3:])).magnitude())  # fmt: skip
                cell.motion = dict(t0=time.monotonic(), d=float(d), v=speed, a=acceleration,
                                   **{"from": list(cell._tcp), "to": pose})  # fmt: skip
                if not asynchronous:
                    cell._tcp, cell.motion, cell._idle = pose, None, cell._next_idle()
                return True

            def stopL(self, a=10.0, asynchronous=False):
                rec("stopL", a, asynchronous)
                if not 0 < a <= STOP_DECEL_MAX_M_S2:
                    cell._refuse(f"stopL deceleration {a} outside (0, {STOP_DECEL_MAX_M_S2}]")
                m = cell.motion
                if m is not None:  # decelerate from the current speed to rest on the path
                    frac, v, _ = cell._progress(m)
                    brake = v * v / (2 * a) / m["d"] if m["d"] > 0 else 0.0
                    cell._tcp = cell._pose_at(m, min(1.0, frac + brake))
                    cell.motion, cell._idle = None, cell._next_idle()
                return True

            def getAsyncOperationProgress(self):
                rec("getAsyncOperationProgress")
                if cell.on_poll is not None:
                    cell.on_poll(cell)
                cell._advance()
                return 0 if cell.motion is not None else cell._idle

            def isConnected(self):
                rec("isConnected")
                return cell.connected

            def isProgramRunning(self):
                rec("isProgramRunning")
                return cell.program_running

            def stopScript(self):
                rec("stopScript")
                cell.stopped = True

            def disconnect(self):
                rec("disconnect")

        class RTDEReceiveInterface:
            def __init__(self, hostname, frequency=-1.0, variables=(), verbose=False,
                         use_upper_range_registers=False, rt_priority=0):  # fmt: skip
                self.host = hostname

            def getActualTCPPose(self):
                rec("getActualTCPPose")
                return cell.reported_tcp()

            def getRobotMode(self):
                rec("getRobotMode")
                return cell.robot_mode

            def getSafetyMode(self):
                rec("getSafetyMode")
                return cell.safety_mode

            def getSpeedScaling(self):
                rec("getSpeedScaling")
                return cell.speed_scaling

            def isConnected(self):
                rec("isConnected/receive")
                return cell.connected

            def disconnect(self):
                rec("disconnect/receive")

        control = types.ModuleType("rtde_control")
        control.RTDEControlInterface = RTDEControlInterface
        receive = types.ModuleType("rtde_receive")
        receive.RTDEReceiveInterface = RTDEReceiveInterface
        return {"rtde_control": control, "rtde_receive": receive, "pyrealsense2": self._rs()}

    def names(self) -> list[str]:
        """The names of the rtde calls so far, in order."""
        return [c[1] for c in self.calls]

    # ---------------------------------------------------------- pyrealsense2 fake
    def render(self, intr) -> np.ndarray:
        """Depth z (H, W) m of the table and box from the camera at the current TCP pose
        (the tool frame = the TCP frame; librealsense pixel centers at integers)."""
        T = np.eye(4)
        T[:3, :3] = Rotation.from_rotvec(self.tcp[3:]).as_matrix()
        T[:3, 3] = np.asarray(self.tcp[:3]) + self.base_m
        R, o = T[:3, :3], T[:3, 3] + T[:3, :3] @ self.camera_offset_m
        u, v = np.meshgrid(np.arange(intr.width), np.arange(intr.height))
        rays = np.stack([(u - intr.ppx) / intr.fx, (v - intr.ppy) / intr.fy, np.ones(u.shape)], -1)
        d = rays @ R.T  # world directions, camera-frame z = 1
        table_z, lo, hi = self.scene
        with np.errstate(divide="ignore", invalid="ignore"):
            t_table = np.where(d[..., 2] < 0, (table_z - o[2]) / d[..., 2], np.inf)
            t0 = (lo - o) / d
            t1 = (hi - o) / d
        t_near = np.nanmax(np.minimum(t0, t1), -1)
        t_far = np.nanmin(np.maximum(t0, t1), -1)
        t_box = np.where((t_near <= t_far) & (t_near > 0), t_near, np.inf)
        z = np.minimum(t_table, t_box)
        return np.where(np.isfinite(z), z, 0.0)

    def _rs(self) -> types.ModuleType:
        cell = self
        rs = types.ModuleType("pyrealsense2")
        rs.stream = SimpleNamespace(depth="stream.depth")
        rs.format = SimpleNamespace(z16="format.z16")

        class config:
            def __init__(self):
                self.streams, self.device = [], None

            def enable_device(self, serial):
                self.device = serial

            def enable_stream(self, *args):
                self.streams.append(args)

        class _Frame:
            def __init__(self, data):
                self.data = data

            def get_data(self):
                return self.data

            def __bool__(self):
                return True

        class pipeline:
            def start(self, cfg):
                cell.rs_config = cfg
                sensor = SimpleNamespace(get_depth_scale=lambda: cell.depth_scale_m)
                device = SimpleNamespace(first_depth_sensor=lambda: sensor)
                video = SimpleNamespace(get_intrinsics=lambda: cell.intrinsics)
                stream = SimpleNamespace(as_video_stream_profile=lambda: video)
                return SimpleNamespace(get_device=lambda: device, get_stream=lambda s: stream)

            def wait_for_frames(self, timeout_ms=5000):
                intr = cell.intrinsics
                z = (cell.depth_fn or cell.render)(intr)
                raw = np.clip(np.rint(z / cell.depth_scale_m), 0, 65535).astype(np.uint16)
                return SimpleNamespace(get_depth_frame=lambda: _Frame(raw))

            def stop(self):
                cell.calls.append((time.monotonic(), "pipeline.stop", ()))

        rs.pipeline, rs.config = pipeline, config
        return rs


def install(cell: FakeCell, setitem=None) -> None:
    """Put the fake vendor modules in ``sys.modules`` (``setitem``: pytest's
    ``monkeypatch.setitem``, so they leave again after the test)."""
    for name, mod in cell.modules().items():
        if setitem is None:
            sys.modules[name] = mod
        else:
            setitem(sys.modules, name, mod)


class FakeRobotiq:
    """The Robotiq URCap's ASCII server on localhost: ``SET NAME v ...`` → ``ack``, ``GET
    NAME`` → ``NAME v``; a finger move reports OBJ 0 for ``settle_polls`` polls, then 2 (an
    object stopped a closing move) when ``object_present()`` says so, else 3."""

    def __init__(self, active: bool = False, object_present=lambda: True, settle_polls: int = 2):
        self.vars = {k: 0 for k in ("ACT", "GTO", "ATR", "POS", "SPE", "FOR", "PRE", "FLT")}
        self.vars.update(STA=3 if active else 0, ACT=1 if active else 0, OBJ=3)
        self.object_present, self.settle_polls = object_present, settle_polls
        self.lines: list[str] = []
        self.garbage = False  # answer nonsense (a protocol error)
        self._moving = 0
        self._activating = 0
        self.server = socket.create_server(("127.0.0.1", 0))
        self.port = self.server.getsockname()[1]
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    def closed_on_object(self) -> bool:
        return self.vars["PRE"] == 255 and self.vars["OBJ"] == 2

    def _reply(self, line: str) -> str:
        if self.garbage:
            return "?"
        words = line.split()
        if words[0] == "SET":
            pairs = dict(zip(words[1::2], map(int, words[2::2]), strict=True))
            self.vars.update(pairs)
            if pairs.get("ACT") == 0:
                self.vars["STA"] = 0
            if pairs.get("ACT") == 1:
                self._activating = 2
            if pairs.get("GTO") == 1 and "POS" in pairs:
                self.vars["PRE"], self.vars["OBJ"] = pairs["POS"], 0
                self._moving = self.settle_polls
            return "ack"
        name = words[1]
        if name == "STA" and self._activating:
            self._activating -= 1
            self.vars["STA"] = 1 if self._activating else 3
        if name == "OBJ" and self.vars["OBJ"] == 0:
            self._moving -= 1
            if self._moving <= 0:
                closing = self.vars["PRE"] > 0
                hit = closing and self.object_present()
                self.vars["OBJ"] = 2 if hit else 3
                self.vars["POS"] = 120 if hit else self.vars["PRE"]
        return f"{name} {self.vars[name]}"

    def _serve(self) -> None:
        while True:
            try:
                conn, _ = self.server.accept()
            except OSError:
                return
            with conn:
                while True:
                    data = conn.recv(1024)
                    if not data:
                        break
                    line = data.decode().strip()
                    self.lines.append(line)
                    conn.sendall(self._reply(line).encode())

    def close(self) -> None:
        self.server.close()


class FakeBladeRFBinding:
    """A stand-in for ``bladerf._bladerf`` (Nuand's CFFI binding): the module's names the
    backend uses (enums, ``CHANNEL_RX``/``CHANNEL_TX``, ``get_device_list``, ``ffi``,
    ``libbladeRF.bladerf_get_timestamp``, ``_check_error``, ``BladeRFError``) and a
    ``BladeRF`` class with only the binding's method names and signatures: any other name
    raises AttributeError. Each board loops its transmit burst back to its receiver (at 0.5,
    ``skew`` samples late) on a timestamp counter; every call is recorded in ``calls``."""

    class ChannelLayout(enum.Enum):
        RX_X1, TX_X1, RX_X2, TX_X2 = 0, 1, 2, 3

    class Format(enum.Enum):
        SC16_Q11, SC16_Q11_META = 0, 1

    class GainMode(enum.Enum):
        Default, Manual, FastAttack_AGC, SlowAttack_AGC, Hybrid_AGC = 0, 1, 2, 3, 4

        def __int__(self):
            return self.value

    class ClockSelect(enum.Enum):
        VCTCXO, External = 0, 1

    class BladeRFError(Exception):
        pass

    def __init__(self):
        self.boards: dict = {}
        self.ffi = SimpleNamespace(new=self._new)
        self.libbladeRF = SimpleNamespace(
            BLADERF_RX=0, BLADERF_TX=1, bladerf_get_timestamp=self._get_timestamp
        )
        binding = self

        def channel(ch):
            if not isinstance(ch, int) or ch not in (0, 1, 2, 3):
                raise binding.BladeRFError(f"invalid channel {ch!r}")

        class BladeRF:
            def __init__(self, device_identifier=None, devinfo=None):
                self.dev, self.calls, self.burst = [self], [], (0, np.zeros(0, np.complex64))
                self.clock, self.skew, self.closed = 1000, 7, False
                binding.boards[device_identifier] = self

            def _rec(self, name, *args):
                if self.closed:
                    raise binding.BladeRFError(f"{name} on a closed board")
                self.calls.append((name, args, {}))

            def close(self):
                self._rec("close")
                self.closed = True

            def enable_module(self, ch, enable):
                channel(ch)
                self._rec("enable_module", ch, bool(enable))

            def set_gain(self, ch, gain):
                channel(ch)
                self._rec("set_gain", ch, int(gain))

            def set_gain_mode(self, ch, mode):
                channel(ch)
                self._rec("set_gain_mode", ch, int(mode))

            def set_sample_rate(self, ch, rate):
                channel(ch)
                self._rec("set_sample_rate", ch, int(rate))
                return int(rate)

            def set_bandwidth(self, ch, bandwidth):
                channel(ch)
                self._rec("set_bandwidth", ch, int(bandwidth))
                return int(bandwidth)

            def set_frequency(self, ch, frequency):
                channel(ch)
                self._rec("set_frequency", ch, int(frequency))

            def set_clock_output(self, enable):
                self._rec("set_clock_output", bool(enable))

            def set_clock_select(self, sel):
                self._rec("set_clock_select", sel.value if isinstance(sel, enum.Enum) else sel)

            def sync_config(self, layout, fmt, num_buffers, buffer_size, num_transfers,
                            stream_timeout):  # fmt: skip
                self._rec("sync_config", layout.value, fmt.value)  # the binding reads .value

            def sync_tx(self, buf, num_samples, timeout_ms=None, meta=None):
                self._rec("sync_tx", num_samples)
                iq = np.frombuffer(bytes(buf), np.int16).astype(np.float32) / 2048.0
                self.burst = (meta.timestamp, iq[0::2] + 1j * iq[1::2])
                assert len(self.burst[1]) == num_samples and meta.flags == 3

            def sync_rx(self, buf, num_samples, timeout_ms=None, meta=None):
                self._rec("sync_rx", num_samples)
                t0, x = self.burst
                t = meta.timestamp + np.arange(num_samples) - self.skew - t0
                y = np.where((t >= 0) & (t < len(x)), 0.5 * x[np.clip(t, 0, len(x) - 1)], 0.02)
                iq = np.empty(2 * num_samples, np.int16)
                iq[0::2], iq[1::2] = np.round(y.real * 2048), np.round(y.imag * 2048)
                buf[:] = iq.tobytes()
                meta.actual_count = num_samples

        self.BladeRF = BladeRF

    @staticmethod
    def CHANNEL_RX(ch):
        return ch << 1

    @staticmethod
    def CHANNEL_TX(ch):
        return (ch << 1) | 1

    def _check_error(self, err):
        if err < 0:
            raise self.BladeRFError(err)

    @staticmethod
    def get_device_list():
        return [SimpleNamespace(serial_str="aaa"), SimpleNamespace(serial_str="bbb")]

    @staticmethod
    def _new(ctype):
        if ctype == "bladerf_timestamp *":
            return [0]
        if ctype == "struct bladerf_metadata *":
            return SimpleNamespace(timestamp=0, flags=0, status=0, actual_count=0)
        raise TypeError(f"the fake ffi knows no {ctype!r}")

    def _get_timestamp(self, dev, direction, ts):
        ts[0] = dev.clock + (dev.skew if direction == 0 else 0)
        return 0


SHIPPED_POLICY = Path(__file__).resolve().parents[1] / "policies" / "dop-h200" / "policy.npz"

"""The real cell as one object for the loop: :class:`Robot` delegates the Protocols' calls to an
``Arm``, a ``DepthCamera``, a ``Ranger`` and a ``Gripper``; :func:`robot_from_yaml` builds it
from a small YAML (``configs/robot/ur5e.yaml``: a UR5e over RTDE, a RealSense, a Robotiq 2F
through its URCap, and a ranger).

Rangers (``ranger.kind``):

* ``bladerf``: :class:`rfusion_jax.runtime.backends.bladerf.BladeRFRanger` (the RFID reader
  on a bladeRF; every other key of the section is passed to it as a keyword);
* ``twin-rf``: :class:`TwinRFRanger`, the twin's RF model for a virtual tag at ``tag_m``, no
  radio: a dry run of the arm, camera and gripper.

No JAX import.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from rfusion_jax.config import Config, ConfigError, read_yaml_file
from rfusion_jax.runtime.backends.bladerf import BladeRFRanger
from rfusion_jax.runtime.backends.realsense import RealSenseCamera
from rfusion_jax.runtime.backends.rtde import ArmGripper, RobotiqGripper, UR5eArm
from rfusion_jax.runtime.backends.ur_safety import as_box, cell_box
from rfusion_jax.sensors.rf import Measurement, measure_tag


class Robot:
    """One object with ``pose``, ``move_to``, ``depth``, ``measure``, ``pick`` and
    ``set_aside`` (what :func:`rfusion_jax.runtime.loop.retrieve` drives), from four parts."""

    def __init__(self, arm: Any, camera: Any, ranger: Any, gripper: Any, spec: dict | None = None):
        self.arm, self.camera, self.ranger, self.gripper = arm, camera, ranger, gripper
        self.spec = dict(spec or {})  # what it was built from (the YAML), for the run summary

    def pose(self) -> tuple[Any, float]:
        return self.arm.pose()

    def move_to(self, pos_m: Any, yaw_rad: float) -> None:
        self.arm.move_to(pos_m, yaw_rad)

    def depth(self) -> Any:
        return self.camera.depth()

    def measure(self) -> Measurement:
        return self.ranger.measure()

    def pick(self, grasp: Any, lift_to_m: Any) -> bool:
        return bool(self.gripper.pick(grasp, lift_to_m))

    def set_aside(self) -> None:
        self.gripper.set_aside()

    def stop(self) -> bool:
        """Bring the arm to rest now (``stopL`` with its configured deceleration); False when
        it could not be told (use the emergency stop). The first thing every abort does."""
        fn = getattr(self.arm, "stop", None)
        return True if fn is None else bool(fn())

    def disconnect(self) -> None:
        """Stop the arm first, then release the ranger, the gripper and the camera, and the
        arm's control script and connection last (all are tried; the first error is raised
        after)."""
        errors = []
        if not self.stop():
            errors.append(getattr(self.arm, "stop_error", None) or RuntimeError("stopL failed"))
        parts = (self.ranger, getattr(self.gripper, "hand", self.gripper), self.camera, self.arm)
        for part in parts:
            fn = getattr(part, "disconnect", None)
            if fn is None:
                continue
            try:
                fn()
            except Exception as e:  # noqa: BLE001 - the rest must still be released
                errors.append(e)
        if errors:
            raise errors[0]

    def __enter__(self) -> Robot:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.disconnect()


class TwinRFRanger:
    """The twin's RF model (``sensors/rf.py``: round trip, calibrated noise, polarization) for
    a virtual tag at ``tag_m`` (3,) world, dipole along ``tag_axis`` (3,), nothing occluding,
    measured from ``pose_fn()`` (the arm's (position (3,) m, yaw rad))."""

    def __init__(
        self,
        cfg: Config,
        pose_fn: Callable[[], tuple[Any, float]],
        tag_m: Any,
        tag_axis: Any = (1.0, 0.0, 0.0),
        seed: int = 0,
    ):
        self.cfg, self.pose_fn = cfg, pose_fn
        self.tag_m = np.asarray(tag_m, np.float32).reshape(-1)
        self.tag_axis = np.asarray(tag_axis, np.float32).reshape(-1)
        if self.tag_m.shape != (3,) or self.tag_axis.shape != (3,):
            raise ConfigError("ranger.tag_m and ranger.tag_axis need 3 numbers each (m, world)")
        self.rng = np.random.default_rng([int(seed), 0x7F1D])

    def measure(self) -> Measurement:
        pos, yaw = self.pose_fn()
        return measure_tag(self.cfg, self.rng, self.tag_m, self.tag_axis, pos, yaw)


# The YAML's schema: section -> (required keys, optional keys)
_ARM = (
    {"host"},
    {"speed_m_s", "accel_m_s2", "base_m", "tcp_from_tool", "on_unreachable", "stop_decel_m_s2"}
    | {"control_period_s", "timeout_margin_s", "box_m", "path_step_m"},
)
_CAMERA = (set(), {"serial", "width", "height", "fps", "timeout_ms"})
_HAND = {"host", "port", "speed", "force", "timeout_s"}  # RobotiqGripper
_PICK = {"drop_m", "drop_yaw_rad", "floor_clearance_m"}  # ArmGripper
_GRIPPER = ({"drop_m"}, (_HAND | _PICK) - {"drop_m"})
_RANGERS = ("bladerf", "twin-rf")


def _section(spec: dict, name: str, keys: tuple, path: Path) -> dict:
    sec = spec.get(name)
    if not isinstance(sec, dict):
        raise ConfigError(f"{path}: section '{name}:' is missing or not a mapping")
    required, optional = keys
    unknown = set(sec) - required - optional
    if unknown:
        raise ConfigError(
            f"{path}: unknown key(s) {sorted(unknown)} in '{name}:' "
            f"(allowed: {sorted(required | optional)})"
        )
    missing = required - {k for k, v in sec.items() if v is not None}
    if missing:
        raise ConfigError(f"{path}: '{name}:' needs {sorted(missing)}")
    return {k: v for k, v in sec.items() if v is not None}


def load_robot_spec(path: str | Path) -> dict:
    """The robot YAML as a checked dict (sections ``arm``, ``camera``, ``gripper``,
    ``ranger``); ConfigError naming the file and key on anything wrong."""
    path = Path(path)
    spec = read_yaml_file(path, "robot file", " (see configs/robot/ur5e.yaml)") or {}
    if not isinstance(spec, dict):
        raise ConfigError(f"{path}: expected a mapping with arm, camera, gripper, ranger")
    extra = set(spec) - {"arm", "camera", "gripper", "ranger"}
    if extra:
        raise ConfigError(f"{path}: unknown section(s) {sorted(extra)}")
    out = {
        "arm": _section(spec, "arm", _ARM, path),
        "camera": _section(spec, "camera", _CAMERA, path),
        "gripper": _section(spec, "gripper", _GRIPPER, path),
    }
    ranger = spec.get("ranger")
    if not isinstance(ranger, dict) or ranger.get("kind") not in _RANGERS:
        raise ConfigError(f"{path}: 'ranger:' needs kind: one of {list(_RANGERS)}")
    if ranger["kind"] == "twin-rf" and ranger.get("tag_m") is None:
        raise ConfigError(f"{path}: ranger kind twin-rf needs tag_m: [x, y, z] (the virtual tag)")
    out["ranger"] = dict(ranger)
    return out


def make_ranger(
    cfg: Config, spec: dict, pose_fn: Callable[[], tuple[Any, float]]
) -> TwinRFRanger | BladeRFRanger:
    """The ranger of a ``ranger:`` section (``kind`` plus the ranger's own keywords)."""
    options = {k: v for k, v in spec.items() if k != "kind"}
    if spec["kind"] == "twin-rf":
        allowed = {"tag_m", "tag_axis", "seed"}
        if set(options) - allowed:
            raise ConfigError(
                f"ranger kind twin-rf takes {sorted(allowed)}, not {sorted(set(options) - allowed)}"
            )
        return TwinRFRanger(cfg, pose_fn, **options)
    allowed = set(inspect.signature(BladeRFRanger).parameters) - {"cfg", "pose_fn"}
    if set(options) - allowed:
        raise ConfigError(
            f"ranger kind bladerf takes {sorted(allowed)}, not {sorted(set(options) - allowed)}"
        )
    return BladeRFRanger(cfg, pose_fn, **options)


def robot_from_yaml(cfg: Config, path: str | Path) -> Robot:
    """Connect to the cell described by the YAML at ``path`` and return it as a
    :class:`Robot`. Parts already connected are released again if a later one fails."""
    spec = load_robot_spec(path)
    a, c, g = spec["arm"], spec["camera"], spec["gripper"]
    made: list = []
    if a.get("box_m") is None:  # the workspace, grown to hold the drop pose
        a = {**a, "box_m": np.stack(cell_box(cfg, [g["drop_m"]]))}
    else:
        lo, hi = as_box(a["box_m"])
        drop = np.asarray(g["drop_m"], np.float64)
        if np.any(drop < lo) or np.any(drop > hi):
            raise ConfigError(f"{path}: gripper.drop_m {drop.tolist()} is outside arm.box_m")
    try:
        arm = UR5eArm(cfg, **a)
        made.append(arm)
        camera = RealSenseCamera(cfg.camera, **c)
        made.append(camera)
        hand_args = {k: v for k, v in g.items() if k in _HAND}
        hand_args.setdefault("host", a["host"])  # the URCap runs on the arm's controller
        hand = RobotiqGripper(**hand_args)
        made.append(hand)
        gripper = ArmGripper(cfg.world, arm, hand, **{k: v for k, v in g.items() if k in _PICK})
        ranger = make_ranger(cfg, spec["ranger"], arm.pose)
    except BaseException:
        for part in reversed(made):
            try:
                part.disconnect()
            except Exception:  # noqa: BLE001 - report the error that stopped the build
                pass
        raise
    return Robot(arm, camera, ranger, gripper, spec)


__all__ = ["Robot", "TwinRFRanger", "load_robot_spec", "make_ranger", "robot_from_yaml"]

"""The MuJoCo digital twin of the cell: one settled pile scene behind the runtime's Protocols.

* **Arm**: kinematic tool moves. The loop clips the poses to the env's tool box (the twin
  refuses one outside it); with ``reach="ur5e"`` (the default) a move out of the UR5e's reach
  (closed-form IK, ``world.ur5e``) stops at the reach limit and a grasp out of reach holds
  nothing, as on the real arm (``backends/rtde.py``).
* **DepthCamera**: MuJoCo C ``mj_multiRay`` through the CPU reference's renderer, with the
  D415 noise model (``camera.noise``).
* **Ranger**: the RF model of ``sensors/rf.py`` (round trip, calibrated noise, polarization,
  occlusion) on NumPy draws, for the target tag at the current tool pose.
* **The world**: ``cfg.truth`` drawn once per trial from the seed (``sensors.truth``, its own
  stream): the sensors measure that world (the camera's and the antennas' true poses, the RF
  noise and threshold, the depth noise, the tag's standoff) while the Measurement reports the
  calibrated antenna positions, as a real cell's radio does.
* **Gripper**: the grasp closes on the topmost object under the grasp point (a vertical ray);
  it holds nothing when it closed on the table or the quality-dependent failure draw of
  ``grasping.fail_probability`` says so. A held item lifts with the tool; ``set_aside`` parks
  it and re-settles the rest of the pile with MuJoCo C (``world.build.declutter``): the target
  may move.

No JAX import (the CPU reference, the fusion and the RF code are NumPy / Array API).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from rfusion_jax.actions import tool_box
from rfusion_jax.config import Config
from rfusion_jax.env.core import bank_tables, pick_scene, world_scene
from rfusion_jax.env.cpu_reference import CpuReferenceEnv
from rfusion_jax.grasping import fail_probability
from rfusion_jax.runtime.backends import FINGERTIP_M
from rfusion_jax.sensors.rf import Blockers, Measurement, measure_tag
from rfusion_jax.sensors.truth import WORLD_STREAM, draw_world, world_config
from rfusion_jax.world.bank import PileBank
from rfusion_jax.world.build import declutter
from rfusion_jax.world.scene import Cell
from rfusion_jax.world.ur5e import base_position, limit_to_reach, reachable


class Twin:
    """One scene (row ``scene`` of ``bank``, tagged slot ``target``: the bank's, or a random
    targetable one) as an ``Arm``, ``DepthCamera``, ``Ranger`` and ``Gripper`` at once."""

    def __init__(
        self,
        cfg: Config,
        bank: PileBank,
        scene: int = 0,
        target: int | None = None,
        seed: int = 0,
        cell: Cell | None = None,
        start_m: Any = None,
        reach: str = "ur5e",
    ):
        if reach not in ("ur5e", "box"):
            raise ValueError(f"reach={reach!r} must be 'ur5e' (the arm's) or 'box' (the env's)")
        self.cfg = cfg
        self.reach = reach
        self.base_m = base_position(cfg)
        self.clipped_moves = 0  # moves stopped short at the UR5e's reach limit
        self.unreachable_grasps = 0  # grasps out of reach: empty, nothing moved
        self.rng = np.random.default_rng([int(seed), 0x7A11])
        # the trial's world, from its own stream (self.rng's draws are unchanged by it)
        self.world = draw_world(cfg, np.random.default_rng([int(seed), 0x7A11, WORLD_STREAM]))
        self.sim_cfg = world_config(cfg)  # what the sensors are simulated with
        self.bank = bank.take(np.array([int(scene)]))
        self.ref = CpuReferenceEnv(cfg, self.bank, cell, n_threads=1)
        self.cell = self.ref.cell
        tables = bank_tables(cfg, self.bank, self.cell)
        fixed = int(tables["target"][0])
        if target is None:
            choices = np.flatnonzero(tables["targetable"][0])
            target = fixed if fixed >= 0 else int(self.rng.choice(choices))
        self.target = int(target)
        self.scene = world_scene(pick_scene(tables, 0, self.target, np), self.world)
        self.scene_start = self.scene  # as it was before any pick
        lo, hi = tool_box(cfg)
        self.pos = np.asarray((lo + hi) / 2 if start_m is None else start_m, np.float32)
        self.yaw = 0.0
        self.held: int | None = None  # slot in the gripper
        self._lift = np.zeros(3, np.float32)  # how far the held item moved with the tool
        self.moves = 0
        self.set_aside_targets: list[bool] = []  # per set-aside item: was it the target?

    # ------------------------------------------------------------------------ Arm
    def pose(self) -> tuple[np.ndarray, float]:
        return self.pos.copy(), float(self.yaw)

    def move_to(self, pos_m: Any, yaw_rad: float) -> None:
        pos = np.asarray(pos_m, np.float32)
        lo, hi = tool_box(self.cfg)
        turn = bool(np.all(np.abs(pos - self.pos) <= 1e-6))  # a wrist turn where the tool is:
        # allowed below the box too (after a pick whose lift stopped at the reach limit)
        if not turn and (np.any(pos < lo - 1e-4) or np.any(pos > hi + 1e-4)):
            raise ValueError(f"tool target {pos.round(3).tolist()} is outside the reachable box")
        if self.reach == "ur5e":  # the real arm's rule (backends/rtde.py): stop at the limit
            lim, clipped = limit_to_reach(pos, float(yaw_rad), self.pos, self.base_m)
            pos = lim.astype(np.float32)
            self.clipped_moves += int(clipped)
        if self.held is not None:
            self._lift = self._lift + (pos - self.pos)
        self.pos, self.yaw = pos, float(yaw_rad)
        self.moves += 1

    # ---------------------------------------------------------------- DepthCamera
    def depth(self) -> np.ndarray:
        scene, pos, yaw = self._visible_scene(), self.pos, np.float32(self.yaw)
        return self.ref.render(self.rng, scene, pos, yaw, self.world)

    def _visible_scene(self) -> Any:
        """The scene as the camera sees it: a held item hangs below the tool, so it leaves
        the pile (it is drawn nowhere; the camera looks past the fingers)."""
        if self.held is None:
            return self.scene
        active = np.array(self.scene.active, copy=True)
        active[self.held] = False
        return self.scene.replace(active=active)

    # --------------------------------------------------------------------- Ranger
    def tag_m(self) -> np.ndarray:
        """The target tag's center now (it moves with the gripper while held)."""
        tag = np.asarray(self.scene.tag_pos_m, np.float32)
        return tag + self._lift if self.held == self.target else tag

    def measure(self) -> Measurement:
        s = self._visible_scene()
        active = np.array(s.active, copy=True)
        active[self.target] = True  # the tag's own object never blocks it
        return measure_tag(
            self.sim_cfg,
            self.rng,
            self.tag_m(),
            self.scene.tag_axis,
            self.pos,
            self.yaw,
            Blockers(s.obj_pos, s.obj_radius_m, active, self.target),
            self.world,
        )

    # -------------------------------------------------------------------- Gripper
    def slot_under(self, point_m: Any) -> int:
        """Slot of the topmost object under ``point_m`` (3,), by a vertical ray (-1: the
        table or nothing)."""
        return self.ref.slot_below(self._visible_scene(), point_m)

    def pick(self, grasp: Any, lift_to_m: Any) -> bool:
        if self.held is not None:
            raise RuntimeError("the gripper already holds an item: set it aside first")
        g = np.asarray(grasp.grasp_m, np.float32)
        tool_g = np.array([g[0], g[1], g[2] + FINGERTIP_M], np.float32)
        if self.reach == "ur5e" and not reachable(tool_g, self.yaw, self.base_m):
            self.unreachable_grasps += 1  # the arm refuses it before moving (ArmGripper)
            return False
        # the descent: fingertips at the grasp point (below the vantage-point box; contact
        # with the pile is not simulated)
        self.pos = tool_g
        self.moves += 1
        slot = self.slot_under(g)
        fails = self.rng.uniform() < float(fail_probability(float(grasp.quality), self.cfg.eval))
        if slot >= 0 and not fails:
            self.held, self._lift = slot, np.zeros(3, np.float32)
        self.move_to(lift_to_m, self.yaw)
        return self.held is not None

    def set_aside(self) -> None:
        if self.held is None:
            return
        slot, self.held, self._lift = self.held, None, np.zeros(3, np.float32)
        self.set_aside_targets.append(slot == self.target)
        if slot == self.target:  # retrieved: the item leaves the cell with its tag
            active = np.array(self.scene.active, copy=True)
            active[slot] = False
            self.scene = self.scene.replace(active=active)
            return
        self.bank = declutter(self.cfg, self.bank, [0], [slot], cell=self.cell, backend="mujoco_c")
        scene = pick_scene(bank_tables(self.cfg, self.bank, self.cell), 0, self.target, np)
        self.scene = world_scene(scene, self.world)


__all__ = ["Twin"]

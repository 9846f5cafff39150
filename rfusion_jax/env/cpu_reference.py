"""CPU reference of the retrieval env: MuJoCo C ray casting (``mj_multiRay``) + the NumPy side
of the shared fusion / RF code, stepped over all host threads.

It runs the *same* vantage-point logic as the jitted env (:func:`rfusion_jax.env.core.visit`
with ``xp = numpy``); only the depth renderer differs (MuJoCo C instead of the JAX analytic
caster) and random draws come from a NumPy ``Generator`` (or are passed in, for parity).
Threads: one task per env and step; each thread owns a copy of the ``MjModel`` (per-scene geom
sizes are written into it) and an ``MjData`` whose geom poses are set directly from the
shared ``world.scene.geom_poses``; ``mj_multiRay`` releases the GIL, NumPy works vectorized
over the voxel grid of one env.

D415 noise here is a NumPy twin of ``sensors.camera.add_d415_noise`` (same model, NumPy draws):
noise off gives images equal to the JAX renderer's within float32 rounding.
"""

from __future__ import annotations

import dataclasses
import os
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import mujoco
import numpy as np

from rfusion_jax.actions import (
    action_offsets,
    apply_action,
    clip_to_reach,
    min_tool_height,
    tool_box,
)
from rfusion_jax.config import CameraConfig, Config
from rfusion_jax.env.core import EnvData, Scene, bank_tables, empty_data, pick_scene, visit
from rfusion_jax.geometry import pixel_rays_of
from rfusion_jax.sensors.rf import draw_noise
from rfusion_jax.sensors.truth import true_camera_pose, world_config
from rfusion_jax.world.bank import PileBank
from rfusion_jax.world.scene import GEOM_GROUP_OBJECTS, GEOM_GROUP_TABLE, Cell, build_cell

_FAR_M = 1e3  # inactive slots' geoms are moved this far away (the JAX caster masks them)


def numpy_d415_noise(
    rng: np.random.Generator,
    depth: np.ndarray,
    seg: np.ndarray,
    cos_inc: np.ndarray | None,
    cam_cfg: CameraConfig,
) -> np.ndarray:
    """NumPy twin of the D415 model: z² noise, grazing and edge dropout, range limits."""
    valid = depth > 0
    z = depth + cam_cfg.noise_z2_coef * depth * depth * rng.standard_normal(depth.shape)
    if cos_inc is not None and cam_cfg.grazing_cos > 0:
        valid &= cos_inc >= cam_cfg.grazing_cos
    if cam_cfg.edge_dropout > 0:
        p = np.pad(seg, 1, mode="edge")
        c = p[1:-1, 1:-1]
        edge = (p[:-2, 1:-1] != c) | (p[2:, 1:-1] != c) | (p[1:-1, :-2] != c) | (p[1:-1, 2:] != c)
        valid &= ~(edge & (rng.random(depth.shape) < cam_cfg.edge_dropout))
    valid &= (z >= cam_cfg.min_range_m) & (z <= cam_cfg.max_range_m)
    return np.where(valid, z, 0.0).astype(np.float32)


class CpuReferenceEnv:
    """The retrieval env on MuJoCo C + NumPy, for the benchmark ratio and parity tests."""

    def __init__(
        self, cfg: Config, bank: PileBank, cell: Cell | None = None, n_threads: int | None = None
    ):
        self.cfg = cfg
        self.cell = build_cell(cfg) if cell is None else cell
        self.tables = bank_tables(cfg, bank, self.cell)
        self.n_scenes = int(bank.n_scenes)
        self.offsets = action_offsets(cfg.env)
        self.rays = pixel_rays_of(cfg.camera, normalize=True).reshape(-1, 3).astype(np.float64)
        self.hw = (int(cfg.camera.height), int(cfg.camera.width))
        self.n_threads = int(n_threads or os.cpu_count() or 1)
        self._local = threading.local()
        c = self.cell
        s0 = np.where(c.geom_size0[:, 0] > 0, c.geom_size0[:, 0], 1.0)
        self._size0 = s0
        self._bvh0 = np.array(c.model.bvh_aabb, np.float64)
        self._group = np.zeros(6, np.uint8)
        self._group[GEOM_GROUP_OBJECTS] = self._group[GEOM_GROUP_TABLE] = 1

    # ---------------------------------------------------------------- rendering
    def _mj(self) -> tuple:
        loc = self._local
        if not hasattr(loc, "model"):
            import copy

            loc.model = copy.copy(self.cell.model)
            loc.data = mujoco.MjData(loc.model)
            mujoco.mj_forward(loc.model, loc.data)
            n = self.rays.shape[0]
            loc.geomid = np.zeros(n, np.int32)
            loc.dist = np.zeros(n)
            loc.normal = np.zeros(3 * n)
        return loc

    def _write_scene(self, m: Any, d: Any, scene: Scene) -> None:
        """Pose and size this thread's model/data for ``scene``.

        Per-scene geom sizes scale geom positions, bounding spheres, boxes and each body's
        BVH boxes (``mj_multiRay`` culls with the body BVH: left at the compiled sizes, it
        would miss the outer part of enlarged objects). Inactive slots move far away.
        """
        c = self.cell
        size = np.asarray(scene.geom_size, np.float64)
        scale = np.where(c.geom_mesh >= 0, 1.0, size[:, 0] / self._size0)
        scale = np.where(c.geom_slot >= 0, scale, 1.0)
        m.geom_size[:] = size
        m.geom_pos[:] = c.geom_pos0 * scale[:, None]
        m.geom_rbound[:] = c.geom_rbound0 * scale
        m.geom_aabb[:] = c.geom_aabb0 * scale[:, None]
        body_scale = np.ones(m.nbody)
        body_scale[m.geom_bodyid] = scale  # one scale per object body
        bvh_scale = np.ones(m.nbvh)
        for b in np.flatnonzero(m.body_bvhnum > 0):
            a = m.body_bvhadr[b]
            bvh_scale[a : a + m.body_bvhnum[b]] = body_scale[b]
        m.bvh_aabb[:] = self._bvh0 * bvh_scale[:, None] * 1.001
        pos = np.asarray(scene.obj_pos, np.float64)
        act = np.asarray(scene.active, bool)
        pos = np.where(act[:, None], pos, _FAR_M)
        for i, a in enumerate(c.slot_qpos_adr):
            d.qpos[a : a + 3] = pos[i]
            d.qpos[a + 3 : a + 7] = scene.obj_quat[i]
        mujoco.mj_kinematics(m, d)

    def render(
        self, rng: Any, scene: Scene, tool_pos_m: Any, yaw_rad: Any, world: Any = None
    ) -> np.ndarray:
        """Depth (H, W) float32 m (0 missing) by ``mj_multiRay``; noise per ``camera.noise``;
        from the camera's true pose and noise in ``world`` (``sensors.truth``; None: as
        calibrated)."""
        cfg, c = self.cfg, self.cell
        loc = self._mj()
        m, d = loc.model, loc.data
        self._write_scene(m, d, scene)
        slot = c.geom_slot
        cam_pos, cam_rot = true_camera_pose(
            np.asarray(tool_pos_m, np.float32), np.asarray(yaw_rad, np.float32), cfg.tool, world, np
        )
        rot = np.asarray(cam_rot, np.float64)
        vec = self.rays @ rot.T
        cc = cfg.camera
        if world is not None:  # the world's depth noise
            cc = dataclasses.replace(
                cc, noise_z2_coef=cc.noise_z2_coef * float(world.depth_noise_scale)
            )
        noisy = bool(cc.noise)
        margin = 4.0 * cc.noise_z2_coef * cc.max_range_m**2 if noisy else 0.0
        n = vec.shape[0]
        want_n = noisy and cc.grazing_cos > 0
        mujoco.mj_multiRay(
            m,
            d,
            np.asarray(cam_pos, np.float64),
            vec.ravel(),
            self._group,
            1,
            -1,
            loc.geomid,
            loc.dist,
            loc.normal if want_n else None,
            n,
            float(cc.max_range_m + margin),
        )
        hit = loc.geomid >= 0
        depth = np.where(hit, loc.dist * self.rays[:, 2], 0.0)
        lo = max(float(cc.min_range_m) - margin, 0.0)
        ok = hit & (depth >= lo) & (depth <= cc.max_range_m + margin)
        depth = np.where(ok, depth, 0.0).reshape(self.hw).astype(np.float32)
        if not noisy:
            return depth
        seg = np.where(ok, slot[np.maximum(loc.geomid, 0)], -1).reshape(self.hw)
        cos = None
        if want_n:
            nrm = loc.normal.reshape(-1, 3)
            cos = np.abs(np.sum(nrm * vec, -1)).reshape(self.hw)
        return numpy_d415_noise(rng, depth, seg, cos, cc)

    def slot_below(self, scene: Scene, point_m: Any) -> int:
        """Slot of the object a vertical ray down through ``point_m`` (3,) meets first, from
        0.5 m above it (-1: the table or nothing): what a top-down grasp there closes on."""
        loc = self._mj()
        m, d = loc.model, loc.data
        self._write_scene(m, d, scene)
        group = np.zeros(6, np.uint8)
        group[GEOM_GROUP_OBJECTS] = 1
        geom = np.zeros(1, np.int32)
        start = np.asarray(point_m, np.float64) + (0.0, 0.0, 0.5)
        dist = mujoco.mj_ray(m, d, start, np.array([0.0, 0.0, -1.0]), group, 1, -1, geom)
        return int(self.cell.geom_slot[geom[0]]) if dist >= 0 and geom[0] >= 0 else -1

    # ---------------------------------------------------------------- episodes
    def draws(self, rng: np.random.Generator) -> tuple:
        """NumPy draws of one vantage point: (RF draws (K + 1,), k-means uniforms, camera rng)."""
        cfg = self.cfg
        rf = draw_noise(rng, (int(cfg.env.max_rotations) + 1,), world_config(cfg))
        return rf, rng.random(int(cfg.fusion.n_clusters)).astype(np.float32), rng

    def visit(
        self,
        data: EnvData,
        pos_m: Any,
        rf_draws: Any,
        km_draws: Any,
        cam_noise: Any,
        allow_stop: bool = True,
        force_stop: bool = False,
    ) -> tuple:
        """One vantage point with given draws: (data, obs, reward, done, metrics)."""
        return visit(
            self.cfg,
            data,
            pos_m,
            rf_draws,
            km_draws,
            cam_noise,
            self.render,
            np,
            allow_stop,
            force_stop,
        )

    def start(self, scene: Scene, init_pos_m: Any, draws: tuple) -> tuple:
        """Episode in ``scene`` from ``init_pos_m`` (clipped): the first vantage point."""
        z_min = min_tool_height(self.cfg, np.asarray(scene.pile_top_m), np)
        pos = clip_to_reach(self.cfg, np.asarray(init_pos_m, np.float32), z_min, np)
        data = empty_data(self.cfg, np, np.zeros(2, np.uint32), scene, pos, z_min)
        return self.visit(data, pos, *draws)

    def move(self, data: EnvData, action: int, draws: tuple) -> tuple:
        """Grid action ``action`` from ``data``'s tool pose: the next vantage point."""
        pos = apply_action(
            self.cfg, data.tool_pos_m, np.asarray(action), data.z_min_m, self.offsets, np
        )
        return self.visit(data, pos, *draws)

    def reset(self, rng: np.random.Generator) -> tuple:
        """A fresh episode (random scene, target and initial pose), like the JAX env."""
        idx = int(rng.integers(self.n_scenes))
        fixed = int(self.tables["target"][idx])
        active = np.flatnonzero(self.tables["targetable"][idx])
        target = fixed if fixed >= 0 else int(rng.choice(active))
        scene = pick_scene(self.tables, idx, target, np)
        lo, hi = tool_box(self.cfg)
        z_min = float(min_tool_height(self.cfg, np.asarray(scene.pile_top_m), np))
        u = rng.random(3)
        pos = np.array(
            [
                lo[0] + u[0] * (hi[0] - lo[0]),
                lo[1] + u[1] * (hi[1] - lo[1]),
                z_min + u[2] * (hi[2] - z_min),
            ],
            np.float32,
        )
        return self.start(scene, pos, self.draws(rng))

    def _env_steps(self, seed: int, n_steps: int) -> int:
        """One env run for ``n_steps`` random-action steps with auto-reset (a thread task)."""
        rng = np.random.default_rng(seed)
        data, *_ = self.reset(rng)
        for _ in range(n_steps):
            data, _, _, done, _ = self.move(
                data, int(rng.integers(len(self.offsets))), self.draws(rng)
            )
            if bool(done):
                data, *_ = self.reset(rng)
        return n_steps

    def steps_per_s(self, n_envs: int, n_steps: int, seed: int = 0) -> dict:
        """Throughput with all threads: ``n_envs`` envs × ``n_steps`` random steps each
        (resets included, as the JAX env's auto-reset does them too)."""
        t0 = time.perf_counter()
        with ThreadPoolExecutor(self.n_threads) as pool:
            total = sum(pool.map(lambda i: self._env_steps(seed + i, n_steps), range(n_envs)))
        wall = time.perf_counter() - t0
        return {
            "steps": total,
            "wall_s": wall,
            "steps_per_s": total / wall,
            "threads": self.n_threads,
        }


__all__ = ["CpuReferenceEnv", "numpy_d415_noise"]

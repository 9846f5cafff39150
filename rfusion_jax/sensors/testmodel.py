"""Synthetic pile scenes for checking and benchmarking the depth proxy (MuJoCo C, NumPy).

A table (plane or box) and ``n_objects`` free bodies built from every geom type the object
library uses (sphere, capsule, box, ellipsoid, convex mesh, and a two-geom compound), so the
proxy can be checked against ``mj_multiRay`` without the world stage. Poses are random and
may overlap: the ray caster does not care whether a pile is physical.
"""

from __future__ import annotations

from typing import Any

import numpy as np

KINDS = ("sphere", "capsule", "box", "ellipsoid", "mesh", "compound")


def _hull_vertices(rng: np.random.Generator, n: int = 40) -> np.ndarray:
    """Vertices of a random convex blob (≤ n points on a squashed sphere)."""
    v = rng.normal(size=(n, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    v *= rng.uniform(0.02, 0.045, size=3)
    return v


def pile_model(n_objects: int = 35, seed: int = 0, table: str = "plane") -> tuple:
    """A model with a table and ``n_objects`` free objects of mixed geom types.

    Returns (mj_model, geom_slot (ngeom,) int32: the object index of each geom, -1 table).
    """
    import mujoco

    rng = np.random.default_rng(seed)
    spec = mujoco.MjSpec()
    spec.add_material(name="m", rgba=[0.7, 0.7, 0.7, 1])  # mjx.ray needs a material
    w = spec.worldbody
    if table == "plane":
        w.add_geom(type=mujoco.mjtGeom.mjGEOM_PLANE, size=[1.5, 1.5, 0.01], material="m")
    else:
        w.add_geom(
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=[0.6, 0.7, 0.02],
            pos=[0.55, 0, -0.02],
            material="m",
        )
    for i in range(n_objects):
        kind = KINDS[i % len(KINDS)]
        b = w.add_body(name=f"obj{i}", pos=[0.5, 0.0, 0.1 + 0.05 * i])
        b.add_freejoint()
        g = mujoco.mjtGeom
        if kind == "sphere":
            b.add_geom(type=g.mjGEOM_SPHERE, size=[rng.uniform(0.015, 0.04), 0, 0], material="m")
        elif kind == "capsule":
            b.add_geom(
                type=g.mjGEOM_CAPSULE,
                size=[rng.uniform(0.01, 0.025), rng.uniform(0.02, 0.06), 0],
                material="m",
            )
        elif kind == "box":
            b.add_geom(type=g.mjGEOM_BOX, size=rng.uniform(0.01, 0.05, 3), material="m")
        elif kind == "ellipsoid":
            b.add_geom(type=g.mjGEOM_ELLIPSOID, size=rng.uniform(0.015, 0.04, 3), material="m")
        elif kind == "mesh":
            spec.add_mesh(name=f"mesh{i}", uservert=_hull_vertices(rng).ravel().tolist())
            b.add_geom(type=g.mjGEOM_MESH, meshname=f"mesh{i}", material="m")
        else:  # a glove-like compound: a flat box palm and a capsule finger
            b.add_geom(type=g.mjGEOM_BOX, size=[0.04, 0.025, 0.008], material="m")
            b.add_geom(
                type=g.mjGEOM_CAPSULE,
                size=[0.008, 0.03, 0],
                pos=[0.05, 0, 0],
                quat=[0.7071068, 0, 0.7071068, 0],
                material="m",
            )
    for geom in spec.geoms:  # render-only model: no contacts (MJX lacks ellipsoid-box)
        geom.contype, geom.conaffinity = 0, 0
    m = spec.compile()
    slot = np.full(m.ngeom, -1, np.int32)
    for gi in range(m.ngeom):
        bid = m.geom_bodyid[gi]
        slot[gi] = bid - 1 if bid > 0 else -1
    return m, slot


def random_qpos(
    mj_model: Any,
    rng: np.random.Generator,
    center_xy: tuple = (0.55, 0.0),
    spread_m: float = 0.08,
    height_m: tuple = (0.0, 0.15),
    n_active: int | None = None,
) -> np.ndarray:
    """Random (overlapping) pile poses; objects past ``n_active`` are parked far away."""
    m = mj_model
    nb = (m.nq) // 7
    q = np.zeros(m.nq)
    for i in range(nb):
        xy = np.asarray(center_xy) + rng.normal(scale=spread_m, size=2)
        z = rng.uniform(*height_m)
        if n_active is not None and i >= n_active:
            xy, z = np.array([10.0 + i, 10.0]), -5.0
        quat = rng.normal(size=4)
        q[7 * i : 7 * i + 7] = [*xy, z, *(quat / np.linalg.norm(quat))]
    return q


def scene_arrays(mj_model: Any, qpos: np.ndarray) -> tuple:
    """(MjData after kinematics, xpos (ngeom,3), xmat (ngeom,3,3), size (ngeom,3))."""
    import mujoco

    d = mujoco.MjData(mj_model)
    d.qpos[:] = qpos
    mujoco.mj_kinematics(mj_model, d)
    return (d, d.geom_xpos.copy(), d.geom_xmat.reshape(-1, 3, 3).copy(), mj_model.geom_size.copy())

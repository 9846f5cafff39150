"""Exact sphere- and capsule-versus-convex contacts for MJX (``world.mjx_convex_collision``).

MJX 4.1's ``sphere_convex`` and ``capsule_convex`` (used for spheres and capsules against boxes
and convex meshes) pick one "best" face by its plane distance and then one of its edges by the
edge's *line* distance. Near a rim or a corner that edge is often not the closest one, so MJX
reports a gap of several mm where the shapes overlap by several mm (measured against MuJoCo C on
random poses: ``tests/test_narrowphase.py``), and a capsule whose axis runs past a face's edge
gets no contact at all. In a settled pile those misses are the deepest overlaps: a sphere or a
capsule sinks 5-11 mm into a tape roll or a box.

The functions here compute the closest points exactly while the core (sphere center, capsule
segment) is outside the convex: the minimum over every face's interior projection and every
edge, for the center and for both segment ends, and over every edge-versus-segment pair. When
the core is inside, the depth comes from a separating-axis test over the face normals (and, for
a capsule, every edge direction crossed with the segment). They keep MJX's contact counts
(sphere 1, capsule 2: a capsule flat on a face keeps MJX's two-point manifold when MJX agrees
with the exact distance), so contact slots and caps do not change.

:func:`install` swaps them into MJX's collision table (process-wide, at trace time); the
``mjx`` setting restores MJX's own functions.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from mujoco.mjx._src import math as mjx_math

_AGREE_M = 5e-4  # MJX's capsule manifold is kept when its depth is within this of the exact one


def _edges(convex) -> jax.Array:
    """(E, 2, 3) edge end points of a convex, in its own frame."""
    return jnp.take(convex.vert, convex.edge, axis=0).reshape(-1, 2, 3)


def _point_convex(p: jax.Array, convex, edges: jax.Array) -> tuple:
    """(closest point on the convex's surface to ``p``, signed plane distance and outward
    normal of the face whose plane ``p`` is farthest in front of), in the convex frame. Exact
    when ``p`` is outside; when inside, the point is the projection onto the nearest face."""
    faces, normals = convex.face, convex.face_normal
    plane = jnp.einsum("fj,fj->f", p[None] - faces[:, 0], normals)  # (F,)
    proj = p[None] - plane[:, None] * normals  # (F, 3)
    e0, e1 = faces, jnp.roll(faces, -1, axis=1)  # (F, V, 3) polygon edges
    side = jnp.cross(e1 - e0, normals[:, None, :])  # outward side normals (zero if degenerate)
    inside_face = jnp.all(jnp.einsum("fvj,fvj->fv", proj[:, None] - e0, side) <= 1e-9, axis=1)
    d_face = jnp.where(inside_face & (plane >= 0), plane, jnp.inf)
    q_edge = jax.vmap(lambda e: mjx_math.closest_segment_point(e[0], e[1], p))(edges)  # (E, 3)
    d_edge = jnp.linalg.norm(q_edge - p[None], axis=-1)
    i_f, i_e = jnp.argmin(d_face), jnp.argmin(d_edge)
    q_out = jnp.where(d_face[i_f] <= d_edge[i_e], proj[i_f], q_edge[i_e])
    best = jnp.argmax(plane)
    inside = plane[best] <= 0
    return jnp.where(inside, proj[best], q_out), plane[best], normals[best]


def sphere_convex_exact(sphere, convex):
    """One contact (dist, pos, frame) between a sphere and a convex (box or mesh), world frame;
    the normal points from the sphere into the convex."""
    r = sphere.size[0]
    p = convex.mat.T @ (sphere.pos - convex.pos)
    q, plane, n_face = _point_convex(p, convex, _edges(convex))
    inside = plane <= 0
    v = q - p
    dq = jnp.linalg.norm(v)
    n = jnp.where(inside | (dq < 1e-9), -n_face, v / jnp.maximum(dq, 1e-12))
    dist = jnp.where(inside, plane - r, dq - r)
    pos = 0.5 * (q + p + n * r)
    return dist, convex.mat @ pos + convex.pos, mjx_math.make_frame(convex.mat @ n)


def _capsule_exact(cap, convex):
    """(dist, pos, n) of the deepest point between a capsule and a convex, in the convex
    frame; n from the capsule into the convex."""
    r, half = cap.size[0], cap.size[1]
    c = convex.mat.T @ (cap.pos - convex.pos)
    axis = convex.mat.T @ cap.mat[:, 2]
    a, b = c - axis * half, c + axis * half
    edges = _edges(convex)
    # core outside: closest points are at a segment end versus the convex, or segment vs edge
    qa, _, _ = _point_convex(a, convex, edges)
    qb, _, _ = _point_convex(b, convex, edges)
    pe, qe = jax.vmap(lambda e: mjx_math.closest_segment_to_segment_points(a, b, e[0], e[1]))(edges)
    de = jnp.linalg.norm(pe - qe, axis=-1)
    ie = jnp.argmin(de)
    cand_p = jnp.stack([a, b, pe[ie]])
    cand_q = jnp.stack([qa, qb, qe[ie]])
    cand_d = jnp.stack([jnp.linalg.norm(qa - a), jnp.linalg.norm(qb - b), de[ie]])
    k = jnp.argmin(cand_d)
    p_out, q_out, d_out = cand_p[k], cand_q[k], cand_d[k]
    # core inside or through: separating axes (face normals, edge x segment)
    faces_n = convex.face_normal
    dirs = edges[:, 1] - edges[:, 0]
    cross = jnp.cross(dirs, (b - a)[None])
    cross_n = jnp.linalg.norm(cross, axis=-1, keepdims=True)
    ok = cross_n[:, 0] > 1e-6 * jnp.maximum(jnp.linalg.norm(dirs, axis=-1), 1e-9)
    cross = jnp.where(ok[:, None], cross / jnp.maximum(cross_n, 1e-12), faces_n[:1])
    axes = jnp.concatenate([faces_n, -faces_n, cross, -cross])  # (A, 3), both orientations
    pv = convex.vert @ axes.T  # (Nv, A)
    sa, sb = axes @ a, axes @ b
    # separation of the core along each axis, the convex's max side toward it
    sep = jnp.minimum(sa, sb) - pv.max(0)
    j = jnp.argmax(sep)
    u = axes[j]
    core_sep = sep[j]  # < 0: the core overlaps the convex by -core_sep along u
    deep = jnp.where(sa[j] <= sb[j], a, b)  # core point deepest along -u
    mid = 0.5 * (a + b)
    deep = jnp.where(jnp.abs(sa[j] - sb[j]) < 1e-6, mid, deep)
    # the axes are complete for a segment against a polytope: the core misses the convex
    # exactly when one of them separates it, and then the closest points above are exact
    separated = core_sep > 0
    v = q_out - p_out
    n_out = v / jnp.maximum(jnp.linalg.norm(v), 1e-12)
    n = jnp.where(separated, n_out, -u)
    dist = jnp.where(separated, d_out - r, core_sep - r)
    surf = jnp.where(separated, q_out, deep + u * (-core_sep))
    core = jnp.where(separated, p_out, deep)
    pos = 0.5 * (surf + core + n * r)
    return dist, pos, n


def capsule_convex_exact(cap, convex):
    """Two contacts (dist (2,), pos (2, 3), frame (2, 3, 3)) between a capsule and a convex:
    MJX's own pair where its depth agrees with the exact one (its two-point manifold for a
    capsule lying on a face), else the exact deepest contact and an empty slot."""
    from mujoco.mjx._src.collision_convex import _capsule_convex

    d_m, pos_m, n_m = _capsule_convex(cap, convex)
    d_x, pos_x, n_x = _capsule_exact(cap, convex)
    agree = jnp.abs(d_m.min() - d_x) <= _AGREE_M
    pos_x = convex.mat @ pos_x + convex.pos
    n_x = convex.mat @ n_x
    dist = jnp.where(agree, d_m, jnp.stack([d_x, jnp.float32(1.0)]))
    pos = jnp.where(agree, pos_m, jnp.stack([pos_x, pos_x]))
    n = jnp.where(agree, n_m, jnp.stack([n_x, n_x]))
    return dist, pos, jax.vmap(mjx_math.make_frame)(n)


_TABLES: dict = {}  # mode -> {geom-type pair: collider}, filled on the first install


def install(mode: str = "exact") -> None:
    """Use these functions (``exact``) or MJX's own (``mjx``) for sphere and capsule versus
    box and mesh, in every MJX collision traced from now on in this process."""
    from mujoco.mjx._src import collision_driver as cd
    from mujoco.mjx._src.collision_convex import collider
    from mujoco.mjx._src.types import GeomType

    table = getattr(cd, "_COLLISION_FUNC", None)
    keys = [
        (c, t) for c in (GeomType.SPHERE, GeomType.CAPSULE) for t in (GeomType.BOX, GeomType.MESH)
    ]
    if table is None or any(k not in table for k in keys):
        raise RuntimeError(
            "world.mjx_convex_collision=exact needs MJX's collision table "
            "(mujoco.mjx._src.collision_driver._COLLISION_FUNC, MJX 3.3-4.1); this MJX has "
            "none: set world.mjx_convex_collision=mjx"
        )
    if not _TABLES:
        sphere, capsule = (
            collider(ncon=1)(sphere_convex_exact),
            collider(ncon=2)(capsule_convex_exact),
        )
        _TABLES["mjx"] = {k: table[k] for k in keys}
        _TABLES["exact"] = {k: sphere if k[0] == GeomType.SPHERE else capsule for k in keys}
    table.update(_TABLES[mode])

"""Initial (pre-drop) states of scenes: training scenes (paper §6.2) and the five evaluation
scenario types (§7, as docs/design.md reads it). NumPy with an explicit ``Generator``.

Objects are dropped from random poses around random pile centers. Drop poses never overlap
(oriented bounding boxes, separating-axis test): each object takes a random height in
``world.drop_height_m`` and is raised just above whatever it would intersect, so a big pile
becomes a loose heap that collapses.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import numpy as np

from rfusion_jax.config import Config, WorldConfig
from rfusion_jax.world.objects import OBJECT_TYPES, object_box, quat_to_mat, sample_tags
from rfusion_jax.world.scene import Cell, slot_scale_ok

SCENARIOS = ("los_scattered", "los_1_pile", "nlos_1_pile", "nlos_2_piles", "nlos_big_small_pile")
NLOS_SCENARIOS = (2, 3, 4)


@functools.lru_cache(maxsize=4)
def _boxes(types: tuple) -> tuple[np.ndarray, np.ndarray]:
    """Per type: center (T, 3) and half-extents (T, 3) of its body-frame box at scale 1."""
    b = [object_box(t) for t in types]
    return np.array([x[0] for x in b]), np.array([x[1] for x in b])


# Types that hide others well (large and flat; best first) and types small enough to be hidden.
_NAMES = tuple(t.name for t in OBJECT_TYPES)
OCCLUDER_TYPES = tuple(
    _NAMES.index(n) for n in ("notebook", "glove", "chalk_box", "sponge", "plastic_bottle")
)
HIDEABLE_TYPES = tuple(_NAMES.index(n) for n in ("thread_skein", "marker_pen", "sponge"))


class InitialScenes(NamedTuple):
    """Pre-drop scenes, leading axis S: poses (S, N, 3)/(S, N, 4) wxyz, obj_scale,
    obj_density (S, N), active (S, N) bool, tag pose in the body frame (S, N, 3) x3,
    target (S,) int (-1: any active object), scenario (S,) int (-1: training)."""

    obj_pos: np.ndarray
    obj_quat: np.ndarray
    obj_scale: np.ndarray
    obj_density: np.ndarray
    active: np.ndarray
    tag_pos_local: np.ndarray
    tag_axis_local: np.ndarray
    tag_width_local: np.ndarray
    target: np.ndarray
    scenario: np.ndarray


def random_quat(rng: np.random.Generator, n: int) -> np.ndarray:
    """Uniform random unit quaternions (n, 4) wxyz."""
    q = rng.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def _inset_bounds(world_cfg: WorldConfig, margin_m: float = 0.08) -> tuple[np.ndarray, np.ndarray]:
    w = world_cfg
    c = np.asarray(w.workspace_center_xy_m)
    h = np.asarray(w.workspace_m[:2]) / 2 - margin_m
    return c - h, c + h


def spread_xy(
    rng: np.random.Generator,
    mean: np.ndarray,
    sigma_m: float,
    lo: np.ndarray,
    hi: np.ndarray,
    rounds: int = 32,
) -> np.ndarray:
    """Positions (n, 2) around ``mean`` (n, 2): N(mean, sigma_m) truncated to the box [lo, hi]
    (a draw outside is redrawn). Clipping instead would pile every outside draw onto the bound
    line: a wall of objects 0.23 m from the table edge that collapses outwards (2/3 of the objects
    that ended off the table had started on that line)."""
    mean = np.clip(np.asarray(mean, np.float64), lo, hi)
    xy = mean + rng.normal(0, sigma_m, size=mean.shape)
    for _ in range(rounds):
        bad = ~np.all((xy >= lo) & (xy <= hi), -1)
        if not bad.any():
            break
        xy[bad] = mean[bad] + rng.normal(0, sigma_m, size=(int(bad.sum()), 2))
    return np.clip(xy, lo, hi)  # after ``rounds`` (a mean on the bound, sigma huge): clip


def obb_overlap(
    c: np.ndarray, R: np.ndarray, h: np.ndarray, cs: np.ndarray, Rs: np.ndarray, hs: np.ndarray
) -> np.ndarray:
    """Whether oriented box (c (3,), R (3, 3) columns = axes, h (3,) half-extents) overlaps each
    of the boxes (cs (n, 3), Rs (n, 3, 3), hs (n, 3)): separating-axis test, (n,) bool."""
    n = cs.shape[0]
    if n == 0:
        return np.zeros(0, bool)
    A = np.broadcast_to(R.T, (n, 3, 3))  # rows: this box's axes
    B = np.swapaxes(Rs, 1, 2)  # rows: the other boxes' axes
    cross = np.cross(A[:, :, None, :], B[:, None, :, :]).reshape(n, 9, 3)
    axes = np.concatenate([A, B, cross], axis=1)  # (n, 15, 3): the 15 candidate axes
    norm = np.linalg.norm(axes, axis=-1)
    ok = norm > 1e-9
    axes = axes / np.where(ok, norm, 1.0)[..., None]
    ra = np.abs(axes @ R) @ h  # (n, 15) projected half-extent of this box
    rb = np.sum(np.abs(axes @ Rs) * hs[:, None, :], -1)  # ... and of each other box
    dist = np.abs(np.einsum("nki,ni->nk", axes, cs - c))
    return ~np.any(ok & (dist > ra + rb), axis=1)


def place_drops(
    rng: np.random.Generator,
    xy: np.ndarray,
    quat: np.ndarray,
    box_center: np.ndarray,
    box_half: np.ndarray,
    z_floor: float,
    z_lo: float,
    z_hi: float,
    jitter_m: float = 0.0,
    tries: int = 6,
    gap_m: float = 3e-3,
    fixed_z: np.ndarray | None = None,
    xy_bounds: tuple | None = None,
) -> tuple:
    """Drop positions for objects around ``xy`` (n, 2), in order, with orientations ``quat``
    (n, 4) and body-frame boxes (``box_center``, ``box_half`` (n, 3), scaled): a random height
    in [z_lo, z_hi], above the table ``z_floor``, raised until the object's oriented box clears
    every earlier one by ``gap_m``; of ``tries`` positions jittered by N(0, jitter_m) the lowest
    wins (piles stay low). The first ``len(fixed_z)`` objects stay where they are (obstacles
    at heights ``fixed_z``). ``xy_bounds`` (lo (2,), hi (2,)), optional: the given position is
    clipped into it and jittered positions outside it are skipped, *before* the overlap test, so
    a drop never moves after its height is found (clipping afterwards pushed it into its
    neighbours). Returns xy (n, 2) and z (n,) of
    the body origins."""
    n = xy.shape[0]
    R = quat_to_mat(quat)
    off = np.einsum("nij,nj->ni", R, box_center)  # box center relative to the body origin
    half_z = np.sum(np.abs(R[:, 2, :]) * box_half, -1)  # world-z half-extent of each box
    hg = box_half + gap_m / 2
    out_xy, z = np.array(xy, np.float64), np.zeros(n)
    n_fixed = 0 if fixed_z is None else len(fixed_z)
    z[:n_fixed] = [] if fixed_z is None else fixed_z
    for i in range(n_fixed, n):
        z_min = z_floor + half_z[i] - off[i, 2] + 1e-3
        z_start = max(rng.uniform(z_lo, z_hi), z_min)
        cands = xy[i] + np.concatenate([np.zeros((1, 2)), rng.normal(0, jitter_m, (tries - 1, 2))])
        if xy_bounds is not None:  # the given position is clipped in, jittered ones must be in
            cands[0] = np.clip(cands[0], xy_bounds[0], xy_bounds[1])
            cands = cands[np.all((cands >= xy_bounds[0]) & (cands <= xy_bounds[1]), -1)]
        best = (np.inf, xy[i])
        cs = np.concatenate([out_xy[:i], z[:i, None]], 1) + off[:i]
        for p in cands if jitter_m > 0 else cands[:1]:
            zi = z_start
            for _ in range(4 * n + 4):  # each round clears at least one obstacle
                c = np.array([p[0], p[1], zi]) + off[i]
                hit = obb_overlap(c, R[i], hg[i], cs, R[:i], hg[:i])
                if not hit.any():
                    break
                top = np.max(cs[hit, 2] + half_z[:i][hit])
                zi = top + half_z[i] - off[i, 2] + gap_m
            if zi < best[0]:
                best = (zi, p)
        z[i], out_xy[i] = best
    return out_xy, z


def _scene_arrays(cell: Cell, world_cfg: WorldConfig, rng: np.random.Generator, n: int) -> dict:
    w = world_cfg
    N = cell.n_slots
    scale = slot_scale_ok(cell, rng.uniform(*w.size_scale, size=(n, N)))
    density = rng.uniform(*w.density_kg_m3, size=(n, N))
    pos = np.broadcast_to(cell.parked_pos, (n, N, 3)).astype(np.float64).copy()
    quat = np.broadcast_to(cell.parked_quat, (n, N, 4)).astype(np.float64).copy()
    tp, ta, tw = sample_tags(
        np.broadcast_to(cell.slot_type, (n, N)),
        scale,
        rng.uniform(size=(n, N)),
        rng.uniform(0, 2 * np.pi, size=(n, N)),
        cell.types,
    )
    return dict(
        obj_pos=pos,
        obj_quat=quat,
        obj_scale=scale,
        obj_density=density,
        active=np.zeros((n, N), bool),
        tag_pos_local=tp,
        tag_axis_local=ta,
        tag_width_local=tw,
    )


def _drop(
    cell: Cell,
    world_cfg: WorldConfig,
    rng: np.random.Generator,
    a: dict,
    s: int,
    slots: np.ndarray,
    xy: np.ndarray,
    jitter_m: float = 0.0,
) -> None:
    """Drop ``slots`` (in this order) at ``xy`` into scene ``s`` of arrays ``a``."""
    lo, hi = _inset_bounds(world_cfg)
    xy = np.clip(xy, lo, hi)
    sc = a["obj_scale"][s, slots][:, None]
    t = cell.slot_type[slots]
    quat = random_quat(rng, len(slots))
    z0 = world_cfg.table_height_m
    # objects placed earlier in this scene (e.g. an NLOS stack) are obstacles too
    prev = np.flatnonzero(a["active"][s])
    if prev.size:
        t_all = np.concatenate([cell.slot_type[prev], t])
        sc_all = np.concatenate([a["obj_scale"][s, prev][:, None], sc])
        xy_all = np.concatenate([a["obj_pos"][s, prev, :2], xy])
        q_all = np.concatenate([a["obj_quat"][s, prev], quat])
    else:
        t_all, sc_all, xy_all, q_all = t, sc, xy, quat
    box_c, box_h = _boxes(cell.types)
    xy_all, z_all = place_drops(
        rng,
        xy_all,
        q_all,
        box_c[t_all] * sc_all,
        box_h[t_all] * sc_all,
        z0,
        z0 + world_cfg.drop_height_m[0],
        z0 + world_cfg.drop_height_m[1],
        jitter_m=jitter_m,
        fixed_z=a["obj_pos"][s, prev, 2],
        xy_bounds=(lo, hi),
    )
    k = prev.size
    xy = xy_all[k:]  # inside (lo, hi) already: place_drops clips before it finds the height
    a["obj_pos"][s, slots] = np.concatenate([xy, z_all[k:, None]], 1)
    a["obj_quat"][s, slots] = quat
    a["active"][s, slots] = True


def _yaw_quat(yaw_rad: float) -> np.ndarray:
    return np.array([np.cos(yaw_rad / 2), 0.0, 0.0, np.sin(yaw_rad / 2)])


def _stack_flat(
    cell: Cell, world_cfg: WorldConfig, rng: np.random.Generator, a: dict, s: int, slots: list
) -> None:
    """Lay ``slots`` flat (random yaw) in a stack at the first one's xy: the NLOS target on the
    table, its occluders just above it, so they come to rest covering it."""
    z = world_cfg.table_height_m
    xy = a["obj_pos"][s, slots[0], :2].copy()
    box_c, box_h = _boxes(cell.types)
    for i in slots:
        c = box_c[cell.slot_type[i]] * a["obj_scale"][s, i]
        h = box_h[cell.slot_type[i], 2] * a["obj_scale"][s, i]
        a["obj_pos"][s, i] = (xy[0] - c[0], xy[1] - c[1], z + h - c[2] + 1e-3)
        a["obj_quat"][s, i] = _yaw_quat(0.0)
        a["active"][s, i] = True
        z += 2 * h + 3e-3


def training_scenes(cell: Cell, cfg: Config, rng: np.random.Generator, n: int) -> InitialScenes:
    """§6.2: ``world.n_objects`` objects in 0-3 piles (``world.min_piles..max_piles``)."""
    w = cfg.world
    a = _scene_arrays(cell, cfg.world, rng, n)
    lo, hi = _inset_bounds(cfg.world)
    for s in range(n):
        slots = rng.permutation(cell.n_slots)[: w.n_objects]
        n_piles = int(rng.integers(w.min_piles, w.max_piles + 1))
        if n_piles == 0:
            xy = rng.uniform(lo, hi, size=(len(slots), 2))
        else:
            centers = rng.uniform(lo, hi, size=(n_piles, 2))
            which = rng.integers(0, n_piles, size=len(slots))
            xy = spread_xy(rng, centers[which], w.pile_radius_m, lo, hi)
        _drop(cell, cfg.world, rng, a, s, slots, xy, jitter_m=w.pile_radius_m / 2)
    return InitialScenes(**a, target=-np.ones(n, np.int32), scenario=-np.ones(n, np.int32))


def eval_scenes(
    cell: Cell,
    cfg: Config,
    rng: np.random.Generator,
    scenario: np.ndarray,
    target_xy_m: np.ndarray | None = None,
    n_piles: int | None = None,
) -> InitialScenes:
    """§7: one target and 5-15 distractors (``world.eval_distractors``) per scene.

    scenario (S,) ids into :data:`SCENARIOS`. NLOS scenes drop the target first at a pile center
    with large flat occluders straight above it; LOS pile scenes drop it last. ``target_xy_m``
    (S, 2) or (2,), optional: where the target (and its pile) goes. ``n_piles`` (≥ 1): every
    scene in this many piles, the target's first (the stress suite's crowded cell); None: each
    scenario type's own. Visibility is *checked* after settling (``nlos.target_visibility``),
    not assumed.
    """
    scenario = np.asarray(scenario, np.int32)
    n = scenario.shape[0]
    a = _scene_arrays(cell, cfg.world, rng, n)
    lo, hi = _inset_bounds(cfg.world)
    target = np.zeros(n, np.int32)
    d_lo, d_hi = cfg.world.eval_distractors
    by_type = [np.flatnonzero(cell.slot_type == t) for t in range(len(OBJECT_TYPES))]
    for s in range(n):
        sc = int(scenario[s])
        nlos = sc in NLOS_SCENARIOS
        pool = [
            t for t in (HIDEABLE_TYPES if nlos else range(len(OBJECT_TYPES))) if len(by_type[t])
        ] or [t for t in range(len(OBJECT_TYPES)) if len(by_type[t])]
        tgt = int(rng.choice(by_type[int(rng.choice(pool))]))
        rest = rng.permutation(np.setdiff1d(np.arange(cell.n_slots), [tgt]))
        k = min(int(rng.integers(d_lo, d_hi + 1)), cell.n_slots - 1)  # as many as the cell has
        occ = sorted(
            [i for i in rest if cell.slot_type[i] in OCCLUDER_TYPES],
            key=lambda i: OCCLUDER_TYPES.index(cell.slot_type[i]),
        )[: 2 if nlos else 0]
        others = [i for i in rest if i not in occ][: max(k - len(occ), 0)]
        t_xy = (
            rng.uniform(lo, hi)
            if target_xy_m is None
            else np.broadcast_to(np.asarray(target_xy_m, np.float64), (n, 2))[s]
        )
        n_p = {0: 0, 1: 1, 2: 1, 3: 2, 4: 2}[sc] if n_piles is None else int(n_piles)
        centers = np.concatenate([t_xy[None], rng.uniform(lo, hi, size=(max(n_p - 1, 0), 2))])
        sigma = cfg.world.pile_radius_m
        if n_p == 0:
            slots = np.array([tgt] + others)
            xy = np.concatenate([t_xy[None], rng.uniform(lo, hi, size=(len(others), 2))])
        else:
            if sc == 4 and n_p == 2:  # big + small pile; the target's pile is either, at random
                n_small = max(2, len(others) // 4)
                big_first = bool(rng.integers(0, 2))
                which = np.zeros(len(others), int)
                small = np.arange(len(others)) < n_small
                which[small if big_first else ~small] = 1
            else:
                which = rng.integers(0, n_p, size=len(others))
            o_xy = spread_xy(rng, centers[which], sigma, lo, hi)
            if nlos:  # the target lies flat under its occluders; the rest drop around them
                a["obj_pos"][s, tgt, :2] = np.clip(t_xy, lo, hi)
                _stack_flat(cell, cfg.world, rng, a, s, [tgt] + occ)
                slots, xy = np.array(others, int), o_xy
            else:
                slots = np.array(others + [tgt], int)
                xy = np.concatenate([o_xy, spread_xy(rng, t_xy[None], sigma / 2, lo, hi)])
        _drop(cell, cfg.world, rng, a, s, slots, xy, jitter_m=sigma / 2)
        target[s] = tgt
    return InitialScenes(**a, target=target, scenario=scenario)


def fix_tag_orientation(
    obj_quat: np.ndarray,
    tag_pos: np.ndarray,
    tag_axis: np.ndarray,
    tag_width: np.ndarray,
    angle_rad: float,
) -> tuple:
    """Turn a tag (in its object's frame) so its dipole lies horizontal at ``angle_rad`` from the
    world x axis (Table 1: 0-150°) for the object's current pose ``obj_quat`` (..., 4).

    The tag keeps its center; its width axis is re-orthogonalized against the new dipole.
    Returns (tag_pos, tag_axis, tag_width) in the body frame.
    """
    R = quat_to_mat(obj_quat)  # world from body
    d_world = np.array([np.cos(angle_rad), np.sin(angle_rad), 0.0])
    axis = np.einsum("...ji,j->...i", R, d_world)
    w = tag_width - np.sum(tag_width * axis, -1, keepdims=True) * axis
    bad = np.linalg.norm(w, axis=-1, keepdims=True) < 1e-6
    alt = np.cross(axis, np.array([0.0, 0.0, 1.0]))
    w = np.where(bad, alt, w)
    w = w / np.linalg.norm(w, axis=-1, keepdims=True)
    return tag_pos, axis.astype(np.float32), w.astype(np.float32)

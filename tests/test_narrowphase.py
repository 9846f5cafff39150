"""world/narrowphase.py: MJX's sphere- and capsule-versus-convex contacts against MuJoCo C's on
random overlapping poses of the library's meshes and a box (one MJX compile)."""

import mujoco
import numpy as np
import pytest

from rfusion_jax.world import narrowphase
from rfusion_jax.world.objects import MESHES

# (convex, core) pairs, each in its own corner of the world so that only its own geoms touch
PAIRS = [
    ("tape_roll", "sphere"),
    ("tape_roll", "capsule"),
    ("plastic_cup", "sphere"),
    ("plastic_cup", "capsule"),
    ("box", "sphere"),
    ("box", "capsule"),
]
CORE_SIZE = {"sphere": "0.02", "capsule": "0.012 0.04"}
N_POSES = 384


def _model() -> mujoco.MjModel:
    assets = "".join(
        f'<mesh name="{k}" vertex="{" ".join(f"{x:.6f}" for x in v.ravel())}"/>'
        for k, v in MESHES.items()
    )
    bodies = []
    for i, (convex, core) in enumerate(PAIRS):
        g = (
            '<geom type="box" size="0.05 0.03 0.02"/>'
            if convex == "box"
            else f'<geom type="mesh" mesh="{convex}"/>'
        )
        bodies.append(f'<body name="c{i}" pos="{i} 0 0"><freejoint/>{g}</body>')
        bodies.append(
            f'<body name="k{i}" pos="{i} 0 0"><freejoint/>'
            f'<geom type="{core}" size="{CORE_SIZE[core]}"/></body>'
        )
    xml = (
        f'<mujoco><asset>{assets}</asset><option gravity="0 0 0"/>'
        f"<worldbody>{''.join(bodies)}</worldbody></mujoco>"
    )
    return mujoco.MjModel.from_xml_string(xml)


def _quat(rng) -> np.ndarray:
    q = rng.normal(size=4)
    return q / np.linalg.norm(q)


def _pair_depths(m, contact_geom, contact_dist) -> np.ndarray:
    """(pairs,) deepest signed distance per pair (1.0: no contact)."""
    out = np.ones(len(PAIRS))
    for g, dist in zip(contact_geom, contact_dist, strict=True):
        i = int(m.geom_bodyid[g[0]] - 1) // 2
        out[i] = min(out[i], dist)
    return out


@pytest.fixture(scope="module")
def poses():
    """Random poses where each pair overlaps (by MuJoCo C) or nearly does, and C's depths."""
    m = _model()
    d = mujoco.MjData(m)
    rng = np.random.default_rng(0)
    qs, cs = [], []
    while len(qs) < N_POSES:
        q = np.zeros(m.nq)
        for i in range(len(PAIRS)):
            a, b = 14 * i, 14 * i + 7
            q[a : a + 3] = (i, 0, 0)
            q[a + 3 : a + 7] = _quat(rng)
            u = rng.normal(size=3)
            q[b : b + 3] = (i, 0, 0) + u / np.linalg.norm(u) * rng.uniform(0.02, 0.075)
            q[b + 3 : b + 7] = _quat(rng)
        d.qpos[:] = q
        mujoco.mj_forward(m, d)
        c = _pair_depths(m, d.contact.geom[: d.ncon], d.contact.dist[: d.ncon])
        qs.append(q)
        cs.append(c)
    return m, np.array(qs), np.array(cs)


def _mjx_depths(m, qpos: np.ndarray, mode: str) -> np.ndarray:
    import jax
    import jax.numpy as jnp
    from mujoco import mjx

    mx = mjx.put_model(m)
    narrowphase.install(mode)
    try:

        def fwd(q):
            c = mjx.forward(mx, mjx.make_data(mx).replace(qpos=q))._impl.contact
            return c.geom, c.dist

        geom, dist = (np.asarray(x) for x in jax.jit(jax.vmap(fwd))(jnp.asarray(qpos, jnp.float32)))
    finally:
        narrowphase.install("exact")  # the package default, for every later trace
    return np.stack([_pair_depths(m, g, dd) for g, dd in zip(geom, dist, strict=True)])


def test_exact_contacts_match_mujoco_c(poses):
    """Where C finds an overlap of 1-15 mm, the exact functions find it too, and within 0.5 mm
    (C's own capsule-mesh depth is off by more on ~1 % of poses: brute force on the segment
    agrees with ours there, hence the 3 % allowance). MJX's own functions, on the same poses,
    are never closer to C, and miss some of the sphere-tape roll overlaps outright."""
    m, q, c = poses
    exact = _mjx_depths(m, q, "exact")
    own = _mjx_depths(m, q, "mjx")
    worse = []
    for i, (convex, core) in enumerate(PAIRS):
        sel = (c[:, i] < -0.001) & (c[:, i] > -0.015)
        off_x = (np.abs(exact[sel, i] - c[sel, i]) > 5e-4).sum()
        off_m = (np.abs(own[sel, i] - c[sel, i]) > 5e-4).sum()
        assert off_x <= off_m, (convex, core, off_x, off_m)
        worse.append(off_m > off_x)
    # MJX 4.1: worse on every pair but sphere-box, and sphere-tape roll overlaps missed; if
    # this fails after an MJX upgrade, MJX's own functions may have been fixed: re-measure
    # before keeping world.mjx_convex_collision=exact as the default
    fixed = "MJX's own convex functions now match C: is world/narrowphase.py still needed?"
    assert sum(worse) >= 3, (fixed, worse)
    assert (own[:, 0][(c[:, 0] < -0.001)] >= 0).any(), fixed
    for i, (convex, core) in enumerate(PAIRS):
        sel = (c[:, i] < -0.001) & (c[:, i] > -0.015)
        assert sel.sum() >= 20, (convex, core, sel.sum())
        missed = (exact[sel, i] >= 0).mean()
        off = (np.abs(exact[sel, i] - c[sel, i]) > 5e-4).mean()
        assert missed == 0.0, f"{core} vs {convex}: exact misses {missed:.1%} of C's overlaps"
        assert off <= 0.03, f"{core} vs {convex}: {off:.1%} of depths off C's by > 0.5 mm"
        # no contact invented where C sees the shapes apart by more than 1 mm
        apart = c[:, i] > 0.001
        assert np.all(exact[apart, i] >= 0.0), (convex, core)


def test_install_switches_and_restores():
    from mujoco.mjx._src import collision_driver as cd
    from mujoco.mjx._src.types import GeomType

    key = (GeomType.SPHERE, GeomType.MESH)
    narrowphase.install("mjx")
    original = cd._COLLISION_FUNC[key]
    narrowphase.install("exact")
    assert cd._COLLISION_FUNC[key] is not original
    assert cd._COLLISION_FUNC[key].ncon == original.ncon
    narrowphase.install("mjx")
    assert cd._COLLISION_FUNC[key] is original
    narrowphase.install("exact")

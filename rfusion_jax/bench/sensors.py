"""``rfusion bench sensors``: depth-proxy images/s against vmapped ``mjx.ray``, same run.

One function per section (``bench_depth`` here; the RF model may add its own); ``main`` runs
them and writes ``bench/results/sensors-DEVICE.json`` with ``ratios.proxy_vs_mjx_ray`` at
4096 envs (the largest batch in ``--quick`` mode), per-batch figures and compile times.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from rfusion_jax import geometry as geo
from rfusion_jax.common import print_table, write_bench


def _scene_batch(cfg: Any, n_envs: int, n_distinct: int, seed: int = 0) -> tuple:
    """Model, geom_slot and stacked (B, ...) geom poses + camera poses over pile scenes."""
    from rfusion_jax.sensors import testmodel as tm

    m, slot = tm.pile_model(cfg.world.n_slots, seed=seed)
    rng = np.random.default_rng(seed)
    xs, ms = [], []
    for _ in range(n_distinct):
        _, xpos, xmat, _ = tm.scene_arrays(m, tm.random_qpos(m, rng))
        xs.append(xpos)
        ms.append(xmat)
    pick = rng.integers(0, n_distinct, n_envs)
    xpos = np.stack(xs)[pick].astype(np.float32)
    xmat = np.stack(ms)[pick].astype(np.float32)
    lo, hi = cfg.tool.height_range_m
    tool = np.stack(
        [
            0.55 + rng.normal(scale=0.08, size=n_envs),
            rng.normal(scale=0.08, size=n_envs),
            rng.uniform(lo, hi, n_envs),
        ],
        -1,
    )
    yaw = rng.uniform(-np.pi, np.pi, n_envs)
    cam_pos, cam_rot = geo.camera_pose(tool, yaw, cfg.tool)
    return m, slot, xpos, xmat, cam_pos.astype(np.float32), cam_rot.astype(np.float32)


def proxy_renderer(cfg: Any, mj_model: Any, geom_slot: Any) -> Any:
    """jit(vmap) proxy: (xpos, xmat, cam_pos, cam_rot) batched → (depth, seg) (B, H, W)."""
    import jax
    import jax.numpy as jnp

    from rfusion_jax.sensors.raycast import geoms_from_model, render_depth

    geoms = geoms_from_model(mj_model, geom_slot)
    rays = jnp.asarray(geo.pixel_rays_of(cfg.camera, normalize=True))
    size = jnp.asarray(mj_model.geom_size, jnp.float32)
    active = jnp.ones(mj_model.ngeom, bool)
    c = cfg.camera

    def one(xpos, xmat, cam_pos, cam_rot):
        return render_depth(
            geoms, xpos, xmat, size, active, cam_pos, cam_rot, rays, c.min_range_m, c.max_range_m
        )

    return jax.jit(jax.vmap(one))


def mjx_ray_renderer(cfg: Any, mj_model: Any) -> Any:
    """The baseline: ``mjx.ray`` vmapped over pixels and envs, same inputs and outputs."""
    import jax
    import jax.numpy as jnp
    from mujoco import mjx

    mx = mjx.put_model(mj_model)
    d0 = mjx.make_data(mx)
    rays = jnp.asarray(geo.pixel_rays_of(cfg.camera, normalize=True)).reshape(-1, 3)
    H, W = cfg.camera.height, cfg.camera.width
    c = cfg.camera

    def one(xpos, xmat, cam_pos, cam_rot):
        d = d0.replace(geom_xpos=xpos, geom_xmat=xmat)
        vec = rays @ cam_rot.T
        dist, gid = jax.vmap(lambda v: mjx.ray(mx, d, cam_pos, v))(vec)
        z = dist * rays[:, 2]
        ok = (dist >= 0) & (z >= c.min_range_m) & (z <= c.max_range_m)
        return jnp.where(ok, z, 0.0).reshape(H, W), jnp.where(ok, gid, -1).reshape(H, W)

    return jax.jit(jax.vmap(one))


def _time(fn: Any, args: tuple, reps: int) -> tuple:
    """(compile+first-run seconds, seconds per call over ``reps`` calls)."""
    import jax

    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    for _ in range(reps):
        out = fn(*args)
    jax.block_until_ready(out)
    return first, (time.perf_counter() - t0) / reps


def bench_depth(cfg: Any, quick: bool) -> tuple:
    """Figures and ratios of the depth proxy vs vmapped mjx.ray."""
    import jax.numpy as jnp

    batches = (8, 32) if quick else (1024, 4096)
    reps = 2 if quick else 10
    m, slot, xpos, xmat, cp, cr = _scene_batch(cfg, max(batches), 16 if quick else 256)
    renderers = {"proxy": proxy_renderer(cfg, m, slot), "mjx_ray": mjx_ray_renderer(cfg, m)}
    fig: dict = {}
    for b in batches:
        args = tuple(jnp.asarray(a[:b]) for a in (xpos, xmat, cp, cr))
        outs = {}
        for name, fn in renderers.items():
            first, dt = _time(fn, args, reps)
            fig[f"{name}_images_per_s_b{b}"] = b / dt
            fig[f"{name}_compile_s_b{b}"] = first - dt
            outs[name] = fn(*args)
        dp, dm = np.asarray(outs["proxy"][0]), np.asarray(outs["mjx_ray"][0])
        fig[f"agree_1mm_frac_b{b}"] = float(np.mean(np.abs(dp - dm) <= 1e-3))
    big = max(batches)
    ratios = {
        "proxy_vs_mjx_ray": fig[f"proxy_images_per_s_b{big}"] / fig[f"mjx_ray_images_per_s_b{big}"]
    }
    counts = dict(
        zip(
            ("plane", "sphere", "capsule", "ellipsoid", "box", "mesh"),
            _counts(m, slot),
            strict=True,
        )
    )
    conf = {
        "width": cfg.camera.width,
        "height": cfg.camera.height,
        "n_objects": cfg.world.n_slots,
        "geoms": counts,
        "batches": list(batches),
        "reps": reps,
        "dtype": "float32",
        "scenes": "sensors.testmodel.pile_model",
    }
    return fig, ratios, conf


def _counts(m: Any, slot: Any) -> tuple:
    from rfusion_jax.sensors.raycast import geoms_from_model

    return geoms_from_model(m, slot).counts


def main(cfg: Any, args: Any) -> int:
    quick = bool(getattr(args, "quick", False))
    fig, ratios, conf = bench_depth(cfg, quick)
    rows = [(k, f"{v:,.4g}") for k, v in {**fig, **ratios}.items()]
    print_table("sensors: depth proxy vs mjx.ray" + (" (quick)" if quick else ""), rows)
    path = write_bench(
        "sensors",
        fig,
        ratios,
        {"depth": conf, "quick": quick},
        out_dir=getattr(args, "out", "bench/results"),
    )
    print(f"wrote {path}")
    return 0

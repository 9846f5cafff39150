"""``rfusion bench env``: full retrieval-env throughput against the CPU reference, same run.

A full env step = a Q-network-sized MLP forward (obs → train.hidden → 75 Q-values, greedy
action) + ``step`` (move, orientation module, RF, depth, fusion, k-means, localization,
features, stop rule) + auto-reset of finished envs (``BatchedAutoReset``, what the trainer
runs), ``lax.scan``-ned and jitted, at 1024, 4096, 16384 and 65536 envs (an out-of-memory size
is recorded and skipped). Compile time is reported apart. The CPU reference
(``env.cpu_reference``: ``mj_multiRay`` + NumPy fusion over all host threads, random actions,
resets included) runs on the same host in the same run: ``ratios.vs_cpu_reference``.

Per-stage cost at one batch (jit(vmap) of each stage on states of a rollout): RF with the
orientation module, render, fuse (carve + rings), cluster (k-means), locate (+ features and
stop rule); and the cost per fused vantage point per env. Writes
``bench/results/env-DEVICE.json``.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from rfusion_jax.common import artifact_meta, device_name, print_table, write_bench

BATCHES = (1024, 4096, 16384, 65536)
QUICK_BATCHES = (64,)


def bench_bank(cfg: Any, n: int, quick: bool) -> Any:
    """A small training bank for the benchmark (cached under runs/bench_env/)."""
    from rfusion_jax.world.bank import BankError, build_bank, load_bank, save_bank

    tag = f"bank_{cfg.world.n_slots}slots_{n}"
    path = Path("runs/bench_env") / tag
    try:
        bank, _ = load_bank(path, cfg)
        if bank.n_scenes >= n:
            return bank
    except BankError:
        pass
    bank = build_bank(cfg, n, seed=0, progress=not quick)
    save_bank(path, bank, cfg)
    return bank


def _mlp_params(key: Any, sizes: list[int]) -> list:
    import jax

    out = []
    for a, b in zip(sizes[:-1], sizes[1:], strict=True):
        key, k = jax.random.split(key)
        out.append((jax.random.normal(k, (a, b)) / np.sqrt(a), jax.numpy.zeros((b,))))
    return out


def _q(params: list, x: Any) -> Any:
    import jax

    for i, (w, b) in enumerate(params):
        x = x @ w + b
        if i < len(params) - 1:
            x = jax.nn.relu(x)
    return x


def time_rollout(env: Any, params: list, n_envs: int, n_steps: int, reset_frac: float) -> dict:
    """Compile and time a scan of ``n_steps`` full env steps at ``n_envs`` envs."""
    import jax
    import jax.numpy as jnp

    from rfusion_jax.env.wrappers import BatchedAutoReset

    auto = BatchedAutoReset(env, reset_frac=reset_frac)

    def run(state):
        def body(s, _):
            a = jnp.argmax(_q(params, s.obs), axis=-1).astype(jnp.int32)
            s = auto.step(s, a)
            return s, jnp.sum(s.done)

        return jax.lax.scan(body, state, None, length=n_steps)

    t0 = time.perf_counter()
    state = jax.jit(auto.reset)(jax.random.split(jax.random.PRNGKey(0), n_envs))
    jax.block_until_ready(state)
    reset_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    fn = jax.jit(run).lower(state).compile()
    compile_s = time.perf_counter() - t0
    state, _ = fn(state)  # warm-up
    jax.block_until_ready(state)
    t0 = time.perf_counter()
    state, dones = fn(state)
    jax.block_until_ready(state)
    wall = time.perf_counter() - t0
    return {
        "steps_per_s": n_envs * n_steps / wall,
        "wall_s": wall,
        "compile_s": compile_s,
        "first_reset_s": reset_s,
        "episodes_per_step": float(np.mean(dones)) / n_envs,
    }


def stage_costs(env: Any, n_envs: int, reps: int = 3) -> dict:
    """Seconds per call of each stage, jit(vmap) over ``n_envs`` envs (states mid-episode)."""
    import jax
    import jax.numpy as jnp

    from rfusion_jax import fusion
    from rfusion_jax.env.core import sense_rf
    from rfusion_jax.env.retrieval import visit_draws
    from rfusion_jax.geometry import camera_pose

    cfg = env.cfg
    keys = jax.random.split(jax.random.PRNGKey(1), n_envs)
    s = jax.jit(jax.vmap(env.reset))(keys)
    s = jax.jit(jax.vmap(env.step))(s, jnp.full((n_envs,), 12, jnp.int32))
    d = s.data
    draws = jax.vmap(lambda k: visit_draws(cfg, k))(keys)
    rf_d, km = draws[1], draws[2]

    def cam(p, y):
        return camera_pose(p, y, cfg.tool, jnp)

    stages = {
        "rf": (
            lambda sc, p, y, dr: sense_rf(cfg, sc, p, y, dr, jnp),
            (d.scene, d.tool_pos_m, d.tool_yaw_rad, rf_d),
        ),
        "render": (
            lambda k, sc, p, y: env.render(k, sc, p, y),
            (keys, d.scene, d.tool_pos_m, d.tool_yaw_rad),
        ),
    }
    depth = jax.jit(jax.vmap(stages["render"][0]))(*stages["render"][1])
    i = jnp.zeros((n_envs,), jnp.int32)
    tx, rx, rng = d.hist_tx_m[:, 0], d.hist_rx_m[:, 0], d.hist_range_m[:, 0]
    stages["fuse"] = (
        lambda fs, dep, p, y, a, b, r, v: fusion.fuse(fs, dep, *cam(p, y), a, b, r, v, cfg),
        (d.fusion, depth, d.tool_pos_m, d.tool_yaw_rad, tx, rx, rng, d.hist_valid[:, 0]),
    )
    stages["cluster"] = (lambda fs, k: fusion.cluster_candidates(fs, cfg, k), (d.fusion, km))
    cl = jax.jit(jax.vmap(stages["cluster"][0]))(*stages["cluster"][1])

    def locate(a, b, r, v, fs, c, pm, po, tool, yaw, n):
        est = fusion.locate_fused(a, b, r, v, fs, c, cfg, pm, po)
        obs = fusion.encode_features(fs, c, est, tool, yaw, (a + b) / 2, r, v, r[0], v[0], n, cfg)
        hist = jnp.broadcast_to(est.pos_m, a.shape)
        return obs, fusion.stop_rule(hist, v, n, n, cfg)

    stages["locate"] = (
        locate,
        (
            d.hist_tx_m,
            d.hist_rx_m,
            d.hist_range_m,
            d.hist_valid,
            d.fusion,
            cl,
            d.estimate_m,
            d.estimate_ok,
            d.tool_pos_m,
            d.tool_yaw_rad,
            d.n_distinct + i,
        ),
    )
    out = {}
    for name, (f, args) in stages.items():
        fn = jax.jit(jax.vmap(f)).lower(*args).compile()
        jax.block_until_ready(fn(*args))
        t0 = time.perf_counter()
        for _ in range(reps):
            r = fn(*args)
        jax.block_until_ready(r)
        out[name] = (time.perf_counter() - t0) / reps
    return out


def _is_oom(e: Exception) -> bool:
    text = str(e).lower()
    return "resource_exhausted" in text or "out of memory" in text or "oom" in text


def main(cfg: Any, args: Any) -> int:
    import jax

    from rfusion_jax.common import enable_compilation_cache
    from rfusion_jax.env import make_env
    from rfusion_jax.env.cpu_reference import CpuReferenceEnv

    enable_compilation_cache()
    quick = bool(getattr(args, "quick", False))
    if quick:  # a CPU smoke run: tiny world and image, coarse grid
        from rfusion_jax.config import load_config, to_dict

        cfg = load_config(
            data=to_dict(cfg),
            overrides=[
                "world.n_slots=10",
                "world.n_objects=10",
                "world.eval_distractors=[4, 8]",
                "world.settle_steps=200",
                "world.backend=mujoco_c",
                "camera.width=32",
                "camera.height=20",
                "fusion.voxel_m=0.05",
            ],
        )
    batches = QUICK_BATCHES if quick else BATCHES
    n_steps = 3 if quick else 16
    stage_batch = 64 if quick else 4096
    bank = bench_bank(cfg, 8 if quick else 64, quick)
    env = make_env(cfg, bank)
    hidden = [int(h) for h in cfg.train.hidden]
    params = _mlp_params(jax.random.PRNGKey(0), [env.obs_size, *hidden, env.num_actions])
    # ≈ 10-30% of episodes end per step (2-12 steps each): one 25% chunk resets them
    reset_frac = 0.25
    figures: dict = {}
    runs: dict = {}
    best = 0.0
    for b in batches:
        try:
            r = time_rollout(env, params, b, n_steps, reset_frac)
        except Exception as e:  # noqa: BLE001 - OOM surfaces as several XLA error types
            if not _is_oom(e):
                raise
            runs[str(b)] = {"oom": True, "error": str(e).splitlines()[0][:200]}
            print(f"env bench: {b} envs ran out of memory; skipped")
            continue
        runs[str(b)] = r
        figures[f"env_steps_per_s_b{b}"] = r["steps_per_s"]
        figures[f"compile_s_b{b}"] = r["compile_s"]
        best = max(best, r["steps_per_s"])
    figures["env_steps_per_s"] = best
    stages = stage_costs(env, stage_batch)
    for k, v in stages.items():
        figures[f"stage_{k}_us_per_env"] = 1e6 * v / stage_batch
    b_best = max((int(k) for k, v in runs.items() if "steps_per_s" in v), default=0)
    if b_best:
        figures["us_per_fused_vantage_point_per_env"] = 1e6 / runs[str(b_best)]["steps_per_s"]
    ref = CpuReferenceEnv(cfg, bank, env.cell)
    n_ref_envs = 2 * ref.n_threads if quick else 4 * ref.n_threads
    cpu = ref.steps_per_s(n_ref_envs, 3 if quick else 12)
    figures["cpu_reference_steps_per_s"] = cpu["steps_per_s"]
    figures["cpu_reference_threads"] = cpu["threads"]
    ratios = {"vs_cpu_reference": best / max(cpu["steps_per_s"], 1e-9)}
    config = {
        "batches": list(batches),
        "n_steps": n_steps,
        "stage_batch": stage_batch,
        "quick": quick,
        "n_scenes": bank.n_scenes,
        "n_slots": cfg.world.n_slots,
        "image": [cfg.camera.width, cfg.camera.height],
        "voxel_m": cfg.fusion.voxel_m,
        "hidden": hidden,
        "reset_frac": reset_frac,
        "cpu_reference_envs": n_ref_envs,
        "meta": artifact_meta(cfg)["commit"],
    }
    path = write_bench(
        "env",
        figures,
        ratios,
        config,
        out_dir=args.out,
        extra={"runs": runs, "stages_s": stages, "device": device_name()},
    )
    rows = [(k, v) for k, v in figures.items()] + [(k, v) for k, v in ratios.items()]
    print_table(f"env bench ({device_name()})", rows)
    print(f"wrote {path}")
    return 0

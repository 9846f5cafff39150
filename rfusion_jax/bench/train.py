"""``rfusion bench train``: wall time to a policy that meets the learning target, and seeds scaling.

Quality target (issue 42's, on the run's held-out episodes): the greedy policy's median travel
≤ ``TRAVEL_RATIO`` × the 9-point array baseline's (same scenes, same run), the p90 of the
closest-point error ≤ ``P90_CM`` cm on every axis and its median ≤ ``ERROR_CM`` cm. The clock
starts before the first compile and stops when an evaluation after a chunk meets the target, so
``wall_s_to_target`` includes compilation and the evaluations; building/loading the pile banks
is reported apart.

Then ``ratios.sixteen_seeds_vs_one_wall``: wall time of the same chunks for 16 vmapped seeds ÷
one seed, measured back to back after both are compiled.

Figures: ``wall_s_to_target`` (-1 when the target was not reached within the run's steps),
``travel_ratio_vs_array``, ``median_error_cm``, ``p90_{x,y,z}_cm`` (of the last evaluated
policy), and the rest named below. Without ``--config`` the bench uses the recipe,
``configs/train/rfusion.yaml``, on an accelerator and ``configs/train/default.yaml`` on a CPU.
The training part stops at ``train.max_wall_s``, at most 0.6 × ``RFUSION_BENCH_BUDGET_S`` (540 s
by default: the recipe's 9 minutes, the seeds comparison included). ``--quick``: small sizes
for a CPU smoke run (the target is not expected).
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from rfusion_jax.agents import dqn
from rfusion_jax.agents.evaluate import greedy_policy, make_rollout, max_episode_steps, summarize
from rfusion_jax.agents.learners import make_trainer
from rfusion_jax.common import device_slug, enable_compilation_cache, print_table, write_bench
from rfusion_jax.config import Config, load_config
from rfusion_jax.eval.baselines import N_ARRAY_POINTS, array_target
from rfusion_jax.policy_file import export_policy
from rfusion_jax.training.envs import build_envs

TRAVEL_RATIO = 0.48
P90_CM = 2.6
ERROR_CM = 0.9
QUICK = [
    "train.n_envs=8",
    "train.total_steps=64",
    "train.chunk_steps=32",
    "train.buffer_size=256",
    "train.min_buffer=32",
    "train.batch_size=32",
    "train.hidden=[64,64]",
    "train.eval_episodes=16",
    "train.n_devices=1",
    "world.n_scenes=8",
    "train.eval_scenes=5",
    "train.out_dir=runs/bench-train-quick",
]


def array_rollout(cfg: Config, env: Any, n_episodes: int) -> Any:
    """Jitted ``rollout(None, key) -> metrics`` of the 9-point array baseline (§9.2a).

    The k-th point is ``eval.baselines.array_target`` (serpentine order nearest the initial
    pose, clipped above the pile); the env's absolute-pose step visits it with the stop rule
    off and ends the episode on the last point. Same key → same scenes as the policy's
    evaluation.
    """

    def policy(params: Any, states: Any, key: jax.Array) -> tuple:
        d = states.data
        k = d.n_vantage - 1  # the reset measured vantage point 1 at the initial pose
        target = array_target(cfg, d.init_pos_m, k, d.scene.pile_top_m, jnp)
        return target, k >= N_ARRAY_POINTS - 1

    def step(state: Any, act: tuple) -> Any:
        return env.step_to(state, act[0], allow_stop=False, force_stop=act[1])

    return make_rollout(env, policy, n_episodes, N_ARRAY_POINTS, step=step)


def array_reference(cfg: Config, eval_env: Any, n_episodes: int, key: jax.Array) -> dict:
    """The 9-point array baseline on ``n_episodes`` held-out episodes: summary dict."""
    return summarize(array_rollout(cfg, eval_env, n_episodes)(None, key))


def held_out_figures(metrics: dict, array_travel_m: float) -> dict:
    """Travel ratio, median error, p90 per axis and worst, success over finished episodes."""
    m = {k: np.asarray(v) for k, v in jax.device_get(metrics).items()}
    fin = m["finished"] > 0.5
    if not fin.any():
        return {"finished_frac": 0.0}
    p90 = {ax: 100.0 * float(np.percentile(m[f"error_{ax}_m"][fin], 90)) for ax in "xyz"}
    return {
        "travel_ratio": float(np.median(m["travel_m"][fin])) / max(array_travel_m, 1e-9),
        "median_error_cm": 100.0 * float(np.median(m["error_m"][fin])),
        "p90_cm": p90,
        "p90_worst_cm": max(p90.values()),
        "success": float(np.mean(m["success"][fin])),
        "vantage_points_mean": float(np.mean(m["vantage_points"][fin])),
        "finished_frac": float(np.mean(fin)),
    }


def meets_target(fig: dict) -> bool:
    """Does a policy's :func:`held_out_figures` meet the module's target?"""
    if fig.get("finished_frac", 0.0) <= 0.0:
        return False
    return (
        fig["travel_ratio"] <= TRAVEL_RATIO
        and fig["p90_worst_cm"] <= P90_CM
        and fig["median_error_cm"] <= ERROR_CM
    )


def _seeds_wall(cfg: Config, env: Any, n_chunks: int, tr1: dqn.Trainer | None = None) -> dict:
    """Wall time of ``n_chunks`` chunks with 1 and with 16 vmapped seeds (compiled first).

    ``tr1``: an already compiled one-seed trainer of the same config to reuse.
    """
    out = {}
    for n in (1, 16):
        tr = tr1 if (n == 1 and tr1 is not None) else make_trainer(cfg, env, n_agents=n)
        state = tr.init(dqn.agent_keys(cfg.train.seed, n), tr.default_hparams())
        t0 = time.perf_counter()
        state, m = tr.run_chunk(state)
        jax.block_until_ready(m)
        out[f"compile_and_first_chunk_s_{n}"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        for _ in range(n_chunks):
            state, m = tr.run_chunk(state)
        jax.block_until_ready((state, m))
        out[f"wall_s_{n}_seeds"] = time.perf_counter() - t0
        del state
    return out


def bench_config(cfg: Config, args: argparse.Namespace) -> Config:
    """Without ``--config``: the recipe ``configs/train/rfusion.yaml`` on an accelerator, else
    the laptop ``configs/train/default.yaml``, with the command line's overrides on top."""
    if getattr(args, "config", None):
        return cfg
    name = "default.yaml" if jax.default_backend() == "cpu" else "rfusion.yaml"
    path = Path(__file__).resolve().parents[2] / "configs" / "train" / name
    if not path.exists():  # installed without the configs folder: the given config
        return cfg
    return load_config(path, list(getattr(args, "overrides", []) or []))


def main(cfg: Config, args: argparse.Namespace) -> int:
    enable_compilation_cache()
    quick = bool(getattr(args, "quick", False))
    cfg = bench_config(cfg, args)
    if quick:
        cfg = load_config(data=cfg.to_dict(), overrides=QUICK)
    budget_s = float(os.environ.get("RFUSION_BENCH_BUDGET_S", "540"))
    cap = 0.6 * budget_s  # leave time for the seeds comparison
    if not quick and not 0 < cfg.train.max_wall_s <= cap:
        cfg = load_config(data=cfg.to_dict(), overrides=[f"train.max_wall_s={cap:g}"])
    tc = cfg.train
    t0 = time.perf_counter()
    env, eval_env = build_envs(cfg, tc.out_dir)
    bank_s = time.perf_counter() - t0
    n_eval = tc.eval_episodes if quick else max(1000, tc.eval_episodes)
    key_eval = jax.random.PRNGKey(cfg.eval.seed)
    t0 = time.perf_counter()
    array = array_reference(cfg, eval_env, n_eval, key_eval)
    array_m = float(array["travel_m_median"])
    array_s = time.perf_counter() - t0

    t_start = time.perf_counter()
    tr = make_trainer(cfg, env, n_agents=1)
    state = tr.init(dqn.agent_keys(tc.seed, 1), tr.default_hparams())
    roll = make_rollout(
        eval_env, greedy_policy(tr.q_values), n_eval, max_episode_steps(eval_env, cfg.env)
    )
    # evaluations bound the time-to-target's resolution: an accelerator evaluates 1000 episodes
    # in about a second, a CPU in about half a minute
    eval_every = max(1, tr.sizes.n_chunks // (8 if jax.default_backend() == "cpu" else 32))
    reached, wall_to_target, steps_to_target, ev, train_s = False, -1.0, -1, None, 0.0
    first_chunk_s = 0.0
    history = []
    for c in range(tr.sizes.n_chunks):
        tc0 = time.perf_counter()
        state, m = tr.run_chunk(state)
        jax.block_until_ready(m)
        if c == 0:
            first_chunk_s = time.perf_counter() - tc0  # compile + one chunk
        else:
            train_s += time.perf_counter() - tc0
        out_of_time = 0 < tc.max_wall_s <= time.perf_counter() - t_start
        if (c + 1) % eval_every and c + 1 != tr.sizes.n_chunks and not out_of_time:
            continue
        params = jax.tree.map(lambda x: x[0], state.params)
        ev = held_out_figures(roll(params, key_eval), array_m)
        steps = (c + 1) * tr.sizes.env_steps_per_chunk
        history.append({"env_steps": steps, "wall_s": time.perf_counter() - t_start, **ev})
        if meets_target(ev):
            reached, wall_to_target, steps_to_target = True, time.perf_counter() - t_start, steps
            break
        if out_of_time:
            break  # train.max_wall_s: report the last evaluated policy
    # the evaluated policy, for the evaluation suite (`rfusion eval eval.policy=...`)
    params = jax.tree.map(lambda x: x[0], state.params)
    policy_path = Path(args.out) / f"train-policy-{device_slug()}.npz"
    export_policy(policy_path, params, cfg, env, obs_mask=tr.obs_mask)
    print(f"bench train: policy -> {policy_path}", flush=True)
    seeds = _seeds_wall(cfg, env, n_chunks=1, tr1=tr)
    figures = {
        "wall_s_to_target": wall_to_target,
        "target_reached": float(reached),
        "env_steps_to_target": float(steps_to_target),
        "travel_ratio_vs_array": ev.get("travel_ratio", -1.0),
        "median_error_cm": ev.get("median_error_cm", -1.0),
        **{f"p90_{ax}_cm": ev.get("p90_cm", {}).get(ax, -1.0) for ax in "xyz"},
        "policy_success_mean": ev.get("success", -1.0),
        "array_travel_m_median": array_m,
        "array_error_cm_median": 100.0 * array["error_m_median"],
        "train_env_steps_per_s": (
            (c * tr.sizes.env_steps_per_chunk) / train_s if c > 0 else -1.0
        ),  # after the first chunk (compile excluded)
        "compile_and_first_chunk_s": first_chunk_s,
        "bank_s": bank_s,
        "array_eval_s": array_s,
        "eval_episodes": float(n_eval),
        **seeds,
    }
    ratios = {"sixteen_seeds_vs_one_wall": seeds["wall_s_16_seeds"] / seeds["wall_s_1_seeds"]}
    path = write_bench(
        "train",
        figures,
        ratios,
        config=cfg.to_dict(),
        out_dir=args.out,
        extra={
            "quick": quick,
            "history": history,
            "target": {
                "travel_ratio_max": TRAVEL_RATIO,
                "p90_cm_max_every_axis": P90_CM,
                "median_error_cm_max": ERROR_CM,
            },
        },
    )
    print_table(
        "bench train",
        [(k, float(v)) for k, v in {**figures, **ratios}.items()] + [("json", str(path))],
    )
    return 0

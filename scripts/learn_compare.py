"""Which learner earns its samples? The DQN of gpu.yaml beside PQN variants, on one device.

    python scripts/learn_compare.py --out DIR [--steps N] [--variants dqn,pqn,recipe]
        [--eval-episodes 1024] [--points 8] [--deadline-s 510] [--quick] [--export] [key=value ...]

Each variant trains from random initialization for ``--steps`` env steps per agent (agents of
one variant that differ only in per-agent hyperparameters, e.g. PQN's λ, train as one vmapped
program); at ``--points`` env-step counts spaced evenly on a log scale its greedy policy runs
the same held-out episodes (``train.eval_scenes`` §7 scenes, key ``eval.seed``) as the 9-point
array baseline (``rfusion bench train``'s ``array_reference``). Figures per point: the travel
ratio (median travel ÷ the array's), the median closest-point error, p90 of each axis's error
and the worst axis, the success rate. Banks are built once and shared by every variant.

Writes ``DIR/learn_compare-DEVICE.json`` (device, commit, date, versions; each variant's
overrides, curve, throughput and compile time) after every variant, so a call cut short keeps
what it finished, and prints a table last. ``--deadline-s``: a variant still training then
is evaluated where it stands and the ones after it are skipped. ``--quick``: tiny sizes for a
CPU smoke run. Trailing ``key=value`` overrides apply to every variant (on a GPU:
``world.backend=mujoco_c``). With a planner-teacher variant the XLA autotuner is turned off
(it does not finish compiling the planner in 140 s on an H100; docs/benchmarks.md).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]

#: configs/train/rfusion.yaml without its planner teacher and its valid/DOP maps: plain PQN
PLAIN = [
    "train.teacher_frac=0",
    "train.teacher_margin_w=0",
    "env.valid_features=false",
    "env.dop_features=false",
]
#: the recipe's valid and DOP maps (layout 7) without its teacher
DOP = ["train.teacher_frac=0", "train.teacher_margin_w=0"]
#: name -> (config file, overrides, {agent name: per-agent hyperparameters})
VARIANTS = {
    "dqn": ("configs/train/gpu.yaml", [], {"dqn": {}}),
    "pqn": (
        "configs/train/rfusion.yaml",
        PLAIN,
        {"pqn-l0.65": {"lam": 0.65}, "pqn-l0.9": {"lam": 0.9}},
    ),
    # the recipe itself: PQN with the valid and DOP maps and the pvalid planner's margin
    "recipe": ("configs/train/rfusion.yaml", [], {"recipe": {}}),
    # the planner's margin on and off in one program (train.teacher_margin_w is per-agent data)
    "pqn-margin": (
        "configs/train/rfusion.yaml",
        [],
        {"dop-margin1": {"margin_w": 1.0}, "dop-margin0": {"margin_w": 0.0}},
    ),
    # the planner as a bootstrap, 2 x 2 in one program: its margin loss kept or faded out over
    # the first half (per-agent data), under the paper's discount and under none (measured on
    # one H200 at 5dde0a5, docs/training.md)
    "pqn-teacher-fade": (
        "configs/train/rfusion.yaml",
        [],
        {
            "dop-margin-g0.9": {"gamma": 0.9},
            "dop-fade-g0.9": {"gamma": 0.9, "margin_decay": 0.5},
            "dop-margin-g1": {"gamma": 1.0},
            "dop-fade-g1": {"gamma": 1.0, "margin_decay": 0.5},
        },
    ),
    # the fade buys accuracy and loses travel: the learner's own cost per metre (β, training
    # only: train.travel_cost) sets where RL alone puts that trade once the margin is gone
    "recipe-fade-beta": (
        "configs/train/rfusion.yaml",
        [],
        {
            "kept-b1": {},
            "fade-b1": {"margin_decay": 0.5},
            "fade-b2": {"margin_decay": 0.5, "beta": 2.0},
            "fade-b3": {"margin_decay": 0.5, "beta": 3.0},
        },
    ),
    # the planner's own quantities as inputs (layout 7), no teacher
    "pqn-dop": ("configs/train/rfusion.yaml", DOP, {"pqn-l0.9-dop": {}}),
    # the discount: the §4.2 reward comes once, at the end, so γ < 1 charges every extra
    # vantage point γ^k of the whole reward: with γ 0.9 a step costs as much as ~0.3 m of travel
    "pqn-gamma": (
        "configs/train/rfusion.yaml",
        DOP,
        {
            "pqn-dop-g0.9": {"gamma": 0.9},
            "pqn-dop-g0.97": {"gamma": 0.97},
            "pqn-dop-g0.99": {"gamma": 0.99},
            "pqn-dop-g1": {"gamma": 1.0},
        },
    ),
    "pqn-gamma2": (
        "configs/train/rfusion.yaml",
        DOP,
        {"pqn-dop-g0.9": {"gamma": 0.9}, "pqn-dop-g1": {"gamma": 1.0}},
    ),
    "dqn-dop": (
        "configs/train/gpu.yaml",
        ["env.valid_features=true", "env.dop_features=true"],
        {"dqn-dop": {}},
    ),
}
DEFAULT = "dqn,pqn,recipe"
COMMON = ["train.chunk_steps=262144", "train.max_wall_s=0", "train.checkpoint_every=1000000"]
QUICK = [
    "world.n_slots=10",
    "world.n_objects=10",
    "world.settle_steps=1000",
    "world.settle_check_every=50",
    "world.batch_size=16",
    "world.backend=mujoco_c",
    "world.n_scenes=8",
    "train.eval_scenes=5",
    "train.n_envs=8",
    "train.chunk_steps=64",
    "train.rollout_steps=4",
    "train.batch_size=16",
    "train.buffer_size=256",
    "train.min_buffer=32",
    "train.hidden=[32,32]",
    "train.n_devices=1",
]


def uses_teacher(name: str) -> bool:
    """Does variant ``name`` run the planner teacher (configs/train/rfusion.yaml keeps it)?"""
    path, extra, _ = VARIANTS[name]
    return path.endswith("rfusion.yaml") and "train.teacher_margin_w=0" not in extra


def parse_args(argv: list[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", required=True, help="folder for the JSON, the banks and run folders")
    p.add_argument("--steps", type=int, default=8388608, help="env steps per agent")
    p.add_argument("--variants", default=DEFAULT, help=f"comma list of {sorted(VARIANTS)}")
    p.add_argument("--eval-episodes", type=int, default=1024)
    p.add_argument("--points", type=int, default=8, help="evaluations per variant (log-spaced)")
    p.add_argument("--deadline-s", type=float, default=510.0, help="stop training after this")
    p.add_argument("--quick", action="store_true", help="tiny sizes (CPU smoke run)")
    p.add_argument("--export", action="store_true", help="write each agent's final policy")
    p.add_argument("overrides", nargs="*", help="dotted overrides for every variant")
    a = p.parse_args(argv)
    a.variants = [v.strip() for v in a.variants.split(",") if v.strip()]
    bad = [v for v in a.variants if v not in VARIANTS]
    if bad:
        p.error(f"unknown variants {bad}; choose from {sorted(VARIANTS)}")
    if a.quick:
        a.steps, a.eval_episodes = min(a.steps, 256), min(a.eval_episodes, 16)
    return a


def eval_chunks(n_chunks: int, points: int) -> set[int]:
    """Chunk indices after which to evaluate: ``points`` log-spaced, the last chunk among them."""
    marks = np.unique(np.round(np.geomspace(1, n_chunks, max(1, points))).astype(int))
    return {int(c) - 1 for c in marks} | {n_chunks - 1}


def main(argv: list[str]) -> int:
    args = parse_args(argv)
    teacher = any(uses_teacher(v) for v in args.variants)
    if teacher and "xla_gpu_autotune_level" not in os.environ.get("XLA_FLAGS", ""):
        os.environ["XLA_FLAGS"] = os.environ.get("XLA_FLAGS", "") + " --xla_gpu_autotune_level=0"
    # imported here, after XLA_FLAGS is set: JAX reads it once, when it starts
    import jax

    from rfusion_jax.agents.dqn import agent_keys, summarize_chunk
    from rfusion_jax.agents.evaluate import greedy_policy, make_rollout, max_episode_steps
    from rfusion_jax.agents.learners import make_trainer
    from rfusion_jax.bench.train import array_rollout, held_out_figures
    from rfusion_jax.common import enable_compilation_cache, write_bench
    from rfusion_jax.config import load_config
    from rfusion_jax.policy_file import export_policy
    from rfusion_jax.training.envs import build_envs

    enable_compilation_cache()
    t_start = time.perf_counter()
    out = Path(args.out)
    common = [*COMMON, *(QUICK if args.quick else []), *args.overrides]
    banks = [f"train.bank={out / 'bank-train.npz'}", f"train.eval_bank={out / 'bank-eval.npz'}"]
    doc: dict = {"steps_per_agent": args.steps, "eval_episodes": args.eval_episodes}
    doc.update(overrides=common, xla_flags=os.environ.get("XLA_FLAGS", ""), variants={})
    rollouts: dict = {}  # (network, features) -> (jitted greedy rollout, its eval env)
    array = None
    for name in args.variants:
        path, extra, agents = VARIANTS[name]
        rec = {"config": path, "overrides": extra, "agents": {a: {} for a in agents}}
        doc["variants"][name] = rec
        if time.perf_counter() - t_start > args.deadline_s:
            rec["skipped"] = f"--deadline-s {args.deadline_s:g} passed before it started"
            continue
        run_dir = out / name
        ov = [*common, *extra, f"train.total_steps={args.steps}", f"train.out_dir={run_dir}"]
        cfg = load_config(ROOT / path, ov)
        t0 = time.perf_counter()
        if array is None:  # the first variant builds the banks into --out; the rest read them
            env, eval_env = build_envs(cfg, out)
            doc["bank_s"] = time.perf_counter() - t0
        cfg = load_config(ROOT / path, [*ov, *banks])
        env, eval_env = build_envs(cfg, run_dir)
        n_ep, key_eval = args.eval_episodes, jax.random.PRNGKey(cfg.eval.seed)
        if array is None:
            t0 = time.perf_counter()
            arr = array_rollout(cfg, eval_env, n_ep)(None, key_eval)
            arr = jax.device_get(arr)
            array = float(np.median(arr["travel_m"][arr["finished"] > 0.5]))
            doc["array"] = {"travel_m_median": array, "eval_s": time.perf_counter() - t0}
        tr = make_trainer(cfg, env, n_agents=len(agents))
        hp = tr.default_hparams()
        for i, values in enumerate(agents.values()):
            for k, v in values.items():
                hp = hp.replace(**{k: getattr(hp, k).at[i].set(v)})
        state = tr.init(agent_keys(cfg.train.seed, len(agents)), hp)
        ec = cfg.env
        net = (tuple(tr.net.hidden), tr.net.layer_norm, tr.obs_mask is None)
        rkey = (*net, ec.stop_features, ec.valid_features, ec.dop_features, ec.rf_only)
        if rkey not in rollouts:
            steps = max_episode_steps(eval_env, cfg.env)
            rollouts[rkey] = make_rollout(eval_env, greedy_policy(tr.q_values), n_ep, steps)
        roll = rollouts[rkey]
        sizes, todo = tr.sizes, eval_chunks(tr.sizes.n_chunks, args.points)
        t_train, train_s, eval_s = time.perf_counter(), 0.0, 0.0
        for c in range(sizes.n_chunks):
            t0 = time.perf_counter()
            state, m = tr.run_chunk(state)
            s = summarize_chunk(m)  # blocks until the chunk is done
            if c == 0:
                rec["compile_and_first_chunk_s"] = time.perf_counter() - t0
            else:
                train_s += time.perf_counter() - t0
            late = time.perf_counter() - t_start > args.deadline_s
            if c not in todo and not late:
                continue
            t0 = time.perf_counter()
            for i, a in enumerate(agents):
                params = jax.tree.map(lambda x, i=i: x[i], state.params)
                fig = held_out_figures(jax.device_get(roll(params, key_eval)), array)
                point = {"env_steps": (c + 1) * sizes.env_steps_per_chunk, **fig}
                point["wall_s"] = time.perf_counter() - t_train
                point["train_finite"] = bool(s["finite"])
                rec["agents"][a].setdefault("curve", []).append(point)
            eval_s += time.perf_counter() - t0
            if late:
                rec["stopped"] = f"--deadline-s {args.deadline_s:g} after chunk {c + 1}"
                break
        steps_done = c * sizes.env_steps_per_chunk * len(agents)  # after the first chunk
        rec["env_steps_per_s_all_agents"] = steps_done / train_s if train_s > 0 else -1.0
        rec.update(train_s=train_s, eval_s=eval_s, wall_s=time.perf_counter() - t_train)
        for i, a in enumerate(agents):
            rec["agents"][a]["final"] = rec["agents"][a]["curve"][-1]
            if args.export:  # the final greedy policy, for `rfusion eval` on the paper suite
                params = jax.tree.map(lambda x, i=i: x[i], state.params)
                f = export_policy(out / f"{a}.npz", params, cfg, tr.env, obs_mask=tr.obs_mask)
                rec["agents"][a]["policy"] = f.name
        del state
        doc["wall_s"] = time.perf_counter() - t_start
        _write(doc, out, write_bench)
    doc["wall_s"] = time.perf_counter() - t_start
    print(f"learn_compare: {_write(doc, out, write_bench)}")
    _table(doc)
    return 0


def _write(doc: dict, out: Path, write_bench) -> Path:  # noqa: ANN001
    """The JSON so far (``write_bench``: device, commit, date, versions)."""
    figures, ratios = {}, {}
    finals = {a: r["final"] for v in doc["variants"].values() for a, r in v["agents"].items() if r}
    for a, f in finals.items():
        for k in ("travel_ratio", "median_error_cm", "p90_worst_cm", "success"):
            if k in f:
                figures[f"{a}.{k}"] = f[k]
    if "dqn" in finals and "travel_ratio" in finals["dqn"]:
        for a, f in finals.items():
            if a != "dqn" and "travel_ratio" in f:
                ratios[f"{a}_vs_dqn_travel"] = f["travel_ratio"] / finals["dqn"]["travel_ratio"]
    return write_bench("learn_compare", figures, ratios, config=doc, out_dir=out)


def _table(doc: dict) -> None:
    cols = ("env steps", "travel×", "med cm", "p90 worst", "p90 x/y/z cm", "success", "steps/s")
    widths = (11, 9, 8, 10, 18, 8, 10)
    print(
        "\n" + f"{'agent':18s}" + "".join(f"{c:>{w}s}" for c, w in zip(cols, widths, strict=True))
    )
    print(f"{'array (9 points)':18s}{'':>11s}{1.0:>9.3f}")
    for v in doc["variants"].values():
        for a, r in v["agents"].items():
            f = r.get("final")
            if not f or "travel_ratio" not in f:
                print(f"{a:18s}  {v.get('skipped', 'no finished episodes')}")
                continue
            xyz = "/".join(f"{f['p90_cm'][ax]:.2f}" for ax in "xyz")
            rate = v["env_steps_per_s_all_agents"] / len(v["agents"])
            print(
                f"{a:18s}{f['env_steps']:>11,d}{f['travel_ratio']:>9.3f}"
                f"{f['median_error_cm']:>8.2f}{f['p90_worst_cm']:>10.2f}{xyz:>18s}"
                f"{f['success']:>8.3f}{rate:>10.3g}"
            )
    print(f"wall {doc['wall_s']:.0f} s (banks {doc.get('bank_s', 0.0):.0f} s)")


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

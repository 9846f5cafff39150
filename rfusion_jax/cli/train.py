"""``rfusion train``: train the DQN policy into ``train.out_dir``, or continue it with ``--resume``.

The run itself is :func:`rfusion_jax.training.train.run_training`; this module checks the run
folder before any work (named, writable, owned by no other run, a ``--resume`` config that fits
its checkpoint), builds the envs, says what it is about to do and prints the final figures. On
Ctrl-C it names the checkpoint kept and the command that resumes (exit code 130).
"""

from __future__ import annotations

import argparse
import shlex
import sys

from rfusion_jax.agents import checkpoint as ckpt
from rfusion_jax.agents.learners import make_trainer
from rfusion_jax.common import enable_compilation_cache, print_table
from rfusion_jax.config import Config
from rfusion_jax.run_folder import check_writable, lock_run_folder
from rfusion_jax.training.envs import build_envs
from rfusion_jax.training.train import (
    RunResult,
    TrainingDiverged,
    TrainingInterrupted,
    check_resume,
    run_training,
)

#: evaluation figures shown in the final table (eval.json holds them all)
EVAL_ROWS = (
    "episodes",
    "finished_frac",
    "return_mean",
    "success_mean",
    "error_m_median",
    "travel_m_median",
    "vantage_points_mean",
)


def add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--resume", action="store_true", help="continue the run in train.out_dir")


def _rows(res: RunResult) -> list[tuple]:
    last = res.records[-1] if res.records else {}
    rows = [("env steps", last.get("env_steps", 0)), ("wall s", last.get("wall_s", 0.0))]
    for k in ("return", "success", "error_m", "travel_m", "env_steps_per_s"):
        if k in last:
            rows.append((f"last chunk {k}", float(last[k])))
    for k in EVAL_ROWS:
        if k in (res.eval or {}):
            rows.append((f"eval {k}", res.eval[k]))
    return rows + [
        ("checkpoint", str(res.checkpoint)),
        ("policy", str(res.policy)),
        ("curves", str(res.out_dir / "curves.png")),
    ]


def command_line(args: argparse.Namespace, resume: bool) -> str:
    """This run's command line, with ``--resume`` when ``resume``."""
    words = ["rfusion", "train"]
    if getattr(args, "config", None):
        words += ["--config", args.config]
    words += list(getattr(args, "overrides", None) or [])
    return shlex.join([*words, "--resume"] if resume else words)


def main(cfg: Config, args: argparse.Namespace) -> int:
    resume = bool(getattr(args, "resume", False))
    out = check_writable(cfg.train.out_dir, "train.out_dir")  # before any work
    with lock_run_folder(out, command_line(args, resume)):
        try:
            if resume:
                check_resume(cfg, out / "checkpoints")  # a config that fits the checkpoint
            elif ckpt.latest(out / "checkpoints") is not None:
                raise FileExistsError(
                    f"{out} already holds checkpoints: pass --resume to continue that run, or "
                    "set train.out_dir to a new folder"
                )
        except (FileExistsError, ckpt.CheckpointError) as e:
            print(f"rfusion train: {e}", file=sys.stderr)
            return 1
        try:
            return _train(cfg, resume, command_line(args, resume))
        except TrainingInterrupted as e:
            if e.checkpoint is None:
                print("rfusion train: interrupted; no checkpoint yet", file=sys.stderr)
            else:
                print(
                    f"rfusion train: interrupted; kept checkpoint {e.checkpoint} (chunk "
                    f"{e.chunk}/{e.n_chunks}); continue with: {command_line(args, True)}",
                    file=sys.stderr,
                )
            return 130
        except KeyboardInterrupt:
            print("rfusion train: interrupted before training started", file=sys.stderr)
            return 130


def _train(cfg: Config, resume: bool, command: str) -> int:
    enable_compilation_cache()
    env, eval_env = build_envs(cfg)
    tr = make_trainer(cfg, env)  # train.algo: dqn or pqn
    s = tr.sizes
    print(
        f"rfusion train: {s.n_envs} envs × {s.chunk_len} steps × {s.n_chunks} chunks = "
        f"{s.total_env_steps} env steps, {tr.n_agents} agent(s) on {s.n_devices} device(s); "
        f"run folder {cfg.train.out_dir}",
        file=sys.stderr,
    )
    try:
        res = run_training(cfg, env, resume=resume, trainer=tr, eval_env=eval_env, command=command)
    except TrainingDiverged as e:
        print(f"rfusion train: {e}", file=sys.stderr)
        return 3
    except (FileExistsError, ckpt.CheckpointError) as e:
        print(f"rfusion train: {e}", file=sys.stderr)
        return 1
    print_table("rfusion train", _rows(res))
    return 0

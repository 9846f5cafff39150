"""One training run: the jitted DQN chunk by chunk into a run folder, with checkpoints and resume.

A run folder (``train.out_dir``) holds ``config.yaml`` (the resolved config), ``metrics.jsonl``
(one record per chunk; also TensorBoard scalars in ``tb/``), ``checkpoints/ckpt-<chunk>.npz``
(the whole train state, the newest two kept), ``curves.png`` and, at the end (or when
``train.max_wall_s`` stops it), ``policy.npz``/``policy.json`` (the exported policy of agent
0) and ``eval.json`` (greedy episodes on held-out scenes).

``--resume`` restores the newest intact checkpoint (a damaged newer one is named and skipped)
and continues: because the train state holds every key and the replay buffer, the resumed run
is bit-exact equal to an uninterrupted one. It refuses a config that changes a key shaping the
train state (``checkpoint.resume_changes`` names them). A NaN or inf in the loss or the
parameters stops the run without overwriting the last good checkpoint; Ctrl-C
(``KeyboardInterrupt``) saves a checkpoint of the last finished chunk and raises
:class:`TrainingInterrupted` naming it.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

import jax
from tqdm.auto import tqdm

from rfusion_jax.agents import checkpoint as ckpt
from rfusion_jax.agents import dqn
from rfusion_jax.agents.evaluate import greedy_policy, make_rollout, max_episode_steps, summarize
from rfusion_jax.agents.learners import make_trainer
from rfusion_jax.common import atomic_write, command_line, device_name, process_wall_s
from rfusion_jax.config import Config
from rfusion_jax.policy_file import export_policy
from rfusion_jax.training.curves import plot_curves, read_metrics
from rfusion_jax.training.tensorboard import ScalarWriter
from rfusion_jax.training.warm_start import warm_start


class TrainingDiverged(RuntimeError):
    """A NaN/inf appeared in the loss or the parameters; the message names the last good state."""


class TrainingInterrupted(KeyboardInterrupt):
    """Ctrl-C stopped the run; ``checkpoint`` is the checkpoint kept (None if no chunk ran)."""

    def __init__(self, checkpoint: Path | None, chunk: int, n_chunks: int) -> None:
        super().__init__(f"interrupted after chunk {chunk}/{n_chunks}")
        self.checkpoint, self.chunk, self.n_chunks = checkpoint, chunk, n_chunks


@dataclasses.dataclass
class RunResult:
    state: Any  # final TrainState (agent axis first)
    records: list  # metrics.jsonl records of this run folder
    out_dir: Path
    checkpoint: Path | None
    policy: Path | None = None
    eval: dict | None = None


def _bar(total: int, initial: int, desc: str) -> tqdm:
    disable = os.environ.get("RFUSION_NO_PROGRESS", "") == "1"
    return tqdm(
        total=total,
        initial=initial,
        desc=desc,
        unit="step",
        unit_scale=True,
        dynamic_ncols=True,
        disable=disable,
    )


def chunk_record(
    c: int, sizes: dqn.Sizes, wall_s: float, chunk_s: float, summary: dict, **extra: Any
) -> dict:
    """One metrics.jsonl line: chunk index, env steps so far, wall and chunk time, throughput
    (per agent), then ``extra`` and the chunk's summary (``dqn.summarize_chunk``)."""
    return {
        "chunk": c,
        "env_steps": (c + 1) * sizes.env_steps_per_chunk,
        "wall_s": wall_s,
        "chunk_s": chunk_s,
        "env_steps_per_s": sizes.env_steps_per_chunk / chunk_s,
        **extra,
        **summary,
    }


def check_resume(cfg: Config, ck_dir: Path) -> None:
    """Before any work: ``--resume`` needs a checkpoint in ``ck_dir`` whose state-shaping config
    keys ``cfg`` keeps (raises :class:`~rfusion_jax.agents.checkpoint.CheckpointError` naming
    the keys that differ, or ``FileNotFoundError``)."""
    path, meta, _ = ckpt.newest_meta(ck_dir)
    if path is None:
        if ckpt.list_checkpoints(ck_dir):
            return  # all damaged: restore_newest names each
        raise FileNotFoundError(
            f"--resume: no checkpoint in {ck_dir}; start the run without --resume"
        )
    changed = ckpt.resume_changes(meta, cfg)
    if changed:
        raise ckpt.CheckpointError(
            f"--resume: {path} was saved under another config: {', '.join(changed[:8])} "
            f"(checkpoint→now); resume with its settings, or start a new run in another "
            "train.out_dir"
        )


def _keep_records(path: Path, upto_chunk: int) -> list[dict]:
    """Metrics records of chunks < ``upto_chunk`` (drops chunks done after the last checkpoint)."""
    recs = [r for r in read_metrics(path) if r["chunk"] < upto_chunk]
    atomic_write(path, "".join(json.dumps(r) + "\n" for r in recs))
    return recs


def run_training(
    cfg: Config,
    env: Any,
    out_dir: str | Path | None = None,
    resume: bool = False,
    trainer: dqn.Trainer | None = None,
    hparams: dqn.HParams | None = None,
    max_chunks: int | None = None,
    eval_env: Any = None,
    inject: Any = None,
    keys: Any = None,
    command: str | None = None,
) -> RunResult:
    """Train under ``cfg`` on ``env``; see the module docstring for the run folder.

    ``max_chunks``: stop after this many chunks of this call (simulates a killed run).
    ``eval_env``: env over held-out scenes for the final greedy evaluation (skipped if None or
    ``train.eval_episodes`` is 0). ``inject(state, chunk) -> state``: test hook applied before
    each chunk (e.g. to inject a NaN). ``hparams``/``keys``: per-agent hyperparameters and keys
    (default: the config's, ``agent_keys(train.seed, n_agents)``), e.g. for vmapped sweeps.
    """
    out = Path(out_dir or cfg.train.out_dir)
    ck_dir = out / "checkpoints"
    metrics_path = out / "metrics.jsonl"
    tr = trainer or make_trainer(cfg, env)  # train.algo: dqn or pqn
    sizes = tr.sizes
    if resume:
        check_resume(cfg, ck_dir)
        template = jax.eval_shape(tr.init, dqn.agent_keys(0, tr.n_agents), tr.default_hparams())
        state, meta, last, skipped = ckpt.restore_newest(ck_dir, template, tr.state_sharding)
        for line in skipped:
            print(f"rfusion train: {line}; skipped", file=sys.stderr)
        if skipped:
            print(f"rfusion train: resuming from {last}, the newest intact one", file=sys.stderr)
        start = int(meta["chunk"])
        records = _keep_records(metrics_path, start)
    else:
        if ckpt.latest(ck_dir) is not None:
            raise FileExistsError(
                f"{out} already holds checkpoints: pass --resume to continue "
                "that run, or set train.out_dir to a new folder"
            )
        hp = tr.default_hparams() if hparams is None else hparams
        keys = dqn.agent_keys(cfg.train.seed, tr.n_agents) if keys is None else keys
        state = tr.init(keys, hp)
        if cfg.train.init_policy:
            state = warm_start(state, cfg.train.init_policy, tr)
        start, records, last = 0, [], None
        out.mkdir(parents=True, exist_ok=True)
        atomic_write(metrics_path, "")
    atomic_write(out / "config.yaml", cfg.to_yaml())
    kept_step = records[-1]["env_steps"] if records else -1  # tb/ keeps what metrics.jsonl does
    tb = ScalarWriter(out / "tb", kept_step) if cfg.train.tensorboard else None
    end = sizes.n_chunks if max_chunks is None else min(sizes.n_chunks, start + max_chunks)
    boxed = False  # stopped by train.max_wall_s
    bar = _bar(sizes.total_env_steps, start * sizes.env_steps_per_chunk, "train")
    t_run = time.perf_counter()

    def record(c: int, m: Any, t0: float) -> dict:
        """Chunk ``c``'s metrics line, once its metrics ``m`` are in (stops on a NaN)."""
        s = dqn.summarize_chunk(m)  # device_get: blocks until the chunk is done
        dt = time.perf_counter() - t0
        if not s.pop("finite"):
            where = f"the last good checkpoint is {last}" if last else "no checkpoint was saved"
            raise TrainingDiverged(
                f"NaN/inf in the loss or the Q-network parameters during chunk {c} (env "
                f"steps {c * sizes.env_steps_per_chunk}–{(c + 1) * sizes.env_steps_per_chunk}"
                f"); training stopped and {where}. Lower train.lr or train.max_grad_norm, "
                "check the env's observations for non-finite values, then rerun "
                "(--resume continues from that checkpoint)."
            )
        rec = chunk_record(c, sizes, time.perf_counter() - t_run, dt, s)
        records.append(rec)
        with open(metrics_path, "a") as f:
            f.write(json.dumps(rec) + "\n")
        if tb is not None:
            tb.add_record(rec)
        return rec

    # (chunks done by the state, the state, that chunk's metrics, its start time), stored as one
    # tuple so Ctrl-C never sees a state with another chunk's count (run_chunk donates its input)
    held: tuple = (start, state, None, 0.0)
    recorded = start
    try:
        for c in range(start, end):
            st = held[1] if inject is None else inject(held[1], c)
            t0 = time.perf_counter()  # before the call: on a GPU it may return only when done
            held = (c + 1, *tr.run_chunk(st), t0)
            rec = record(c, held[2], held[3])
            recorded, state = c + 1, held[1]
            bar.update(sizes.env_steps_per_chunk)
            bar.set_postfix(
                {
                    k: f"{rec[k]:.3g}"
                    for k in ("env_steps_per_s", "return", "success", "error_m", "teacher_agree")
                    if k in rec
                }
            )
            out_of_time = 0 < cfg.train.max_wall_s <= time.perf_counter() - t_run
            if (c + 1) % cfg.train.checkpoint_every == 0 or c + 1 == sizes.n_chunks or out_of_time:
                last = ckpt.save(
                    ckpt.checkpoint_path(ck_dir, c + 1),
                    state,
                    cfg,
                    step=(c + 1) * sizes.env_steps_per_chunk,
                    chunk=c + 1,
                )
                ckpt.prune(ck_dir, keep=2)
            if out_of_time and c + 1 < end:
                print(
                    f"rfusion train: train.max_wall_s={cfg.train.max_wall_s:g} reached after "
                    f"chunk {c + 1}/{sizes.n_chunks}: exporting the policy so far; --resume "
                    "continues",
                    file=sys.stderr,
                )
                end, boxed = c + 1, True
                break
    except KeyboardInterrupt:
        bar.close()
        n, st, m, t0 = held
        alive = not any(x.is_deleted() for x in jax.tree.leaves(st) if hasattr(x, "is_deleted"))
        if alive and n > recorded:  # the chunk in flight had been dispatched: finish its line
            record(n - 1, m, t0)
            recorded = n
        kept = _keep_on_interrupt(cfg, ck_dir, last, recorded, st if alive else None, sizes)
        raise TrainingInterrupted(kept, int(kept_chunk(kept, start)), sizes.n_chunks) from None
    finally:
        bar.close()
    plot_curves(records, out / "curves.png", title=f"DQN · {out.name}")
    result = RunResult(state=state, records=records, out_dir=out, checkpoint=last)
    if end == sizes.n_chunks or boxed:  # done, or time-boxed: a usable policy either way
        result.policy, result.eval = _finish(
            cfg, tr, state, out, eval_env, end * sizes.env_steps_per_chunk, command
        )
    return result


def _keep_on_interrupt(
    cfg: Config, ck_dir: Path, last: Path | None, chunk: int, state: Any, sizes: dqn.Sizes
) -> Path | None:
    """The checkpoint to resume from after Ctrl-C: a new one of ``state`` (the state after
    ``chunk`` chunks) unless ``last`` holds that chunk already or the state is gone (None:
    ``last``, the newest saved)."""
    path = ckpt.checkpoint_path(ck_dir, chunk)
    if state is None or chunk == 0 or (last is not None and last == path):
        return last if last is not None else ckpt.latest(ck_dir)
    kept = ckpt.save(path, state, cfg, step=chunk * sizes.env_steps_per_chunk, chunk=chunk)
    ckpt.prune(ck_dir, keep=2)
    return kept


def kept_chunk(path: Path | None, default: int = 0) -> int:
    """The chunk count of checkpoint ``path`` (from its name; ``default`` for None)."""
    return int(path.stem.split("-")[1]) if path is not None else default


def _finish(
    cfg: Config,
    tr: dqn.Trainer,
    state: Any,
    out: Path,
    eval_env: Any,
    env_steps: int,
    command: str | None = None,
) -> tuple[Path, dict | None]:
    """Export every agent's greedy policy (agent 0: ``policy.npz``, agent i > 0:
    ``policy-seed<i>.npz``), each with its provenance (command, commit and resolved config via
    ``artifact_meta``, seed, device, wall time), and evaluate each on the held-out scenes
    (``eval.json``, ``eval-seed<i>.json``); returns agent 0's (policy path, eval)."""
    n_agents = int(jax.tree.leaves(state.params)[0].shape[0])
    n = cfg.train.eval_episodes
    roll = None
    if eval_env is not None and n > 0:
        roll = make_rollout(
            eval_env, greedy_policy(tr.q_values), n, max_episode_steps(eval_env, cfg.env)
        )
    first: tuple[Path, dict | None] | None = None
    for i in range(n_agents):
        params = jax.tree.map(lambda x, i=i: x[i], state.params)
        tag = "" if i == 0 else f"-seed{i}"
        ev = None
        if roll is not None:
            ev = summarize(roll(params, jax.random.PRNGKey(cfg.eval.seed)))
            atomic_write(out / f"eval{tag}.json", json.dumps(ev, indent=1) + "\n")
        provenance = {
            "command": command or command_line(),
            "seed": int(cfg.train.seed),
            "agent": i,
            "agent_key": f"fold_in(PRNGKey({int(cfg.train.seed)}), {i})",
            "n_agents": n_agents,
            "device": device_name(),
            "n_devices": len(jax.devices()),
            "env_steps": env_steps,
            "wall_s": round(process_wall_s(), 1),
            "held_out": ev,
        }
        path = export_policy(
            out / f"policy{tag}.npz", params, cfg, tr.env, obs_mask=tr.obs_mask, **provenance
        )
        if first is None:
            first = (path, ev)
    assert first is not None
    return first

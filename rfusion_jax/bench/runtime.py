"""``rfusion bench runtime``: the NumPy runtime's decision latency on one core, with the jitted
JAX env's per-step cost on the same core in the same run (the reference).

**Decision latency** is what a robot waits on between a measurement and the next move: from the
moment a vantage point's depth image is in hand to the loop's next call on the robot (the move
to the next vantage point; after the stop rule fired, the move towards the grasp). In between,
the loop (``runtime.loop.localize``) finds the pile top, runs ``env.core.assimilate`` (fusion,
k-means, localization, features, the stop rule), logs, and evaluates the policy's NumPy
forward pass (Q). It is measured on real twin retrievals (``runtime.loop.retrieve`` on a
:class:`~rfusion_jax.runtime.backends.sim.Twin`, §7 evaluation scenes, the committed policy
``policies/dop-h200`` by default, under its own config, i.e. its camera resolution) by a
wrapper around the twin that stamps every call the loop makes; the first trial warms up and is
not counted. Twice: as ``rfusion run`` logs (a ``RunLog`` in a temporary folder, the twin behind
a ``Recorder``; the headline figures) and with no log (``nolog_*``).

**By stage**: while the trials run, the functions the env core reaches through the package
(``fusion.fuse``, ``fusion.cluster_candidates`` (k-means: the candidates capped, seeded and
Lloyd-iterated), ``fusion.locate_fused`` / ``locate_rf``, ``fusion.encode_features``,
``fusion.stop_rule``), the policy's ``act`` (q), and the log callback with the loop's
``fusion_view`` (log) are swapped for timed pass-throughs (restored after; a timed call inside
another counts for the outer one); ``other`` is the rest of each decision. The stages are
disjoint parts of each decision, so their sum never exceeds it. The garbage collector's pauses
inside decisions are counted too.

**Twin vantage-point cycle**: from one vantage point's depth image to the next one's in the same
localization: the decision, the move, the orientation module's wrist turns and RF readings and
the render (MuJoCo C ray casting with the D415 noise); the simulated parts' times beside it.

**Reference** (:mod:`rfusion_jax.bench.runtime_jax`, imported after the timing, so that JAX's
objects are not in the heap while the NumPy runtime is timed): the jitted env's step with the
policy's greedy action, one env at a time and ``jit(vmap(step))`` per env, on JAX's CPU device.

**One core**: every thread of the process is pinned to one CPU (``os.sched_setaffinity``) and
``OMP/MKL/OPENBLAS_NUM_THREADS=1`` for anything started while the bench runs; JAX's CPU thread
pool, started inside, sizes itself to that CPU. Affinity and variables are restored after. The
host's load average before and after is in ``config`` (``RFUSION_BENCH_NOTE`` adds a note, e.g.
that the host was shared). ``RFUSION_RUNTIME_POLICY`` names another policy. Writes
``bench/results/runtime-cpuN.json`` (``runtime-quick-cpuN.json`` with ``--quick``).
"""

from __future__ import annotations

import argparse
import contextlib
import gc
import json
import os
import platform
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from rfusion_jax import fusion
from rfusion_jax.actions import tool_box
from rfusion_jax.common import print_table, write_bench
from rfusion_jax.config import Config, load_config
from rfusion_jax.runtime import loop
from rfusion_jax.runtime.backends.record import Recorder
from rfusion_jax.runtime.backends.sim import Twin
from rfusion_jax.runtime.log import RunLog
from rfusion_jax.runtime.loop import retrieve
from rfusion_jax.runtime.policy import Policy, load_policy
from rfusion_jax.world.bank import BankError, PileBank, load_bank, save_bank
from rfusion_jax.world.build import build_bank
from rfusion_jax.world.scene import Cell, build_cell
from rfusion_jax.world.ur5e import base_position, reachable

POLICY = "policies/dop-h200/policy.npz"
#: the issue's targets for the decision latency (ms)
TARGET_MEDIAN_MS, TARGET_P99_MS = 20.0, 40.0
#: the stages of a decision, in the order the loop runs them; "other" is the rest
STAGES = ("fuse", "kmeans", "locate", "features", "stop_rule", "q", "log")
#: (package attribute of ``rfusion_jax.fusion`` the env core calls, stage it times)
_TIMED = (
    ("fuse", "fuse"),
    ("cluster_candidates", "kmeans"),
    ("locate_fused", "locate"),
    ("locate_rf", "locate"),
    ("encode_features", "features"),
    ("stop_rule", "stop_rule"),
)
QUICK = (  # a smoke run: a tiny world and image, a coarse grid
    "world.n_slots=10",
    "world.n_objects=10",
    "world.eval_distractors=[4, 8]",
    "world.settle_steps=200",
    "camera.width=32",
    "camera.height=20",
    "fusion.voxel_m=0.05",
)
_THREAD_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")


# ------------------------------------------------------------------------------- one core
def _threads() -> list[int]:
    try:
        return [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:  # not Linux: the calling thread only
        return [0]


@contextlib.contextmanager
def one_core() -> Iterator[dict]:
    """Pin every thread of this process to one CPU (the last one allowed) and set the BLAS /
    OpenMP thread counts to 1 for what starts inside; restore both on the way out. Yields what
    was done: ``cpu`` (None where affinity is not supported) and ``threads_pinned``."""
    saved_env = {k: os.environ.get(k) for k in _THREAD_VARS}
    os.environ.update({k: "1" for k in _THREAD_VARS})
    saved: dict[int, set] = {}
    info: dict = {"cpu": None, "threads_pinned": 0}
    if hasattr(os, "sched_setaffinity"):
        cpu = max(os.sched_getaffinity(0))
        for tid in _threads():
            try:
                saved[tid] = os.sched_getaffinity(tid)
                os.sched_setaffinity(tid, {cpu})
            except OSError:  # the thread ended meanwhile
                continue
        info = {"cpu": cpu, "threads_pinned": len(saved)}
    try:
        yield info
    finally:
        for tid, cpus in saved.items():
            with contextlib.suppress(OSError):
                os.sched_setaffinity(tid, cpus)
        if saved:  # threads started inside (JAX's pool) get the calling thread's old set
            back = saved.get(0, next(iter(saved.values())))
            for tid in set(_threads()) - set(saved):
                with contextlib.suppress(OSError):
                    os.sched_setaffinity(tid, back)
        for k, v in saved_env.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def cpu_name() -> str:
    """The CPU model and core count (the device of this benchmark, whatever JAX's default)."""
    name = platform.processor() or platform.machine()
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                name = line.split(":", 1)[1].strip()
                break
    return f"CPU {name} ({os.cpu_count()} cores)"


# ------------------------------------------------------------------- timing the NumPy loop
class StageClock:
    """Seconds spent in each stage since :meth:`start`, from timed pass-throughs, and the
    garbage collector's pauses in that time (``gc_s``, ``gc_full``: full collections), which
    fall inside whichever stage was running."""

    def __init__(self) -> None:
        self.start()
        self._gc_t0 = 0.0

    def start(self) -> None:
        self.spent: dict[str, float] = {}
        self.calls: dict[str, int] = {}
        self.gc_s, self.gc_full = 0.0, 0
        self._inside = 0

    def timed(self, stage: str, fn: Callable) -> Callable:
        """``fn`` timed as ``stage``; a timed call inside another counts for the outer one."""

        def wrapper(*args: Any, **kwargs: Any) -> Any:
            if self._inside:
                return fn(*args, **kwargs)
            self._inside += 1
            t0 = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                self.spent[stage] = self.spent.get(stage, 0.0) + time.perf_counter() - t0
                self.calls[stage] = self.calls.get(stage, 0) + 1
                self._inside -= 1

        return wrapper

    def on_gc(self, phase: str, info: dict) -> None:
        """A ``gc.callbacks`` entry."""
        if phase == "start":
            self._gc_t0 = time.perf_counter()
            return
        self.gc_s += time.perf_counter() - self._gc_t0
        self.gc_full += int(info.get("generation") == 2)


@contextlib.contextmanager
def timed_stages(clock: StageClock) -> Iterator[None]:
    """The fusion functions the env core reaches through ``rfusion_jax.fusion`` replaced by
    timed pass-throughs (the same functions, the same results); restored on the way out."""
    saved = {name: getattr(fusion, name) for name, _ in _TIMED}
    view = getattr(loop, "fusion_view", None)  # the log's 3-D view, made before the move
    try:
        for name, stage in _TIMED:
            setattr(fusion, name, clock.timed(stage, saved[name]))
        if view is not None:
            loop.fusion_view = clock.timed("log", view)
        yield
    finally:
        for name, fn in saved.items():
            setattr(fusion, name, fn)
        if view is not None:
            loop.fusion_view = view


class TimedPolicy:
    """``policy`` whose ``act`` (the NumPy forward pass and argmax) is timed as stage q."""

    def __init__(self, policy: Policy, clock: StageClock):
        self._policy = policy
        self.act = clock.timed("q", policy.act)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._policy, name)


class TimedTwin:
    """A :class:`Twin` behind a wrapper that stamps every call the loop makes on it.

    An interval that opens when ``depth`` returns and in which the env core fused is one
    vantage point's decision; it closes at the loop's next call on the robot."""

    def __init__(self, twin: Twin, clock: StageClock, sink: dict):
        self._twin, self._clock, self._sink = twin, clock, sink
        self._depth_end: float | None = None  # open decision: when its image came
        self._last_vp: float | None = None  # the previous vantage point's image, same path
        self._sim = {"render": 0.0, "measure": 0.0, "move": 0.0}

    def __getattr__(self, name: str) -> Any:  # counters (clipped_moves, ...) and the rest
        return getattr(self._twin, name)

    def _close(self, by: str) -> None:
        now = time.perf_counter()
        if self._depth_end is None:
            return
        start, self._depth_end = self._depth_end, None
        spent = dict(self._clock.spent)
        if not self._clock.calls.get("fuse"):  # a grasp view's image: not a vantage point
            return
        self._sink["decision_s"].append(now - start)
        self._sink["stages_s"].append(spent)
        self._sink["gc_s"].append(self._clock.gc_s)
        self._sink["gc_full"].append(self._clock.gc_full)
        if self._last_vp is not None:
            self._sink["cycle_s"].append(start - self._last_vp)
            self._sink["sim_s"].append(dict(self._sim))
        # the next vantage point follows only when the loop moves on from this one
        self._last_vp = start if by == "move_to" else None
        self._sim = {"render": 0.0, "measure": 0.0, "move": 0.0}

    def _sim_call(self, part: str, fn: Callable, *args: Any) -> Any:
        t0 = time.perf_counter()
        out = fn(*args)
        self._sim[part] += time.perf_counter() - t0
        return out

    def pose(self) -> tuple:
        self._close("pose")
        return self._twin.pose()

    def move_to(self, pos_m: Any, yaw_rad: float) -> None:
        self._close("move_to")
        self._sim_call("move", self._twin.move_to, pos_m, yaw_rad)

    def measure(self) -> Any:
        self._close("measure")
        return self._sim_call("measure", self._twin.measure)

    def depth(self) -> np.ndarray:
        self._close("depth")
        img = self._sim_call("render", self._twin.depth)
        self._clock.start()
        self._depth_end = time.perf_counter()
        return img

    def pick(self, grasp: Any, lift_to_m: Any) -> bool:
        self._close("pick")
        self._last_vp = None
        return self._twin.pick(grasp, lift_to_m)

    def set_aside(self) -> None:
        self._close("set_aside")
        self._last_vp = None
        return self._twin.set_aside()


def _start_pose(cfg: Config, rng: np.random.Generator) -> np.ndarray:
    """A start pose uniform in the tool box and in the UR5e's reach (as ``rfusion run``)."""
    lo, hi = tool_box(cfg)
    while True:
        p = (lo + rng.random(3) * (hi - lo)).astype(np.float32)
        if reachable(p, 0.0, base_position(cfg)):
            return p


def _sink() -> dict:
    return {"decision_s": [], "stages_s": [], "gc_s": [], "gc_full": [], "cycle_s": [], "sim_s": []}


def runtime_latency(
    cfg: Config,
    policy: Policy,
    bank: PileBank,
    n_decisions: int,
    seed: int = 0,
    cell: Cell | None = None,
    log_dir: str | Path | None = None,
    max_trials: int = 200,
) -> dict:
    """Twin retrievals (``runtime.loop.retrieve``, the UR5e's reach) until ``n_decisions``
    vantage-point decisions are timed (after one warm-up trial). Returns the per-decision
    lists ``decision_s``, ``stages_s`` (dicts), ``gc_s`` and ``gc_full`` (the garbage
    collector's pauses in each), ``cycle_s``, ``sim_s`` (dicts) and ``trials``.

    ``log_dir``: log as ``rfusion run`` does, into a :class:`RunLog` there, every twin call
    through a :class:`Recorder` (its writes of the depth image and of the move fall inside
    those calls, outside the decision); None: no log."""
    cell = build_cell(cfg) if cell is None else cell
    clock = StageClock()
    timed_policy = TimedPolicy(policy, clock)
    rng = np.random.default_rng([int(seed), 0xBE4C])
    sink, t = _sink(), 0
    gc.callbacks.append(clock.on_gc)
    with contextlib.ExitStack() as stack:
        stack.callback(gc.callbacks.remove, clock.on_gc)
        runlog = None
        if log_dir is not None:
            runlog = stack.enter_context(RunLog(Path(log_dir), cfg, meta={"bench": "runtime"}))
        stack.enter_context(timed_stages(clock))

        def event(e: dict) -> None:  # what `rfusion run` does with each event
            runlog.event({"trial": t, "time_ns": time.time_ns(), **e})

        # no log: the loop's own default, which also skips the log's 3-D view
        kw = {"log": clock.timed("log", event)} if runlog is not None else {}
        while len(sink["decision_s"]) < n_decisions:
            if t > max_trials:
                raise RuntimeError(f"{max_trials} trials timed {len(sink['decision_s'])}")
            warm = _sink()
            start = _start_pose(cfg, rng)
            tw = Twin(
                cfg, bank, scene=t % bank.n_scenes, seed=int(seed) * 1000 + t, cell=cell,
                start_m=start,
            )  # fmt: skip
            backend: Any = tw
            if runlog is not None:
                backend = Recorder(tw, runlog)
                backend.begin(t, int(seed) * 1000 + t, start, 0.0, scene=t % bank.n_scenes)
            robot = TimedTwin(backend, clock, warm if t == 0 else sink)
            retrieve(cfg, timed_policy, robot, t, **kw)
            t += 1
            if t == 1 and not warm["decision_s"]:
                raise RuntimeError(
                    "the stage timers saw no fusion call: the env core no longer reaches "
                    "fusion.fuse through the rfusion_jax.fusion package (bench/runtime.py)"
                )
    sink["trials"] = t - 1
    return sink


# ------------------------------------------------------------------------------ the bench
def _stats(name: str, xs: list, scale: float = 1e3) -> dict:
    a = np.asarray(xs, np.float64) * scale
    return {
        f"{name}_median": float(np.median(a)),
        f"{name}_p99": float(np.percentile(a, 99)),
        f"{name}_mean": float(np.mean(a)),
        f"{name}_max": float(np.max(a)),
    }


def latency_figures(lat: dict, prefix: str = "") -> dict:
    """Figures (ms) of one :func:`runtime_latency` run, names prefixed with ``prefix``."""
    fig = {f"{prefix}n_decisions": len(lat["decision_s"]), f"{prefix}n_trials": lat["trials"]}
    fig.update(_stats(f"{prefix}decision_ms", lat["decision_s"]))
    stages = {s: [d.get(s, 0.0) for d in lat["stages_s"]] for s in STAGES}
    stages["other"] = [
        tot - sum(d.values()) for tot, d in zip(lat["decision_s"], lat["stages_s"], strict=True)
    ]
    for s, xs in stages.items():
        a = 1e3 * np.asarray(xs)
        fig[f"{prefix}stage_{s}_ms_median"] = float(np.median(a))
        fig[f"{prefix}stage_{s}_ms_mean"] = float(np.mean(a))
    fig[f"{prefix}gc_ms_max"] = float(1e3 * max(lat["gc_s"]))
    fig[f"{prefix}decisions_with_full_gc"] = int(sum(g > 0 for g in lat["gc_full"]))
    if lat["cycle_s"]:
        fig.update(_stats(f"{prefix}twin_cycle_ms", lat["cycle_s"]))
        for part in ("render", "measure", "move"):
            fig[f"{prefix}twin_cycle_{part}_ms_median"] = float(
                1e3 * np.median([d[part] for d in lat["sim_s"]])
            )
    return fig


def summarize(logged: dict, bare: dict, ref: dict) -> tuple[dict, dict]:
    """(figures, ratios) in ms: the decisions as ``rfusion run`` makes them (``logged``, the
    headline figures) and with no log (``bare``, prefixed ``nolog_``), and the reference
    (:func:`rfusion_jax.bench.runtime_jax.jax_reference`)."""
    fig = {**latency_figures(logged), **latency_figures(bare, "nolog_")}
    fig.update(_stats("jax_step_ms", ref["step_s"]))
    fig["jax_step_compile_s"] = ref["step_compile_s"]
    fig["jax_start_compile_s"] = ref["start_compile_s"]
    step = fig["jax_step_ms_median"]
    ratios = {
        "decision_vs_jax_step": fig["decision_ms_median"] / step,
        "nolog_decision_vs_jax_step": fig["nolog_decision_ms_median"] / step,
        "decision_vs_nolog": fig["decision_ms_median"] / fig["nolog_decision_ms_median"],
    }
    if "twin_cycle_ms_median" in fig:
        ratios["twin_cycle_vs_jax_step"] = fig["twin_cycle_ms_median"] / step
    if "batched_s_per_env" in ref:
        per_env = 1e3 * ref["batched_s_per_env"]
        fig[f"jax_batched_step_ms_per_env_b{ref['batch']}"] = per_env
        fig["jax_batched_compile_s"] = ref["batched_compile_s"]
        ratios["decision_vs_jax_batched_per_env"] = fig["decision_ms_median"] / per_env
        ratios["jax_step_vs_batched_per_env"] = step / per_env
    ratios["decision_median_vs_target"] = fig["decision_ms_median"] / TARGET_MEDIAN_MS
    ratios["decision_p99_vs_target"] = fig["decision_ms_p99"] / TARGET_P99_MS
    return fig, ratios


def bench_bank(cfg: Config, n: int, quick: bool) -> PileBank:
    """``n`` §7 evaluation scenes for the policy's world (cached under runs/bench_runtime/)."""
    path = Path("runs/bench_runtime") / f"bank_eval_{cfg.world.n_slots}slots_{n}"
    with contextlib.suppress(BankError):
        bank, _ = load_bank(path, cfg)
        if bank.n_scenes >= n:
            return bank
    bank = build_bank(cfg, n, seed=1, eval=True, progress=not quick)
    save_bank(path, bank, cfg)
    return bank


def run_bench(
    cfg: Config,
    policy: Policy,
    bank: PileBank,
    *,
    n_decisions: int,
    jax_steps: int,
    batch: int,
    out_dir: str | Path,
    name: str = "runtime",
    config: dict | None = None,
) -> Path:
    """Measure on one core (:func:`one_core`) and write ``NAME-cpuN.json``."""
    cell = build_cell(cfg)
    load0 = os.getloadavg() if hasattr(os, "getloadavg") else None
    t0 = time.perf_counter()
    with one_core() as core, tempfile.TemporaryDirectory(prefix="rfusion-bench-") as tmp:
        logged = runtime_latency(cfg, policy, bank, n_decisions, cell=cell, log_dir=tmp)
        bare = runtime_latency(cfg, policy, bank, n_decisions, cell=cell)
        jax_loaded = "jax" in sys.modules  # False from `rfusion bench runtime`
        from rfusion_jax.bench.runtime_jax import jax_reference  # JAX after the timing

        ref = jax_reference(cfg, policy, bank, jax_steps, batch, cell=cell)
    figures, ratios = summarize(logged, bare, ref)
    figures["bench_wall_s"] = time.perf_counter() - t0
    doc_config = {
        **(config or {}),
        "image": [int(cfg.camera.width), int(cfg.camera.height)],
        "voxel_m": float(cfg.fusion.voxel_m),
        "n_slots": int(cfg.world.n_slots),
        "n_scenes": int(bank.n_scenes),
        "max_vantage_points": int(cfg.env.max_vantage_points),
        "jax_steps": int(jax_steps),
        "batch": int(batch),
        "one_core": core,
        "jax_loaded_while_timing": jax_loaded,
        "loadavg_before": list(load0) if load0 else None,
        "loadavg_after": list(os.getloadavg()) if load0 else None,
        "target_ms": {"median": TARGET_MEDIAN_MS, "p99": TARGET_P99_MS},
        "note": os.environ.get("RFUSION_BENCH_NOTE", ""),
    }
    extra = {
        "targets_met": bool(
            figures["decision_ms_median"] <= TARGET_MEDIAN_MS
            and figures["decision_ms_p99"] <= TARGET_P99_MS
        ),
        "stages": list(STAGES) + ["other"],
    }
    return write_bench(
        name, figures, ratios, doc_config, out_dir=out_dir, device=cpu_name(), extra=extra
    )


def main(cfg: Config, args: argparse.Namespace) -> int:
    quick = bool(getattr(args, "quick", False))
    policy_path = os.environ.get("RFUSION_RUNTIME_POLICY", POLICY)
    policy = load_policy(policy_path)
    # the runtime runs a policy under its own config (`rfusion run`), the overrides on top
    overrides = ["world.backend=mujoco_c", *(args.overrides or [])]
    if quick:
        overrides += list(QUICK)
    run_cfg = load_config(data=policy.meta["config"], overrides=overrides)
    bank = bench_bank(run_cfg, 3 if quick else 16, quick)
    path = run_bench(
        run_cfg,
        policy,
        bank,
        n_decisions=20 if quick else 240,
        jax_steps=20 if quick else 200,
        batch=8 if quick else 64,
        out_dir=args.out,
        name="runtime-quick" if quick else "runtime",
        config={"policy": str(policy_path), "quick": quick, "overrides": overrides},
    )
    doc = json.loads(Path(path).read_text())
    rows = list(doc["figures"].items()) + list(doc["ratios"].items())
    print_table(f"runtime bench ({doc['device']}, one core)", rows)
    print(f"wrote {path}")
    return 0

"""``rfusion bench runtime`` at tiny sizes: it times real twin decisions on one core, breaks
them into stages, measures the jitted env's step as the reference and writes a sane JSON."""

import json
import os
from pathlib import Path

import numpy as np
import pytest

from rfusion_jax.bench import runtime as rb
from rfusion_jax.config import load_config
from rfusion_jax.runtime.policy import load_policy

POLICY = Path(__file__).resolve().parents[1] / rb.POLICY


def test_runtime_bench_writes_sane_figures(tmp_path, small_eval_bank):
    policy = load_policy(POLICY)
    cfg = load_config(data=policy.meta["config"], overrides=["world.backend=mujoco_c", *rb.QUICK])
    before = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else None
    path = rb.run_bench(
        cfg, policy, small_eval_bank, n_decisions=10, jax_steps=5, batch=0, out_dir=tmp_path,
        name="runtime-test",
    )  # fmt: skip
    if before is not None:  # the process is no longer pinned to one CPU
        assert os.sched_getaffinity(0) == before
    doc = json.loads(Path(path).read_text())
    assert path.name.startswith("runtime-test-cpu") and doc["commit"] and doc["date"]
    f, r, c = doc["figures"], doc["ratios"], doc["config"]
    assert c["image"] == [32, 20] and (before is None or c["one_core"]["cpu"] in before)
    for p in ("", "nolog_"):
        assert f[f"{p}n_decisions"] >= 10 and f[f"{p}n_trials"] >= 1
        med, p99 = f[f"{p}decision_ms_median"], f[f"{p}decision_ms_p99"]
        assert 0 < med <= p99 <= f[f"{p}decision_ms_max"]
        stages = [f[f"{p}stage_{s}_ms_mean"] for s in rb.STAGES]
        # the timed stages are disjoint parts of each decision: their sum never exceeds it
        assert sum(stages) <= f[f"{p}decision_ms_mean"] * (1 + 1e-9)
        assert f[f"{p}stage_other_ms_mean"] >= 0
        for s in ("fuse", "kmeans", "locate", "features", "stop_rule", "q"):
            assert f[f"{p}stage_{s}_ms_median"] > 0, s
        assert f[f"{p}twin_cycle_ms_median"] > f[f"{p}twin_cycle_render_ms_median"] > 0
    assert f["stage_log_ms_mean"] > 0 and f["nolog_stage_log_ms_mean"] == 0
    # the reference: the jitted env's step on the same CPU, in the same run
    assert 0 < f["jax_step_ms_median"] <= f["jax_step_ms_p99"] and f["jax_step_compile_s"] > 0
    assert r["decision_vs_jax_step"] == pytest.approx(
        f["decision_ms_median"] / f["jax_step_ms_median"]
    )
    assert np.isfinite(list(r.values())).all() and "jax_batched_compile_s" not in f

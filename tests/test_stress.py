"""The stress suite (issue 44): its cells change the world only, its targets on hand-made
figures, its report from hand-made trials (NumPy), and one tiny two-cell ``rfusion eval`` that
runs, caches and resumes (the coarse env of tests/test_eval.py: one localization, planner and
grasp program, shared by both cells)."""

import json
import shutil
from pathlib import Path
from types import SimpleNamespace

import jax
import numpy as np
import pytest
from eval_sizes import FAST

from rfusion_jax import fusion
from rfusion_jax.agents.networks import init_params, make_network
from rfusion_jax.cli.eval import main
from rfusion_jax.config import ConfigError, load_config, to_dict
from rfusion_jax.env import make_env
from rfusion_jax.eval.experiments import target_tilt_deg
from rfusion_jax.eval.intervals import FIGURES
from rfusion_jax.eval.stress import (
    SCENE_KEYS,
    StressCell,
    _Base,
    cell_config,
    cell_context,
    judge,
    parse_cells,
    replot_stress,
    write_stress_report,
)
from rfusion_jax.policy_file import export_policy
from rfusion_jax.world.bank import save_bank

ROOT = Path(__file__).resolve().parents[1]
ROW_KEYS = set(FIGURES) | {
    "travel_ratio_lo",
    "travel_ratio_hi",
    "p90_worst_cm_lo",
    "p90_worst_cm_hi",
    "median_error_cm",
    "within_tol",
    "success",
    "median_vantage_points",
    "n_trials",
    "scenarios",
}
TARGETS = {"within_tol", "p90_worst_cm", "travel_ratio", "ahead_of_array_p90"}
ISSUE_CELLS = {  # the issue's grid: each cell's one override key
    "nominal": (),
    "rf_sigma_x0.5": ("truth.rf_sigma_scale",),
    "rf_sigma_x1.5": ("truth.rf_sigma_scale",),
    "rf_sigma_x2": ("truth.rf_sigma_scale",),
    "outliers_5pct": ("truth.outlier_frac",),
    "outliers_35pct": ("truth.outlier_frac",),
    "outlier_width_15cm": ("truth.outlier_halfwidth_m",),
    "outlier_width_25cm": ("truth.outlier_halfwidth_m",),
    "snr_minus3db": ("truth.snr_offset_db",),
    "snr_plus3db": ("truth.snr_offset_db",),
    "rf_channel_model": ("truth.rf_fidelity",),
    "depth_noise_x3": ("truth.depth_noise_scale",),
    "camera_pos_1cm": ("truth.camera_pos_err_m",),
    "camera_rot_2deg": ("truth.camera_rot_err_deg",),
    "antenna_pos_1cm": ("truth.antenna_pos_err_m",),
    "tag_standoff_2cm": ("truth.tag_standoff_m",),
    "tilted_45deg": ("eval.target_min_tilt_deg",),
    "crowded_35_in_3": ("world.eval_distractors", "eval.scene_piles"),
}
BELIEFS = ("rf", "tool", "camera", "fusion", "env", "train")


# ------------------------------------------------------------------------- the cells


def test_the_stress_config_holds_the_issues_cells_each_a_world_only_change():
    cfg = load_config(ROOT / "configs/eval/stress.yaml")
    assert cfg.eval.experiments == ("stress",) and cfg.eval.n_trials >= 400
    cells = parse_cells(cfg.eval)
    assert {c.name: tuple(o.split("=")[0] for o in c.overrides) for c in cells} == ISSUE_CELLS
    for c in cells:
        cc = cell_config(cfg, c)
        assert all(getattr(cc, s) == getattr(cfg, s) for s in BELIEFS), c.name
        if c.overrides:
            assert cc != cfg, c.name  # the override reached the world
    nominal = cell_config(cfg, cells[0])
    assert nominal == cfg
    by = {c.name: cell_config(cfg, c) for c in cells}
    assert by["rf_sigma_x2"].truth.rf_sigma_scale == (2.0, 2.0)
    assert by["crowded_35_in_3"].world.eval_distractors == (34, 34)
    assert by["crowded_35_in_3"].eval.scene_piles == 3
    assert 1 + by["crowded_35_in_3"].world.eval_distractors[0] <= cfg.world.n_slots  # 35 fit


@pytest.mark.parametrize(
    "overrides, words",
    [
        (("rf.noise_sigma_m=0.02",), "['rf']"),  # a belief: the calibration itself
        (("fusion.stop_move_m=0.05",), "['fusion']"),
        (("eval.n_trials=3",), "eval (beyond"),
        (("truth.no_such_key=1",), "unknown key"),
        (("world.table_height_m=0.05",), "world.table_height_m"),  # the system stands on it
    ],
)
def test_a_cell_that_reaches_beyond_the_world_is_refused(overrides, words):
    cfg = load_config()
    with pytest.raises(ConfigError, match=None) as e:
        cell_config(cfg, StressCell("bad", overrides))
    assert words in str(e.value) and "bad" in str(e.value)


def test_cell_entries_are_parsed_and_checked():
    ec = load_config(
        overrides=["eval.stress_cells=['a', \"b truth.rf_sigma_scale='[2.0, 2.0]'\"]"]
    ).eval
    assert parse_cells(ec) == [
        StressCell("a", ()),
        StressCell("b", ("truth.rf_sigma_scale=[2.0, 2.0]",)),
    ]
    for bad in (["a", "a"], ["a x"], ["key=1"], [""]):
        with pytest.raises(ConfigError):
            parse_cells(load_config(overrides=[f"eval.stress_cells={bad}"]).eval)
    with pytest.raises(ConfigError, match="runs alone"):
        load_config(overrides=["eval.experiments=[stress, fig12]", "eval.stress_cells=[a]"])


# ------------------------------------------------------------------------- targets


def _rows(within=0.9, p90=3.0, travel=0.5, array_p90=8.0):
    rf = {"within_tol": within, "p90_worst_cm": p90, "travel_ratio": travel}
    return {"rfusion": rf, "array": {"p90_worst_cm": array_p90}}


def _passes(cell, **kw):
    return {k: v["pass"] for k, v in judge(cell, _rows(**kw)).items()}


def test_targets_hold_at_their_thresholds_and_fail_past_them():
    at = _passes("nominal", within=0.83, p90=5.0, travel=0.65, array_p90=5.01)
    assert at == dict.fromkeys(TARGETS, True)
    assert not _passes("nominal", within=0.8299)["within_tol"]
    assert not _passes("nominal", p90=5.001)["p90_worst_cm"]
    assert not _passes("nominal", travel=0.6501)["travel_ratio"]
    # the σ ×2 cell has its own worst-axis p90 limit, 6 cm; no other cell does
    assert _passes("rf_sigma_x2", p90=6.0)["p90_worst_cm"]
    assert not _passes("rf_sigma_x2", p90=6.001)["p90_worst_cm"]
    assert not _passes("rf_sigma_x1.5", p90=5.5)["p90_worst_cm"]
    assert judge("rf_sigma_x2", _rows())["p90_worst_cm"]["limit"] == 6.0
    # RFusion must be ahead of the array in the same cell: trailing or level fails
    trail = _passes("nominal", p90=4.0, array_p90=3.9)
    assert trail == {**dict.fromkeys(TARGETS, True), "ahead_of_array_p90": False}
    assert not _passes("nominal", p90=4.0, array_p90=4.0)["ahead_of_array_p90"]
    nan = _passes("nominal", within=float("nan"), p90=float("nan"), travel=float("nan"))
    assert not any(nan.values())  # a figure that could not be measured fails


def _trials(n, err_cm, travel_m, ok, rng, n_ok_ret=None):
    """Hand-made per-trial arrays: 5 scenes × n/5 trials, |error| per axis ``err_cm`` (n, 3)."""
    e = np.abs(err_cm) / 100.0
    ok = np.asarray(ok, bool)
    return {
        "error_x_m": e[:, 0],
        "error_y_m": e[:, 1],
        "error_z_m": e[:, 2],
        "error_m": np.linalg.norm(e, axis=1),
        "travel_m": np.asarray(travel_m, np.float64),
        "success": ok.astype(np.float32),
        "vantage_points": np.full(n, 6.0, np.float32),
        "scene_idx": np.arange(n) % 5,
        "scenario_id": (np.arange(n) % 5).astype(np.float32),
    }


def _cell(rng, n=100, rf_err=1.0, array_err=2.0, n_within=90):
    ok = np.arange(n) < n_within
    rf = _trials(n, rng.normal(0, rf_err, (n, 3)), np.full(n, 0.5), ok, rng)
    ar = _trials(n, rng.normal(0, array_err, (n, 3)), np.full(n, 1.0), np.ones(n), rng)
    pl = _trials(n, rng.normal(0, 1.5, (n, 3)), np.full(n, 0.6), np.ones(n), rng)
    ret = {k: {"success": np.arange(n) < n - 10} for k in ("rfusion", "array", "planner_lam_0.05")}
    return {"main": {"rfusion": rf, "array": ar}, "planner": {"lam_0.05": pl}, "retrieval": ret}


def test_the_report_and_summary_from_hand_made_trials(tmp_path):
    rng = np.random.default_rng(0)
    raw = {
        "nominal": _cell(rng, n_within=83),  # exactly 83 of 100 within the tolerance: holds
        "worse": _cell(rng, rf_err=2.5, array_err=1.0),  # RFusion trails the array
    }
    cells = {"nominal": (), "worse": ("truth.rf_sigma_scale=[2.0,2.0]",)}
    meta = {"device": "cpu", "commit": "x", "trials_per_cell": 20, "planner_lams": [0.05]}
    path, checks = write_stress_report(tmp_path, raw, cells, meta, ["a note"])
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["all_pass"] is False and set(s["cells"]) == set(cells)
    for name, c in s["cells"].items():
        assert set(c["rows"]) == {"rfusion", "array", "planner_lam_0.05"}
        for row in c["rows"].values():
            assert set(row) == ROW_KEYS and row["n_trials"] == 100 and row["success"] == 0.9
        assert set(c["targets"]) == TARGETS and c["overrides"] == list(cells[name])
        assert c["pass"] == all(t["pass"] for t in c["targets"].values())
    nom, worse = s["cells"]["nominal"], s["cells"]["worse"]
    assert nom["rows"]["rfusion"]["within_tol"] == 0.83 and nom["targets"]["within_tol"]["pass"]
    assert nom["rows"]["array"]["travel_ratio"] == 1.0
    assert nom["rows"]["rfusion"]["travel_ratio"] == pytest.approx(0.5)
    assert nom["pass"]
    assert not worse["targets"]["ahead_of_array_p90"]["pass"] and not worse["pass"]
    p90 = np.percentile(raw["worse"]["main"]["rfusion"]["error_x_m"], 90) * 100
    assert worse["rows"]["rfusion"]["p90_x_cm"] == pytest.approx(p90)
    md = path.read_text()
    for text in ("## The grid", "### nominal", "### worse", "truth.rf_sigma_scale", "a note"):
        assert text in md, text
    assert (tmp_path / "stress_grid.png").stat().st_size > 1000
    assert [c["pass"] for c in checks] == [True, False, False]
    before = s["cells"]
    (tmp_path / "summary.json").unlink()
    replot_stress(tmp_path)  # the report again from results.npz and meta.json
    assert json.loads((tmp_path / "summary.json").read_text())["cells"] == before


# ------------------------------------------------------------------------- a tiny suite


@pytest.fixture(scope="module")
def cfg(small_cfg):
    return load_config(data=to_dict(small_cfg), overrides=list(FAST))


@pytest.fixture(scope="module")
def policy_file(tmp_path_factory, cfg, small_eval_bank, small_cell):
    """Fresh (untrained) weights: the suite's machinery is under test, not the policy."""
    env = make_env(cfg, small_eval_bank, small_cell)
    net = make_network((16,), env.num_actions)
    params = init_params(net, jax.random.key(3), env.obs_size)
    fake = SimpleNamespace(
        obs_size=env.obs_size, num_actions=env.num_actions, feature_layout=fusion.feature_slices()
    )
    return export_policy(tmp_path_factory.mktemp("policy") / "policy.npz", params, cfg, fake)


def test_a_world_cell_gets_its_own_env_and_a_scene_cell_shares_the_programs(
    cfg, small_eval_bank, small_cell, policy_file, tmp_path
):
    base = _Base(cfg, tmp_path, str(policy_file), small_cell, small_eval_bank)
    notes = []
    scene = cell_config(cfg, StressCell("tilt", ("eval.target_min_tilt_deg=30",)))
    world = cell_config(cfg, StressCell("sigma", ("truth.rf_sigma_scale=[2.0,2.0]",)))
    c1 = cell_context(base, "tilt", scene, notes)
    c2 = cell_context(base, "sigma", world, notes)
    assert c1.env is base.ctx.env and c1._fns is base.ctx._fns and c1.cfg == scene
    assert c2.env is not base.ctx.env and c2.env.cfg.truth.rf_sigma_scale == (2.0, 2.0)
    assert c2.bank is small_eval_bank and c2.env.cfg.rf == cfg.rf  # the same beliefs
    assert notes == []


def test_a_two_cell_suite_runs_every_row_caches_and_resumes(
    cfg, small_eval_bank, policy_file, tmp_path
):
    tilt = target_tilt_deg(small_eval_bank)
    thr = float(np.sort(tilt)[-2])  # keeps the two most tilted targets' scenes
    assert thr > 0
    bank = save_bank(tmp_path / "bank", small_eval_bank, cfg)
    out = tmp_path / "stress"
    c = load_config(
        data=to_dict(cfg),
        overrides=[
            f"eval.policy={policy_file}",
            f"eval.bank={bank}",
            f"eval.out_dir={out}",
            "eval.policy_rf_only=",
            "eval.planner_lams=[0.05]",
            "eval.experiments=[stress]",
            f"eval.stress_cells=[nominal, 'tilted eval.target_min_tilt_deg={thr!r}']",
        ],
    )
    assert main(c, SimpleNamespace(config=None)) == 0
    s = json.loads((out / "summary.json").read_text())
    assert set(s) >= {"cells", "all_pass", "target_limits", "trials_per_cell", "device", "commit"}
    assert list(s["cells"]) == ["nominal", "tilted"]
    for cell in s["cells"].values():
        assert set(cell["rows"]) == {"rfusion", "array", "planner_lam_0.05"}
        assert set(cell["targets"]) == TARGETS
        for row in cell["rows"].values():
            assert set(row) == ROW_KEYS
            assert 0.0 <= row["within_tol"] <= 1.0 and 0.0 <= row["success"] <= 1.0
    assert s["cells"]["nominal"]["rows"]["rfusion"]["n_trials"] == 5  # one per scenario type
    assert s["cells"]["tilted"]["rows"]["array"]["n_trials"] == 2
    assert (out / "stress_grid.png").stat().st_size > 1000
    assert "### tilted: eval.target_min_tilt_deg=" in (out / "REPORT.md").read_text()
    with np.load(out / "results.npz") as z:
        idx = z["tilted/main/rfusion/scene_idx"]
        for name in ("tilted/main/array", "tilted/planner/lam_0.05"):  # the same trials
            np.testing.assert_array_equal(z[f"{name}/scene_idx"], idx)
        assert z["tilted/retrieval/planner_lam_0.05/success"].shape == idx.shape
    assert np.all(tilt[idx] >= thr) and np.unique(idx).size == 2
    # a cut run resumes: only the missing run is made again, to the same figures
    runs = sorted(p.name for p in (out / "cells" / "tilted").glob("run-*.npz"))
    assert runs == ["run-main.npz", "run-planner.npz", "run-retrieval.npz"]
    for p in (out / "cells" / "tilted").glob("run-retrieval.*"):
        p.unlink()
    kept = (out / "cells" / "nominal" / "run-main.npz").stat().st_mtime_ns
    shutil.move(out / "summary.json", tmp_path / "first.json")
    assert main(c, SimpleNamespace(config=None)) == 0
    assert json.loads((out / "summary.json").read_text())["cells"] == s["cells"]
    assert (out / "cells" / "tilted" / "run-retrieval.npz").exists()
    assert (out / "cells" / "nominal" / "run-main.npz").stat().st_mtime_ns == kept
    assert SCENE_KEYS == ("target_min_tilt_deg", "scene_piles")

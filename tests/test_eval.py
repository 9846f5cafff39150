"""Evaluation on CPU: baseline geometry, the depth-only masked grasp, the abort rule, and a
tiny end-to-end ``rfusion eval`` that writes every table and plot.

One coarse env config (32 x 20 depth, 5 cm voxels, as tests/test_env.py) and one trial batch
shape keep compilation to one localization program per env variant and one grasp program.
"""

import dataclasses
import itertools
import json
import math
import shutil
from pathlib import Path
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from eval_sizes import FAST

from rfusion_jax import fusion
from rfusion_jax.agents.networks import init_params, make_network
from rfusion_jax.cli.eval import main
from rfusion_jax.config import load_config, to_dict
from rfusion_jax.env import make_env
from rfusion_jax.eval import policies as P
from rfusion_jax.eval.baselines import N_ARRAY_POINTS, array_grid, array_target
from rfusion_jax.eval.batched_retrieval import retrieve
from rfusion_jax.eval.diagnostics import explain, fig8_note
from rfusion_jax.eval.experiments import _tables
from rfusion_jax.eval.grasp_view import make_grasp, run_grasp
from rfusion_jax.eval.intervals import scene_bootstrap
from rfusion_jax.eval.pipeline import fingerprint, run_fingerprints
from rfusion_jax.eval.policy_match import (
    SHIPPED_POLICY,
    match_feature_layout,
    policy_path,
    resolve_policy_file,
)
from rfusion_jax.eval.prefixes import prefix_metrics, stop_points
from rfusion_jax.eval.report import stop_criteria, summary
from rfusion_jax.eval.results import load_raw, results_digest, save_raw
from rfusion_jax.geometry import camera_pose
from rfusion_jax.grasping import bare_mask, choose_grasp, fail_probability, grasp_quality
from rfusion_jax.policy_file import export_policy
from rfusion_jax.runtime.policy import load_policy
from rfusion_jax.world.bank import save_bank
from rfusion_jax.world.sampling import SCENARIOS


@pytest.fixture(scope="module")
def cfg(small_cfg):
    return load_config(data=to_dict(small_cfg), overrides=list(FAST))


@pytest.fixture(scope="module")
def env(cfg, small_eval_bank, small_cell):
    return make_env(cfg, small_eval_bank, small_cell)


@pytest.fixture(scope="module")
def policy_file(tmp_path_factory, env, cfg):
    """A Q-network policy file with fresh (untrained) weights: the loader and the rollout are
    under test here, not the policy's quality."""
    net = make_network((16,), env.num_actions)
    params = init_params(net, jax.random.key(3), env.obs_size)
    path = tmp_path_factory.mktemp("policy") / "policy.npz"
    fake_env = SimpleNamespace(
        obs_size=env.obs_size, num_actions=env.num_actions, feature_layout=fusion.feature_slices()
    )
    return export_policy(path, params, cfg, fake_env)


# ------------------------------------------------------------------------- geometry


def test_array_baseline_nine_points_serpentine(cfg):
    grid = array_grid(cfg)
    assert grid.shape == (4, N_ARRAY_POINTS, 3)
    sx, sy = cfg.eval.array_span_xy_m
    cx, cy = cfg.world.workspace_center_xy_m
    for order in grid:
        xs, ys = np.unique(order[:, 0].round(6)), np.unique(order[:, 1].round(6))
        np.testing.assert_allclose(xs, [cx - sx / 2, cx, cx + sx / 2], atol=1e-6)
        np.testing.assert_allclose(ys, [cy - sy / 2, cy, cy + sy / 2], atol=1e-6)
        assert len({tuple(p) for p in order.round(6)}) == 9
        steps = np.linalg.norm(np.diff(order[:, :2], axis=0), axis=-1)
        # serpentine: every step joins grid neighbours (half a span in x or in y)
        assert np.all(np.isclose(steps, sx / 2) | np.isclose(steps, sy / 2))
    # the order starts at the corner nearest the initial pose
    init = np.array([cx + 0.3, cy - 0.4, 0.5], np.float32)
    first = array_target(cfg, init, 0, np.float32(0.0))
    np.testing.assert_allclose(first[:2], [cx + sx / 2, cy - sy / 2], atol=1e-6)


def test_no_rl_vision_square_corners_diagonal_and_side():
    h_diag = P.square_half_side(0.6, "diagonal")
    h_side = P.square_half_side(0.6, "side")
    assert math.isclose(h_side, 0.3) and math.isclose(2 * h_diag * math.sqrt(2), 0.6)
    center = jnp.asarray([0.5, 0.1, 0.0])
    for h, diag, side in ((h_diag, 0.6, 0.6 / math.sqrt(2)), (h_side, 0.6 * math.sqrt(2), 0.6)):
        c = np.asarray(P.square_corners(center, jnp.float32(h), jnp.asarray([0.9, 0.9, 0.5])))
        assert c.shape == (4, 2)
        np.testing.assert_allclose(c.mean(0), [0.5, 0.1], atol=1e-6)
        np.testing.assert_allclose(np.linalg.norm(c[0] - c[2]), diag, atol=1e-5)
        np.testing.assert_allclose(np.linalg.norm(np.diff(c, axis=0), axis=-1), side, atol=1e-5)
        np.testing.assert_allclose(c[0], [0.5 + h, 0.1 + h], atol=1e-6)  # nearest corner first
    with pytest.raises(ValueError, match="diagonal"):
        P.square_half_side(0.6, "area")


# ------------------------------------------------------------------------- grasp


def test_grasp_quality_prefers_a_raised_flat_top():
    z = np.zeros((20, 32), np.float32)
    z[8:13, 12:20] = 0.05  # a 5 cm block on the table
    q = np.asarray(grasp_quality(jnp.asarray(z), jnp.ones(z.shape, bool), 4, 0.02, 0.02))
    i, j = np.unravel_index(np.argmax(q), q.shape)
    assert 8 <= i < 13 and 12 <= j < 20 and q[i, j] > 0.5
    assert q[0, 0] == 0.0  # bare table: nothing to close around
    q_missing = np.asarray(grasp_quality(jnp.asarray(z), jnp.zeros(z.shape, bool), 4, 0.02, 0.02))
    assert np.all(q_missing == 0.0)


def test_grasp_tries_the_item_not_the_table_when_no_pixel_scores(cfg):
    """A slab wider than the fingers fills half the mask, bare table the rest, both under the
    camera's depth noise: no pixel has clearance above the noise floor, and the grasp goes to
    the slab's top (the higher surface), not the table."""
    table = float(cfg.world.table_height_m)
    view = np.array([0.55, 0.0, table + 0.35], np.float32)
    cam_pos, cam_rot = camera_pose(view, np.float32(0.0), cfg.tool, np)
    h, w = int(cfg.camera.height), int(cfg.camera.width)
    flat = np.full((h, w), 1.0, np.float32)
    pts, _ = fusion.backproject(flat, cam_pos, cam_rot, cfg.camera)
    down = cam_rot @ np.array([0.0, 0.0, 1.0])
    assert down[2] < -0.99  # the grasp view looks straight down
    d_table = float(cam_pos[2] - table) / float(cam_pos[2] - pts[0, 2])  # depth to the table
    depth = np.full((h, w), d_table, np.float32)
    est = np.array([view[0], view[1], table], np.float32)
    pts, _ = fusion.backproject(depth, cam_pos, cam_rot, cfg.camera)
    np.testing.assert_allclose(pts[:, 2], table, atol=1e-4)
    rng = np.random.default_rng(0)
    for side in (1.0, -1.0, 1.0, -1.0):  # the slab on either side of the estimate
        slab = (side * (pts[:, 0] - est[0]) > 0.0).reshape(h, w)
        d = np.where(slab, d_table - 0.016, d_table)
        d = (d + rng.normal(size=d.shape) * float(cfg.camera.noise_z2_coef) * d**2).astype(
            np.float32
        )
        g = choose_grasp(cfg, d, cam_pos, cam_rot, est)
        gp = np.asarray(g.grasp_m)
        assert gp[2] > table + 0.01 and side * (gp[0] - est[0]) > 0, gp
        assert float(g.quality) == 0.0 and not bare_mask(cfg, g.mask_top_m)
    g = choose_grasp(cfg, depth, cam_pos, cam_rot, est)
    assert bare_mask(cfg, g.mask_top_m) and int(g.mask_px) > 0


def test_grasp_respects_mask_and_ignores_segmentation(cfg, env, small_eval_bank):
    """The chosen grasp lies inside the mask; relabelling segmentation changes only which slot
    is picked, never the grasp (the choice uses depth only)."""
    ctx = SimpleNamespace(cfg=cfg, cell=env.cell)
    tables = _tables(ctx, small_eval_bank)
    idx = np.arange(5)
    scenes = P.gather_scenes(tables, idx, small_eval_bank.target[idx])
    est = scenes.tag_pos_m.copy()
    est[4] = [cfg.world.workspace_center_xy_m[0] + 0.3, 0.45, 0.0]  # a corner: bare table?
    keys = jax.random.split(jax.random.key(0), 5)
    real = run_grasp(make_grasp(env), scenes, est, keys)

    relabel = SimpleNamespace(
        cfg=env.cfg,
        cell=env.cell,
        geom_active=env.geom_active,
        camera=lambda *a: (lambda d, s: (d, jnp.where(s >= 0, 0, s)))(*env.camera(*a)),
    )
    fake = run_grasp(make_grasp(relabel), scenes, est, keys)
    np.testing.assert_array_equal(real["grasp_m"], fake["grasp_m"])
    np.testing.assert_array_equal(real["quality"], fake["quality"])
    has = real["mask_px"] > 0
    assert has[:4].all()
    d_xy = np.linalg.norm(real["grasp_m"][:, :2] - est[:, :2], axis=-1)
    assert np.all(d_xy[has] <= cfg.eval.mask_radius_m + 1e-4)
    assert np.all((fake["slot"] == 0) | (fake["slot"] == -1))
    assert np.all((real["slot"] >= 0) == (fake["slot"] >= 0))
    # the view's RF range check: an estimate at the tag predicts the measured round trip
    # within the noise; one at a far corner does not
    dr = np.abs(real["check_range_m"] - real["check_expected_m"])
    ok = real["check_valid"].astype(bool)
    assert ok[:4].any()
    assert np.all(dr[:4][ok[:4]] < 0.1), dr
    assert dr[4] > cfg.eval.check_tol_m, dr
    # the depth-only bare-mask check: an estimate at the tag sees its item above the table

    assert not bare_mask(cfg, real["mask_top_m"][:4]).any(), real["mask_top_m"]
    assert np.all(real["mask_top_m"][:4] >= scenes.tag_pos_m[:4, 2] - 0.01)


# ------------------------------------------------------------------------- abort rule


def _scripted_grasp(script, check_off=None, top=None):
    """A grasp function that returns scripted slots (one row per round) with quality 1;
    ``check_off``: per-round (B,) range-check disagreement (m), else no valid check; ``top``:
    per-round (B,) highest surface in the mask (m), else 5 cm (an item under the mask)."""
    calls = {"n": 0}

    def fn(scenes, est, keys, world_keys):  # make_grasp's signature
        r = calls["n"]
        calls["n"] += 1
        b = est.shape[0]
        off = np.zeros(b)
        if check_off is not None:
            off = np.asarray(check_off[min(r, len(check_off) - 1)])
        mask_top = np.full(b, 0.05) if top is None else np.asarray(top[min(r, len(top) - 1)])
        return {
            "slot": np.asarray(script[min(r, len(script) - 1)], np.int32),
            "quality": np.ones(b, np.float32),
            "grasp_m": np.asarray(est),
            "mask_px": np.full(b, 10),
            "mask_top_m": mask_top,
            "view_m": np.asarray(est) + 0.3,
            "check_range_m": 0.6 + off,
            "check_valid": np.full(b, check_off is not None),
            "check_expected_m": np.full(b, 0.6),
        }

    return fn


def test_range_check_relocalizes_before_a_reattempt(cfg, small_eval_bank, small_cell):
    """§5: a new range that disagrees with the estimate re-localizes instead of grasping (not
    before the first attempt, at most eval.max_relocalizations times); one that agrees does not."""
    c = load_config(
        data=to_dict(cfg),
        overrides=["eval.grasp_fail_min=0.0", "eval.max_picks=8", "eval.max_relocalizations=2"],
    )
    assert c.eval.relocalize_check == "range"
    bank = small_eval_bank.take(np.array([0, 1]))
    tgt = bank.target.astype(np.int64)
    far = c.eval.check_tol_m + 0.05
    # every round: trial 0 grasps nothing; trial 1's check always disagrees
    calls = []

    def reloc(live, view, need):
        calls.append(need.copy())
        return np.full((2, 3), 0.5, np.float32)

    out = retrieve(
        c,
        small_cell,
        _scripted_grasp([[-1, -1]], check_off=[[0.0, far]]),
        bank,
        tgt,
        np.zeros((2, 3)),
        0,
        reloc,
    )
    assert [n.tolist() for n in calls] == [[False, True], [False, True]]
    assert out["relocalizations"].tolist() == [0, 2]
    assert out["aborted"].tolist() == [True, True]
    # trial 1: round 0 grasps, rounds 1-2 re-localize, rounds 3-4 grasp → aborted after 3
    assert out["failed_grasps"].tolist() == [3, 3] and out["attempts"].tolist() == [3, 3]


def test_bare_mask_relocalizes_from_the_first_attempt(cfg, small_eval_bank, small_cell):
    """A depth image with nothing but table under the mask re-localizes instead of grasping,
    the first attempt too (at most eval.max_relocalizations times, shared with the range check);
    an item under the mask, or eval.relocalize_bare=false, grasps."""
    table = float(cfg.world.table_height_m)
    assert bare_mask(cfg, np.array([table, table + 0.005, -np.inf])).all()
    assert not bare_mask(cfg, np.array([table + 0.01, table + 0.05])).any()
    bank = small_eval_bank.take(np.array([0, 1]))
    tgt = bank.target.astype(np.int64)
    top = [[table, table + 0.05]]  # trial 0: bare table every round; trial 1: an item
    for on, relocs, attempts in ((True, [2, 0], [3, 3]), (False, [0, 0], [3, 3])):
        c = load_config(
            data=to_dict(cfg),
            overrides=[
                "eval.grasp_fail_min=0.0",
                "eval.max_picks=8",
                "eval.max_relocalizations=2",
                f"eval.relocalize_bare={str(on).lower()}",
            ],
        )
        calls = []

        def reloc(live, view, need, calls=calls):
            calls.append(need.copy())
            return np.full((2, 3), 0.5, np.float32)

        out = retrieve(
            c,
            small_cell,
            _scripted_grasp([[-1, -1]], top=top),
            bank,
            tgt,
            np.zeros((2, 3)),
            0,
            reloc,
        )
        assert out["relocalizations"].tolist() == relocs
        assert [n.tolist() for n in calls] == [[True, False]] * relocs[0]
        assert out["attempts"].tolist() == attempts and out["aborted"].all()


def test_abort_after_three_empty_grasps_wrong_item_is_a_pick(cfg, small_eval_bank, small_cell):
    c = load_config(data=to_dict(cfg), overrides=["eval.grasp_fail_min=0.0", "eval.max_picks=8"])
    bank = small_eval_bank.take(np.array([0, 1]))
    tgt = bank.target.astype(np.int64)
    other = np.array(
        [np.flatnonzero(bank.active[i] & (np.arange(bank.n_slots) != tgt[i]))[0] for i in range(2)]
    )
    # trial 0: nothing ×3 → aborted; trial 1: nothing, nothing, wrong item, nothing ×2, target
    script = [[-1, -1], [-1, -1], [-1, other[1]], [-1, -1], [-1, -1], [-1, tgt[1]]]
    out = retrieve(
        c,
        small_cell,
        _scripted_grasp(script),
        bank,
        tgt,
        np.zeros((2, 3)),
        0,
        lambda live, view, need: np.zeros((2, 3), np.float32),
    )
    assert out["aborted"].tolist() == [True, False]
    assert out["success"].tolist() == [False, True]
    assert out["failed_grasps"].tolist() == [3, 4]
    assert out["picks"].tolist() == [0, 2] and out["wrong_picks"].tolist() == [0, 1]
    assert out["attempts"].tolist() == [3, 6]


def test_layout1_policy_reads_the_leading_features_of_a_layout2_env(cfg, tmp_path):
    c2 = load_config(overrides=["env.stop_features=true"])
    n1, n2, na = fusion.feature_size(cfg), fusion.feature_size(c2), 75
    env1 = SimpleNamespace(obs_size=n1, num_actions=na, feature_layout=fusion.layout_meta(cfg))
    env2 = SimpleNamespace(obs_size=n2, num_actions=na, feature_layout=fusion.layout_meta(c2))
    net = make_network((8,), na)
    p1 = export_policy(tmp_path / "l1.npz", init_params(net, jax.random.key(0), n1), cfg, env1)
    p2 = export_policy(tmp_path / "l2.npz", init_params(net, jax.random.key(1), n2), c2, env2)
    w, m, _ = P.load_q(p1, env2)
    assert w[0][0].shape == (n2, 8) and m.shape == (n2,) and not m[n1:].any()
    obs = np.random.default_rng(0).normal(size=(4, n2)).astype(np.float32)
    w1, m1, _ = P.load_q(p1, env1)
    np.testing.assert_allclose(  # the appended features change nothing
        np.asarray(P.q_forward(w, jnp.asarray(m), jnp.asarray(obs))),
        np.asarray(P.q_forward(w1, jnp.asarray(m1), jnp.asarray(obs[:, :n1]))), atol=1e-5,
    )  # fmt: skip
    with pytest.raises(ValueError, match="another layout"):
        P.load_q(p2, env1)  # a layout-2 policy never runs on layout 1
    assert match_feature_layout(cfg, str(p1)) == (cfg, None)
    c, note = match_feature_layout(cfg, str(p2))
    assert c.env.stop_features and "layout 2" in note


SHIPPED = sorted(Path(__file__).resolve().parents[1].glob("policies/**/policy.npz"))


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: str(p.parent.name))
def test_each_shipped_policy_gets_its_own_layout_from_the_paper_eval(path):
    """`rfusion eval` turns on exactly the optional features a shipped policy was trained
    with, so its input size and feature names match; its metadata names no machine path."""
    root = Path(__file__).resolve().parents[1]
    meta = load_policy(path).meta
    c, _ = match_feature_layout(load_config(root / "configs/eval/paper.yaml"), str(path))
    layout = [(str(n), int(k)) for n, k in meta["feature_layout"]["layout"]]
    assert [(n, int(k)) for n, k in fusion.feature_layout(c)] == layout
    assert fusion.feature_size(c) == meta["obs_size"]
    assert fusion.layout_version(c) == meta["feature_layout"]["version"]
    text = json.dumps(meta)
    assert "/tmp/" not in text and "/home/" not in text and "/work/" not in text


def test_the_paper_config_names_shipped_policies_found_from_any_directory(tmp_path, monkeypatch):

    root = Path(__file__).resolve().parents[1]
    c = load_config(root / "configs/eval/paper.yaml")
    monkeypatch.chdir(tmp_path)
    assert Path(policy_path(c.eval)) == root / "policies" / SHIPPED_POLICY / "policy.npz"
    assert resolve_policy_file(c.eval.policy_rf_only) == root / c.eval.policy_rf_only / "policy.npz"
    with pytest.raises(FileNotFoundError, match="no policy at policies/none"):
        resolve_policy_file("policies/none")


def test_fail_probability_is_monotone(cfg):
    p = fail_probability(np.linspace(0, 1, 5), cfg.eval)
    assert np.all(np.diff(p) < 0)
    assert math.isclose(p[0], cfg.eval.grasp_fail_max) and math.isclose(
        p[-1], cfg.eval.grasp_fail_min
    )


def test_resume_fingerprint_keys_on_bank_contents_not_its_path(
    cfg, small_eval_bank, policy_file, tmp_path
):
    def fp(bank_path, bank):
        c = cfg.replace(eval=dataclasses.replace(cfg.eval, bank=bank_path))
        return fingerprint(c, [policy_file], bank)

    assert fp("a/bank.npz", small_eval_bank) == fp("b/moved.npz", small_eval_bank)
    pos = small_eval_bank.obj_pos.copy()
    pos[0, 0, 0] += 1e-3
    other = dataclasses.replace(small_eval_bank, obj_pos=pos)
    assert fp("a/bank.npz", other) != fp("a/bank.npz", small_eval_bank)
    # the policy file's bytes count, not its path: a copy of it matches its cached runs

    copy = tmp_path / "elsewhere" / Path(policy_file).name
    copy.parent.mkdir()
    shutil.copy(policy_file, copy)
    for f in Path(policy_file).parent.glob(Path(policy_file).stem + ".*"):
        shutil.copy(f, copy.parent / f.name)
    c_moved = cfg.replace(eval=dataclasses.replace(cfg.eval, policy=str(copy)))
    assert fingerprint(c_moved, [str(copy)], small_eval_bank) == fp("a/bank.npz", small_eval_bank)


def test_localization_runs_do_not_key_on_the_retrieval_settings(cfg, small_eval_bank, policy_file):
    """A changed grasp model re-runs only the retrieval runs (eval.resume); a changed env or
    fusion setting re-runs everything."""
    base = run_fingerprints(cfg, [policy_file], small_eval_bank)
    grasp = load_config(data=to_dict(cfg), overrides=["eval.grasp_fail_max=0.4"])
    g = run_fingerprints(grasp, [policy_file], small_eval_bank)
    assert g["main"] == base["main"] and g["table1"] == base["table1"]
    assert g["*"] != base["*"]
    env = load_config(data=to_dict(cfg), overrides=["env.max_rotations=3"])
    e = run_fingerprints(env, [policy_file], small_eval_bank)
    assert e["main"] != base["main"] and e["*"] != base["*"]
    assert e["planner"] != base["planner"]
    # the planner's rows do not read the policy: another policy file re-runs all but them
    other = run_fingerprints(cfg, [], small_eval_bank)
    assert other["planner"] == base["planner"] and other["main"] != base["main"]


# ------------------------------------------------------------------------- end to end


# the summary.json keys
HEADLINE_KEYS = (
    "travel_ratio_vs_array",
    "median_error_cm",
    "p90_error_cm_x",
    "p90_error_cm_y",
    "p90_error_cm_z",
    "success_rate_min_scenario",
    "ablation_travel_m",
    "trials_per_cell",
    "device",
    "commit",
)


def assert_headline_keys(s: dict) -> None:
    missing = [k for k in HEADLINE_KEYS if k not in s]
    assert not missing, missing
    assert set(s["ablation_travel_m"]) >= {"no_rl_vision", "rl_no_vision"}


def test_small_eval_writes_every_table_and_plot(cfg, small_eval_bank, policy_file, tmp_path):
    bank = save_bank(tmp_path / "bank", small_eval_bank, cfg)
    out = tmp_path / "report"
    c = load_config(
        data=to_dict(cfg),
        overrides=[
            f"eval.policy={policy_file}",
            f"eval.policy_rf_only={policy_file}",
            f"eval.bank={bank}",
            f"eval.out_dir={out}",
            "eval.table1_angles_deg=[0.0, 90.0]",
            "eval.fig10_errors_cm=[1.0, 8.0]",
            "eval.planner_lams=[0.05]",
        ],
    )
    assert main(c, SimpleNamespace(config=None)) == 0
    assert_planner_rows(out, c.eval.planner_lams)
    md = (out / "REPORT.md").read_text()
    for head in (
        "Fig. 8",
        "Fig. 9",
        "Fig. 10",
        "Fig. 11",
        "Fig. 12 and 13",
        "Fig. 14",
        "Table 1",
        "Table 2",
        "Headline checks",
        "Where the travel goes",
    ):
        assert head in md, head
    split = json.loads((out / "tables.json").read_text())["travel_split"]
    for name in ("rfusion", "array"):  # the last leg is part of the travel, and goes down
        r = split[name]
        assert 0 < r["leg_vertical_m"] <= r["leg_m"] and 0 < r["path_m"] < r["travel_m"], r
    for png in (
        "fig8_vantage_points",
        "fig9_stopping",
        "fig10_retrieval_efficiency",
        "fig11_error_cdf",
        "fig12_travel_cdf",
        "fig13_ablations",
        "fig14_picks",
        "table1_orientation",
    ):
        assert (out / f"{png}.png").stat().st_size > 1000, png
    s = json.loads((out / "summary.json").read_text())
    assert_headline_keys(s)
    with np.load(out / "results.npz") as z:
        names = set(z.files)
        travel = z["main/array/travel_m"]
        vp = z["main/array/vantage_points"]
        sq = z["main/no_rl_vision/vantage_points"]
    assert {
        "main/rfusion/error_m",
        "fixed13/hist_est_m",
        "retrieval/picks",
        "table1/without_rotation/90/error_m",
        "fig10/8/success",
        "ceiling/success",
        "ceiling/scenario_id",
    } <= names
    # Table 2's ceiling: the same trials retrieved from the true tag + the paper's median error
    assert "ceiling: rate from tag + 1.1 cm" in md
    with np.load(out / "results.npz") as z:  # the same trials as the main run
        ceil_ok, ceil_sid = z["ceiling/success"], z["ceiling/scenario_id"]
        np.testing.assert_array_equal(ceil_sid, z["main/rfusion/scenario_id"])
    ceil = json.loads((out / "tables.json").read_text())["table2_ceiling"]["scenarios"]
    assert sorted(ceil) == sorted(SCENARIOS[i] for i in np.unique(ceil_sid))
    for i in np.unique(ceil_sid):
        row = ceil[SCENARIOS[i]]
        assert row["n"] == (ceil_sid == i).sum() and row["success"] == ceil_ok[ceil_sid == i].sum()
        assert row["rate"] == pytest.approx(ceil_ok[ceil_sid == i].mean())
    rates = [ceil_ok[ceil_sid == i].mean() for i in np.unique(ceil_sid)]
    assert s["success_rate_min_scenario_ceiling"] == pytest.approx(min(rates))
    with np.load(out / "results.npz") as z:
        ab, last = z["retrieval/aborted"], z["retrieval/last_empty_type"]
    assert np.all(last[ab] >= -1)  # an aborted trial had empty grasps, on an item or the table
    assert travel.shape == (5,) and np.all(travel > 0.5)
    assert np.all(vp == N_ARRAY_POINTS + 1)  # the reset's pose + 9 array points
    assert np.all(sq == 5)  # no-RL-vision stops after the 5th measurement
    # Fig. 9 reads stopped episodes off the 13-point run: at the default rule (4 cm, 2x) they
    # must be the main RFusion run itself (same trial keys, the policy never sees the rule)

    raw = load_raw(out / "results.npz")
    pm = prefix_metrics(c, raw["fixed13"])
    n_stop = stop_points(c, raw["fixed13"], pm, c.fusion.stop_move_m, c.fusion.stop_consecutive)
    rows = np.arange(n_stop.size)
    np.testing.assert_array_equal(n_stop, raw["main"]["rfusion"]["vantage_points"])
    np.testing.assert_allclose(
        pm["travel_m"][rows, n_stop - 1], raw["main"]["rfusion"]["travel_m"], rtol=1e-5, atol=1e-5
    )
    np.testing.assert_allclose(
        pm["error_m"][rows, n_stop - 1], raw["main"]["rfusion"]["error_m"], rtol=1e-5, atol=1e-5
    )
    # a criterion that stops later (smaller X, more k) never has a shorter path, and its travel
    # is shorter only by as much as the grasp point over its later estimate moved
    gp = raw["fixed13"]["hist_est_m"].astype(np.float64)  # the grasp point is the estimate + up
    crit = list(itertools.product((1.0, 4.0, 6.0), (2, 3)))
    at = {(x, k): stop_points(c, raw["fixed13"], pm, x / 100, k) - 1 for x, k in crit}
    for (x1, k1), (x2, k2) in itertools.product(crit, repeat=2):
        if x2 > x1 or k2 < k1:  # (x2, k2) is the stricter rule: it stops later
            continue
        i1, i2 = at[x1, k1], at[x2, k2]
        shift = np.linalg.norm(gp[rows, i2] - gp[rows, i1], axis=-1)
        assert np.all(i2 >= i1)
        assert np.all(pm["path_m"][rows, i2] >= pm["path_m"][rows, i1])
        assert np.all(pm["travel_m"][rows, i2] >= pm["travel_m"][rows, i1] - shift - 1e-5)

    # a second call reuses the cached runs (eval.resume) and writes the same tables
    before = (out / "tables.json").read_text()
    assert sorted(p.name for p in out.glob("run-*.npz")) == [
        f"run-{n}.npz"
        for n in ("ceiling", "fig10", "fixed13", "main", "planner", "retrieval", "table1")
    ]
    assert main(c, SimpleNamespace(config=None)) == 0
    assert (out / "tables.json").read_text() == before

    # the error tail by tag tilt: every RFusion and array trial in exactly one bin
    t = json.loads((out / "tables.json").read_text())
    tail = t["tail_by_tilt"]
    assert "Error tail by the tag's tilt" in md and set(tail) == {"rfusion", "array"}
    for name in tail:
        assert sum(r["trials"] for r in tail[name].values()) == len(raw["main"][name]["error_m"])

    # the Fig. 8 note: only when 3 points are 2x or more off the paper's error, and it counts
    # the trials whose first 3 points all read the tag from the raw 13-point run

    suite = {"raw": raw}
    t["fig8"]["error_cm"][2]["median"] = 100.0
    note = fig8_note(c, suite, t)
    share = np.asarray(raw["fixed13"]["hist_valid"], bool)[:, :3].all(1).mean()
    assert len(note) == 1 and f"Only {share:.0%} of trials" in note[0]
    f13 = raw["fixed13"]
    d1 = np.linalg.norm(f13["hist_tool_m"][:, 0] - f13["tag_pos_m"], axis=-1)
    assert f"a median {np.median(d1):.2f} m from the tag" in note[0]
    t["fig8"]["error_cm"][2]["median"] = 1.5  # under 2x the paper's 1.0 cm
    assert fig8_note(c, suite, t) == []


def test_travel_note_names_distinct_points_and_the_papers_own_ratio():
    rf = {
        "vantage_points": np.array([9.0, 10.0, 11.0]),
        "n_distinct": np.array([6.0, 7.0, 8.0]),
        "error_m": np.array([0.01, 0.02, 0.01]),
        "valid_measurements": np.array([8.0, 9.0, 8.0]),
    }
    suite = {"raw": {"main": {"rfusion": rf}}}
    failed = [{"check": "median travel RFusion / array", "pass": False}]
    (note,) = explain({}, failed, suite, None)
    assert "median of 10 vantage points (7 distinct)" in note
    assert "make 0.511×" in note  # 1.18 / 2.31 m, from paper_results.json
    assert explain({}, [{"check": "median travel RFusion / array", "pass": True}], suite) == []


def test_the_committed_paper_report_is_consistent_and_complete():
    """reports/paper (what users read first): its summary.json holds the issue's headline keys,
    at >= 1000 trials per cell, and equals what report.summary makes from its own tables.json;
    its per-scenario success counts add up to its per-trial results."""
    rep = Path(__file__).resolve().parents[1] / "reports" / "paper"
    s = json.loads((rep / "summary.json").read_text())
    t = json.loads((rep / "tables.json").read_text())
    meta = json.loads((rep / "meta.json").read_text())["meta"]
    assert_headline_keys(s)
    assert s["trials_per_cell"] >= 1000
    assert summary(t, meta) == s
    raw = load_raw(rep / "results.npz")
    ret, main = raw["retrieval"], raw["main"]["rfusion"]
    for name, row in t["table2"].items():
        sel = np.asarray(main["scenario_id"]) == SCENARIOS.index(name)
        assert row["n"] == sel.sum() >= 1000
        assert row["success"] == int(np.asarray(ret["success"])[sel].sum())
        assert row["aborted"] == int(np.asarray(ret["aborted"])[sel].sum())


def assert_planner_rows(rep: Path, lams: tuple) -> None:
    """A report folder's planner rows and scene-bootstrap intervals: one row per λ, on the
    main trials; the intervals are what ``intervals.scene_bootstrap`` makes from results.npz
    with the report's resamples and seed; the point values are the report's own figures;
    REPORT.md and summary.json show them."""
    t = json.loads((rep / "tables.json").read_text())
    s = json.loads((rep / "summary.json").read_text())
    md = (rep / "REPORT.md").read_text()
    raw = load_raw(rep / "results.npz")
    names = sorted(f"lam_{float(lam):g}" for lam in lams)
    assert names and sorted(raw["planner"]) == names == sorted(t["planner"])
    rows = {"rfusion": raw["main"]["rfusion"], "array": raw["main"]["array"]}
    rows |= {f"planner_{n}": raw["planner"][n] for n in names}
    for r in rows.values():
        np.testing.assert_array_equal(r["scene_idx"], raw["main"]["array"]["scene_idx"])
    iv = t["intervals"]
    assert iv["level"] == 0.9 and iv["n_resamples"] >= 1000
    assert iv["n_scenes"] == np.unique(raw["main"]["array"]["scene_idx"]).size
    again = scene_bootstrap(rows, n_resamples=iv["n_resamples"], seed=iv["seed"])
    assert iv["rows"] == json.loads(json.dumps(again))
    for name, r in iv["rows"].items():
        st = t["fig13"].get(name) or t["planner"][name.removeprefix("planner_")]
        assert r["median_travel_m"]["value"] == pytest.approx(st["travel_m"]["median"])
        assert all(v["lo"] <= v["hi"] for v in r.values())
        cells = f"| {name} | " + ("—" if name in t["fig13"] else f"{st['lam']:g}")
        assert f"{cells} | {r['travel_ratio']['value']:.3f} [{r['travel_ratio']['lo']:.3f}, " in md
        assert s["intervals"][name]["travel_ratio"] == [r["travel_ratio"][q] for q in ("lo", "hi")]
    ratio = iv["rows"]["rfusion"]["travel_ratio"]["value"]
    assert ratio == pytest.approx(t["fig12"]["travel_ratio_median"])
    for ax in "xyz":
        assert iv["rows"]["rfusion"][f"p90_{ax}_cm"]["value"] == pytest.approx(
            t["fig11"][ax]["p90"]
        )
    assert "| no planner row dominates RFusion |" in md and "## The geometry planner" in md


PAPER_REPORT = Path(__file__).resolve().parents[1] / "reports" / "paper"


def test_the_committed_reports_fig9_reads_each_criterion_at_its_own_stop():
    """reports/paper's Fig. 9 rows are what ``report.stop_criteria`` makes from its own
    13-point run: each criterion's travel, error and vantage points at that criterion's stop."""
    t = json.loads((PAPER_REPORT / "tables.json").read_text())
    cfg = load_config(PAPER_REPORT.parents[1] / "configs" / "eval" / "paper.yaml")
    f13 = load_raw(PAPER_REPORT / "results.npz")["fixed13"]
    rows = stop_criteria(cfg, f13, prefix_metrics(cfg, f13))
    assert set(rows) == set(t["fig9"])
    for name, r in t["fig9"].items():
        for f in ("travel_m", "error_cm", "vantage_points"):
            for q in ("median", "p10", "p90", "mean"):
                assert rows[name][f][q] == pytest.approx(r[f][q], rel=1e-6, abs=1e-6), (name, f)
        if "path_m" in r:  # reports made since the path column came
            assert rows[name]["path_m"]["median"] == pytest.approx(r["path_m"]["median"])
            assert rows[name]["vs_chosen"] == pytest.approx(r["vs_chosen"])


def test_the_committed_paper_report_has_the_planner_rows_and_intervals():
    t = json.loads((PAPER_REPORT / "tables.json").read_text())
    if "intervals" not in t:
        pytest.skip(
            "reports/paper predates eval.planner_lams and the bootstrap intervals: re-run "
            "`rfusion eval --config configs/eval/paper.yaml` on a GPU (docs/paper-suite.md)"
        )
    cfg = load_config(PAPER_REPORT.parents[1] / "configs" / "eval" / "paper.yaml")
    assert_planner_rows(PAPER_REPORT, cfg.eval.planner_lams)


def test_results_digest_sees_the_per_trial_values_not_the_zip(tmp_path):
    """Equal per-trial arrays give equal digests whatever order they were saved in (another
    device's run of the same command); one flipped value or a renamed field changes it."""
    a = {"main": {"rfusion": {"error_m": np.arange(6, dtype=np.float32), "n": np.ones(3)}}}
    b = {"main": {"rfusion": {"n": np.ones(3), "error_m": np.arange(6, dtype=np.float32)}}}
    save_raw(tmp_path / "a.npz", {"raw": a})
    save_raw(tmp_path / "b.npz", {"raw": b})
    assert results_digest(tmp_path / "a.npz") == results_digest(tmp_path / "b.npz")
    a["main"]["rfusion"]["error_m"][3] += np.float32(1e-7) * 3
    save_raw(tmp_path / "c.npz", {"raw": a})
    assert results_digest(tmp_path / "c.npz") != results_digest(tmp_path / "b.npz")
    save_raw(tmp_path / "d.npz", {"raw": {"main": {"rfusion": {"err": b["main"]["rfusion"]["n"]}}}})
    assert results_digest(tmp_path / "d.npz") != results_digest(tmp_path / "b.npz")

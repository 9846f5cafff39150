"""Retrieval env on CPU: one env shape compiled once per session (64 envs × 100 steps with the
batched auto-reset), then smoke, reach, determinism, auto-reset and CPU-reference parity
checks on its outputs."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rfusion_jax.actions import tool_box
from rfusion_jax.config import load_config
from rfusion_jax.env import make_env
from rfusion_jax.env.core import METRIC_NAMES
from rfusion_jax.env.wrappers import AutoReset, BatchedAutoReset

N_ENVS, N_STEPS = 64, 100
# a coarse voxel grid (5 cm: 14 x 20 x 6) and a small image keep the CPU test quick
ENV_OVERRIDES = ("camera.width=32", "camera.height=20", "camera.noise=false", "fusion.voxel_m=0.05")


@pytest.fixture(scope="session")
def env_cfg(small_cfg):
    from rfusion_jax.config import to_dict

    return load_config(data=to_dict(small_cfg), overrides=list(ENV_OVERRIDES))


@pytest.fixture(scope="session")
def env(env_cfg, small_bank, small_cell):
    return make_env(env_cfg, small_bank, small_cell)


@pytest.fixture(scope="session")
def rollout(env):
    """jit(reset + scan of N_STEPS auto-reset steps, vmapped) with given actions.

    Single-env ``AutoReset`` under vmap (the env's step and reset share one compiled visit);
    the trainer's ``BatchedAutoReset`` is checked against it on the toy env below."""
    auto = AutoReset(env)

    def run(key, actions):
        state = jax.vmap(auto.reset)(jax.random.split(key, N_ENVS))

        def body(s, a):
            out = {"key": s.data.key, "prev_init": s.data.init_pos_m}
            s = jax.vmap(auto.step)(s, a)
            out.update(
                obs=s.obs,
                reward=s.reward,
                done=s.done,
                metrics=s.metrics,
                terminal_obs=s.info["terminal_obs"],
                tool=s.data.tool_pos_m,
                z_min=s.data.z_min_m,
                init=s.data.init_pos_m,
            )
            return s, out

        _, outs = jax.lax.scan(body, state, actions)
        return state, outs

    return jax.jit(run)


@pytest.fixture(scope="session")
def actions():
    rng = np.random.default_rng(0)
    return jnp.asarray(rng.integers(0, 75, (N_STEPS, N_ENVS)), jnp.int32)


@pytest.fixture(scope="session")
def run0(rollout, actions):
    first, outs = rollout(jax.random.PRNGKey(0), actions)
    return jax.tree_util.tree_map(np.asarray, (first, outs))


def test_smoke_finite_shapes_and_episodes_end(env, run0):
    first, outs = run0
    assert env.obs_size == env.feature_layout["size"] == first.obs.shape[-1]
    assert outs["obs"].shape == (N_STEPS, N_ENVS, env.obs_size)
    assert env.num_actions == 75
    assert np.isfinite(outs["obs"]).all() and np.isfinite(outs["terminal_obs"]).all()
    assert np.isfinite(outs["reward"]).all()
    assert set(METRIC_NAMES) <= set(outs["metrics"])
    for k, v in outs["metrics"].items():
        assert v.shape == (N_STEPS, N_ENVS) and np.isfinite(v).all(), k
    done = outs["done"]
    # every env finishes several episodes (≤ T - 1 = 12 steps each); rewards only on done
    assert (done.sum(0) >= N_STEPS // env.max_episode_steps).all()
    assert np.all(outs["reward"][~done] == 0.0)
    m = {k: v[done] for k, v in outs["metrics"].items()}
    assert np.all((m["vantage_points"] >= 2) & (m["vantage_points"] <= env.max_vantage_points))
    assert np.all(m["travel_m"] > 0) and np.all(m["error_m"] <= m["error_center_m"] + 1e-6)
    assert set(np.unique(m["success"])) <= {0.0, 1.0}
    # reward = success * (ζ − β d − η N), from the metrics
    c = env.cfg.env
    want = m["success"] * (c.zeta - c.beta * m["travel_m"] - c.eta * m["vantage_points"])
    assert np.allclose(outs["reward"][done], want, atol=1e-5)


def test_auto_reset_draws_fresh_scenes(run0):
    _, outs = run0
    done = outs["done"]
    # the obs after a done is the new episode's first one, not the terminal obs
    assert np.all(np.any(outs["obs"][done] != outs["terminal_obs"][done], axis=-1))
    # a fresh initial pose after every done (never a replay of one cached first state)
    assert np.all(np.any(outs["init"][done] != outs["prev_init"][done], axis=-1))
    firsts = outs["obs"][done]
    assert len(np.unique(np.round(firsts, 5), axis=0)) > 0.9 * len(firsts)
    # within an episode the initial pose stays
    assert np.all(outs["init"][~done] == outs["prev_init"][~done])


def test_actions_never_leave_the_workspace(env_cfg, run0):
    _, outs = run0
    lo, hi = tool_box(env_cfg)
    tool = outs["tool"]
    assert np.all(tool >= lo - 1e-5) and np.all(tool <= hi + 1e-5)
    assert np.all(tool[..., 2] >= outs["z_min"] - 1e-5)
    assert np.all(outs["z_min"] >= lo[2] - 1e-6) and np.all(outs["z_min"] <= hi[2] + 1e-6)


def test_same_key_same_episode(rollout, actions, run0):
    first, outs = jax.tree_util.tree_map(np.asarray, rollout(jax.random.PRNGKey(0), actions))
    np.testing.assert_array_equal(outs["obs"], run0[1]["obs"])
    np.testing.assert_array_equal(outs["metrics"]["travel_m"], run0[1]["metrics"]["travel_m"])
    # different keys (the envs of one batch) give different episodes
    assert len(np.unique(np.round(first.obs, 5), axis=0)) == N_ENVS


N_REPLAY = 12  # first episodes replayed on the CPU reference


def test_cpu_reference_gives_the_same_features(env, env_cfg, small_bank, small_cell, actions, run0):
    """Replay the first episode of N_REPLAY envs on MuJoCo C + NumPy with the same scenes,
    poses and draws: the features agree (float32 rounding; depth noise is off in this config).

    The k-means is one Array-API code under both, but its seeding floors D² weights on a voxel
    grid and its first assignment measures grid points against grid-point seeds, so some
    decisions sit exactly on a boundary that XLA's float32 and NumPy's may take either way;
    the clusters (and the features and fused estimate built on them) then differ. Where a
    float64 k-means of this file (:func:`_kmeans_f64`) finds every decision clear of rounding,
    the clusters must be its own and both envs' cluster features agree to 1e-3; elsewhere
    they may differ, on few steps."""
    from rfusion_jax.env.cpu_reference import CpuReferenceEnv
    from rfusion_jax.env.retrieval import visit_draws
    from rfusion_jax.fusion import cluster_candidates
    from rfusion_jax.fusion.clusters import capped_candidates

    first, outs = run0
    ref = CpuReferenceEnv(env_cfg, small_bank, small_cell, n_threads=1)
    to_np = lambda t: jax.tree_util.tree_map(np.asarray, t)  # noqa: E731

    def draws(key):
        _, rf, km, _ = visit_draws(env_cfg, key)
        return to_np(rf), np.asarray(km), None

    # an undetermined estimate (< 3 valid ranges) is not unique: float rounding may move it
    # anywhere along the ring, so estimate-derived features (and the episode's travel and
    # success, which read the final estimate) are compared once it is determined
    sl = env.feature_layout_slices
    est = np.zeros(env.obs_size, bool)
    est[sl["estimate_rel"]] = est[sl["estimate_quality"]] = True
    ok_idx = sl["estimate_quality"].start
    clus = np.zeros(env.obs_size, bool)
    clus[sl["rf_dop"]] = clus[sl["displacement"]] = True
    est &= ~clus
    rest = ~est & ~clus
    n_iters = int(env_cfg.fusion.kmeans_iters)
    steps = agree = clear = n_ok = 0

    def same(a, b, data, km):
        """The features of one vantage point: the reference's ``a``, the JAX env's ``b``."""
        nonlocal steps, agree, clear, n_ok
        np.testing.assert_allclose(a[rest], b[rest], atol=1e-3)
        assert a[ok_idx] == b[ok_idx]
        pts, mask = capped_candidates(data.fusion, env_cfg)
        c64, n64, is_clear = _kmeans_f64(pts, mask, km, n_iters)
        is_clear &= bool(mask.any())
        same_clusters = bool(np.abs(a[clus] - b[clus]).max() <= 1e-3)
        if is_clear:  # every decision clear of rounding: no flip in either env
            cl = cluster_candidates(data.fusion, env_cfg, km)
            np.testing.assert_array_equal(cl.counts, n64)
            np.testing.assert_allclose(cl.centers_m[n64 > 0], c64[n64 > 0], atol=1e-5)
            x_u = c64[n64 > 0].mean(0)  # Eq. 6: (p_gripper − mean C) / 0.5 m
            np.testing.assert_allclose(
                a[sl["displacement"]], (data.tool_pos_m - x_u) / 0.5, atol=1e-5
            )
            assert same_clusters, np.abs(a[clus] - b[clus]).max()
        if b[ok_idx] > 0.5 and same_clusters:  # locate_fused reads the clusters too
            np.testing.assert_allclose(a[est], b[est], atol=1e-3)
            n_ok += 1
        steps, agree, clear = steps + 1, agree + same_clusters, clear + is_clear
        return b[ok_idx] > 0.5 and same_clusters

    keys = jax.random.split(jax.random.PRNGKey(0), N_ENVS)
    for e in range(N_REPLAY):
        scene = jax.tree_util.tree_map(lambda x, e=e: x[e], first.data.scene)
        d0 = draws(jax.random.split(keys[e], 3)[0])
        data, obs, *_ = ref.start(scene, first.data.init_pos_m[e], d0)
        # the fused voxel state (seen-empty, ring disagreements, counts) agrees exactly
        fj = jax.tree_util.tree_map(lambda x, e=e: np.asarray(x[e]), first.data.fusion)
        for f in ("vis", "counts", "n_valid", "n_views"):
            np.testing.assert_array_equal(np.asarray(getattr(data.fusion, f)), getattr(fj, f))
        same(obs, first.obs[e], data, d0[1])
        t = 0
        while True:
            d_t = draws(jax.random.split(jnp.asarray(outs["key"][t, e]))[0])
            data, obs, reward, done, metrics = ref.move(data, int(actions[t, e]), d_t)
            if not outs["done"][t, e]:  # on done, the state holds the next episode's pose
                np.testing.assert_allclose(data.tool_pos_m, outs["tool"][t, e], atol=1e-6)
            determined = same(obs, outs["terminal_obs"][t, e], data, d_t[1])
            assert bool(done) == bool(outs["done"][t, e]), (e, t)
            if done:
                compared = ("vantage_points", "rotations")
                if determined:
                    compared += ("travel_m", "success")
                for k in compared:
                    np.testing.assert_allclose(metrics[k], outs["metrics"][k][t, e], atol=1e-4)
                break
            t += 1
    # flips are rare (7 of 135 steps here, 33 of 705 over all 64 first episodes); a real
    # difference would show on most steps. 12 steps here are clear of rounding, checked
    # against the float64 k-means, and 48 compare a determined estimate
    assert agree >= 0.9 * steps and clear >= 8 and n_ok >= 30, (agree, clear, n_ok, steps)


def _kmeans_f64(points_m, mask, draws, n_iters):
    """``fusion.kmeans`` written again in float64: k-means++ seeds on D² weights floored to
    255 levels, each picked by its uniform from the integer prefix sums, then ``n_iters``
    Lloyd iterations, the first center winning a tie. Returns (centers (k, 3), counts (k,),
    clear): ``clear`` is False where a decision sits within float32 rounding of its boundary
    (a floored weight within 1e-3 of an integer whose ±1 could move a pick, a point whose two
    nearest centers are within 1e-6 m²), where float32 arithmetic may decide either way."""
    p = np.asarray(points_m, np.float64)
    m = np.asarray(mask, bool)
    clear = True

    def pick(lo, hi, u):  # the least and most index picked by u for weights in [lo, hi]
        c_lo, c_hi = np.cumsum(lo), np.cumsum(hi)

        def target(total):
            t = int(np.floor(np.float32(u) * np.float32(total)))
            return min(max(t, 0), max(int(total) - 1, 0))

        return int((c_hi <= target(c_lo[-1])).sum()), int((c_lo <= target(c_hi[-1])).sum())

    i, _ = pick(m.astype(int), m.astype(int), draws[0])
    centers = [p[i]]
    mind = ((p - p[i]) ** 2).sum(-1)
    for u in draws[1:]:
        dm = np.where(m, mind, 0.0)
        if dm.max() <= 0:
            i, _ = pick(m.astype(int), m.astype(int), u)
        else:
            r = dm / dm.max() * 255.0
            lo, hi = (np.where(m, np.floor(r + s), 0).astype(int) for s in (-1e-3, 1e-3))
            lo[np.argmax(dm)] = hi[np.argmax(dm)] = 255  # x / x is 1 in any float arithmetic
            i, i_hi = pick(lo, hi, u)
            clear &= i == i_hi
        centers.append(p[i])
        mind = np.minimum(mind, ((p - p[i]) ** 2).sum(-1))
    c = np.stack(centers)

    def nearest(c):
        d2 = ((p[:, None, :] - c[None]) ** 2).sum(-1)
        gap = np.diff(np.sort(d2[m], -1)[:, :2], axis=-1)
        return np.argmin(d2, -1), bool((gap > 1e-6).all())

    for _ in range(n_iters):
        a, ok = nearest(c)
        clear &= ok
        for k in range(len(c)):
            if ((a == k) & m).any():
                c[k] = p[(a == k) & m].mean(0)
    a, ok = nearest(c)
    counts = np.array([((a == k) & m).sum() for k in range(len(c))])
    return c, counts, clear and ok


def test_batched_auto_reset_equals_vmapped_auto_reset():
    """BatchedAutoReset (resets only finished envs, with a budget and a fallback) gives the
    same states as vmap(AutoReset) — on the trainer's toy env, cheap to compile."""
    from toy_env import ToyEnv

    env = ToyEnv(max_steps=3)
    single, batched = AutoReset(env), BatchedAutoReset(env, reset_frac=0.25)
    keys = jax.random.split(jax.random.PRNGKey(1), 16)
    acts = jax.random.randint(jax.random.PRNGKey(2), (12, 16), 0, 9)

    def run(step):
        def f(s, a):
            s = step(s, a)
            return s, (s.obs, s.done, s.info["terminal_obs"], s.data.target)

        return jax.lax.scan(f, jax.vmap(env.reset)(keys), acts)[1]

    a = jax.jit(lambda: run(jax.vmap(single.step)))()
    b = jax.jit(lambda: run(batched.step))()
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert np.asarray(a[1]).sum() > 16  # episodes ended, several at once


def test_rf_only_env_localizes_without_vision(env_cfg, small_bank, small_cell):
    """``env.rf_only`` (RL-no-vision): each estimate is plain trilateration from the previous
    estimate and the workspace starts, blind to the fusion candidates; the RF-visual env on the
    same scene, poses and draws measures the same ranges but localizes otherwise."""
    import dataclasses

    from rfusion_jax import fusion
    from rfusion_jax.env.cpu_reference import CpuReferenceEnv

    cfg_rf = env_cfg.replace(env=dataclasses.replace(env_cfg.env, rf_only=True))
    ref = CpuReferenceEnv(env_cfg, small_bank, small_cell, n_threads=1)
    ref_rf = CpuReferenceEnv(cfg_rf, small_bank, small_cell, n_threads=1)
    ws = fusion.workspace_starts(cfg_rf.world)
    checked, differs = 0, 0
    for seed in range(8):
        rng = np.random.default_rng(seed)
        d, *_ = ref.reset(np.random.default_rng(seed))
        d_rf, *_ = ref_rf.reset(np.random.default_rng(seed))
        for _ in range(5):
            prev, prev_ok = d_rf.estimate_m, d_rf.estimate_ok
            a, draws = int(rng.integers(75)), ref.draws(rng)
            d, _, _, done, _ = ref.move(d, a, draws)
            d_rf, _, _, done_rf, _ = ref_rf.move(d_rf, a, draws)
            np.testing.assert_array_equal(d.hist_range_m, d_rf.hist_range_m)
            want = fusion.locate(
                d_rf.hist_tx_m,
                d_rf.hist_rx_m,
                d_rf.hist_range_m,
                d_rf.hist_valid,
                np.concatenate([np.asarray(prev, np.float32)[None], ws]),
                np.concatenate([[bool(prev_ok)], np.ones(len(ws), bool)]),
                cfg_rf,
            )
            np.testing.assert_allclose(d_rf.estimate_m, want.pos_m, atol=1e-6)
            assert np.isfinite(d_rf.estimate_m).all()
            checked += 1
            differs += int(np.abs(d.estimate_m - d_rf.estimate_m).max() > 1e-4)
            if bool(done) or bool(done_rf):
                break
    assert checked >= 8 and differs >= 1


def test_a_relocalization_meets_its_trials_world(env, monkeypatch):
    """``reset_to`` draws the episode's world (``cfg.truth``) from ``world_key`` when given (an
    evaluation passes the trial's key), else from its own key; ``run_localize`` hands each
    trial its own key unless told otherwise (eval/policies.py)."""
    from rfusion_jax.eval import policies as P

    used = []
    monkeypatch.setattr(env, "draw_world", lambda k: used.append(k) or None)
    monkeypatch.setattr(env, "_visit", lambda data, pos: data)
    k, w = jax.random.PRNGKey(1), jax.random.PRNGKey(2)
    scene = env.draw_scene(k)
    pos = jnp.array([0.0, 0.0, 0.4], jnp.float32)
    env.reset_to(k, scene, pos)
    env.reset_to(k, scene, pos, world_key=w)
    assert [np.asarray(u).tolist() for u in used] == [
        np.asarray(k).tolist(),
        np.asarray(w).tolist(),
    ]
    got = {}

    def fn(params, scenes, keys, trials):
        got["world_key"] = trials.world_key
        return {}

    keys = jax.random.split(k, 2)
    t = P.Trials(kind=np.zeros(2), allow_stop=np.ones(2, bool), half_side_m=np.zeros(2))
    P.run_localize(fn, None, {}, keys, t)
    assert got["world_key"] is keys
    P.run_localize(fn, None, {}, keys, t._replace(world_key=keys[::-1]))
    assert np.array_equal(np.asarray(got["world_key"]), np.asarray(keys[::-1]))

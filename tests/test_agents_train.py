"""The jitted DQN on the toy env: determinism, vmapped seeds, resume, sharding, NaN guard, learning.

Compiled programs are shared through module fixtures (compile time dominates on CPU).
"""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from toy_env import TINY, greedy_action, make_toy_env
from toy_env import assert_trees_equal as _assert_equal
from toy_env import tree_leaves as _leaves

from rfusion_jax.agents import checkpoint as ckpt
from rfusion_jax.agents import dqn
from rfusion_jax.agents.evaluate import greedy_policy, make_rollout, random_policy, summarize
from rfusion_jax.config import load_config
from rfusion_jax.training.train import TrainingDiverged, run_training


def _run(tr, state, n=None):
    for _ in range(tr.sizes.n_chunks if n is None else n):
        state, _ = tr.run_chunk(state)
    return state


@pytest.fixture(scope="module")
def env():
    return make_toy_env()


@pytest.fixture(scope="module")
def cfg():
    return load_config(overrides=TINY)


@pytest.fixture(scope="module")
def tr1(cfg, env):
    return dqn.make_train(cfg, env, n_agents=1)


@pytest.fixture(scope="module")
def tr2(cfg, env):
    return dqn.make_train(cfg, env, n_agents=2)


def test_same_seed_same_params_seeds_differ_vmapped_equal_alone(cfg, tr1, tr2):
    hp = tr2.default_hparams()
    hp = hp.replace(lr=jnp.array([cfg.train.lr, 0.5 * cfg.train.lr]))  # vmapped hyperparameter
    a = _run(tr2, tr2.init(dqn.agent_keys(3, 2), hp))
    b = _run(tr2, tr2.init(dqn.agent_keys(3, 2), hp))
    _assert_equal(a.params, b.params)
    p0, p1 = (jax.tree.map(lambda x, i=i: x[i], a.params) for i in (0, 1))
    assert any(not np.array_equal(x, y) for x, y in zip(_leaves(p0), _leaves(p1), strict=True))
    # agent 1 of the vmapped run == the same seed and lr trained alone
    hp1 = jax.tree.map(lambda x: x[1:], hp)
    alone = _run(tr1, tr1.init(dqn.agent_keys(3, 1, first=1), hp1))
    for x, y in zip(
        _leaves(jax.tree.map(lambda x: x[1:], a.params)), _leaves(alone.params), strict=True
    ):
        np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-6)
    assert int(a.n_updates[0]) > 0 and int(a.step[0]) == tr2.total_vec_steps
    # the whole run as one jitted program equals the chunk-by-chunk run
    whole, m = tr1.train(dqn.agent_keys(3, 1, first=1), hp1)
    assert m["loss"].shape == (tr1.sizes.n_chunks, 1, tr1.sizes.chunk_len)
    for x, y in zip(_leaves(whole.params), _leaves(alone.params), strict=True):
        np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-6)


def test_resume_is_bit_exact(cfg, env, tr1, tmp_path):
    full = run_training(cfg, env, tmp_path / "full", trainer=tr1)
    part = run_training(cfg, env, tmp_path / "killed", trainer=tr1, max_chunks=2)
    assert part.policy is None and len(part.records) == 2
    with open(tmp_path / "killed" / "metrics.jsonl", "a") as f:  # a chunk lost in the kill
        f.write('{"chunk": 2, "env_steps": 0}\n')
    resumed = run_training(cfg, env, tmp_path / "killed", trainer=tr1, resume=True)
    _assert_equal(full.state, resumed.state)
    assert [r["chunk"] for r in resumed.records] == [0, 1, 2, 3]
    assert resumed.policy.exists() and (tmp_path / "killed" / "curves.png").exists()
    with pytest.raises(FileExistsError, match="--resume"):
        run_training(cfg, env, tmp_path / "full", trainer=tr1)
    # a time-boxed run (train.max_wall_s) stops after one chunk with a checkpoint; resume ends equal
    boxed = load_config(overrides=[*TINY, "train.max_wall_s=0.000001"])
    cut = run_training(boxed, env, tmp_path / "boxed", trainer=tr1)
    assert len(cut.records) == 1 and cut.checkpoint.name == "ckpt-0000000001.npz"
    assert cut.policy is not None and cut.policy.exists()  # the policy so far, exported
    rest = run_training(cfg, env, tmp_path / "boxed", trainer=tr1, resume=True)
    _assert_equal(full.state.params, rest.state.params)


def test_nan_guard_stops_at_last_good_checkpoint(cfg, env, tr1, tmp_path):
    def inject(state, chunk):
        if chunk == 2:
            state = state.replace(params=jax.tree.map(lambda x: x * jnp.nan, state.params))
        return state

    with pytest.raises(TrainingDiverged, match=r"chunk 2.*ckpt-0000000002"):
        run_training(cfg, env, tmp_path, trainer=tr1, inject=inject)
    assert ckpt.latest(tmp_path / "checkpoints").name == "ckpt-0000000002.npz"
    template = jax.eval_shape(tr1.init, dqn.agent_keys(0, 1), tr1.default_hparams())
    good, _ = ckpt.restore(ckpt.latest(tmp_path / "checkpoints"), template)
    assert all(np.isfinite(x).all() for x in _leaves(good.params))


def test_warm_start_from_a_policy_file(cfg, env, tr1, tmp_path):
    from types import SimpleNamespace

    from rfusion_jax.policy_file import export_policy
    from rfusion_jax.runtime.policy import load_policy
    from rfusion_jax.training.warm_start import warm_start

    donor = tr1.init(dqn.agent_keys(9, 1), tr1.default_hparams())
    donor_params = jax.tree.map(lambda x: x[0], donor.params)
    path = export_policy(tmp_path / "donor.npz", donor_params, cfg, env)
    fresh = tr1.init(dqn.agent_keys(0, 1), tr1.default_hparams())
    state = warm_start(fresh, path, tr1)
    for i, (w, b) in enumerate(load_policy(path).weights):
        for tree in (state.params, state.target_params):
            layer = jax.device_get(tree["params"][f"Dense_{i}"])
            np.testing.assert_array_equal(layer["kernel"][0], w)
            np.testing.assert_array_equal(layer["bias"][0], b)
    assert not np.array_equal(
        fresh.params["params"]["Dense_0"]["kernel"], state.params["params"]["Dense_0"]["kernel"]
    )
    state, _ = tr1.run_chunk(state)  # the chunk donates its state: two distinct buffers
    assert all(np.isfinite(x).all() for x in _leaves(state.params))
    # wired through train.init_policy: the run's first chunk starts from the donor
    tuned = load_config(overrides=[*TINY, f"train.init_policy={path}"])
    run = run_training(tuned, env, tmp_path / "tuned", trainer=tr1, max_chunks=1)
    assert "init_policy: " in (tmp_path / "tuned" / "config.yaml").read_text()
    assert np.isfinite(run.records[0]["loss"])
    # a policy of another network or feature mask is refused, naming what differs
    other = SimpleNamespace(**{k: getattr(tr1, k) for k in ("obs_size", "num_actions", "env")})
    other.cfg = load_config(overrides=[*TINY, "train.hidden=[16,16]"])
    other.obs_mask = None
    with pytest.raises(ValueError, match=r"hidden \[32, 32\] \(this run: \[16, 16\]\)"):
        warm_start(fresh, path, other)
    masked = export_policy(
        tmp_path / "masked.npz", donor_params, cfg, env, obs_mask=np.ones(tr1.obs_size)
    )
    with pytest.raises(ValueError, match="feature mask"):
        warm_start(fresh, masked, tr1)
    # a policy of a layout this run's extends starts the new features at zero weight
    n = tr1.obs_size
    full = {"version": 3, "layout": [["a", n - 1], ["b", 1]], "size": n}
    short = {"version": 1, "layout": [["a", n - 1]], "size": n - 1}
    p_short = jax.tree.map(lambda x: x, donor_params)
    p_short["params"]["Dense_0"]["kernel"] = donor_params["params"]["Dense_0"]["kernel"][:-1]
    env_s = SimpleNamespace(obs_size=n - 1, num_actions=tr1.num_actions, feature_layout=short)
    path_s = export_policy(tmp_path / "short.npz", p_short, cfg, env_s)
    tr_full = SimpleNamespace(**{k: getattr(tr1, k) for k in ("obs_size", "num_actions", "cfg")})
    tr_full.obs_mask, tr_full.n_agents = None, tr1.n_agents
    tr_full.env = SimpleNamespace(feature_layout=full)
    k0 = jax.device_get(warm_start(fresh, path_s, tr_full).params["params"]["Dense_0"]["kernel"])
    np.testing.assert_array_equal(k0[0, :-1], p_short["params"]["Dense_0"]["kernel"])
    assert not k0[0, -1].any()


@pytest.mark.parametrize("n_dev", [2, 4])
def test_sharded_over_devices_equals_one(cfg, env, tr1, n_dev):
    if len(jax.devices()) < n_dev:
        pytest.skip(f"needs {n_dev} devices (conftest sets 4 virtual CPU devices)")
    tr_2dev = dqn.make_train(cfg, env, n_agents=1, n_devices=n_dev)
    keys, hp = dqn.agent_keys(5, 1), tr1.default_hparams()
    s2 = tr_2dev.init(keys, hp)
    hlo = tr_2dev.run_chunk.lower(s2).compile().as_text()
    assert "all-reduce" in hlo  # the minibatch is split over the devices: gradients all-reduced
    s2 = _run(tr_2dev, s2)
    assert len(s2.env_state.obs.sharding.device_set) == n_dev
    s1 = _run(tr1, tr1.init(keys, hp))
    for x, y in zip(_leaves(s1.params), _leaves(s2.params), strict=True):
        np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(
        np.asarray(s1.replay.data.action), np.asarray(s2.replay.data.action)
    )


def test_tiny_run_learns(env):
    cfg = load_config(
        overrides=[
            "train.n_envs=16",
            "train.chunk_steps=4000",
            "train.total_steps=24000",
            "train.buffer_size=8000",
            "train.min_buffer=500",
            "train.batch_size=64",
            "train.hidden=[64,64]",
            "train.target_period=100",
            "train.n_devices=1",
            "train.lr=0.001",
            "train.eps_decay_frac=0.4",
        ]
    )
    tr = dqn.make_train(cfg, env, n_agents=1)
    state = _run(tr, tr.init(dqn.agent_keys(0, 1), tr.default_hparams()))
    params = jax.tree.map(lambda x: x[0], state.params)
    n, steps, key = 512, 9, jax.random.PRNGKey(12345)  # held-out: a key never used in training
    inner = env.unwrapped
    ret = {}
    for name, pol in (
        ("learned", greedy_policy(tr.q_values)),
        ("random", random_policy(9)),
        ("scripted", lambda p, st, k: greedy_action(inner, st.obs)),
    ):
        ret[name] = summarize(make_rollout(env, pol, n, steps)(params, key))["return_mean"]
    gap_closed = (ret["learned"] - ret["random"]) / (ret["scripted"] - ret["random"])
    assert gap_closed >= 0.5, ret


def test_rfusion_train_cli_end_to_end(env, tmp_path, monkeypatch, capsys):
    from rfusion_jax import cli
    from rfusion_jax.cli import train as train_cmd

    monkeypatch.setattr(train_cmd, "build_envs", lambda cfg: (env, env))
    args = ["train", *TINY, "train.eval_episodes=32", f"train.out_dir={tmp_path}"]
    assert cli.main(args) == 0
    for name in (
        "config.yaml",
        "metrics.jsonl",
        "curves.png",
        "policy.npz",
        "policy.json",
        "eval.json",
    ):
        assert (tmp_path / name).exists(), name
    assert "eval success_mean" in capsys.readouterr().out
    meta = json.loads((tmp_path / "policy.json").read_text())
    assert meta["command"].startswith("rfusion train train.n_envs=8 ")
    assert meta["seed"] == 0 and meta["agent"] == 0 and meta["n_agents"] == 1
    assert meta["device"] and 0 < meta["wall_s"] < 3600 and meta["env_steps"] > 0
    assert (
        meta["held_out"]["success_mean"]
        == json.loads((tmp_path / "eval.json").read_text())["success_mean"]
    )
    assert cli.main(args) == 1  # the folder holds a run: refuses to overwrite it
    assert "--resume" in capsys.readouterr().err
    assert cli.main([*args, "--resume"]) == 0  # finished run: resumes to the end, re-exports


def test_margin_loss_pulls_the_greedy_action_to_the_teacher(cfg, env, tr1):
    q = jnp.array([[1.0, 2.0, 0.5], [3.0, 0.0, 0.0]])
    # row 0: the expert's action 1 leads by 1.0 ≥ margin 0.8: no loss; row 1: 3 − 0 + 0.8
    np.testing.assert_allclose(dqn.margin_loss(q, jnp.array([1, 2]), 0.8), [0.0, 3.8], atol=1e-6)
    # a teacher RL alone would not follow (always the same diagonal move): with the margin
    # loss the greedy action becomes it; the plain run (tr1, same config) learns otherwise
    teach = lambda st: jnp.full(st.obs.shape[:1], 2, jnp.int32)  # noqa: E731
    ov = [*TINY, "train.total_steps=1600", "train.teacher_margin_w=5"]
    tr = dqn.make_train(load_config(overrides=ov), env, n_agents=1, teacher=teach)
    assert tr.teacher is teach
    state = tr.init(dqn.agent_keys(0, 1), tr.default_hparams())
    for _ in range(tr.sizes.n_chunks):
        state, m = tr.run_chunk(state)
    assert dqn.summarize_chunk(m)["teacher_agree"] > 0.95
    assert state.replay.data.expert.shape == state.replay.data.action.shape
    plain = _run(tr1, tr1.init(dqn.agent_keys(0, 1), tr1.default_hparams()))
    obs = state.env_state.obs[0]
    for st, want in ((state, True), (plain, False)):
        greedy = jnp.argmax(tr.q_values(jax.tree.map(lambda x: x[0], st.params), obs), -1)
        assert bool(jnp.mean((greedy == 2).astype(jnp.float32)) > 0.95) is want


def test_every_seed_of_a_vmapped_run_is_exported(cfg, env, tr1, tmp_path):
    from rfusion_jax.policy_file import read_policy
    from rfusion_jax.training import train as train_run

    st = tr1.init(dqn.agent_keys(0, 1), tr1.default_hparams())
    two = jax.tree.map(lambda x: jnp.concatenate([x, x + 1.0]), st.params)  # 2 distinct agents
    path, ev = train_run._finish(cfg, tr1, st.replace(params=two), tmp_path, None, env_steps=64)
    assert path == tmp_path / "policy.npz" and ev is None
    metas = [read_policy(tmp_path / n).meta for n in ("policy.npz", "policy-seed1.npz")]
    assert [m["agent"] for m in metas] == [0, 1] and all(m["n_agents"] == 2 for m in metas)
    assert all(m["env_steps"] == 64 and m["config"]["train"]["seed"] == 0 for m in metas)
    w = [read_policy(tmp_path / n).weights[0][0] for n in ("policy.npz", "policy-seed1.npz")]
    np.testing.assert_allclose(w[1], w[0] + 1.0, rtol=1e-6)

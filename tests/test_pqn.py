"""PQN (agents/pqn.py): Q(λ) targets by hand, the LayerNorm network's NumPy and JAX forward
passes against flax, and a tiny run on the toy env that learns, exports and resumes."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from toy_env import greedy_action, make_toy_env

from rfusion_jax.agents import hparams, pqn
from rfusion_jax.agents.evaluate import make_rollout, random_policy, summarize
from rfusion_jax.agents.networks import init_params, make_network
from rfusion_jax.config import load_config
from rfusion_jax.eval.policies import q_forward
from rfusion_jax.policy_file import PolicyFileError, export_policy
from rfusion_jax.runtime.policy import extend_policy, load_policy, mlp_q

# two envs over three steps; env 0 ends its episode at t = 2, env 1 at t = 1 and then runs on
REWARD = np.array([[0.0, 0.0], [0.0, 1.0], [2.0, 0.0]], np.float32)
DONE = np.array([[False, False], [False, True], [True, False]])
Q_NEXT = np.array([[1.0, 2.0], [3.0, 4.0], [5.0, 6.0]], np.float32)  # max_a Q(s_{t+1}, a)
GAMMA = 0.5
# by hand, G[t] = r[t] + γ (1 − d[t]) ((1 − λ) Q_NEXT[t] + λ G[t+1]), G[T] = Q_NEXT[T-1]:
HAND = {
    # one-step targets r + γ (1 − d) Q_NEXT
    0.0: [[0.5, 1.0], [1.5, 1.0], [2.0, 3.0]],
    # env 0: γ² · 2 = 0.5, γ · 2 = 1; env 1: γ · 1 = 0.5 (the done cuts the tail), the rollout's
    # end bootstraps 0 + γ · 6 = 3
    1.0: [[0.5, 0.5], [1.0, 1.0], [2.0, 3.0]],
    # env 0: G1 = γ (0.5 · 3 + 0.5 · 2) = 1.25, G0 = γ (0.5 · 1 + 0.5 · 1.25) = 0.5625;
    # env 1: G0 = γ (0.5 · 2 + 0.5 · 1) = 0.75
    0.5: [[0.5625, 0.75], [1.25, 1.0], [2.0, 3.0]],
}

TOY = [
    "train.algo=pqn",
    "train.layer_norm=true",
    "train.n_envs=32",
    "train.rollout_steps=8",
    "train.batch_size=64",
    "train.epochs=2",
    "train.chunk_steps=2048",
    "train.total_steps=12288",
    "train.hidden=[64,64]",
    "train.lr=0.001",
    "train.eps_decay_frac=0.5",
    "train.n_devices=1",
    "train.eval_episodes=32",
]


@pytest.mark.parametrize("lam", sorted(HAND))
def test_q_lambda_targets_by_hand(lam):
    got = pqn.lambda_returns(
        jnp.asarray(REWARD), jnp.asarray(DONE), jnp.asarray(Q_NEXT), GAMMA, lam
    )
    np.testing.assert_allclose(np.asarray(got), np.asarray(HAND[lam]), rtol=1e-6)


def test_margin_weight_fades_linearly_to_zero():
    frac = jnp.array([0.0, 0.25, 0.5, 0.75, 1.0])
    np.testing.assert_allclose(pqn.margin_weight(2.0, frac, 0.5), [2.0, 1.0, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(pqn.margin_weight(2.0, frac, 1.0), [2.0, 1.5, 1.0, 0.5, 0.0])
    np.testing.assert_allclose(pqn.margin_weight(2.0, frac, 0.0), 2.0)  # no decay: constant
    # per-agent data, as the vmapped program passes it: agent 0 fades by 0.5, agent 1 keeps it
    per_agent = jax.vmap(pqn.margin_weight, in_axes=(0, None, 0))
    got = per_agent(jnp.array([2.0, 1.0]), jnp.asarray(0.25), jnp.array([0.5, 0.0]))
    np.testing.assert_allclose(got, [1.0, 1.0])


def test_travel_cost_sets_only_the_learners_beta():
    """train.travel_cost is the learner's β (both trainers); the env keeps env.beta."""
    for mod in (pqn, hparams):
        cfg = load_config(overrides=[*TOY, "train.travel_cost=2.5", "env.beta=1"])
        assert float(mod.default_hparams(cfg, 2, 10).beta[1]) == 2.5 and cfg.env.beta == 1.0
        cfg = load_config(overrides=[*TOY, "env.beta=1.5"])  # default -1: env.beta
        assert float(mod.default_hparams(cfg, 1, 10).beta[0]) == 1.5


def test_sizes_need_whole_minibatches():
    cfg = load_config(overrides=[*TOY, "train.batch_size=48"])
    with pytest.raises(ValueError, match="train.batch_size=48 must divide"):
        pqn.derive_sizes(cfg.train, 1)
    s = pqn.derive_sizes(load_config(overrides=TOY).train, 1)
    assert (s.rollouts_per_chunk, s.n_chunks, s.n_minibatches, s.chunk_len) == (8, 6, 4, 64)


class _Env:
    obs_size, num_actions = 6, 5
    feature_layout = {"version": 1, "layout": [["a", 6]], "size": 6}


def test_layer_norm_forward_numpy_and_jax_equal_flax(tmp_path):
    net = make_network((8, 4), _Env.num_actions, layer_norm=True)
    params = init_params(net, jax.random.PRNGKey(0), _Env.obs_size)
    # LayerNorm starts at scale 1, bias 0: random ones, so a swapped or skipped norm shows
    k = iter(jax.random.split(jax.random.PRNGKey(1), 4))
    for i in (0, 1):
        ln = params["params"][f"LayerNorm_{i}"]
        ln["scale"] = 1.0 + 0.5 * jax.random.normal(next(k), ln["scale"].shape)
        ln["bias"] = 0.5 * jax.random.normal(next(k), ln["bias"].shape)
    obs = np.asarray(3.0 * jax.random.normal(jax.random.PRNGKey(2), (7, _Env.obs_size)))
    want = np.asarray(net.apply(params, obs))
    path = export_policy(tmp_path / "ln.npz", params, load_config(), _Env())
    pol = load_policy(path)
    assert pol.meta["layer_norm"] and pol.meta["schema_version"] == 2
    assert [len(layer) for layer in pol.weights] == [4, 4, 2]
    np.testing.assert_allclose(pol.q(obs), want, rtol=1e-5, atol=1e-5)  # the NumPy runtime
    mask = jnp.ones(_Env.obs_size)
    tj = tuple(tuple(jnp.asarray(a) for a in layer) for layer in pol.weights)
    np.testing.assert_allclose(q_forward(tj, mask, obs), want, rtol=1e-5, atol=1e-5)  # rfusion eval
    # without the norm the same weights give other Q-values: the test sees the norm
    plain = tuple(layer[:2] for layer in pol.weights)
    assert np.abs(mlp_q(plain, obs) - want).max() > 1e-2
    # a layout this one extends reads the new features with zero weight
    longer = {"version": 3, "layout": [["a", 6], ["b", 2]], "size": 8}
    ext = extend_policy(pol, longer)
    more = np.concatenate([obs, np.ones((7, 2), np.float32)], -1)
    np.testing.assert_allclose(ext.q(more), pol.q(obs), rtol=1e-6)
    # a file that says LayerNorm but lacks a norm's array is refused, naming it
    with np.load(path) as z:
        arrays = {n: z[n] for n in z.files if n != "LayerNorm_1/scale"}
    np.savez(tmp_path / "cut.npz", **arrays)
    with pytest.raises(PolicyFileError, match="LayerNorm_1/scale"):
        load_policy(tmp_path / "cut.npz")


def test_tiny_pqn_run_learns_exports_and_resumes(tmp_path, monkeypatch):
    from rfusion_jax import cli
    from rfusion_jax.agents import checkpoint as ckpt
    from rfusion_jax.cli import train as train_cmd
    from rfusion_jax.training.train import run_training

    env = make_toy_env()
    monkeypatch.setattr(train_cmd, "build_envs", lambda cfg: (env, env))
    out = tmp_path / "run"
    assert cli.main(["train", *TOY, f"train.out_dir={out}"]) == 0
    pol = load_policy(out / "policy.npz")
    assert pol.meta["layer_norm"] and pol.meta["config"]["train"]["algo"] == "pqn"
    # the exported policy, evaluated greedily on episodes no training key drew
    w = tuple(tuple(jnp.asarray(a) for a in layer) for layer in pol.weights)
    n, steps, key = 512, 9, jax.random.PRNGKey(12345)
    inner = env.unwrapped
    ret = {}
    for name, act in (
        ("learned", lambda p, st, k: jnp.argmax(mlp_q(p, st.obs, jnp), -1).astype(jnp.int32)),
        ("random", random_policy(9)),
        ("scripted", lambda p, st, k: greedy_action(inner, st.obs)),
    ):
        ret[name] = summarize(make_rollout(env, act, n, steps)(w, key))["return_mean"]
    gap_closed = (ret["learned"] - ret["random"]) / (ret["scripted"] - ret["random"])
    assert gap_closed >= 0.6, ret
    # killed after 2 of 6 chunks and resumed: the same final state as the run never stopped
    cfg = load_config(overrides=TOY)
    run_training(cfg, env, tmp_path / "killed", max_chunks=2)
    resumed = run_training(cfg, env, tmp_path / "killed", resume=True)
    template = jax.eval_shape(lambda: resumed.state)
    full, _ = ckpt.restore(ckpt.latest(out / "checkpoints"), template)
    for a, b in zip(jax.tree.leaves(full), jax.tree.leaves(resumed.state), strict=True):
        if jax.dtypes.issubdtype(a.dtype, jax.dtypes.prng_key):
            a, b = jax.random.key_data(a), jax.random.key_data(b)
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))

"""PPO: GAE against a loop, observation statistics and their exact folding, config checks, pendulum learning."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from stitch_jax.envs import make_task, rollout_returns
from stitch_jax.policies import GaussianPolicy
from stitch_jax.policies.base import fold_input_normalization
from stitch_jax.training import PPOConfig, train_ppo
from stitch_jax.training.ppo import ObsStats, _gae

SHORT = PPOConfig(total_steps=64 * 16 * 64, num_envs=16, unroll_length=64, num_epochs=8, num_minibatches=2,
                  hidden=(64, 64), value_hidden=(64, 64), learning_rate=2e-3, gamma=0.95, reward_scale=0.1,
                  normalize_observations=True)


def test_gae_matches_python_loop():
    rng = np.random.default_rng(0)
    T, N, gamma, lam = 7, 3, 0.9, 0.8
    r, v, v_next = (rng.normal(size=(T, N)).astype(np.float32) for _ in range(3))
    terminal = np.zeros((T, N), np.float32)
    end = np.zeros((T, N), np.float32)
    terminal[2, 0] = end[2, 0] = 1.0  # termination: no bootstrap, no carry
    end[4, 1] = 1.0  # truncation: bootstrap with V(s'), no carry
    want = np.zeros((T, N))
    for n in range(N):
        acc = 0.0
        for t in reversed(range(T)):
            delta = r[t, n] + gamma * v_next[t, n] * (1 - terminal[t, n]) - v[t, n]
            acc = delta + gamma * lam * (1 - end[t, n]) * acc
            want[t, n] = acc
    got = _gae(jnp.asarray(r), jnp.asarray(v), jnp.asarray(v_next), jnp.asarray(terminal), jnp.asarray(end),
               gamma, lam)
    np.testing.assert_allclose(np.asarray(got), want, rtol=1e-5, atol=1e-5)


def test_obs_stats_match_numpy_over_batches():
    rng = np.random.default_rng(1)
    batches = [rng.normal(3.0, 2.0, size=(n, 4)).astype(np.float32) for n in (5, 17, 9)]
    stats = ObsStats.create(4)
    for b in batches:
        stats = stats.update(jnp.asarray(b))
    allx = np.concatenate(batches)
    np.testing.assert_allclose(np.asarray(stats.mean), allx.mean(0), rtol=1e-5)
    np.testing.assert_allclose(np.asarray(stats.std), allx.std(0), rtol=1e-4)
    assert float(stats.count) == 31


def test_folding_stacked_first_layers_is_exact():
    policy = GaussianPolicy(3, 2, hidden=(8, 8), activation="tanh")
    params = policy.init_stack(jax.random.PRNGKey(0), 2)
    mean = jnp.array([[1.0, -2.0, 0.5], [0.0, 3.0, -1.0]])
    std = jnp.array([[2.0, 0.5, 1.5], [1.0, 4.0, 0.25]])
    obs = jax.random.normal(jax.random.PRNGKey(1), (5, 3)) * 3.0
    folded = {**params, "hidden_0": fold_input_normalization(params["hidden_0"], mean, std)}
    for p in range(2):
        one = jax.tree.map(lambda a: a[p], params)
        want = policy.apply(one, (obs - mean[p]) / std[p])
        got = policy.apply(jax.tree.map(lambda a: a[p], folded), obs)
        for w, g in zip(want, got):
            np.testing.assert_allclose(np.asarray(g), np.asarray(w), rtol=1e-5, atol=1e-5)


def test_config_validation_and_round_trip():
    assert PPOConfig.from_dict(SHORT.to_dict()) == SHORT
    assert SHORT.num_updates == 64
    with pytest.raises(ValueError, match="divisible"):
        PPOConfig(num_envs=3, unroll_length=5, num_minibatches=4, total_steps=100)
    with pytest.raises(ValueError, match="less than one update"):
        PPOConfig(num_envs=64, unroll_length=128, total_steps=100)
    with pytest.raises(ValueError, match="unknown PPOConfig fields"):
        PPOConfig.from_dict({"lr": 1.0})


@pytest.fixture(scope="module")
def pendulum_run():
    task = make_task("pendulum")
    return task, train_ppo(task, SHORT, jax.random.PRNGKey(0), snapshot_every=32, progress=False)


def test_ppo_snapshots_and_log(pendulum_run):
    task, (params, snapshots, log) = pendulum_run
    policy = SHORT.policy(task)
    assert policy.squash == "tanh"
    assert policy.validate_params(snapshots, leading=(3,)) == (3,)
    policy.validate_params(params)
    for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(jax.tree.map(lambda x: x[-1], snapshots))):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    np.testing.assert_array_equal(log.update, [0, 32, 64])
    np.testing.assert_array_equal(log.env_steps, [0, 32 * 1024, 64 * 1024])
    assert np.isnan(log.mean_return[0]) and log.episodes[0] == 0
    assert (log.episodes[1:] == 16 * (32 * 64 // 200)).all()  # 2048 steps per env: 10 whole 200-step episodes


def test_ppo_improves_pendulum_return(pendulum_run):
    """Initial (near-random) vs final policy, raw-observation params (the obs normaliser is folded in)."""
    task, (_, snapshots, _) = pendulum_run
    first_last = jax.tree.map(lambda x: x[jnp.array([0, 2])], snapshots)
    returns = np.asarray(rollout_returns(task, SHORT.policy(task), first_last, jax.random.PRNGKey(5), 64))
    mean = returns.mean(1)
    se = returns.std(1) / np.sqrt(returns.shape[1])
    assert mean[1] > mean[0] + 150.0 and mean[1] - mean[0] > 5 * np.hypot(*se), (mean, se)

"""make_dataset: episode structure (terminals, timeouts, continuity, stream cuts), determinism.

A pure-JAX drift task with falls and a 6-step time limit stands in for MJX here (an MJX dataset program costs
tens of seconds to compile on CPU); hopper termination along real physics is tested in test_rollout.py."""

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from stitch_jax.data import Transitions
from stitch_jax.envs import TaskSpec, make_dataset, make_task
from stitch_jax.policies import GaussianPolicy


@flax.struct.dataclass
class DriftState:
    obs: jax.Array
    reward: jax.Array
    done: jax.Array


def drift_reset(key):
    """x ~ U(-0.2, 0.2)."""
    x = jax.random.uniform(key, (), jnp.float32, -0.2, 0.2)
    return DriftState(x[None], jnp.float32(0.0), jnp.float32(0.0))


def drift_step(state, action):
    """x' = x + 0.3 a + 0.05, reward x', terminates once |x'| > 1."""
    x = state.obs[0] + 0.3 * action[0] + 0.05
    return DriftState(x[None], x, (jnp.abs(x) > 1.0).astype(jnp.float32))


def drift_is_terminal(obs):
    return jnp.abs(obs[..., 0]) > 1.0


DRIFT = TaskSpec(name="drift", obs_dim=1, act_dim=1, horizon=10, gamma=0.99, max_episode_steps=6,
                 reset=drift_reset, step=drift_step, is_terminal=drift_is_terminal)
POLICY = GaussianPolicy(1, 1, hidden=(4,), squash=None)


def check_structure(task, data: Transitions, stream_len: int):
    """Every property an auto-reset, stream-by-stream dataset must have; returns its episodes."""
    n = len(data)
    flags = data.terminals | data.timeouts
    assert not (data.terminals & data.timeouts).any()
    np.testing.assert_array_equal(np.asarray(task.is_terminal(data.next_observations)), data.terminals)
    assert not np.asarray(task.is_terminal(data.observations)).any()
    stream_end = ((np.arange(n) + 1) % stream_len == 0) | (np.arange(n) == n - 1)
    assert flags[stream_end].all()  # episodes never cross from one stream into the next
    episodes = data.episodes()
    assert episodes.lengths.sum() == n and np.all(episodes.lengths <= task.max_episode_steps)
    ends = episodes.starts + episodes.lengths - 1
    time_limit = data.timeouts[ends] & ~stream_end[ends]
    assert np.all(episodes.lengths[time_limit] == task.max_episode_steps)
    for start, length in zip(episodes.starts, episodes.lengths):
        rows = slice(start, start + length - 1)
        assert not flags[rows].any()
        np.testing.assert_array_equal(data.next_observations[rows], data.observations[start + 1:start + length])
    return episodes


def test_drift_episode_structure():
    params = POLICY.init(jax.random.PRNGKey(0))
    data = make_dataset(DRIFT, POLICY, params, 203, jax.random.PRNGKey(1), n_envs=4)
    assert len(data) == 203 and (data.obs_dim, data.act_dim) == (1, 1)
    episodes = check_structure(DRIFT, data, stream_len=51)
    assert data.terminals.sum() >= 3 and (episodes.lengths == DRIFT.max_episode_steps).sum() >= 3
    np.testing.assert_allclose(data.rewards, data.next_observations[:, 0])
    np.testing.assert_allclose(data.next_observations[:, 0],
                               data.observations[:, 0] + 0.3 * data.actions[:, 0] + 0.05, rtol=1e-6, atol=1e-6)
    assert np.all(np.abs(data.observations[episodes.starts, 0]) <= 0.2)  # each episode begins at a reset
    assert data.actions.std() > 0.5  # stochastic actions


def test_deterministic_from_key():
    params = POLICY.init(jax.random.PRNGKey(0))
    a = make_dataset(DRIFT, POLICY, params, 60, jax.random.PRNGKey(7), n_envs=3)
    b = make_dataset(DRIFT, POLICY, params, 60, jax.random.PRNGKey(7), n_envs=3)
    c = make_dataset(DRIFT, POLICY, params, 60, jax.random.PRNGKey(8), n_envs=3)
    for name in ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    assert not np.allclose(a.actions, c.actions)


def test_pendulum_default_streams_time_limits():
    task = make_task("pendulum")
    policy = GaussianPolicy(3, 1, hidden=(8,))
    data = make_dataset(task, policy, policy.init(jax.random.PRNGKey(2)), 450, jax.random.PRNGKey(3))
    # ceil(450 / 200) = 3 streams of 150 steps, none longer than the 200-step limit: no short fragments
    episodes = check_structure(task, data, stream_len=150)
    np.testing.assert_array_equal(episodes.lengths, [150, 150, 150])
    assert not data.terminals.any() and data.timeouts.sum() == 3
    full = make_dataset(task, policy, policy.init(jax.random.PRNGKey(2)), 1000, jax.random.PRNGKey(3))
    np.testing.assert_array_equal(full.episodes().lengths, [200] * 5)  # exact multiples: one episode per stream
    np.testing.assert_allclose(task.true_reward(data.observations, data.actions), data.rewards, rtol=1e-5,
                               atol=1e-5)


def test_bad_inputs():
    params = POLICY.init(jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match="n_transitions"):
        make_dataset(DRIFT, POLICY, params, 0, jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match="n_envs"):
        make_dataset(DRIFT, POLICY, params, 10, jax.random.PRNGKey(0), n_envs=0)
    with pytest.raises(ValueError):
        make_dataset(DRIFT, POLICY, POLICY.init_stack(jax.random.PRNGKey(0), 2), 10, jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match="obs_dim"):
        make_dataset(DRIFT, GaussianPolicy(3, 1, hidden=(4,)), params, 10, jax.random.PRNGKey(0))


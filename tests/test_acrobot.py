"""Continuous acrobot: spec, book-variant dynamics (energy conserved, torque work), wrapping and clipping, reset
distribution, termination, exact reward, jitted rollouts with known returns, dataset episodes."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from stitch_jax.envs import TASKS, make_dataset, make_task, rollout_returns
from stitch_jax.envs import acrobot
from stitch_jax.policies import GaussianPolicy
from stitch_jax.suites import load_suite

TASK = make_task("acrobot")
STEP = jax.jit(jax.vmap(TASK.step))
N = 512


def _states(q):
    q = jnp.asarray(q, jnp.float32)
    zero = jnp.zeros(q.shape[:-1], jnp.float32)
    return acrobot.AcrobotState(q, acrobot._obs(q), zero, zero)


def _random_q(key, limits):
    limits = jnp.asarray(limits, jnp.float32)
    return jax.random.uniform(key, (N, 4), jnp.float32, -limits, limits)


def _roll(states, actions):
    for a in actions:
        states = STEP(states, a)
    return states


def test_spec_and_registry():
    assert "acrobot" in TASKS and make_task("acrobot") is TASK
    assert (TASK.obs_dim, TASK.act_dim, TASK.horizon, TASK.gamma, TASK.max_episode_steps) == (6, 1, 256, 0.99, 256)
    assert TASK.true_reward is not None
    state = jax.eval_shape(TASK.reset, jax.random.PRNGKey(0))
    after = jax.eval_shape(TASK.step, state, jnp.zeros(1))
    assert state.obs.shape == (6,) and after.obs.shape == (6,)
    assert jax.tree_util.tree_leaves(state) == jax.tree_util.tree_leaves(after)  # same types: no retrace


def test_hanging_at_rest_is_an_equilibrium():
    states = _roll(_states(jnp.zeros((N, 4))), [jnp.zeros((N, 1))] * 5)
    np.testing.assert_array_equal(states.q, 0.0)
    np.testing.assert_array_equal(states.obs, np.tile([1.0, 0.0, 1.0, 0.0, 0.0, 0.0], (N, 1)))
    np.testing.assert_array_equal(states.reward, -1.0)


def test_energy_is_conserved_without_torque():
    """The book equations are the double pendulum's Lagrangian: RK4 (dt 0.2) keeps the energy over 10 steps to
    within 0.05 (the energies span ~14 J; gym's "nips" variant, which drops a Coriolis term, drifts by ~4 J)."""
    q = _random_q(jax.random.PRNGKey(1), [1.0, 1.0, 0.5, 0.5])
    end = _roll(_states(q), [jnp.zeros((N, 1))] * 10)
    e0, e1 = acrobot.energy(q), acrobot.energy(end.q)
    assert float(e0.max() - e0.min()) > 10.0
    assert float(jnp.abs(e1 - e0).max()) < 0.05
    assert float(jnp.abs(end.q - q).max()) > 0.5  # the links really moved


def test_torque_work_on_joint_two():
    """dE/dt = τ θ̇2, so with τ held over a step ΔE = τ Δθ2 (up to RK4 error); actions beyond ±1 are clipped."""
    q = _random_q(jax.random.PRNGKey(2), [0.5, 0.5, 0.0, 0.0])
    a = jax.random.choice(jax.random.PRNGKey(3), jnp.array([-1.0, 1.0]), (N, 1))
    nxt = STEP(_states(q), a)
    work = a[:, 0] * acrobot._wrap(nxt.q[:, 1] - q[:, 1])
    free = STEP(_states(q), jnp.zeros((N, 1)))
    assert float(jnp.abs(work).mean()) > 0.01
    assert np.all(np.sign(nxt.q[:, 3] - free.q[:, 3]) == a[:, 0])  # the torque accelerates joint 2 its way
    np.testing.assert_allclose(acrobot.energy(nxt.q) - acrobot.energy(q), work, atol=5e-3)
    np.testing.assert_array_equal(STEP(_states(q), 3.0 * a).q, nxt.q)


def test_observations_wrapping_and_velocity_limits():
    q = _random_q(jax.random.PRNGKey(4), [3.0, 3.0, 6.0, 6.0])
    states = _roll(_states(q), jax.random.uniform(jax.random.PRNGKey(5), (20, N, 1), minval=-1.0, maxval=1.0))
    obs, q = np.asarray(states.obs), np.asarray(states.q)
    np.testing.assert_allclose(obs[:, 0] ** 2 + obs[:, 1] ** 2, 1.0, atol=1e-6)
    np.testing.assert_allclose(obs[:, 2] ** 2 + obs[:, 3] ** 2, 1.0, atol=1e-6)
    np.testing.assert_allclose(obs[:, [0, 1, 2, 3]], np.stack([np.cos(q[:, 0]), np.sin(q[:, 0]), np.cos(q[:, 1]),
                                                             np.sin(q[:, 1])], 1), atol=1e-6)
    np.testing.assert_array_equal(obs[:, 4:], q[:, 2:])
    assert np.all((q[:, :2] >= -math.pi) & (q[:, :2] < math.pi))
    assert np.abs(q[:, :2]).max() > 3.0  # angles did go round
    fast = STEP(_states(jnp.tile(jnp.array([0.0, 0.0, 20.0, -40.0]), (N, 1))), jnp.zeros((N, 1)))
    np.testing.assert_allclose(fast.q[:, 2:], np.tile([4 * math.pi, -9 * math.pi], (N, 1)), rtol=1e-6)


def test_reset_distribution():
    states = jax.vmap(TASK.reset)(jax.random.split(jax.random.PRNGKey(6), 4000))
    q = np.asarray(states.q, np.float64)
    assert np.all(np.abs(q) <= 0.1)
    se = 0.2 / math.sqrt(12) / math.sqrt(4000)
    assert np.all(np.abs(q.mean(0)) < 4 * se), q.mean(0)
    np.testing.assert_allclose(q.std(0), 0.2 / math.sqrt(12), rtol=0.05)
    np.testing.assert_allclose(states.obs, acrobot._obs(states.q), atol=1e-7)
    np.testing.assert_array_equal(states.reward, 0.0)
    np.testing.assert_array_equal(states.done, 0.0)


def test_never_terminates_and_is_terminal_agrees_with_done():
    q = _random_q(jax.random.PRNGKey(7), [3.0, 3.0, 4.0, 4.0])
    states = _states(q)
    for a in jax.random.uniform(jax.random.PRNGKey(8), (10, N, 1), minval=-1.0, maxval=1.0):
        states = STEP(states, a)
        np.testing.assert_array_equal(TASK.is_terminal(states.obs), np.asarray(states.done) > 0)
    np.testing.assert_array_equal(states.done, 0.0)
    assert TASK.is_terminal(jnp.zeros((3, 5, 6))).shape == (3, 5)


def test_true_reward_equals_env_reward():
    """+10 when the tip is above one link length after the step, -1 otherwise, recomputed exactly from (s, a)."""
    q = _random_q(jax.random.PRNGKey(9), [math.pi, math.pi, 5.0, 5.0])
    actions = jax.random.uniform(jax.random.PRNGKey(10), (N, 1), minval=-1.5, maxval=1.5)
    states = _states(q)
    for _ in range(3):  # also from states reached by the dynamics
        nxt = STEP(states, actions)
        np.testing.assert_array_equal(TASK.true_reward(states.obs, actions), nxt.reward)
        np.testing.assert_array_equal(nxt.reward, np.where(acrobot.tip_height(nxt.q) > 1.0, 10.0, -1.0))
        assert {-1.0, 10.0} == set(np.asarray(nxt.reward).tolist())
        states = nxt
    upright = _states(jnp.array([[math.pi - 1e-3, 0.0, 0.0, 0.0]]))
    assert float(TASK.true_reward(upright.obs, jnp.zeros((1, 1)))[0]) == 10.0
    assert TASK.true_reward(states.obs.reshape(8, 64, 6), actions.reshape(8, 64, 1)).shape == (8, 64)
    with pytest.raises(ValueError, match=r"obs \[..., 6\]"):
        TASK.true_reward(states.obs[:, :3], actions)


def _linear_policy(gain):
    """Near-deterministic torque tanh(gain · θ̇2) (log σ = -20): gain > 0 pumps energy in, since τ θ̇2 > 0."""
    return {"mean": {"kernel": jnp.zeros((6, 1)).at[5, 0].set(gain), "bias": jnp.zeros(1)},
            "log_std": {"kernel": jnp.zeros((6, 1)), "bias": jnp.full(1, -20.0)}}


def test_rollout_returns_known_values():
    """Zero torque from the reset region never lifts the tip (energy ~ -19.6 J, a tip above 1 needs >= 4.9 J):
    every step costs -1, return -(1 - γ^H)/(1 - γ). Pumping energy in reaches the +10 region."""
    policy = GaussianPolicy(6, 1, hidden=())
    params = jax.tree.map(lambda *x: jnp.stack(x), _linear_policy(0.0), _linear_policy(5.0))
    returns = np.asarray(rollout_returns(TASK, policy, params, jax.random.PRNGKey(11), 4))
    np.testing.assert_allclose(returns[0], -(1 - 0.99**256) / 0.01, rtol=1e-5)
    assert returns[1].min() > returns[0].max() + 20.0


def test_dataset_episodes_are_time_limited():
    policy = GaussianPolicy(6, 1, hidden=(8,))
    data = make_dataset(TASK, policy, policy.init(jax.random.PRNGKey(12)), 512, jax.random.PRNGKey(13))
    assert len(data) == 512 and data.obs_dim == 6 and data.act_dim == 1
    assert np.asarray(data.terminals).sum() == 0 and np.asarray(data.timeouts).sum() == 2
    np.testing.assert_array_equal(data.episodes().lengths, [256, 256])
    np.testing.assert_array_equal(TASK.true_reward(data.observations, data.actions), data.rewards)


def test_committed_suite_oracle_agrees_with_fresh_rollouts():
    """The committed acrobot suite: oracle settings as the task's; the worst and best targets re-evaluated with 64
    fresh rollouts (another key) agree with the stored values within 5 combined standard errors."""
    suite = load_suite("acrobot")
    assert (suite.oracle["n"], suite.oracle["horizon"], suite.oracle["gamma"]) == (500, 256, 0.99)
    assert suite.policy.validate_params(suite.target_params, leading=(10,)) == (10,)
    ends = jax.tree.map(lambda x: x[jnp.array([0, 9])], suite.target_params)
    fresh = np.asarray(rollout_returns(TASK, suite.policy, ends, jax.random.PRNGKey(14), 64), np.float64)
    se = np.hypot(suite.oracle_se[[0, 9]], fresh.std(1, ddof=1) / 8.0)
    assert np.all(np.abs(fresh.mean(1) - suite.oracle_values[[0, 9]]) <= 5 * se + 1e-4), (fresh.mean(1), se)
    assert suite.oracle_values[9] - suite.oracle_values[0] > 50.0  # the ladder spans never-up to swinging up

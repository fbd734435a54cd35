"""Probe task: exact V^π by moment propagation vs a large Monte-Carlo `rollout_returns` run; env and dataset."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from stitch_jax.envs import rollout_returns
from stitch_jax.envs import probe


def ladder():
    """Three linear-Gaussian policies: stabilising, the behavior-like one, and a biased destabilising one."""
    return probe.linear_gaussian_params([[-0.6, -1.0], [-0.3, -0.4], [0.2, 0.4]], [0.0, 0.0, 0.5],
                                        np.log([0.2, 0.6, 0.4]))


def test_exact_value_matches_monte_carlo():
    params = ladder()
    exact = probe.probe_value(params)
    returns = np.asarray(rollout_returns(probe.make_probe(), probe.PROBE_POLICY, params, jax.random.PRNGKey(0),
                                         20_000), np.float64)
    se = returns.std(axis=1) / np.sqrt(returns.shape[1])
    assert exact.shape == (3,)
    assert np.all(np.abs(returns.mean(axis=1) - exact) < 4.0 * se), (returns.mean(axis=1), exact, se)
    assert np.ptp(exact) > 20.0 * se.max()  # the policies are distinguishable at this precision


def test_one_step_value_is_expected_first_reward():
    """H = 1: V = E[r(s0, a0)] = 1 − tr(Q Σ0) − μ0ᵀ Q μ0 − R((Kμ0 + k)² + K Σ0 Kᵀ + σ²)."""
    gain, offset, std = np.array([0.4, -0.7]), 0.3, 0.5
    params = probe.linear_gaussian_params(gain, offset, np.log(std))
    mu, cov = probe.INIT_MEAN, probe.INIT_STD**2 * np.eye(2)
    want = (1.0 - np.trace(probe.Q_MATRIX @ cov) - mu @ probe.Q_MATRIX @ mu
            - probe.R_COST * ((gain @ mu + offset) ** 2 + gain @ cov @ gain + std**2))
    np.testing.assert_allclose(probe.probe_value(params, horizon=1), want, rtol=1e-5)
    assert probe.probe_value(params).shape == ()


def test_env_step_is_linear_gaussian_and_reward_exact():
    task = probe.make_probe()
    assert task is probe.make_probe() and task.name == "probe"
    state = task.reset(jax.random.PRNGKey(3))
    action = jnp.array([0.7])
    nxt = task.step(state, action)
    noise = np.asarray(nxt.obs) - (probe.A_MATRIX @ np.asarray(state.obs) + probe.B_MATRIX @ np.asarray(action))
    assert np.all(np.abs(noise) < 5 * probe.NOISE_STD) and np.any(noise != 0)
    np.testing.assert_allclose(nxt.reward, task.true_reward(state.obs, action), rtol=1e-6)
    assert float(nxt.done) == 0.0 and not bool(task.is_terminal(nxt.obs))
    assert not np.array_equal(task.step(nxt, action).obs, nxt.obs)


def test_probe_dataset_rows_follow_the_model():
    data, behavior = probe.probe_dataset(400, jax.random.PRNGKey(1))
    episodes = data.episodes()
    assert len(data) == 400 and not data.terminals.any()
    assert np.all(episodes.lengths == probe.HORIZON)
    np.testing.assert_allclose(data.rewards, probe.true_reward(data.observations, data.actions), rtol=1e-5,
                               atol=1e-5)
    residual = data.next_observations - data.observations @ probe.A_MATRIX.T - data.actions @ probe.B_MATRIX.T
    assert abs(residual.std() - probe.NOISE_STD) < 0.02
    np.testing.assert_allclose(episodes.observations[:, 1], episodes.next_observations[:, 0], rtol=1e-6)
    first = episodes.observations[:, 0]
    assert np.all(np.abs(first.mean(axis=0) - probe.INIT_MEAN) < 4 * probe.INIT_STD / np.sqrt(len(first)))
    np.testing.assert_array_equal(behavior["mean"]["kernel"][:, 0], np.float32(probe.BEHAVIOR_GAIN))


def test_bad_inputs_raise():
    params = probe.linear_gaussian_params([0.1, 0.2], 0.0, 0.0)
    params["log_std"]["kernel"] = params["log_std"]["kernel"].at[0, 0].set(0.1)
    with pytest.raises(ValueError, match="state-independent"):
        probe.probe_value(params)
    with pytest.raises(ValueError, match="gain"):
        probe.linear_gaussian_params([0.1, 0.2, 0.3], 0.0, 0.0)

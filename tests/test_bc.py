"""fit_behavior_cloning recovers known logging policies; input handling of the shared training helpers."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from stitch_jax.data import Transitions
from stitch_jax.policies import fit_behavior_cloning
from stitch_jax.policies.base import fold_input_normalization
from stitch_jax.policies.bc import fit_minibatch, obs_actions

N = 4096
W = np.array([[0.8, -0.3], [0.1, 0.2], [-1.0, 2.0]], np.float32)
B = np.array([0.1, -0.2], np.float32)


def _states(rng):
    """States with very different scales and offsets per dim (exercises the folded normalisation)."""
    s = rng.uniform(-1.0, 1.0, (N, 3)).astype(np.float32)
    return s * np.array([2.0, 10.0, 0.4], np.float32) + np.array([0.0, 6.0, 0.0], np.float32)


def _transitions(obs, act):
    n = obs.shape[0]
    return Transitions(obs, act, np.zeros(n), obs, np.zeros(n, bool), np.arange(n) % 100 == 99)


def test_recovers_tanh_gaussian_policy_from_transitions():
    rng = np.random.default_rng(0)
    obs = _states(rng)
    w = W * np.array([[1.0], [0.1], [2.5]], np.float32)  # mean pre-activations of order 1
    mu = obs @ w + B
    act = np.tanh(mu + 0.2 * rng.standard_normal(mu.shape)).astype(np.float32)
    policy, params = fit_behavior_cloning(_transitions(obs, act), jax.random.PRNGKey(0), hidden=(16,),
                                          steps=1500, learning_rate=3e-3, progress=False)
    assert policy.squash == "tanh" and policy.hidden == (16,) and (policy.obs_dim, policy.act_dim) == (3, 2)
    policy.validate_params(params)
    test_obs = _states(np.random.default_rng(1))
    err = np.abs(np.asarray(policy.mean_action(params, test_obs)) - np.tanh(test_obs @ w + B))
    assert err.mean() < 0.03 and np.quantile(err, 0.95) < 0.08
    std = np.exp(np.asarray(policy.apply(params, test_obs)[1]))
    np.testing.assert_allclose(np.median(std, axis=0), 0.2, rtol=0.15)


def test_unbounded_actions_give_plain_gaussian_equal_to_least_squares():
    rng = np.random.default_rng(2)
    obs = _states(rng)
    mu = 3.0 * (obs @ W) + B
    act = (mu + 0.5 * rng.standard_normal(mu.shape)).astype(np.float32)
    policy, params = fit_behavior_cloning((obs, act), jax.random.PRNGKey(1), hidden=(), steps=1500,
                                          learning_rate=3e-2, progress=False)
    assert policy.squash is None
    design = np.c_[obs, np.ones(N)]
    ols = np.linalg.lstsq(design, act, rcond=None)[0]  # the Gaussian MLE of a linear mean
    np.testing.assert_allclose(params["mean"]["kernel"], ols[:3], atol=0.03)
    np.testing.assert_allclose(params["mean"]["bias"], ols[3], atol=0.03)
    np.testing.assert_allclose(params["mean"]["kernel"], 3.0 * W, atol=0.1)
    std = np.exp(np.asarray(policy.apply(params, obs)[1]))
    np.testing.assert_allclose(np.median(std, axis=0), (act - design @ ols).std(0), rtol=0.05)


def test_fold_input_normalization_is_exact():
    rng = np.random.default_rng(3)
    layer = {"kernel": rng.standard_normal((3, 4)).astype(np.float32),
             "bias": rng.standard_normal(4).astype(np.float32)}
    mean, std = np.array([1.0, -2.0, 5.0], np.float32), np.array([0.5, 3.0, 10.0], np.float32)
    x = rng.standard_normal((7, 3)).astype(np.float32) * std + mean
    folded = fold_input_normalization(layer, mean, std)
    want = ((x - mean) / std) @ layer["kernel"] + layer["bias"]
    np.testing.assert_allclose(x @ folded["kernel"] + folded["bias"], want, rtol=1e-4, atol=1e-4)


def test_fit_minibatch_runs_exactly_the_requested_steps():
    target = jnp.arange(4.0)
    loss = lambda p, batch, _k: jnp.sum((p - batch[0].mean(0)) ** 2)  # noqa: E731
    data = (np.tile(np.asarray(target), (10, 1)),)
    _, losses = fit_minibatch(loss, jnp.zeros(4), data, jax.random.PRNGKey(0), steps=7, batch_size=2,
                              learning_rate=0.1, progress=False)
    assert losses.shape == (7,) and float(losses[-1]) < float(losses[0])


def test_bad_input():
    obs = np.zeros((5, 3), np.float32)
    with pytest.raises(TypeError, match="Transitions or an \\(obs, act\\) pair"):
        obs_actions(obs)
    with pytest.raises(ValueError, match="same number"):
        obs_actions((obs, np.zeros((4, 2))))
    bad = np.zeros((5, 2), np.float32)
    bad[3, 1] = np.nan
    with pytest.raises(ValueError, match="act has non-finite values, first at row 3"):
        fit_behavior_cloning((obs, bad), jax.random.PRNGKey(0), hidden=(4,), steps=1, progress=False)
    with pytest.raises(ValueError, match="steps"):
        fit_behavior_cloning((obs, np.zeros((5, 2))), jax.random.PRNGKey(0), hidden=(4,), steps=0, progress=False)

"""score(): autodiff against closed forms and finite differences, reference mode, diffusion dispatch, errors."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from stitch_jax.policies import DiffusionPolicy, GaussianPolicy, score

OBS = jax.random.normal(jax.random.PRNGKey(1), (2, 3, 3))


def test_autodiff_plain_gaussian_equals_closed_form():
    policy = GaussianPolicy(3, 2, hidden=(8,), squash=None)
    params = policy.init(jax.random.PRNGKey(0))
    act = 1.5 * jax.random.normal(jax.random.PRNGKey(2), (2, 3, 2))
    mean, log_std = policy.apply(params, OBS)
    want = (mean - act) / jnp.exp(2.0 * log_std)
    got = score(policy, params, OBS, act)
    assert got.shape == (2, 3, 2)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)


def test_autodiff_tanh_matches_finite_differences():
    policy = GaussianPolicy(3, 2, hidden=(8,))
    params = policy.init(jax.random.PRNGKey(0))
    act = 0.9 * jnp.tanh(jax.random.normal(jax.random.PRNGKey(2), (2, 3, 2)))
    got = np.asarray(score(policy, params, OBS, act, mode="autodiff"))
    h = 1e-3
    for d in range(2):
        e = jnp.zeros(2).at[d].set(h)
        fd = (policy.log_prob(params, OBS, act + e) - policy.log_prob(params, OBS, act - e)) / (2 * h)
        np.testing.assert_allclose(got[..., d], fd, rtol=2e-2, atol=2e-2)
    # closed form of the tanh-Gaussian score: (-(u - mu)/sigma^2 + 2a) / (1 - a^2)
    mean, log_std = policy.apply(params, OBS)
    u = jnp.arctanh(act)
    closed = (-(u - mean) / jnp.exp(2.0 * log_std) + 2.0 * act) / (1.0 - act**2)
    np.testing.assert_allclose(got, closed, rtol=1e-3, atol=1e-3)


def test_reference_mode_is_mean_action_minus_action_and_broadcasts():
    policy = GaussianPolicy(3, 2, hidden=(8,))
    params = policy.init(jax.random.PRNGKey(0))
    act = jax.random.uniform(jax.random.PRNGKey(2), (4, 2), minval=-1.0, maxval=1.0)
    got = score(policy, params, OBS[0, 0], act, mode="reference")  # one state, many actions
    assert got.shape == (4, 2)
    np.testing.assert_allclose(got, policy.mean_action(params, OBS[0, 0]) - act, rtol=1e-6)


def test_score_vmaps_over_a_stacked_ladder_under_jit():
    policy = GaussianPolicy(3, 2, hidden=(8,), squash=None)
    ladder = policy.init_stack(jax.random.PRNGKey(0), 3)
    act = jnp.zeros((2, 3, 2))
    got = jax.jit(jax.vmap(lambda p: score(policy, p, OBS, act)))(ladder)
    assert got.shape == (3, 2, 3, 2)
    one = jax.tree.map(lambda x: x[2], ladder)
    np.testing.assert_allclose(got[2], score(policy, one, OBS, act), rtol=1e-5, atol=1e-5)


def test_diffusion_policy_dispatch():
    policy = DiffusionPolicy(3, 2, hidden=(8,), emb_dim=4, n_diffusion_steps=4)
    params = policy.init(jax.random.PRNGKey(0))
    act = jnp.zeros((2, 3, 2))
    want = policy.score(params, OBS, act)
    np.testing.assert_allclose(score(policy, params, OBS, act), want)  # default mode for DiffusionPolicy
    np.testing.assert_allclose(score(policy, params, OBS, act, mode="diffusion"), want)
    with pytest.raises(ValueError, match="tractable log-density"):
        score(policy, params, OBS, act, mode="autodiff")


def test_bad_mode_and_shapes():
    policy = GaussianPolicy(3, 2, hidden=(8,))
    params = policy.init(jax.random.PRNGKey(0))
    act = jnp.zeros((2, 3, 2))
    with pytest.raises(ValueError, match="unknown score mode 'exact'"):
        score(policy, params, OBS, act, mode="exact")
    with pytest.raises(ValueError, match="needs a policy with a score"):
        score(policy, params, OBS, act, mode="diffusion")
    with pytest.raises(ValueError, match=r"act must have shape \[\.\.\., 2\]"):
        score(policy, params, OBS, jnp.zeros((2, 3, 1)))
    with pytest.raises(ValueError, match="incompatible leading dims"):
        score(policy, params, OBS, jnp.zeros((4, 2)))

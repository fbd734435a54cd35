"""GaussianPolicy: shapes, stacking, densities (plain and tanh-squashed), parameter validation, bad input."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from stitch_jax.policies import GaussianPolicy


def _affine_1d(mu: float, sigma: float, squash="tanh"):
    """1-D policy with no hidden layer whose mean and std do not depend on the state."""
    policy = GaussianPolicy(1, 1, hidden=(), squash=squash)
    params = policy.init(jax.random.PRNGKey(0))
    params["mean"] = {"kernel": jnp.zeros((1, 1)), "bias": jnp.full((1,), mu)}
    params["log_std"] = {"kernel": jnp.zeros((1, 1)), "bias": jnp.full((1,), np.log(sigma))}
    return policy, params


def test_shapes_leading_dims_and_stacked_ladder():
    policy = GaussianPolicy(3, 2, hidden=(8,))
    obs = jax.random.normal(jax.random.PRNGKey(1), (4, 5, 3))
    params = policy.init(jax.random.PRNGKey(0))

    @jax.jit
    def forward(params, obs, key):
        act = policy.sample(params, obs, key)
        return policy.apply(params, obs), act, policy.log_prob(params, obs, act), policy.mean_action(params, obs)

    (mean, log_std), act, log_prob, mean_action = forward(params, obs, jax.random.PRNGKey(2))
    assert mean.shape == log_std.shape == act.shape == mean_action.shape == (4, 5, 2)
    assert log_prob.shape == (4, 5) and bool(jnp.all(jnp.abs(act) <= 1.0))

    ladder = policy.init_stack(jax.random.PRNGKey(3), 4)
    assert policy.validate_params(ladder, leading=(None,)) == (4,)
    log_prob = jax.jit(policy.log_prob)
    batched = jax.jit(jax.vmap(policy.log_prob, in_axes=(0, None, None)))(ladder, obs[0], act[0])
    assert batched.shape == (4, 5)
    for i in (0, 3):
        one = jax.tree.map(lambda x: x[i], ladder)
        np.testing.assert_allclose(batched[i], log_prob(one, obs[0], act[0]), rtol=1e-5, atol=1e-5)
    assert not np.allclose(batched[0], batched[1])  # the stacked policies are distinct


def test_policy_is_static_hashable_and_passes_through_jit():
    policy = GaussianPolicy(3, 2, hidden=[8])
    assert policy.hidden == (8,) and hash(policy) == hash(GaussianPolicy(3, 2, hidden=(8,)))
    params = policy.init(jax.random.PRNGKey(0))
    obs = jnp.ones((5, 3))
    out = jax.jit(lambda pol, p, o: pol.mean_action(p, o))(policy, params, obs)
    np.testing.assert_allclose(out, policy.mean_action(params, obs), rtol=1e-6)


def test_plain_gaussian_log_prob_matches_scipy():
    policy = GaussianPolicy(3, 2, hidden=(8,), squash=None)
    params = policy.init(jax.random.PRNGKey(0))
    obs = jax.random.normal(jax.random.PRNGKey(1), (6, 3))
    act = 2.0 * jax.random.normal(jax.random.PRNGKey(2), (6, 2))
    mean, log_std = map(np.asarray, policy.apply(params, obs))
    want = stats.norm.logpdf(np.asarray(act), mean, np.exp(log_std)).sum(-1)
    np.testing.assert_allclose(policy.log_prob(params, obs, act), want, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(policy.mean_action(params, obs), mean, rtol=1e-6)


def test_tanh_log_prob_equals_change_of_variables_in_u():
    policy, params = _affine_1d(0.4, 0.7)
    u = jnp.linspace(-4.0, 4.0, 81)[:, None]
    a = jnp.tanh(u)
    log_det = 2.0 * (jnp.log(2.0) - u - jax.nn.softplus(-2.0 * u))  # log(1 - tanh(u)^2), stable in u
    want = stats.norm.logpdf(np.asarray(u), 0.4, 0.7) - np.asarray(log_det)
    np.testing.assert_allclose(policy.log_prob(params, jnp.zeros((81, 1)), a), want[:, 0], rtol=1e-3, atol=1e-3)
    np.testing.assert_allclose(policy.mean_action(params, jnp.zeros((1, 1))), np.tanh([[0.4]]), rtol=1e-6)


@pytest.mark.parametrize("mu,sigma", [(0.4, 0.7), (-1.0, 0.3)])
def test_tanh_density_integrates_to_one(mu, sigma):
    policy, params = _affine_1d(mu, sigma)
    a = np.linspace(-1.0 + 1e-6, 1.0 - 1e-6, 200_001, dtype=np.float32)
    dens = np.exp(np.asarray(policy.log_prob(params, jnp.zeros((a.size, 1)), a[:, None]), np.float64))
    assert abs(np.trapezoid(dens, a) - 1.0) < 1e-3


def test_tanh_density_matches_monte_carlo_histogram():
    policy, params = _affine_1d(0.4, 0.7)
    n = 200_000
    samples = np.asarray(policy.sample(params, jnp.zeros((n, 1)), jax.random.PRNGKey(7)))[:, 0]
    edges = np.linspace(-1.0, 1.0, 11)
    mc = np.histogram(samples, edges)[0] / n
    grid = np.linspace(-1.0 + 1e-6, 1.0 - 1e-6, 100_001, dtype=np.float32)
    dens = np.exp(np.asarray(policy.log_prob(params, jnp.zeros((grid.size, 1)), grid[:, None]), np.float64))
    quad = np.array([np.trapezoid(dens[(grid >= lo) & (grid <= hi)], grid[(grid >= lo) & (grid <= hi)])
                     for lo, hi in zip(edges[:-1], edges[1:])])
    np.testing.assert_allclose(mc, quad, atol=4e-3)  # binomial s.e. <= sqrt(0.25/n) ~ 1.1e-3
    np.testing.assert_allclose(np.arctanh(samples).mean(), 0.4, atol=0.01)


def test_tanh_log_prob_finite_at_bounds():
    policy, params = _affine_1d(0.0, 1.0)
    lp = policy.log_prob(params, jnp.zeros((3, 1)), jnp.array([[1.0], [-1.0], [1.5]]))
    assert bool(jnp.all(jnp.isfinite(lp)))
    np.testing.assert_allclose(lp[0], lp[2])  # clipped to the same point


def test_log_std_is_clipped():
    policy, params = _affine_1d(0.0, 1.0)
    params["log_std"]["bias"] = jnp.array([50.0])
    assert float(policy.apply(params, jnp.zeros((1, 1)))[1][0, 0]) == policy.log_std_max
    params["log_std"]["bias"] = jnp.array([-50.0])
    assert float(policy.apply(params, jnp.zeros((1, 1)))[1][0, 0]) == policy.log_std_min


def test_validate_params_names_bad_leaf():
    policy = GaussianPolicy(3, 2, hidden=(8,))
    params = policy.init(jax.random.PRNGKey(0))
    assert policy.validate_params(params) == ()
    wrong_task = GaussianPolicy(4, 2, hidden=(8,)).init(jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match=r"hidden_0'\]\['kernel'\] has shape \(4, 8\), expected \(3, 8\)"):
        policy.validate_params(wrong_task)
    wrong_act = GaussianPolicy(3, 1, hidden=(8,)).init(jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match=r"'log_std'\]\['bias'\] has shape \(1,\), expected \(2,\)"):
        policy.validate_params(wrong_act)
    with pytest.raises(ValueError, match=r"hidden_0'\]\['bias'\] has shape \(4, 8\), expected \(5, 8\)"):
        policy.validate_params(policy.init_stack(jax.random.PRNGKey(1), 4), leading=(5,))
    with pytest.raises(ValueError, match=r"has shape \(8,\), expected \(\*, 8\)"):
        policy.validate_params(params, leading=(None,))
    with pytest.raises(ValueError, match=r"missing leaves \[\"\['mean'\]\['bias'\]\", "):
        policy.validate_params({k: v for k, v in params.items() if k != "mean"})
    ragged = policy.init_stack(jax.random.PRNGKey(1), 4)
    ragged["mean"]["bias"] = ragged["mean"]["bias"][:3]
    with pytest.raises(ValueError, match=r"mean.*bias.*\(3, 2\).*expected \(4, 2\)"):
        policy.validate_params(ragged, leading=(None,))


def test_bad_construction_and_input():
    with pytest.raises(ValueError, match="squash"):
        GaussianPolicy(3, 2, squash="sigmoid")
    with pytest.raises(ValueError, match="activation"):
        GaussianPolicy(3, 2, activation="nope")
    with pytest.raises(ValueError, match="act_dim"):
        GaussianPolicy(3, 0)
    with pytest.raises(ValueError, match="log_std_min"):
        GaussianPolicy(3, 2, log_std_min=1.0, log_std_max=0.0)
    policy = GaussianPolicy(3, 2, hidden=(8,))
    params = policy.init(jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match=r"obs must have shape \[\.\.\., 3\]"):
        policy.apply(params, jnp.zeros((5, 4)))
    with pytest.raises(ValueError, match=r"act must have shape \[\.\.\., 2\]"):
        policy.log_prob(params, jnp.zeros((5, 3)), jnp.zeros((5, 3)))


def test_policy_classes_follow_the_protocol_and_share_the_params_helpers():
    from stitch_jax.policies import DiffusionPolicy, Policy
    from stitch_jax.policies.base import StackedParams

    gaussian, diffusion = GaussianPolicy(3, 2, hidden=(4,)), DiffusionPolicy(3, 2, hidden=(4,), emb_dim=4)
    for policy in (gaussian, diffusion):
        assert isinstance(policy, Policy)
        assert type(policy).init_stack is StackedParams.init_stack
        assert type(policy).validate_params is StackedParams.validate_params
        assert jax.tree_util.tree_leaves(policy) == []  # static: no pytree leaves
        stack = policy.init_stack(jax.random.PRNGKey(0), 3)
        assert policy.validate_params(stack, leading=(None,)) == (3,)
        with pytest.raises(ValueError, match="positive integer"):
            policy.init_stack(jax.random.PRNGKey(0), 0)
    assert not isinstance(object(), Policy)

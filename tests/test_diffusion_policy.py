"""DiffusionPolicy: exact-denoiser sampler check, BC on a known 1-D Gaussian policy, protocol and bad input."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from stitch_jax.policies import DiffusionPolicy, train_diffusion_policy
from stitch_jax.policies.diffusion_policy import NoDensityError

STATES = np.array([[-1.5], [0.0], [1.5]], np.float32)


def _mean(s):
    return 0.5 * np.tanh(s)


class _ExactGaussianDenoiser(DiffusionPolicy):
    """ε*(a_k, k) of the data a₀ ~ N(0.3, 0.1²) (state ignored): √(1−ᾱ)(a − √ᾱ·0.3)/(ᾱ·0.01 + 1 − ᾱ)."""

    def epsilon(self, params, act_k, k, obs):
        abar = self.alphas_cumprod[k]
        act_k = jnp.broadcast_to(act_k, jnp.broadcast_shapes(act_k.shape, obs.shape[:-1] + (1,)))
        return jnp.sqrt(1.0 - abar) * (act_k - jnp.sqrt(abar) * 0.3) / (abar * 0.01 + 1.0 - abar)


def test_calibrated_variance_makes_the_sampler_exact_for_a_gaussian():
    policy = _ExactGaussianDenoiser(1, 1, hidden=(2,), emb_dim=2, n_diffusion_steps=32)
    params = policy.init(jax.random.PRNGKey(0))
    data = 0.3 + 0.1 * jax.random.normal(jax.random.PRNGKey(1), (10_000, 1))
    obs = jnp.zeros((10_000, 1))
    sample = jax.jit(policy.sample)
    plain = sample(params, obs, jax.random.PRNGKey(2))
    calibrated = jax.jit(policy.calibrate)(params, obs, data, jax.random.PRNGKey(3))
    sampled = sample(calibrated, obs, jax.random.PRNGKey(2))
    assert float(plain.std()) < 0.08  # plain DDPM variance with 32 steps under-disperses (documented)
    np.testing.assert_allclose(float(sampled.mean()), 0.3, atol=0.005)
    np.testing.assert_allclose(float(sampled.std()), 0.1, rtol=0.03)
    np.testing.assert_allclose(policy.mean_action(calibrated, obs[:1]), [[0.3]], atol=1e-3)
    abar0 = float(policy.alphas_cumprod[0])
    act = np.array([[0.25], [0.4]], np.float32)
    want = -(act - np.sqrt(abar0) * 0.3) / (abar0 * 0.01 + 1.0 - abar0)  # ∇ log N(√ᾱ₀·0.3, ᾱ₀·0.01 + 1 − ᾱ₀)
    np.testing.assert_allclose(policy.score(params, obs[:2], act), want, rtol=1e-4)


@pytest.fixture(scope="module")
def trained():
    """BC on a ~ N(0.5·tanh(s), 0.1²), s ~ U(-2, 2)."""
    rng = np.random.default_rng(0)
    s = rng.uniform(-2.0, 2.0, (4096, 1)).astype(np.float32)
    a = (_mean(s) + 0.1 * rng.standard_normal(s.shape)).astype(np.float32)
    return train_diffusion_policy((s, a), jax.random.PRNGKey(0), steps=1500, hidden=(32, 32), emb_dim=16,
                                  learning_rate=3e-3, progress=False)


def test_trained_score_points_to_the_conditional_mean(trained):
    policy, params = trained
    s = np.linspace(-1.8, 1.8, 13, dtype=np.float32)[:, None]
    offsets = np.array([0.05, 0.1, 0.2], np.float32)
    s_grid = np.repeat(s, 3, axis=0)
    d = np.tile(offsets, 13)[:, None]
    above = np.asarray(jax.jit(policy.score)(params, s_grid, _mean(s_grid) + d))
    below = np.asarray(jax.jit(policy.score)(params, s_grid, _mean(s_grid) - d))
    assert (above < 0).mean() >= 0.95 and (below > 0).mean() >= 0.95


def test_trained_samples_match_the_logging_policy(trained):
    policy, params = trained
    obs = jnp.repeat(STATES[:, None, :], 2000, axis=1)  # [3, 2000, 1]
    acts = np.asarray(jax.jit(policy.sample)(params, obs, jax.random.PRNGKey(5)))[..., 0]
    assert acts.shape == (3, 2000) and np.abs(acts).max() <= 1.0
    np.testing.assert_allclose(acts.mean(axis=1), _mean(STATES[:, 0]), atol=0.04)
    np.testing.assert_allclose(acts.std(axis=1), 0.1, rtol=0.2)
    mean_action = np.asarray(jax.jit(policy.mean_action)(params, STATES))
    np.testing.assert_allclose(mean_action, _mean(STATES), atol=0.05)


def test_protocol_and_bad_input(trained):
    policy, params = trained
    assert policy.has_density is False and (policy.obs_dim, policy.act_dim) == (1, 1)
    assert policy.validate_params(params) == ()
    with pytest.raises(NoDensityError, match="no tractable log-density"):
        policy.log_prob(params, STATES, STATES)
    assert issubclass(NoDensityError, ValueError) and issubclass(NoDensityError, NotImplementedError)
    assert policy.validate_params(policy.init_stack(jax.random.PRNGKey(1), 2), leading=(None,)) == (2,)
    other = DiffusionPolicy(2, 1, hidden=(32, 32), emb_dim=16)
    with pytest.raises(ValueError, match=r"obs_embed.*kernel.*has shape \(1, 16\), expected \(2, 16\)"):
        other.validate_params(params)
    with pytest.raises(ValueError, match=r"obs must have shape \[\.\.\., 1\]"):
        policy.score(params, np.zeros((3, 2)), np.zeros((3, 1)))
    with pytest.raises(ValueError, match=r"must lie in \[-1, 1\]; row 1"):
        train_diffusion_policy((np.zeros((3, 1)), np.array([[0.0], [1.5], [0.0]])), jax.random.PRNGKey(0),
                               steps=1, progress=False)
    with pytest.raises(ValueError, match="emb_dim must be even"):
        DiffusionPolicy(1, 1, emb_dim=3)

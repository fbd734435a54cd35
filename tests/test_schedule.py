"""Cosine DDPM schedule against closed forms; q_sample / denoise_mean / loss with oracle denoisers."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from stitch_jax.diffusion.config import DiffusionConfig
from stitch_jax.diffusion.losses import denoise_mean, loss, loss_weights, predict_x0, q_sample
from stitch_jax.diffusion.schedule import Schedule, cosine_schedule


def abar_closed_form(i, D, s=0.008):
    f = lambda j: math.cos(((j / D) + s) / (1 + s) * math.pi / 2) ** 2  # noqa: E731
    return f(i) / f(0)


@pytest.mark.parametrize("D", [10, 256])
def test_cosine_schedule_matches_closed_form(D):
    sch = cosine_schedule(D)
    assert isinstance(sch, Schedule) and sch.n_steps == D
    for name in Schedule.__dataclass_fields__:
        arr = getattr(sch, name)
        assert arr.shape == (D,) and arr.dtype == jnp.float32, name
    abar = np.array([abar_closed_form(i, D) for i in range(D + 1)])
    betas = np.clip(1 - abar[1:] / abar[:-1], 0, 0.999)
    np.testing.assert_allclose(sch.betas, betas, rtol=1e-6, atol=1e-7)
    assert float(sch.betas[-1]) == pytest.approx(0.999)  # abar(D) = 0: the last beta is clipped
    # cumulative product of the (unclipped) alphas telescopes back to abar(t + 1)
    np.testing.assert_allclose(sch.alphas_cumprod[:-1], abar[1:D], rtol=2e-5, atol=1e-7)
    b = np.asarray(sch.betas, np.float64)
    ac = np.cumprod(1 - b)
    ac_prev = np.concatenate([[1.0], ac[:-1]])
    np.testing.assert_allclose(sch.alphas_cumprod, ac, rtol=1e-6)
    np.testing.assert_allclose(sch.alphas_cumprod_prev, ac_prev, rtol=1e-6)
    np.testing.assert_allclose(sch.sqrt_recip_alphas_cumprod, 1 / np.sqrt(ac), rtol=1e-5)
    np.testing.assert_allclose(sch.sqrt_recipm1_alphas_cumprod, np.sqrt(1 / ac - 1), rtol=1e-5)
    var = b * (1 - ac_prev) / (1 - ac)
    np.testing.assert_allclose(sch.posterior_variance, var, rtol=1e-5, atol=1e-12)
    assert sch.posterior_variance[0] == 0.0
    assert float(sch.posterior_log_variance_clipped[0]) == pytest.approx(math.log(1e-20))
    np.testing.assert_allclose(sch.posterior_log_variance_clipped[1:], np.log(var[1:]), rtol=1e-5)
    np.testing.assert_allclose(sch.posterior_mean_coef1, b * np.sqrt(ac_prev) / (1 - ac), rtol=1e-5)
    np.testing.assert_allclose(sch.posterior_mean_coef2, (1 - ac_prev) * np.sqrt(1 - b) / (1 - ac), rtol=1e-5)
    # noise-free identity: the posterior mean at x_t = sqrt(abar_t) x0 is sqrt(abar_{t-1}) x0
    np.testing.assert_allclose(sch.posterior_mean_coef1 + sch.posterior_mean_coef2 * sch.sqrt_alphas_cumprod,
                               np.sqrt(ac_prev), rtol=1e-5)


@pytest.mark.parametrize("D, s", [(0, 0.008), (2.5, 0.008), (True, 0.008), (10, -0.1), (10, float("nan"))])
def test_cosine_schedule_bad_arguments(D, s):
    with pytest.raises(ValueError):
        cosine_schedule(D, s)


class Oracle:
    """Stand-in denoiser: returns `params` itself, or (mode "eps") the exact noise given the true x0 = `params`."""

    def __init__(self, schedule=None, mode="constant"):
        self.schedule, self.mode = schedule, mode

    def apply(self, params, x_t, t):
        if self.mode == "constant":
            return params
        s = self.schedule
        return ((x_t - s.sqrt_alphas_cumprod[t][:, None, None] * params)
                / s.sqrt_one_minus_alphas_cumprod[t][:, None, None])


SCH = cosine_schedule(20)


def _data(shape=(6, 4, 3), seed=0):
    rng = np.random.default_rng(seed)
    return (jnp.asarray(rng.normal(size=shape), jnp.float32), jnp.asarray(rng.normal(size=shape), jnp.float32),
            jnp.asarray(rng.integers(0, 20, size=shape[0]), jnp.int32))


def test_q_sample_and_predict_x0_are_inverse():
    x0, eps, t = _data()
    x_t = q_sample(SCH, x0, t, eps)
    ac = np.asarray(SCH.alphas_cumprod)[np.asarray(t)][:, None, None]
    np.testing.assert_allclose(x_t, np.sqrt(ac) * x0 + np.sqrt(1 - ac) * eps, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(predict_x0(SCH, x_t, t, eps, True), x0, rtol=1e-4, atol=2e-4)


@pytest.mark.parametrize("predict_epsilon", [True, False])
def test_denoise_mean_with_oracle_is_ddpm_posterior(predict_epsilon):
    x0, eps, t = _data()
    t = t.at[0].set(0).at[1].set(19)
    x_t = q_sample(SCH, x0, t, eps)
    mean, std = denoise_mean(Oracle(), eps if predict_epsilon else x0, SCH, x_t, t, predict_epsilon)
    ti = np.asarray(t)
    b = np.asarray(SCH.betas, np.float64)[ti][:, None, None]
    ac = np.asarray(SCH.alphas_cumprod, np.float64)[ti][:, None, None]
    ac_prev = np.asarray(SCH.alphas_cumprod_prev, np.float64)[ti][:, None, None]
    # Ho et al. eq. 11: mu = (x_t - beta / sqrt(1 - abar) eps) / sqrt(alpha)
    want = (np.asarray(x_t) - b / np.sqrt(1 - ac) * np.asarray(eps)) / np.sqrt(1 - b)
    np.testing.assert_allclose(mean, want, rtol=1e-4, atol=1e-4)
    assert std.shape == (6, 1, 1)
    np.testing.assert_allclose(std[1:, 0, 0], np.sqrt(b * (1 - ac_prev) / (1 - ac))[1:, 0, 0], rtol=1e-4)
    assert float(std[0, 0, 0]) == pytest.approx(1e-10, rel=1e-3)  # t = 0: exp(0.5 log 1e-20)


def test_loss_weights_closed_form():
    w = np.asarray(loss_weights(horizon=3, obs_dim=1, transition_dim=3, action_weight=5.0, loss_discount=0.5))
    rows = np.array([1.0, 0.5, 0.25]) / np.mean([1.0, 0.5, 0.25])
    np.testing.assert_allclose(w[:, 0], rows, rtol=1e-6)
    np.testing.assert_allclose(w[0, 1:], [5.0, 5.0])
    np.testing.assert_allclose(w[1:, 1:], np.repeat(rows[1:, None], 2, axis=1), rtol=1e-6)


@pytest.mark.parametrize("predict_epsilon", [True, False])
def test_loss_is_zero_for_oracle_and_known_for_zero_model(predict_epsilon):
    config = DiffusionConfig(horizon=4, n_diffusion_steps=20, predict_epsilon=predict_epsilon, dim=8,
                             dim_mults=(1, 2))
    rng = np.random.default_rng(3)
    x0 = jnp.asarray(rng.normal(size=(4096, 4, 3)), jnp.float32)
    key = jax.random.PRNGKey(0)
    oracle = Oracle(SCH, mode="eps" if predict_epsilon else "constant")
    assert float(loss(x0, oracle, SCH, config, x0, 2, key)) < 1e-8
    # a model that always outputs 0: E[(0 - target)^2] over the entries that are not inpainted (row 0 states)
    zero_loss = float(loss(jnp.zeros_like(x0), Oracle(), SCH, config, x0, 2, key))
    free = 1 - 2 / (4 * 3)
    expected = free if predict_epsilon else float(jnp.mean(jnp.square(x0).at[:, 0, :2].set(0.0)))
    assert zero_loss == pytest.approx(expected, rel=0.03)


def test_loss_rejects_bad_shapes():
    config = DiffusionConfig(horizon=4, n_diffusion_steps=20, dim=8, dim_mults=(1, 2))
    x0 = jnp.zeros((2, 4, 3))
    with pytest.raises(ValueError, match="x0"):
        loss(x0, Oracle(), SCH, config, jnp.zeros((2, 5, 3)), 2, jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match="obs_dim"):
        loss(x0, Oracle(), SCH, config, x0, 3, jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match="schedule"):
        loss(x0, Oracle(), cosine_schedule(10), config, x0, 2, jax.random.PRNGKey(0))

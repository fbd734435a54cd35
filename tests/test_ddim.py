"""The DDIM sampler: its sub-sequence and guidance weights, its step against the DDPM posterior, and its chain on
the analytic Gaussian denoiser of test_sampler (data x0[t, c] ~ N(mu0[c], s0[c]²), independent entries).

Known answers. (1) With η = 1 and a one-training-step stride, the DDIM step's mean and std are the DDPM
posterior's (Song et al. 2021, §4.1): tested step by step for every t, and for the whole guided chain with the
same noise. (2) With η = 0 the chain is a deterministic function of its initial noise. (3) For the Gaussian data
the chain is linear-Gaussian: with r = x_t − √ᾱ_t mu0, the exact denoiser gives x̂₀ = mu0 + √ᾱ_t s0² r / v_t and
ε̂ = √(1−ᾱ_t) r / v_t (v_t = ᾱ_t s0² + 1 − ᾱ_t), so one step maps the moments by
    gain = (√(ᾱ_s ᾱ_t) s0² + c √(1−ᾱ_t)) / v_t,  m_s = √ᾱ_s mu0 + gain (m_t − √ᾱ_t mu0),  v_s = gain² v_t + σ²
(c = √(1 − ᾱ_s − σ²)), computed here in float64 independently of the sampler.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_sampler import MU0, NORM, S, S0, A, exact_moments, make_diffusion, sample

from stitch_jax.diffusion.ddim import ddim_steps, ddim_timesteps, ddim_update
from stitch_jax.diffusion.guidance import GuidanceConfig, adaptive_factor, span_weights
from stitch_jax.diffusion.losses import denoise_mean
from stitch_jax.diffusion.sampler import SamplerConfig, sample_chunk, sample_chunk_from_noise
from stitch_jax.diffusion.schedule import cosine_schedule
from conftest import unit_gaussian_score

DDIM_ETA1 = lambda D: SamplerConfig(method="ddim", steps=D, eta=1.0)  # noqa: E731


def test_sub_sequence_is_trailing_and_evenly_spaced():
    np.testing.assert_array_equal(ddim_timesteps(32, 8), np.arange(3, 32, 4))
    np.testing.assert_array_equal(ddim_timesteps(8, 8), np.arange(8))
    np.testing.assert_array_equal(ddim_timesteps(32, 1), [31])
    np.testing.assert_array_equal(ddim_timesteps(10, 4), [1, 4, 6, 9])
    with pytest.raises(ValueError, match="n_sampler_steps must be <= n_steps = 8"):
        ddim_timesteps(8, 9)


def test_span_weights_sum_the_factors_of_the_replaced_steps():
    D = 32
    np.testing.assert_array_equal(span_weights(ddim_timesteps(D, 8), D, False), np.full(8, 4.0))
    np.testing.assert_array_equal(span_weights(ddim_timesteps(D, D), D, False), np.ones(D))
    every = np.asarray(adaptive_factor(jnp.arange(D), D))
    np.testing.assert_allclose(span_weights(ddim_timesteps(D, D), D, True), every, atol=1e-6)
    levels = ddim_timesteps(D, 5)  # uneven spans
    w = span_weights(levels, D, True)
    np.testing.assert_allclose(w[1], every[levels[0] + 1:levels[1] + 1].sum(), rtol=1e-6)
    np.testing.assert_allclose(w.sum(), every.sum(), rtol=1e-6)  # the same total guidance for every K
    with pytest.raises(ValueError, match="levels must ascend"):
        span_weights([0, 5], D, False)


class FixedOutput:
    """A 'network' whose output is its params."""

    def apply(self, params, x, t):
        return params


@pytest.mark.parametrize("predict_epsilon", [True, False])
def test_eta_one_step_of_one_training_step_is_the_ddpm_posterior(predict_epsilon):
    D = 32
    schedule = cosine_schedule(D)
    rng = np.random.default_rng(0)
    x_t = jnp.asarray(rng.normal(0, 1, (D, 3, 2)), jnp.float32)
    out = jnp.asarray(rng.normal(0, 1, (D, 3, 2)), jnp.float32)
    steps = ddim_steps(schedule, D, 1.0)
    np.testing.assert_array_equal(steps.t, np.arange(D - 1, -1, -1))
    # every step at once: window j is at level steps.t[j], each step's scalars broadcast over its window
    mean, sigma = ddim_update(x_t, out, jax.tree_util.tree_map(lambda a: a[:, None, None], steps), predict_epsilon)
    ddpm_mean, ddpm_std = denoise_mean(FixedOutput(), out, schedule, x_t, steps.t, predict_epsilon)
    np.testing.assert_allclose(mean, ddpm_mean, rtol=2e-5, atol=2e-5)
    np.testing.assert_allclose(sigma[:-1], ddpm_std[:-1], rtol=2e-5)
    assert float(sigma[-1, 0, 0]) == 0.0  # the last step (t = 0) returns x̂₀
    assert float(jnp.max(ddim_steps(schedule, 8, 0.0).sigma)) == 0.0


def test_eta_one_with_every_step_is_the_guided_ddpm_chain():
    n, D = 64, 16
    cond = jnp.asarray(np.random.default_rng(1).normal(0, 1, (n, S)), jnp.float32)
    key = jax.random.PRNGKey(2)
    scores = (unit_gaussian_score(3.0), unit_gaussian_score(-1.0))
    diff, guidance = make_diffusion(D=D), GuidanceConfig.d4rl(adaptive=True)
    ddpm = sample(diff, cond, key, *scores, guidance)
    ddim = sample(diff, cond, key, *scores, guidance, sampler=DDIM_ETA1(D))
    np.testing.assert_allclose(ddim, ddpm, atol=1e-4)
    unguided = sample(diff, cond, key, *scores, guidance.replace(action_scale=0.0))
    assert float(jnp.abs(ddpm - unguided).max()) > 0.5  # guidance matters: not a trivial match


def test_eta_zero_is_deterministic_given_the_initial_noise():
    n, D, K = 32, 16, 4
    diff = make_diffusion(D=D)
    cond = jnp.zeros((n, S))
    noise = jax.random.normal(jax.random.PRNGKey(3), (K + 1, n, 4, S + A))
    other = noise.at[1:].set(jax.random.normal(jax.random.PRNGKey(4), (K, n, 4, S + A)))
    run = jax.jit(sample_chunk_from_noise, static_argnums=(3, 4))
    scores = (unit_gaussian_score(2.0), unit_gaussian_score(0.0))

    def windows(eta, z):
        return run(diff, cond, z, *scores, GuidanceConfig.d4rl(), sampler=SamplerConfig("ddim", K, eta))

    np.testing.assert_array_equal(windows(0.0, noise), windows(0.0, other))
    assert not np.allclose(windows(0.5, noise), windows(0.5, other))  # eta is traced: the same program
    with pytest.raises(ValueError, match=r"noise must have shape \(5, 32, 4, 3\)"):
        sample_chunk_from_noise(diff, cond, noise[1:], None, None, GuidanceConfig.unguided(),
                                sampler=SamplerConfig("ddim", K))


def exact_ddim_moments(D, K, eta):
    """Mean and std (normalised) of the unconditioned entries after the K-step DDIM chain (module doc, (3))."""
    abar = np.asarray(cosine_schedule(D).alphas_cumprod, np.float64)
    levels = ddim_timesteps(D, K)[::-1]
    m, v = np.zeros(3), np.ones(3)
    mu0, s0 = MU0.astype(np.float64), S0.astype(np.float64)
    for j, t in enumerate(levels):
        at = abar[t]
        as_ = abar[levels[j + 1]] if j + 1 < K else 1.0
        var_t = at * s0**2 + 1 - at
        sigma2 = eta**2 * (1 - as_) / (1 - at) * (1 - at / as_)
        gain = (np.sqrt(as_ * at) * s0**2 + np.sqrt(1 - as_ - sigma2) * np.sqrt(1 - at)) / var_t
        m = np.sqrt(as_) * mu0 + gain * (m - np.sqrt(at) * mu0)
        v = gain**2 * v + sigma2
    return m, np.sqrt(v)


@pytest.mark.parametrize("eta", [0.0, 1.0])
def test_few_step_ddim_known_gaussian_moments(eta):
    n, D, K = 2000, 32, 4
    cond = jnp.asarray(np.random.default_rng(5).normal(0, 1, (n, S)), jnp.float32)
    key = jax.random.PRNGKey(6)
    sampler = SamplerConfig("ddim", K, eta)
    x_eps = sample(make_diffusion(D=D), cond, key, None, None, GuidanceConfig.unguided(), sampler=sampler)
    x_x0 = sample(make_diffusion(D=D, predict_epsilon=False), cond, key, None, None, GuidanceConfig.unguided(),
                  sampler=sampler)
    np.testing.assert_allclose(x_eps, x_x0, rtol=1e-4, atol=2e-4)  # x̂₀ = E[x0|x_t], ε̂ = E[ε|x_t] either way
    z = np.asarray(NORM.normalize(x_eps))[:, 1:].reshape(-1, 3)  # 6000 independent draws per column
    mean, std = exact_ddim_moments(D, K, eta)
    np.testing.assert_allclose(z.mean(0), mean, atol=0.025)  # ≈ 4 standard errors
    np.testing.assert_allclose(z.std(0), std, rtol=0.04)
    # the data mean is recovered at any K; coarse steps shrink the std (first order in 1/K), below the data std
    # in every column: by 27–43 % at K = 4 (η = 0 / 1); with η = 0 by 7–11 % at K = 16 and 4–6 % at K = 32
    np.testing.assert_allclose(mean, MU0, atol=1e-3)
    assert (std < S0).all()
    np.testing.assert_allclose(std, S0, rtol=0.45)
    if eta == 0.0:
        for steps, shortfall in ((16, 0.12), (32, 0.06)):
            more_mean, more_std = exact_ddim_moments(D, steps, eta)
            np.testing.assert_allclose(more_mean, MU0, atol=1e-3)
            assert (more_std < S0).all() and (more_std > std).all()
            np.testing.assert_allclose(more_std, S0, rtol=shortfall)
    else:  # every step with η = 1: test_sampler's DDPM recursion, derived from the posterior coefficients
        np.testing.assert_allclose(exact_ddim_moments(D, D, 1.0), exact_moments(D), rtol=1e-6)  # (float32 tables)


def test_one_step_applies_the_guidance_of_every_replaced_step_at_once():
    n, D = 64, 4
    cond = jnp.zeros((n, S))
    diff = make_diffusion(D=D)
    key = jax.random.PRNGKey(7)
    m_pi, m_beta = 4.0, -1.0
    scores = (unit_gaussian_score(m_pi), unit_gaussian_score(m_beta))
    one_step = SamplerConfig("ddim", 1)
    plain = sample(diff, cond, key, *scores, GuidanceConfig.d4rl(action_scale=0.0), sampler=one_step)
    guided = sample(diff, cond, key, *scores, GuidanceConfig.d4rl(), sampler=one_step)
    a = plain[..., S:]
    expected = a + D * 0.5 * (jnp.clip(m_pi - a, -1, 1) - jnp.clip(0.5 * (m_beta - a), -1, 1))
    np.testing.assert_allclose(guided[..., S:], expected, atol=2e-5)
    np.testing.assert_allclose(guided[..., :S], plain[..., :S], atol=2e-5)


def test_sampler_config_checks_and_round_trip():
    config = SamplerConfig(method="ddim", steps=8, eta=0.5)
    assert SamplerConfig.from_dict(config.to_dict()) == config
    assert config.to_dict() == {"method": "ddim", "steps": 8, "eta": 0.5, "clip_denoised": False,
                                "clip_actions": False, "matmul_dtype": "float32", "matmul_precision": "default"}
    clipping = SamplerConfig(clip_denoised=True, clip_actions=True)
    assert SamplerConfig.from_dict(clipping.to_dict()) == clipping
    with pytest.raises(TypeError, match="clip_actions must be a bool"):
        SamplerConfig(clip_actions=1)
    assert len(jax.tree_util.tree_leaves(config)) == 1  # eta traced, method and steps static
    assert SamplerConfig().n_steps(32) == 32 and config.n_steps(32) == 8
    for bad, message in [(dict(method="dpm"), "method must be one of"), (dict(method="ddim", steps=0), "steps"),
                         (dict(steps=8), "'ddpm' runs all D steps"), (dict(method="ddim", eta=1.5), r"\[0, 1\]"),
                         (dict(eta=0.5), "eta is a DDIM setting"), (dict(method="ddim", steps=2.0), "steps")]:
        with pytest.raises(ValueError, match=message):
            SamplerConfig(**bad)
    with pytest.raises(ValueError, match="unknown SamplerConfig fields"):
        SamplerConfig.from_dict({"method": "ddim", "sampler_steps": 8})
    with pytest.raises(ValueError, match="exceeds the denoiser's n_diffusion_steps = 4"):
        sample_chunk(make_diffusion(D=4), jnp.zeros((2, S)), jax.random.PRNGKey(0), None, None,
                     GuidanceConfig.unguided(), sampler=SamplerConfig("ddim", 5))

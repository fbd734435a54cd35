"""Reconstruction guidance: its push is the denoiser's vector-Jacobian product of the guide, row-normalised."""

import dataclasses
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_sampler import NORM, S, make_diffusion, sample

from stitch_jax.diffusion.guidance import GuidanceConfig
from stitch_jax.diffusion.losses import denoise_mean
from stitch_jax.diffusion.reconstruction import reconstruction_step
from stitch_jax.diffusion.sampler import SamplerConfig, sample_chunk
from stitch_jax.diffusion.schedule import cosine_schedule
from conftest import unit_gaussian_score

W = np.eye(3, dtype=np.float32)
W[0, 2], W[1, 2] = 0.5, -0.25  # x̂₀'s action reads x_t's states: the states must move with the guide


@dataclasses.dataclass(frozen=True)
class LinearDenoiser:
    """x̂₀ = x_t W (x0-prediction mode)."""

    def apply(self, params, x, t):
        return x @ params


def test_push_follows_the_denoisers_coupling_of_states_to_actions():
    D = 4
    diffusion = types.SimpleNamespace(
        obs_dim=S, normalizer=NORM, schedule=cosine_schedule(D), model=LinearDenoiser(), params=jnp.asarray(W),
        config=types.SimpleNamespace(predict_epsilon=False))
    x = jnp.asarray(np.random.default_rng(0).normal(0, 1, (5, 4, 3)), jnp.float32)
    cond = jnp.ones((5, S))
    guidance = GuidanceConfig.pendulum(reconstruction_scale=0.2)  # 1-D action: the guide is +0.1 (target mean 100)
    mu, sigma, push = reconstruction_step(diffusion, x, 2, cond, unit_gaussian_score(100.0), None, guidance)
    expected_mu, expected_sigma = denoise_mean(LinearDenoiser(), jnp.asarray(W), diffusion.schedule, x,
                                               jnp.full((5,), 2), False)
    np.testing.assert_allclose(mu, expected_mu, rtol=1e-6)
    np.testing.assert_allclose(sigma, expected_sigma.reshape(-1)[0], rtol=1e-6)
    direction = W[:, 2] / np.linalg.norm(W[:, 2])  # J^T v = v_a W[:, action] for every row
    np.testing.assert_allclose(push[:, 1:], np.broadcast_to(0.2 * direction, (5, 3, 3)), rtol=1e-5)
    np.testing.assert_allclose(push[:, 0], np.broadcast_to([0.0, 0.0, 0.2], (5, 3)), rtol=1e-5)  # s_0 is fixed


def test_sampler_adds_the_push_and_default_is_off():
    n = 64
    diffusion = make_diffusion(D=1)  # one step at t = 0: x_0 = guided μ + push, no noise
    cond = jnp.zeros((n, S))
    key = jax.random.PRNGKey(7)
    target = unit_gaussian_score(100.0)
    plain = sample(diffusion, cond, key, target, None, GuidanceConfig.pendulum())
    pushed = sample(diffusion, cond, key, target, None, GuidanceConfig.pendulum(reconstruction_scale=0.5))
    # the analytic denoiser has independent entries: diagonal Jacobian, so the push is +0.5 on the action alone
    # (up to the 1e-6 of the row normalisation against ‖g‖ ≈ 0.008 at D = 1, where √ᾱ₀ is small)
    np.testing.assert_allclose(pushed[..., S:] - plain[..., S:], 0.5 * float(NORM.std[S]), rtol=2e-4)
    np.testing.assert_allclose(pushed[..., :S], plain[..., :S], atol=1e-5)
    assert GuidanceConfig().reconstruction_scale == 0.0
    with pytest.raises(ValueError, match="reconstruction_scale"):
        GuidanceConfig(reconstruction_scale=-0.1)
    with pytest.raises(ValueError, match="needs the DDPM sampler"):
        sample_chunk(diffusion, cond, key, target, None, GuidanceConfig.pendulum(reconstruction_scale=0.5),
                     sampler=SamplerConfig(method="ddim", steps=1))
    box = np.stack([np.full(S + 1, -1.0), np.full(S + 1, 1.0)])
    for clip in (SamplerConfig(clip_denoised=True), SamplerConfig(clip_actions=True)):
        with pytest.raises(ValueError, match="clipping .* not implemented with reconstruction guidance"):
            sample_chunk(diffusion, cond, key, target, None, GuidanceConfig.pendulum(reconstruction_scale=0.5),
                         sampler=clip, x0_bounds=box)

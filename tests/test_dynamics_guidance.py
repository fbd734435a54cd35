"""Dynamics guidance: known answers for the state correction, in the sampler and in StitchOPE.

The sampler tests use the analytic Gaussian denoiser of test_sampler and a linear dynamics model, so the final
window follows from the recorded last step: with no noise at t = 0, its states 1 .. T−1 are
(1 − λ) (the step's guided mean) + λ f(the row before). The estimator test uses a dynamics ensemble whose
observation box is one point c, so every generated state after the initial one is exactly c and the value is
known in closed form.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_sampler import NORM, S, make_diffusion

from stitch_jax.data.normalize import Normalizer
from stitch_jax.diffusion.dynamics_guidance import follow_dynamics
from stitch_jax.diffusion.guidance import GuidanceConfig
from stitch_jax.diffusion.sampler import SamplerConfig, sample_chunk
from stitch_jax.estimators.model_based import DeltaEnsemble, _GaussianMLP
from stitch_jax.estimators.stitch import StitchOPE
from stitch_jax.policies.gaussian import GaussianPolicy
from stitch_jax.reward import TrueReward
from conftest import unit_gaussian_score

GAIN = np.array([0.9, -0.5], np.float32)


def linear_dynamics(obs, act):
    """s' = GAIN ⊙ s + [a, −2a]."""
    return obs * GAIN + jnp.concatenate([act, -2.0 * act], axis=-1)


def test_follow_dynamics_moves_states_after_row_0_toward_the_model():
    m = np.random.default_rng(0).normal(size=(3, 5, S + 1)).astype(np.float32)
    out = np.asarray(follow_dynamics(jnp.asarray(m), linear_dynamics, S, 0.25))
    s, a = m[..., :S], m[..., S:]
    predicted = s[:, :-1] * GAIN + np.concatenate([a[:, :-1], -2 * a[:, :-1]], -1)
    np.testing.assert_allclose(out[:, 1:, :S], 0.75 * s[:, 1:] + 0.25 * predicted, rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(out[:, 0], m[:, 0])
    np.testing.assert_array_equal(out[..., S:], a)
    with pytest.raises(ValueError, match="must return next states of shape"):
        follow_dynamics(jnp.asarray(m), lambda o, u: o[..., :1], S, 0.5)


@pytest.mark.parametrize("scale, guidance", [
    (1.0, GuidanceConfig.unguided()),
    (0.5, GuidanceConfig.pendulum(action_scale=0.25)),
], ids=["unguided_full", "guided_half"])
def test_the_last_step_puts_the_window_s_states_on_the_model(scale, guidance):
    n = 256
    guidance = dataclasses.replace(guidance, dynamics_scale=scale)
    diff = make_diffusion(T=4, D=8)
    cond = jnp.asarray(np.random.default_rng(1).normal(0, 1, (n, S)), jnp.float32)
    key, score = jax.random.PRNGKey(4), unit_gaussian_score(2.0)
    run = jax.jit(sample_chunk, static_argnums=(3, 4), static_argnames=("record", "dynamics"))
    window, steps = run(diff, cond, key, score, None, guidance, dynamics=linear_dynamics,
                        record=lambda step: step)
    window = np.asarray(window)
    mean = np.asarray(NORM.unnormalize(steps.mean[-1]))  # the denoiser's mean at t = 0
    if guidance.enabled:  # the guide moved each action by ±0.25 toward 2.0, the states are the denoiser's
        np.testing.assert_allclose(np.abs(window[..., S:] - mean[..., S:]), 0.25, atol=1e-3)  # g / (|g| + 1e-6)
    else:
        np.testing.assert_allclose(window[..., S:], mean[..., S:], rtol=1e-5, atol=1e-5)
    before = mean[..., :S].copy()
    before[:, 0] = cond
    act = window[..., S:]
    predicted = before[:, :-1] * GAIN + np.concatenate([act[:, :-1], -2 * act[:, :-1]], -1)
    np.testing.assert_allclose(window[:, 1:, :S], (1 - scale) * before[:, 1:] + scale * predicted,
                               rtol=1e-4, atol=1e-4)
    np.testing.assert_array_equal(window[:, 0, :S], cond)
    plain = np.asarray(run(diff, cond, key, score, None, dataclasses.replace(guidance, dynamics_scale=0.0)))
    assert np.abs(plain[:, 1:, :S] - window[:, 1:, :S]).mean() > 0.1


def test_clip_actions_bounds_the_guided_actions_the_dynamics_model_sees():
    """`clip_actions`: the guide pulls every action toward 2.0 (±0.25 a step) while the box's action column is
    [−0.5, 0.5] and the data's raw actions are N(2.6, 2.7²), so the guided means leave the box on both sides. With
    the switch every generated action is the last step's guided mean clipped to [−0.5, 0.5] (many sit on a bound),
    and at λ = 1 the states are f(row before, clipped action). The box's state columns, far narrower than the data,
    are not applied (no clip_denoised). Without the switch most actions lie outside [−0.5, 0.5]."""
    n = 256
    guidance = GuidanceConfig.pendulum(action_scale=0.25, dynamics_scale=1.0)
    diff = make_diffusion(T=4, D=8)
    cond = jnp.asarray(np.random.default_rng(1).normal(0, 1, (n, S)), jnp.float32)
    key, score = jax.random.PRNGKey(4), unit_gaussian_score(2.0)
    box = np.array([[-0.01, -0.01, -0.5], [0.01, 0.01, 0.5]], np.float32)
    run = jax.jit(sample_chunk, static_argnums=(3, 4), static_argnames=("record", "dynamics", "sampler"))
    window, steps = run(diff, cond, key, score, None, guidance, dynamics=linear_dynamics, record=lambda step: step,
                        sampler=SamplerConfig(clip_actions=True), x0_bounds=box)
    window = np.asarray(window)
    act = window[..., S:]
    guided = np.asarray(NORM.unnormalize(steps.mean[-1]))[..., S:]  # the denoiser's mean at t = 0, raw
    guided = guided + 0.25 * np.sign(2.0 - guided)  # unit rows of the score 2.0 − a (one action column)
    np.testing.assert_allclose(act, np.clip(guided, -0.5, 0.5), atol=1e-3)
    assert np.mean(np.isclose(np.abs(act), 0.5)) > 0.3
    before = np.array(NORM.unnormalize(steps.mean[-1]))[..., :S]
    predicted = before[:, :-1] * GAIN + np.concatenate([act[:, :-1], -2 * act[:, :-1]], -1)
    predicted[:, 0] = np.asarray(cond) * GAIN + np.concatenate([act[:, 0], -2 * act[:, 0]], -1)
    np.testing.assert_allclose(window[:, 1:, :S], predicted, rtol=1e-4, atol=1e-4)
    assert np.mean(np.abs(window[:, 1:, :S]) > 0.01) > 0.9
    free = np.asarray(run(diff, cond, key, score, None, guidance, dynamics=linear_dynamics))
    assert np.mean(np.abs(free[..., S:]) > 0.5) > 0.6


def test_dynamics_guidance_needs_its_model_and_its_scale():
    diff, cond, key = make_diffusion(T=4, D=8), jnp.zeros((2, S)), jax.random.PRNGKey(0)
    on = GuidanceConfig(dynamics_scale=0.5, use_neg_grad=False)
    with pytest.raises(ValueError, match=r"dynamics_scale = 0.5\) needs dynamics"):
        sample_chunk(diff, cond, key, unit_gaussian_score(0.0), None, on)
    with pytest.raises(ValueError, match="dynamics_scale is 0: it would be ignored"):
        sample_chunk(diff, cond, key, unit_gaussian_score(0.0), None, GuidanceConfig(use_neg_grad=False),
                     dynamics=linear_dynamics)
    for bad in (-0.1, 1.5, True, float("nan")):
        with pytest.raises(ValueError, match="dynamics_scale must be a number in"):
            GuidanceConfig(dynamics_scale=bad)
    assert GuidanceConfig().dynamics_scale == 0.0


def point_ensemble(obs_dim, act_dim, point, *, low=None, high=None, delta=0.0):
    """A DeltaEnsemble whose networks output 0 (mean Δ = `delta`), with observation box [low, high] (default: the
    single point `point`)."""
    mlp = _GaussianMLP((4,), obs_dim)
    params = jax.vmap(lambda k: mlp.init(k, jnp.zeros((1, obs_dim + act_dim))))(jax.random.split(
        jax.random.PRNGKey(0), 2))
    params = jax.tree_util.tree_map_with_path(
        lambda path, x: jnp.zeros_like(x) if "Dense_1" in jax.tree_util.keystr(path) else x, params)
    point = None if point is None else jnp.asarray(point, jnp.float32)
    width = obs_dim + act_dim
    return DeltaEnsemble(params=params, normalizer=Normalizer(jnp.zeros(width), jnp.ones(width)),
                         delta_mean=jnp.full((obs_dim,), delta, jnp.float32), delta_std=jnp.ones(obs_dim),
                         obs_low=point if low is None else jnp.asarray(low, jnp.float32),
                         obs_high=point if high is None else jnp.asarray(high, jnp.float32), hidden=(4,))


def test_mean_next_is_the_members_mean_step_clipped_to_the_box():
    ens = point_ensemble(2, 1, None, low=[-1.0, -1.0], high=[1.0, 0.5], delta=0.25)
    obs = jnp.array([[0.0, 0.0], [0.9, 0.4], [-3.0, 0.1]])
    np.testing.assert_allclose(ens.mean_next(obs, jnp.ones((3, 1))),
                               [[0.25, 0.25], [1.0, 0.5], [-1.0, 0.35]], rtol=1e-6)


@pytest.mark.parametrize("point, expected", [
    ([0.5, 2.0], 0.7 + sum(0.9**t * 2.0 for t in range(1, 9))),  # healthy: every later state is c
    ([4.0, 2.0], 0.7),  # s_1 = c is unhealthy: only the first transition counts
], ids=["healthy", "terminates"])
def test_stitch_ope_values_with_a_point_dynamics_model(point, expected):
    """λ = 1 with a model whose box is the point c: every generated state after s_0 is c, so with reward s[1] and
    termination s[0] > 3 the value is s_0[1] + Σ_{t≥1} 0.9ᵗ c[1] (or s_0[1] alone when c is unhealthy), exactly."""
    policy = GaussianPolicy(S, 1, hidden=(4,))
    guidance = dataclasses.replace(GuidanceConfig.unguided(), dynamics_scale=1.0)
    est = StitchOPE(make_diffusion(T=4, D=8), TrueReward(lambda o, a: o[..., 1]), policy, guidance=guidance,
                    T_gen=9, n_samples=8, gamma=0.9, init_states=np.array([[0.0, 0.7]], np.float32),
                    is_terminal=lambda o: o[..., 0] > 3.0, dynamics=point_ensemble(S, 1, point))
    values = est.estimate(policy.init_stack(jax.random.PRNGKey(0), 2), jax.random.PRNGKey(1))
    np.testing.assert_allclose(values, expected, rtol=1e-5)
    with pytest.raises(ValueError, match="needs dynamics=<DeltaEnsemble>"):
        StitchOPE(est.diffusion, est.reward, policy, guidance=guidance, T_gen=9, init_states=est.init_states)
    with pytest.raises(TypeError, match="dynamics must be a DeltaEnsemble"):
        StitchOPE(est.diffusion, est.reward, policy, guidance=guidance, T_gen=9, init_states=est.init_states,
                  dynamics=linear_dynamics)
    off = StitchOPE(est.diffusion, est.reward, policy, guidance=GuidanceConfig.unguided(), T_gen=9,
                    init_states=est.init_states)
    off.guidance = guidance
    with pytest.raises(ValueError, match="needs the estimator built with dynamics"):
        off.estimate(policy.init_stack(jax.random.PRNGKey(0), 2), jax.random.PRNGKey(1))

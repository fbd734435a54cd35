"""experiments/diagnosis/diagnose.py: its traced sampler reproduces `stitch`, and its per-step records have known values
(on the analytic Gaussian denoiser of test_sampler)."""

import math
import types

import jax
import jax.numpy as jnp
import numpy as np
from test_sampler import NORM, S, exact_moments, make_diffusion

from stitch_jax.diffusion.guidance import GuidanceConfig
from stitch_jax.diffusion.stitching import stitch
from conftest import unit_gaussian_score
from experiment_scripts import load_script

diagnose = load_script("diagnosis/diagnose.py")

T, D, T_GEN, N = 4, 8, 11, 128
THRESHOLD = 3.2  # raw state[0] ~ N(2, 1.33²) for unconditioned rows: some rollouts end, most chunks run on


def terminate_high(obs):
    return obs[..., 0] > THRESHOLD


def _run(guidance, score):
    diff = make_diffusion(T=T, D=D)
    init = jnp.asarray(np.random.default_rng(0).normal(0, 1, (N, S)), jnp.float32)
    key = jax.random.PRNGKey(1)
    traced = jax.jit(diagnose.trace_stitch, static_argnums=(3, 4, 5, 6, 7))(diff, init, key, T_GEN, score, None,
                                                                           guidance, terminate_high)
    plain = jax.jit(stitch, static_argnums=(3, 4, 5, 7))(diff, init, key, T_GEN, score, None, guidance,
                                                          terminate_high)
    return traced, plain


def test_traced_stitch_reproduces_stitch_and_records_known_step_sizes():
    score = unit_gaussian_score(3.0)
    guidance = GuidanceConfig.pendulum(action_scale=0.25)  # unit rows, 1-D action: every guide is ±0.25
    (ro, stats, weights, position, onset), plain = _run(guidance, score)
    np.testing.assert_allclose(ro.states, plain.states, atol=1e-5)
    np.testing.assert_allclose(ro.actions, plain.actions, atol=1e-5)
    np.testing.assert_array_equal(ro.alive, plain.alive)
    steps = diagnose.step_summary({k: np.asarray(v)[None] for k, v in stats.items()}, np.asarray(weights)[None])
    np.testing.assert_allclose(steps["guidance"][0], 0.25, rtol=1e-4)
    assert steps["noise"][0][-1] == 0.0 and (steps["noise"][0][:-1] > 0).all()  # no noise at t = 0
    assert (steps["denoiser"][0] > 0).all() and steps["zero_score"][0].max() == 0.0
    assert np.asarray(weights)[0] == N and np.all(np.diff(np.asarray(weights)) <= 0)  # alive samples per chunk

    # the terminating row's chunk position follows from the rollout length L: stored row r = L mod (T−1) of
    # chunk L // (T−1), generated at position r, or at T−1 of the previous chunk when r = 0 (0: initial state)
    L = diagnose.lengths(np.asarray(ro.alive))
    ended = L < T_GEN
    assert 0 < ended.sum() < N
    r, c = L % (T - 1), L // (T - 1)
    expected = np.where(r > 0, r, np.where(c > 0, T - 1, 0))
    np.testing.assert_array_equal(np.asarray(position)[ended], expected[ended])
    assert (np.asarray(position)[~ended] == -1).all()
    onset = np.asarray(onset)
    assert ((onset[ended] >= 0) & (onset[ended] < D)).all() and (onset[~ended] == -1).all()


def test_unguided_trace_records_no_guidance_and_the_clip_fraction():
    score = unit_gaussian_score(0.0)
    (ro, stats, weights, _, _), plain = _run(GuidanceConfig.unguided(), score)
    np.testing.assert_allclose(ro.actions, plain.actions, atol=1e-5)
    steps = diagnose.step_summary({k: np.asarray(v)[None] for k, v in stats.items()}, np.asarray(weights)[None])
    assert steps["guidance"][0].max() == 0.0
    # at t = 0 the recorded posterior mean is the output: independent entries with the chain's exact moments, so
    # the fraction of actions past ±1 is known (raw action mean ≈ 2.6, std ≈ 2.7: about 0.81)
    mean, std = exact_moments(D)
    raw_mean = float(NORM.mean[S] + NORM.std[S] * mean[S])
    raw_std = float(NORM.std[S] * std[S])
    expected = 1.0 - (_normal_cdf((1.0 - raw_mean) / raw_std) - _normal_cdf((-1.0 - raw_mean) / raw_std))
    assert abs(steps["beyond_clip"][0][-1] - expected) < 0.03
    assert steps["zero_score"][0].max() == 0.0 and np.isfinite(steps["score_beyond"][0]).all()


def _normal_cdf(x):
    return 0.5 * (1.0 + math.erf(x / math.sqrt(2.0)))


def test_traced_stitch_reproduces_reconstruction_guidance():
    guidance = GuidanceConfig.pendulum(action_scale=0.25, reconstruction_scale=0.3)
    (ro, stats, weights, _, _), plain = _run(guidance, unit_gaussian_score(3.0))
    np.testing.assert_allclose(ro.states, plain.states, atol=1e-5)
    np.testing.assert_allclose(ro.actions, plain.actions, atol=1e-5)
    steps = diagnose.step_summary({k: np.asarray(v)[None] for k, v in stats.items()}, np.asarray(weights)[None])
    # diagonal Jacobian (independent entries): the push moves the actions by 0.3 normalised units, not the states
    np.testing.assert_allclose(steps["reconstruction_actions"][0], 0.3 * float(NORM.std[S]), rtol=1e-3)
    np.testing.assert_allclose(steps["reconstruction_states"][0], 0.0, atol=1e-6)


def test_transition_error_is_zero_on_real_pendulum_steps_and_none_without_a_state_map():
    from stitch_jax.envs import make_task

    task = make_task("pendulum")
    start = jax.vmap(task.reset)(jax.random.split(jax.random.PRNGKey(0), 16))
    actions = np.asarray(jax.random.uniform(jax.random.PRNGKey(1), (16, 1), minval=-1.0, maxval=1.0))
    after = jax.vmap(task.step)(start, jnp.asarray(actions))
    states = np.stack([np.asarray(start.obs), np.asarray(after.obs)], axis=1)[None]  # [1, 16, 2, 3]
    acts = np.stack([actions, np.zeros_like(actions)], axis=1)[None]
    alive = np.ones((1, 16, 2), bool)
    err = diagnose.transition_error(task, states, acts, alive, np.ones(3))
    assert err.shape == (1,) and err[0] < 1e-5
    shifted = states.copy()
    shifted[..., 1, 2] += 0.5  # every next angular velocity off by 0.5: 0.5 / 3 per state dim
    np.testing.assert_allclose(diagnose.transition_error(task, shifted, acts, alive, np.ones(3)), 0.5 / 3,
                               rtol=1e-4)
    assert diagnose.transition_error(types.SimpleNamespace(name="hopper"), states, acts, alive, 1.0) is None


def test_traced_stitch_reproduces_the_clipped_sampler():
    """x0_bounds with SamplerConfig.clip_denoised clips x̂₀ as stitch does: the traced rollouts equal stitch's with
    the clip, and a tight box changes them (they differ from the unclipped ones)."""
    from stitch_jax.diffusion.sampler import SamplerConfig

    diff = make_diffusion(T=T, D=D)
    init = jnp.asarray(np.random.default_rng(0).normal(0, 1, (N, S)), jnp.float32)
    key, score = jax.random.PRNGKey(1), unit_gaussian_score(3.0)
    guidance = GuidanceConfig.pendulum(action_scale=0.25)
    bounds = jnp.asarray([[-1.0, -2.0, -1.0], [3.0, 0.0, 2.5]])
    traced = jax.jit(diagnose.trace_stitch, static_argnums=(3, 4, 5, 6, 7))(
        diff, init, key, T_GEN, score, None, guidance, terminate_high,
        sampler=SamplerConfig(clip_denoised=True), x0_bounds=bounds)[0]
    clipped = stitch(diff, init, key, T_GEN, score, None, guidance, terminate_high,
                     sampler=SamplerConfig(clip_denoised=True), x0_bounds=bounds)
    np.testing.assert_allclose(traced.states, clipped.states, atol=1e-5)
    np.testing.assert_allclose(traced.actions, clipped.actions, atol=1e-5)
    unclipped = stitch(diff, init, key, T_GEN, score, None, guidance, terminate_high)
    assert not np.allclose(traced.actions, unclipped.actions, atol=1e-3)

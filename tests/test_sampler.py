"""Guided chunk sampler and stitching, with an analytic denoiser (no trained network).

The data distribution is Gaussian with independent entries, x0[t, c] ~ N(mu0[c], s0[c]²) in normalised units, so
the optimal denoiser is closed form: E[ε | x_t] = b (x_t − a mu0) / (a² s0² + b²) with a = √ᾱ_t, b = √(1−ᾱ_t).
The DDPM reverse chain is then linear-Gaussian and its exact output mean / variance follow a scalar recursion.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

from stitch_jax.data.normalize import Normalizer
from stitch_jax.diffusion.guidance import GuidanceConfig
from stitch_jax.diffusion.ddim import ddim_timesteps
from stitch_jax.diffusion.sampler import SamplerConfig, sample_chunk
from stitch_jax.diffusion.schedule import cosine_schedule
from stitch_jax.diffusion.stitching import Rollouts, discounted_returns, num_chunks, stitch
from conftest import unit_gaussian_score

S, A = 2, 1
MU0 = np.array([0.5, -0.3, 0.2], np.float32)  # normalised data mean per column
S0 = np.array([0.7, 0.4, 0.9], np.float32)  # normalised data std per column
NORM = Normalizer(mean=jnp.array([1.0, -1.0, 2.0]), std=jnp.array([2.0, 0.5, 3.0]))


@dataclasses.dataclass(frozen=True)
class _Config:
    horizon: int
    n_diffusion_steps: int
    predict_epsilon: bool


@dataclasses.dataclass(frozen=True)
class GaussianDenoiser:
    """`apply(params, x [B,T,C], t [B]) -> ε̂ or x̂₀` of the Gaussian data distribution (params: abar, mu0, s0)."""

    predict_epsilon: bool

    def apply(self, params, x, t):
        abar = params["abar"][t][:, None, None]
        a, b = jnp.sqrt(abar), jnp.sqrt(1.0 - abar)
        var = a**2 * params["s0"] ** 2 + b**2
        r = x - a * params["mu0"]
        return b * r / var if self.predict_epsilon else params["mu0"] + a * params["s0"] ** 2 * r / var


@struct.dataclass
class AnalyticDiffusion:
    """Stands in for a TrainedDiffusion: the same fields, with the analytic denoiser as `model`."""

    params: dict
    schedule: object
    normalizer: Normalizer
    config: _Config = struct.field(pytree_node=False)
    obs_dim: int = struct.field(pytree_node=False)
    act_dim: int = struct.field(pytree_node=False)

    @property
    def model(self):
        return GaussianDenoiser(self.config.predict_epsilon)


def make_diffusion(T=4, D=32, predict_epsilon=True):
    schedule = cosine_schedule(D)
    params = dict(abar=schedule.alphas_cumprod, mu0=jnp.asarray(MU0), s0=jnp.asarray(S0))
    return AnalyticDiffusion(params=params, schedule=schedule, normalizer=NORM,
                             config=_Config(T, D, predict_epsilon), obs_dim=S, act_dim=A)


def exact_moments(D):
    """Mean and std (normalised) of the unconditioned entries after the D-step reverse chain, per column."""
    sch = {k: np.asarray(v, np.float64) for k, v in vars(cosine_schedule(D)).items()}
    m, v = np.zeros(3), np.ones(3)
    mu0, s0 = MU0.astype(np.float64), S0.astype(np.float64)
    for t in range(D - 1, -1, -1):
        a = np.sqrt(sch["alphas_cumprod"][t])
        var = a**2 * s0**2 + 1 - a**2
        c1, c2 = sch["posterior_mean_coef1"][t], sch["posterior_mean_coef2"][t]
        gain = c1 * a * s0**2 / var + c2
        m = gain * m + c1 * mu0 * (1 - a**2 * s0**2 / var)
        v = gain**2 * v + (np.exp(sch["posterior_log_variance_clipped"][t]) if t > 0 else 0.0)
    return m, np.sqrt(v)


sample = jax.jit(sample_chunk, static_argnums=(3, 4))


def test_unguided_reproduces_exact_gaussian_moments_in_both_prediction_modes():
    n, D = 2000, 32
    cond = jnp.asarray(np.random.default_rng(0).normal(0, 1, (n, S)), jnp.float32)
    key = jax.random.PRNGKey(0)
    x_eps = sample(make_diffusion(D=D), cond, key, None, None, GuidanceConfig.unguided())
    x_x0 = sample(make_diffusion(D=D, predict_epsilon=False), cond, key, None, None, GuidanceConfig.unguided())
    np.testing.assert_allclose(x_eps, x_x0, atol=2e-4)  # x̂₀ = E[x0|x_t] either way
    z = np.asarray(NORM.normalize(x_eps))[:, 1:].reshape(-1, 3)  # rows 1.. are unconditioned
    mean, std = exact_moments(D)
    np.testing.assert_allclose(z.mean(0), mean, atol=0.03)
    np.testing.assert_allclose(z.std(0), std, rtol=0.03)
    np.testing.assert_allclose(mean, MU0, atol=1e-3)  # the exact chain has the data mean ...
    np.testing.assert_allclose(std, S0, rtol=0.15)  # ... and nearly its std (DDPM posterior variance, D=32)
    a0 = np.asarray(NORM.normalize(x_eps))[:, 0, S:]  # row 0's action is free
    np.testing.assert_allclose(a0.mean(), mean[S], atol=0.06)


def test_shapes_inpainting_exact_and_determinism():
    n = 2000  # the shapes of the test above: no new compile
    cond = jnp.asarray(np.random.default_rng(1).normal(3, 2, (n, S)), jnp.float32)
    diff = make_diffusion()
    key = jax.random.PRNGKey(3)
    x = sample(diff, cond, key, None, None, GuidanceConfig.unguided())
    assert x.shape == (n, 4, S + A) and x.dtype == jnp.float32
    np.testing.assert_array_equal(x[:, 0, :S], cond)
    np.testing.assert_array_equal(x, sample(diff, cond, key, None, None, GuidanceConfig.unguided()))
    assert not np.allclose(x[:, 1:], sample(diff, cond, jax.random.PRNGKey(4), None, None,
                                             GuidanceConfig.unguided())[:, 1:])


def test_guidance_shifts_actions_towards_target_and_away_from_behavior():
    n = 256
    cond = jnp.zeros((n, S))
    diff = make_diffusion(D=16)
    key = jax.random.PRNGKey(5)
    data_mean = float(NORM.unnormalize(jnp.asarray(MU0))[S])  # raw action mean of the data (= behavior)
    target, behavior = unit_gaussian_score(data_mean + 3.0), unit_gaussian_score(data_mean)

    def mean_action(**numbers):  # only traced numbers change: one compiled program
        return float(sample(diff, cond, key, target, behavior, GuidanceConfig.d4rl(**numbers))[..., S:].mean())

    plain = mean_action(action_scale=0.0)
    towards = mean_action(ratio=0.0)  # clamp branch with ratio 0: target guidance only
    both = mean_action()
    assert abs(plain - data_mean) < 0.4  # 4.5 standard errors
    assert towards > plain + 0.5
    assert both > towards + 0.1


def test_guide_is_added_at_the_last_step_without_noise():
    n = 64
    cond = jnp.zeros((n, S))
    diff = make_diffusion(D=1)
    key = jax.random.PRNGKey(6)
    m_pi, m_beta = 4.0, -1.0
    scores = (unit_gaussian_score(m_pi), unit_gaussian_score(m_beta))
    plain = sample(diff, cond, key, *scores, GuidanceConfig.d4rl(action_scale=0.0))
    guided = sample(diff, cond, key, *scores, GuidanceConfig.d4rl())
    a = plain[..., S:]
    expected = a + 0.5 * (jnp.clip(m_pi - a, -1, 1) - jnp.clip(0.5 * (m_beta - a), -1, 1))
    np.testing.assert_allclose(guided[..., S:], expected, atol=2e-5)
    np.testing.assert_allclose(guided[..., :S], plain[..., :S], atol=2e-5)


def test_wrong_conditioning_size_is_a_value_error():
    with pytest.raises(ValueError, match=r"cond_states must have shape \[n, 2\]"):
        sample_chunk(make_diffusion(), jnp.zeros((4, 3)), jax.random.PRNGKey(0), None, None,
                     GuidanceConfig.unguided())
    with pytest.raises(ValueError, match="init_states"):
        stitch(make_diffusion(), jnp.zeros((4,)), jax.random.PRNGKey(0), 5, None, None, GuidanceConfig.unguided())
    with pytest.raises(ValueError, match="target_score"):
        sample_chunk(make_diffusion(), jnp.zeros((4, 2)), jax.random.PRNGKey(0), None, None, GuidanceConfig.d4rl())


THRESHOLD = 3.7  # raw state[0] ~ N(2, 1.33²): each row terminates with probability ≈ 0.1
T_STITCH, T_GEN, N_STITCH = 4, 11, 256  # 4 chunks of 3 new rows, the last one partly used


def terminate_high(obs):
    return obs[..., 0] > THRESHOLD


@pytest.fixture(scope="module")
def stitched():
    diff = make_diffusion(T=T_STITCH, D=8)
    init = jnp.asarray(np.random.default_rng(2).normal(0, 1, (N_STITCH, S)), jnp.float32)
    key = jax.random.PRNGKey(8)
    run = jax.jit(stitch, static_argnums=(3, 4, 5, 7))
    ro = run(diff, init, key, T_GEN, None, None, GuidanceConfig.unguided(), terminate_high)
    return diff, init, key, ro


def test_stitch_matches_chunk_by_chunk_sampling_and_shapes(stitched):
    diff, init, key, ro = stitched
    T = T_STITCH
    assert isinstance(ro, Rollouts) and num_chunks(T_GEN, T) == 4 and num_chunks(12, T) == 4 and num_chunks(13, T) == 5
    assert ro.states.shape == (N_STITCH, T_GEN, S) and ro.actions.shape == (N_STITCH, T_GEN, A)
    assert ro.alive.shape == (N_STITCH, T_GEN) and ro.alive.dtype == jnp.bool_
    cond, alive, rows = init, jnp.ones(N_STITCH, bool), []
    for chunk_key in jax.random.split(key, 4):  # the documented loop, one chunk at a time
        w = sample(diff, cond, chunk_key, None, None, GuidanceConfig.unguided())
        rows.append(w[:, :T - 1])
        alive = alive & ~terminate_high(w[:, :T - 1, :S]).any(axis=1)
        cond = jnp.where(alive[:, None], w[:, T - 1, :S], init)  # next chunk starts at row T-1's state
    rows = jnp.concatenate(rows, axis=1)[:, :T_GEN]
    np.testing.assert_allclose(ro.states, rows[..., :S], atol=1e-5)
    np.testing.assert_allclose(ro.actions, rows[..., S:], atol=1e-5)
    np.testing.assert_array_equal(ro.states[:, 0], init)


def test_alive_mask_semantics_with_a_synthetic_termination(stitched):
    _, init, _, ro = stitched
    T = T_STITCH
    healthy = np.asarray(ro.states[..., 0] <= THRESHOLD)
    np.testing.assert_array_equal(ro.alive, np.cumprod(healthy, axis=1).astype(bool))
    alive = np.asarray(ro.alive)
    assert alive[:, -1].any() and (~alive[:, -1]).any() and alive[:, 0].all()
    # the first unhealthy row is stored: its state is above the threshold
    first_dead = np.argmin(alive, axis=1)
    died = ~alive[:, -1]
    assert (np.asarray(ro.states)[died, first_dead[died], 0] > THRESHOLD).all()
    # a rollout dead by the end of a chunk restarts the next chunk from its initial state
    for k in range(1, num_chunks(T_GEN, T)):
        dead_before = ~alive[:, k * (T - 1) - 1]
        assert dead_before.any()
        np.testing.assert_array_equal(np.asarray(ro.states)[dead_before, k * (T - 1)], np.asarray(init)[dead_before])


def test_discounted_returns_counts_the_transition_into_termination():
    gamma = 0.9
    r = jnp.ones((3, 5))
    alive = jnp.array([[1, 1, 1, 1, 1], [1, 1, 0, 0, 0], [0, 0, 0, 0, 0]], bool)
    ours = discounted_returns(r, alive, gamma)
    ref = discounted_returns(r, alive, gamma, reference=True)
    np.testing.assert_allclose(ours, [sum(gamma**t for t in range(5)), 1 + gamma, 0.0], rtol=1e-6)
    np.testing.assert_allclose(ref, [sum(gamma**t for t in range(4)), 1.0, 0.0], rtol=1e-6)
    nan_after_end = jnp.where(alive, r, jnp.nan)
    np.testing.assert_allclose(discounted_returns(nan_after_end, alive, gamma), ours, rtol=1e-6)
    with pytest.raises(ValueError, match="same shape"):
        discounted_returns(r, alive[:, :4], gamma)


@pytest.mark.parametrize("sampler", [SamplerConfig(clip_denoised=True),
                                     SamplerConfig(method="ddim", steps=8, eta=0.5, clip_denoised=True)])
def test_clip_denoised_keeps_every_generated_entry_in_the_box(sampler):
    """The data is N(MU0, S0²) per column (normalised); with x̂₀ clipped to MU0 ± S0 every generated entry lies in
    that box (the last step's mean is x̂₀ itself), while unclipped samples leave it about a third of the time; a box
    far wider than the data changes nothing."""
    n = 2000
    cond = jnp.asarray(np.random.default_rng(2).normal(0, 1, (n, S)), jnp.float32)
    lo, hi = NORM.unnormalize(jnp.asarray(MU0 - S0)), NORM.unnormalize(jnp.asarray(MU0 + S0))
    diff, key, unguided = make_diffusion(), jax.random.PRNGKey(5), GuidanceConfig.unguided()
    clipped = sample(diff, cond, key, None, None, unguided, sampler=sampler, x0_bounds=np.stack([lo, hi]))
    free = sample(diff, cond, key, None, None, unguided, sampler=sampler.replace(clip_denoised=False))
    z = np.asarray(NORM.normalize(clipped))[:, 1:]
    assert np.all(z >= MU0 - S0 - 1e-4) and np.all(z <= MU0 + S0 + 1e-4)
    outside = np.mean(np.abs(np.asarray(NORM.normalize(free))[:, 1:] - MU0) > S0)
    assert 0.2 < outside < 0.45, outside
    wide = np.stack([NORM.unnormalize(jnp.full(3, -1e3)), NORM.unnormalize(jnp.full(3, 1e3))])
    np.testing.assert_allclose(sample(diff, cond, key, None, None, unguided, sampler=sampler, x0_bounds=wide),
                               free, rtol=1e-5, atol=1e-4)


def test_clip_denoised_needs_a_finite_ordered_box_of_the_right_shape():
    """The clip box is an argument of the sampler: missing, of another shape, not finite, lower > upper, or given
    without clip_denoised is a ValueError naming the problem, before anything is traced."""
    cond, clip = jnp.zeros((2, S)), SamplerConfig(clip_denoised=True)
    for sampler, bounds, match in [
            (clip, None, r"needs x0_bounds of shape \(2, 3\)"),
            (clip, jnp.zeros((2, 4)), r"must have shape \(2, 3\).*got \(2, 4\)"),
            (clip, np.zeros((3, 3)), r"must have shape \(2, 3\).*got \(3, 3\)"),
            (clip, np.array([[0.0, 0, 0], [1.0, np.inf, 1]]), r"finite; columns \[1\]"),
            (clip, np.array([[0.0, 0, np.nan], [1.0, 1, 1]]), r"finite; columns \[2\]"),
            (clip, np.array([[1.0, 0, 0], [0.0, 1, 1]]), r"lower <= upper.*columns \[0\]"),
            (SamplerConfig(clip_actions=True), None, r"clip_actions needs x0_bounds of shape \(2, 3\)"),
            (SamplerConfig(), np.zeros((2, 3)), "clip_denoised and clip_actions are off")]:
        with pytest.raises(ValueError, match=match):
            sample_chunk(make_diffusion(), cond, jax.random.PRNGKey(0), None, None, GuidanceConfig.unguided(),
                         sampler=sampler, x0_bounds=bounds)
    with pytest.raises(ValueError, match="fitted by StitchOPE.fit"):
        SamplerConfig.from_dict({"clip_denoised": True, "x0_bounds": [[0.0], [1.0]]})
    with pytest.raises(TypeError, match="x0_bounds"):
        SamplerConfig(clip_denoised=True, x0_bounds=np.zeros((2, 3)))


def _guided_action_mean(D, shift):
    """Exact mean (normalised) of the action column after the D-step chain of the Gaussian denoiser when a constant
    normalised `shift` is added every step to the posterior mean."""
    sch = {k: np.asarray(v, np.float64) for k, v in vars(cosine_schedule(D)).items()}
    m, mu0, s0 = 0.0, float(MU0[S]), float(S0[S])
    for t in range(D - 1, -1, -1):
        a = np.sqrt(sch["alphas_cumprod"][t])
        var = a**2 * s0**2 + 1 - a**2
        c1, c2 = sch["posterior_mean_coef1"][t], sch["posterior_mean_coef2"][t]
        m = (c1 * a * s0**2 / var + c2) * m + c1 * mu0 * (1 - a**2 * s0**2 / var) + shift
    return m


def test_the_guide_moves_the_posterior_mean_by_its_full_step_at_every_level():
    """A constant raw score c with action_scale s (no normalisation): the guide adds s·c to the posterior mean at
    every step, so the final action mean matches the exact recursion (4000 × 3 action entries: SE ≈ 0.015
    normalised), well away from the unguided chain's."""
    n, D, raw_shift = 4000, 32, 0.3
    cond = jnp.zeros((n, S))
    key = jax.random.PRNGKey(8)
    constant = lambda obs, act: jnp.full_like(act, raw_shift)  # noqa: E731
    base = dict(action_scale=1.0, use_neg_grad=False, normalize_grad=False, clamp=False)
    std_a = float(NORM.std[S])
    x = sample(make_diffusion(D=D), cond, key, constant, None, GuidanceConfig(**base))
    z = np.asarray(NORM.normalize(x))[:, 1:, S]
    np.testing.assert_allclose(z.mean(), _guided_action_mean(D, raw_shift / std_a), atol=0.05)
    assert _guided_action_mean(D, raw_shift / std_a) - _guided_action_mean(D, 0.0) > 0.5


@pytest.mark.parametrize("sampler, guidance", [
    (SamplerConfig(), GuidanceConfig.pendulum(action_scale=0.25, reconstruction_scale=0.3)),
    (SamplerConfig(method="ddim", steps=4, eta=0.5), GuidanceConfig.pendulum(action_scale=0.25)),
], ids=["ddpm_reconstruction", "ddim"])
def test_record_returns_the_sampler_s_own_steps_and_changes_no_window(sampler, guidance):
    """The recorded steps chain (each step's input is the previous one's output, the last output is the window),
    their parts add up to the output, and with unit-row pendulum guidance of a 1-D action every guide is ±0.25 raw
    per training step spanned and every reconstruction push has norm 0.3 (normalised): known values; the windows
    are the unrecorded ones, bit for bit."""
    n, D = 64, 8  # DDIM: 4 steps of 2 training steps
    diff = make_diffusion(D=D)
    cond = jnp.asarray(np.random.default_rng(3).normal(0, 1, (n, S)), jnp.float32)
    key, score = jax.random.PRNGKey(9), unit_gaussian_score(3.0)
    run = jax.jit(sample_chunk, static_argnums=(3, 4), static_argnames=("sampler", "record"))
    plain = run(diff, cond, key, score, None, guidance, sampler=sampler)
    window, steps = run(diff, cond, key, score, None, guidance, sampler=sampler, record=lambda step: step)
    np.testing.assert_array_equal(window, plain)
    K = sampler.n_steps(D)
    levels = np.arange(D - 1, -1, -1) if sampler.method == "ddpm" else ddim_timesteps(D, K)[::-1]
    np.testing.assert_array_equal(steps.t, levels)
    assert steps.x.shape == (K, n, 4, S + A) and steps.cond_states.shape == (K, n, S)
    np.testing.assert_array_equal(steps.x[1:], steps.x_next[:-1])
    np.testing.assert_allclose(NORM.unnormalize(steps.x_next[-1]).at[:, 0, :S].set(cond), window, atol=1e-6)
    push = 0.0 if steps.push is None else steps.push
    moved = (steps.guided + push + steps.noise).at[:, :, 0, :S].set(steps.x_next[:, :, 0, :S])
    np.testing.assert_allclose(moved, steps.x_next, atol=1e-6)
    conditioned = jnp.broadcast_to(NORM.take(0, S).normalize(cond), (K, n, S))
    np.testing.assert_array_equal(steps.x_next[:, :, 0, :S], conditioned)
    actions = NORM.unnormalize(steps.mean)[..., S:]
    gp = 3.0 - actions  # the unit Gaussian score at the unguided actions, made a unit row
    expected = 0.25 * (D / K) * gp / (np.abs(gp) + 1e-6)  # DDIM: weight D / K, the training steps spanned
    np.testing.assert_allclose(NORM.unnormalize(steps.guided)[..., S:] - actions, expected, rtol=1e-4, atol=1e-6)
    assert np.all(steps.noise[-1] == 0.0) and np.all(np.any(steps.noise[:-1] != 0.0, axis=(1, 2, 3)))
    if sampler.method == "ddpm":
        norm = np.linalg.norm(steps.push, axis=-1)  # 0.3 ‖g‖ / (‖g‖ + 1e-6): just below 0.3 where g is small
        assert np.all(norm <= 0.3 + 1e-6) and np.all(norm > 0.3 * (1 - 1e-3))
    else:
        assert steps.push is None
    with pytest.raises(TypeError, match="record must be a function"):
        sample_chunk(diff, cond, key, score, None, guidance, sampler=sampler, record="x")


def test_stitch_records_every_chunk_and_changes_no_rollout(stitched):
    """`stitch(record=...)` stacks the records [C, D, ...]; chunk c's recorded conditioning states are the stored
    rows c·(T−1) (a live rollout's state, or the initial state of an ended one); the rollouts are the unrecorded
    ones, bit for bit."""
    diff, init, key, ro = stitched
    T, C = T_STITCH, num_chunks(T_GEN, T_STITCH)
    run = jax.jit(stitch, static_argnums=(3, 4, 5, 7), static_argnames=("record",))
    recorded, conds = run(diff, init, key, T_GEN, None, None, GuidanceConfig.unguided(), terminate_high,
                          record=lambda step: step.cond_states)
    for name in Rollouts._fields:
        np.testing.assert_array_equal(getattr(recorded, name), getattr(ro, name))
    assert conds.shape == (C, 8, N_STITCH, S)
    for c in range(C):
        np.testing.assert_array_equal(conds[c], jnp.broadcast_to(ro.states[:, c * (T - 1)], (8, N_STITCH, S)))

"""StitchOPE end to end: known values with an analytic denoiser, and the real U-Net path with bad inputs.

Known answer. With the analytic Gaussian denoiser of test_sampler (independent entries), every generated state
is an independent draw, so under a termination predicate each generated row is healthy with a probability p that
follows from the exact moments of the reverse chain. With reward ≡ 1 and a healthy initial state,
    E[return] = Σ_{t<T_gen} (γp)ᵗ                       (counts the transition into termination)
    E[reference return] = Σ_{t<T_gen−1} γᵗ p^{t+1}       (the official code's sum)
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.stats import norm
from test_ddim import exact_ddim_moments
from test_sampler import NORM, S, exact_moments, make_diffusion

from stitch_jax.data.transitions import Transitions
from stitch_jax.data.normalize import Normalizer
from stitch_jax.diffusion.config import DiffusionConfig
from stitch_jax.diffusion.guidance import GuidanceConfig
from stitch_jax.diffusion.sampler import SamplerConfig
from stitch_jax.diffusion.schedule import cosine_schedule
from stitch_jax.diffusion.train import TrainedDiffusion, make_model
from stitch_jax.envs.registry import make_task
from stitch_jax.estimators.base import Estimator
from stitch_jax.estimators.stitch import StitchOPE
from stitch_jax.policies.gaussian import GaussianPolicy
from stitch_jax.reward import TrueReward

GAMMA, T_GEN, D, CUT = 0.9, 11, 8, 3.0


def healthy_probability(mean, std):
    raw_mean = float(NORM.unnormalize(jnp.asarray(mean, jnp.float32))[0])
    return float(norm.cdf((CUT - raw_mean) / (std[0] * float(NORM.std[0]))))


def analytic_estimator(returns, sampler=None):
    policy = GaussianPolicy(S, 1, hidden=(4,))
    return StitchOPE(make_diffusion(T=4, D=D), TrueReward(lambda o, a: jnp.ones(o.shape[:-1])), policy,
                     guidance=GuidanceConfig.unguided(), T_gen=T_GEN, n_samples=1024, gamma=GAMMA,
                     init_states=np.zeros((5, S), np.float32), is_terminal=lambda o: o[..., 0] > CUT,
                     returns=returns, sampler=sampler), policy.init_stack(jax.random.PRNGKey(0), 2)


def test_known_values_with_and_without_the_transition_into_termination():
    p = healthy_probability(*exact_moments(D))
    assert 0.7 < p < 0.9
    full, params = analytic_estimator("full")
    reference, _ = analytic_estimator("reference")
    key = jax.random.PRNGKey(1)
    v_full = full.estimate(params, key, trials=2)
    v_ref = reference.estimate(params, key, trials=2)
    assert v_full.shape == (2, 2)
    expected_full = sum((GAMMA * p) ** t for t in range(T_GEN))
    expected_ref = sum(GAMMA**t * p ** (t + 1) for t in range(T_GEN - 1))
    assert expected_full - expected_ref > 0.5
    np.testing.assert_allclose(v_full, expected_full, atol=0.15)  # ≈ 4 standard errors of 1024 samples
    np.testing.assert_allclose(v_ref, expected_ref, atol=0.15)
    assert not np.allclose(v_full[0], v_full[1])  # trials differ by key only


def test_replace_gives_a_fresh_program_with_the_new_settings_and_leaves_the_original():
    """`replace(reward=2, gamma=1)`: the known value Σ_t 2 pᵗ of the new settings; the original keeps its own."""
    p = healthy_probability(*exact_moments(D))
    full, params = analytic_estimator("full")
    key = jax.random.PRNGKey(1)
    before = full.estimate(params, key, trials=1)
    doubled = full.replace(reward=TrueReward(lambda o, a: 2.0 * jnp.ones(o.shape[:-1])), gamma=1.0)
    samples = doubled.estimate_samples(params, key, trials=1)  # [1, 2, 1024]
    se = samples.std(-1) / np.sqrt(samples.shape[-1])
    assert np.all(np.abs(samples.mean(-1) - 2 * sum(p**t for t in range(T_GEN))) < 4 * se)
    np.testing.assert_array_equal(full.estimate(params, key, trials=1), before)
    assert doubled.diffusion is full.diffusion and full.gamma == GAMMA
    with pytest.raises(AttributeError, match="no attribute"):
        full.replace(gama=1.0)


def test_ddim_sampler_known_values_and_a_new_eta_reuses_the_program():
    """Known values as above with the moments of the 2-step DDIM chain (test_ddim), whose narrower states
    terminate less often than the DDPM chain's."""
    est, params = analytic_estimator("full", SamplerConfig(method="ddim", steps=2))
    key = jax.random.PRNGKey(2)
    for eta in (0.0, 1.0):
        est.sampler = est.sampler.replace(eta=eta)
        p = healthy_probability(*exact_ddim_moments(D, 2, eta))
        assert p > healthy_probability(*exact_moments(D)) + 0.05
        expected = sum((GAMMA * p) ** t for t in range(T_GEN))
        np.testing.assert_allclose(est.estimate(params, key), expected, atol=0.15)
    assert est.n_compiled == 1
    with pytest.raises(ValueError, match="exceeds the denoiser's n_diffusion_steps = 8"):
        analytic_estimator("full", SamplerConfig(method="ddim", steps=9))
    with pytest.raises(TypeError, match="sampler must be a SamplerConfig"):
        analytic_estimator("full", {"method": "ddim"})


PENDULUM_CONFIG = DiffusionConfig(horizon=4, n_diffusion_steps=4, dim=8, dim_mults=(1,), steps=1)


@pytest.fixture(scope="module")
def unet_estimator():
    """Pendulum task, a randomly initialised (untrained) U-Net, negative guidance with a behavior policy."""
    task = make_task("pendulum")
    model = make_model(PENDULUM_CONFIG, 4)
    params = model.init(jax.random.PRNGKey(0), jnp.zeros((1, 4, 4)), jnp.zeros((1,), jnp.int32))
    diffusion = TrainedDiffusion(config=PENDULUM_CONFIG, obs_dim=3, act_dim=1, params=params,
                                 schedule=cosine_schedule(4), normalizer=Normalizer(jnp.zeros(4), jnp.ones(4)))
    policy = GaussianPolicy(3, 1, hidden=(8,))
    behavior = (policy, policy.init(jax.random.PRNGKey(1)))
    est = StitchOPE(diffusion, TrueReward(task.true_reward), policy, behavior=behavior, task=task, T_gen=7,
                    n_samples=4, guidance=GuidanceConfig.d4rl())
    targets = policy.init_stack(jax.random.PRNGKey(2), 3)
    compile_seconds = est.compile(targets, trials=2)
    return est, targets, compile_seconds


def test_unet_estimate_shapes_determinism_and_keys(unet_estimator):
    est, targets, compile_seconds = unet_estimator
    assert isinstance(est, Estimator) and compile_seconds > 0
    key = jax.random.PRNGKey(3)
    values = est.estimate(targets, key, trials=2)
    assert values.shape == (2, 3) and values.dtype == np.float32 and np.isfinite(values).all()
    np.testing.assert_array_equal(values, est.estimate(targets, key, trials=2))
    samples = est.estimate_samples(targets, key, trials=2)
    assert samples.shape == (2, 3, 4)
    np.testing.assert_allclose(samples.mean(-1), values, rtol=1e-6)
    other = est.estimate(targets, jax.random.PRNGKey(4), trials=2)
    assert not np.allclose(values, other)
    # pendulum rewards lie in [-(π² + 0.1·8² + 0.004), 0] for states on the circle; the untrained model's are
    # unconstrained, so only the sign is certain
    assert (values <= 0).all()
    guidance, est.guidance = est.guidance, est.guidance.replace(action_scale=0.05)  # traced number: no recompile
    try:
        weaker = est.estimate(targets, key, trials=2)
    finally:
        est.guidance = guidance
    assert not np.allclose(weaker, values)
    assert est.n_compiled == 1  # every call above reused the one compiled program


def test_bad_target_params_and_nan_rollouts_raise(unet_estimator):
    est, targets, _ = unet_estimator
    key = jax.random.PRNGKey(5)
    wrong = GaussianPolicy(3, 1, hidden=(16,)).init_stack(jax.random.PRNGKey(0), 3)
    with pytest.raises(ValueError, match="hidden_0"):
        est.estimate(wrong, key)
    unstacked = GaussianPolicy(3, 1, hidden=(8,)).init(jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match="shape"):
        est.estimate(unstacked, key)
    with pytest.raises(ValueError, match="trials"):
        est.estimate(targets, key, trials=0)
    poisoned = jax.tree_util.tree_map(lambda x: x, targets)
    poisoned["mean"]["bias"] = poisoned["mean"]["bias"].at[1].set(jnp.nan)
    with pytest.raises(ValueError, match=r"target policy 1 \(trial 0\) at step 0"):
        est.estimate(poisoned, key, trials=2)


def test_construction_errors(unet_estimator):
    est, _, _ = unet_estimator
    diffusion, policy = est.diffusion, est.target_policy
    reward = TrueReward(lambda o, a: o[..., 0])
    with pytest.raises(ValueError, match=r"init_states must have shape \[M, 3\]"):
        StitchOPE(diffusion, reward, policy, guidance=GuidanceConfig.unguided(), T_gen=5,
                  init_states=np.zeros((4, 4)))
    with pytest.raises(ValueError, match="target_policy has obs_dim"):
        StitchOPE(diffusion, reward, GaussianPolicy(4, 1), guidance=GuidanceConfig.unguided(), T_gen=5,
                  init_states=np.zeros((4, 3)))
    with pytest.raises(ValueError, match="behavior"):
        StitchOPE(diffusion, reward, policy, T_gen=5, init_states=np.zeros((4, 3)))
    with pytest.raises(ValueError, match=r"task \(reset distribution\) or init_states"):
        StitchOPE(diffusion, reward, policy, guidance=GuidanceConfig.unguided(), T_gen=5)
    with pytest.raises(ValueError, match="score mode"):
        StitchOPE(diffusion, reward, policy, guidance=GuidanceConfig.unguided(), T_gen=5,
                  init_states=np.zeros((4, 3)), score_mode="exact")
    with pytest.raises(ValueError, match="init_states has a non-finite"):
        StitchOPE(diffusion, reward, policy, guidance=GuidanceConfig.unguided(), T_gen=5,
                  init_states=np.full((4, 3), np.nan))


def test_fit_uses_dataset_episode_starts_without_a_task(unet_estimator):
    est, _, _ = unet_estimator
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(12, 3)).astype(np.float32)
    timeouts = np.zeros(12, bool)
    timeouts[[3, 8]] = True  # episodes start at rows 0, 4, 9
    data = Transitions(obs, rng.uniform(-1, 1, (12, 1)), np.zeros(12), obs, np.zeros(12, bool), timeouts)
    fitted = StitchOPE.fit(data, est.target_policy, jax.random.PRNGKey(0), diffusion=est.diffusion,
                           reward=lambda o, a: o[..., 0], behavior=est.behavior, T_gen=5, progress=False)
    np.testing.assert_array_equal(fitted.init_states, obs[[0, 4, 9]])
    assert fitted.T_gen == 5 and fitted.gamma == pytest.approx(0.99)
    with pytest.raises(ValueError, match="true_reward"):
        StitchOPE.fit(data, est.target_policy, jax.random.PRNGKey(0), diffusion=est.diffusion, reward="true",
                      behavior=est.behavior, T_gen=5)
    wide = Transitions(np.zeros((4, 5)), np.zeros((4, 1)), np.zeros(4), np.zeros((4, 5)), np.zeros(4, bool),
                       np.zeros(4, bool))
    with pytest.raises(ValueError, match="do not match the transitions"):
        StitchOPE.fit(wide, est.target_policy, jax.random.PRNGKey(0), diffusion=est.diffusion,
                      reward=lambda o, a: o[..., 0], behavior=est.behavior, T_gen=5)


def test_fit_stores_the_dataset_box_on_the_estimator(unet_estimator):
    """`sampler.clip_denoised` (or `clip_actions` alone) without bounds: fit stores the per-column range of the
    logged rows (states over observations and next observations, actions over actions) as the estimator's
    `x0_bounds`, not in the sampler; the estimator runs; construction without bounds, or with a bad box, is an
    error; without either clip there is no box."""
    est, _, _ = unet_estimator
    obs = np.array([[0.0, 1, 2], [3, -4, 5], [1, 1, 1]], np.float32)
    next_obs = np.array([[9.0, 1, 2], [0, 0, 0], [1, 1, -7]], np.float32)
    act = np.array([[0.5], [-0.25], [0.0]], np.float32)
    data = Transitions(obs, act, np.zeros(3), next_obs, np.array([False, False, True]), np.zeros(3, bool))
    fitted = StitchOPE.fit(data, est.target_policy, jax.random.PRNGKey(0), diffusion=est.diffusion,
                           reward=lambda o, a: o[..., 0], behavior=est.behavior, T_gen=5, progress=False,
                           sampler=SamplerConfig(clip_denoised=True))
    np.testing.assert_array_equal(fitted.x0_bounds, [[0, -4, -7, -0.25], [9, 1, 5, 0.5]])
    assert fitted.x0_bounds.dtype == np.float32 and fitted.sampler == SamplerConfig(clip_denoised=True)
    assert est.x0_bounds is None
    values = fitted.estimate(fitted.target_policy.init_stack(jax.random.PRNGKey(1), 2), jax.random.PRNGKey(2))
    assert values.shape == (1, 2) and np.isfinite(values).all()

    def build(**kwargs):
        return StitchOPE(est.diffusion, TrueReward(lambda o, a: o[..., 0]), est.target_policy,
                         behavior=est.behavior, T_gen=5, init_states=obs, **kwargs)

    with pytest.raises(ValueError, match=r"clip_denoised needs x0_bounds of shape \(2, 4\)"):
        build(sampler=SamplerConfig(clip_denoised=True))
    with pytest.raises(ValueError, match=r"lower <= upper.*columns \[3\]"):
        build(sampler=SamplerConfig(clip_denoised=True), x0_bounds=[[0, 0, 0, 1.0], [1, 1, 1, 0.0]])
    with pytest.raises(ValueError, match="clip_denoised and clip_actions are off"):
        build(x0_bounds=fitted.x0_bounds)
    actions_only = StitchOPE.fit(data, est.target_policy, jax.random.PRNGKey(0), diffusion=est.diffusion,
                                 reward=lambda o, a: o[..., 0], behavior=est.behavior, T_gen=5, progress=False,
                                 sampler=SamplerConfig(clip_actions=True))
    np.testing.assert_array_equal(actions_only.x0_bounds, fitted.x0_bounds)


def test_fit_trains_the_dynamics_model_of_dynamics_guidance(unet_estimator):
    """With `guidance.dynamics_scale > 0` fit trains a DeltaEnsemble with `dynamics_kwargs` (on a key of its own:
    the denoiser, reward and behavior keys are those of a fit without it) and the estimator runs; the keywords
    without the guidance are an error."""
    from stitch_jax.estimators.model_based import DeltaEnsemble

    est, _, _ = unet_estimator
    rng = np.random.default_rng(1)
    obs = rng.normal(size=(64, 3)).astype(np.float32)
    data = Transitions(obs, rng.uniform(-1, 1, (64, 1)), np.zeros(64), obs + 0.1, np.zeros(64, bool),
                       np.zeros(64, bool))
    guidance = GuidanceConfig.d4rl(dynamics_scale=0.5)
    common = dict(diffusion=est.diffusion, reward=lambda o, a: o[..., 0], behavior=est.behavior, T_gen=5,
                  progress=False, init_states=obs[:4])
    fitted = StitchOPE.fit(data, est.target_policy, jax.random.PRNGKey(0), guidance=guidance,
                           dynamics_kwargs=dict(n_members=2, hidden=(8,), steps=4, blocks=1), **common)
    assert isinstance(fitted.dynamics, DeltaEnsemble) and fitted.dynamics.n_members == 2
    values = fitted.estimate(fitted.target_policy.init_stack(jax.random.PRNGKey(1), 2), jax.random.PRNGKey(2))
    assert values.shape == (1, 2) and np.isfinite(values).all()
    with pytest.raises(ValueError, match="dynamics_kwargs given without dynamics guidance"):
        StitchOPE.fit(data, est.target_policy, jax.random.PRNGKey(0), dynamics_kwargs=dict(steps=4), **common)

"""PGD: one guided window of L >= H rows per rollout, no stitching, target score only.

Exact checks with an untrained U-Net: the window is sampled at L = H rounded up to the U-Net's down-sampling
factor with the training-window parameters (the denoiser is fully convolutional) and cut at H, so with reward ≡ 1
the value is exactly Σ_{t<H} γᵗ, and exactly 1 when every generated state is terminal (the initial state is not
checked, as in `rollout_returns`).

Probe (trained denoiser, T = H = 20: the whole trajectory is one training-length window). What PGD estimates is
not V^π: the row-normalised target score pulls every action towards the policy's mean action at every denoising
step, which removes most of π's action noise. So the test compares with two exact values — V^π and V^μ, the value
of the policy's mean action (σ → 0) — and checks that the estimates lie within 0.8 of V^μ (the unguided model's
own error on the behavior value, checked separately, is of that size: a small denoiser trained for 800 steps
under-disperses the states) and, for the noisy target (σ = 0.5, V^μ − V^π = 1.5), closer to V^μ than to V^π.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from stitch_jax.data.normalize import Normalizer
from stitch_jax.diffusion.config import DiffusionConfig
from stitch_jax.diffusion.guidance import GuidanceConfig
from stitch_jax.diffusion.schedule import cosine_schedule
from stitch_jax.diffusion.train import TrainedDiffusion, make_model
from stitch_jax.diffusion.unet import init_params
from stitch_jax.envs import probe
from stitch_jax.estimators import PGD
from stitch_jax.estimators.pgd import PGD_GUIDANCE, sample_length
from stitch_jax.reward import TrueReward
from stitch_jax.suites.load import load_suite

GAIN, OFFSET, STD = [[-0.6, -1.0], [-0.3, -0.4]], [0.0, 0.1], [0.2, 0.5]
TARGETS = probe.linear_gaussian_params(GAIN, OFFSET, np.log(STD))
MEAN_ACTION = probe.linear_gaussian_params(GAIN, OFFSET, [-20.0, -20.0])
PROBE_CONFIG = DiffusionConfig(horizon=20, n_diffusion_steps=8, predict_epsilon=False, dim=16, dim_mults=(1, 2),
                               learning_rate=2e-3, lr_schedule="cosine", warmup_steps=50, batch_size=64, steps=800,
                               ema_decay=0.99, block_steps=400, checkpoint_every=0)


def untrained_pgd(horizon, is_terminal=None):
    config = DiffusionConfig(horizon=4, n_diffusion_steps=4, dim=8, dim_mults=(1, 2), steps=1)
    params = jax.jit(lambda k: init_params(make_model(config, 3), k))(jax.random.PRNGKey(0))
    diffusion = TrainedDiffusion(config=config, obs_dim=2, act_dim=1, params=params, schedule=cosine_schedule(4),
                                 normalizer=Normalizer(jnp.zeros(3), jnp.ones(3)))
    ones = TrueReward(lambda o, a: jnp.ones(o.shape[:-1]))
    return PGD(diffusion, ones, probe.PROBE_POLICY, horizon=horizon, gamma=0.9, n_samples=8, task=probe.make_probe(),
               is_terminal=is_terminal, guidance=GuidanceConfig.unguided())


def test_one_window_cut_at_the_horizon_gives_exact_values():
    assert sample_length(7, (1, 2)) == 8 and sample_length(200, (1, 2, 4)) == 200 and sample_length(30, (1,) * 4) == 32
    est = untrained_pgd(7)
    assert est.length == 8 and est.diffusion.config.horizon == 8
    values = est.estimate(TARGETS, jax.random.PRNGKey(0))
    np.testing.assert_allclose(values, sum(0.9**t for t in range(7)), rtol=1e-6)
    dead = untrained_pgd(7, is_terminal=lambda o: jnp.ones(o.shape[:-1], bool))
    np.testing.assert_allclose(dead.estimate(TARGETS, jax.random.PRNGKey(0)), 1.0, rtol=1e-6)


@pytest.fixture(scope="module")
def probe_pgd():
    data, behavior = probe.probe_dataset(20_000, jax.random.PRNGKey(0))
    est = PGD.fit(data, probe.PROBE_POLICY, jax.random.PRNGKey(1), task=probe.make_probe(), reward="true",
                  diffusion=PROBE_CONFIG, n_samples=500, progress=False)
    return est, behavior


def test_probe_estimates_track_the_mean_action_value(probe_pgd):
    est, _ = probe_pgd
    assert est.length == probe.HORIZON  # one window covers the whole horizon: no stitching
    values = est.estimate(TARGETS, jax.random.PRNGKey(2))[0]
    v_pi, v_mean = probe.probe_value(TARGETS), probe.probe_value(MEAN_ACTION)
    assert v_mean[1] - v_pi[1] > 1.0
    np.testing.assert_allclose(values, v_mean, atol=0.8)
    assert abs(values[1] - v_mean[1]) < abs(values[1] - v_pi[1])


def test_guidance_numbers_reuse_the_program_and_negative_guidance_is_refused(probe_pgd):
    est, _ = probe_pgd
    key = jax.random.PRNGKey(2)
    default = est.estimate(TARGETS, key)
    compiled = est.n_compiled
    est.guidance = PGD_GUIDANCE.replace(action_scale=0.05)
    try:
        weaker = est.estimate(TARGETS, key)
    finally:
        est.guidance = PGD_GUIDANCE
    assert not np.allclose(weaker, default) and est.n_compiled == compiled
    with pytest.raises(ValueError, match="use_neg_grad"):
        PGD(est.diffusion, est.reward, probe.PROBE_POLICY, horizon=7, gamma=0.9, task=probe.make_probe(),
            guidance=GuidanceConfig.d4rl())
    with pytest.raises(ValueError, match="score mode"):
        PGD(est.diffusion, est.reward, probe.PROBE_POLICY, horizon=7, gamma=0.9, task=probe.make_probe(),
            score_mode="exact")


def test_probe_unguided_window_model_reproduces_the_behavior_value(probe_pgd):
    est, behavior = probe_pgd
    guidance, est.guidance = est.guidance, GuidanceConfig.unguided()
    try:
        values = est.estimate(TARGETS, jax.random.PRNGKey(3))[0]
    finally:
        est.guidance = guidance
    np.testing.assert_allclose(values, probe.probe_value(behavior), atol=1.2)  # the data's own value, any target


def test_pendulum_suite_end_to_end():
    """All 10 pendulum targets; a 32-row window model (10 training steps) sampled as one 200-row window."""
    suite = load_suite("pendulum")
    config = DiffusionConfig(horizon=32, n_diffusion_steps=2, predict_epsilon=False, dim=8, dim_mults=(1,),
                             batch_size=8, steps=10, block_steps=10, checkpoint_every=0)
    est = PGD.fit(suite.dataset(2_000), suite.policy, jax.random.PRNGKey(0), task=suite.task, reward="true",
                  diffusion=config, n_samples=2, progress=False)
    assert est.length == suite.task.horizon == 200
    values = est.estimate(suite.target_params, jax.random.PRNGKey(1))
    assert values.shape == (1, suite.n_targets) and np.isfinite(values).all() and np.all(values <= 0)

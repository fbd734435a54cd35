"""DWM: states from the diffusion model, actions from the target policy, windows chained on the last state.

Known answers that hold for ANY denoiser (checked with an untrained U-Net): every generated action is a draw of
the target policy at its generated state (a linear-Gaussian policy's residual a − (K s + k) is exactly σ ε), and
with every generated state terminal the value is E[r(s_0, a_0)] with s_0 ~ reset and a_0 ~ π(·|s_0): the probe's
V^π at H = 1 in closed form (the initial state is not checked, as in `rollout_returns`). The probe accuracy test with a trained denoiser states its own tolerance.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from stitch_jax.data.normalize import Normalizer
from stitch_jax.diffusion.config import DiffusionConfig
from stitch_jax.diffusion.schedule import cosine_schedule
from stitch_jax.diffusion.train import TrainedDiffusion, make_model
from stitch_jax.diffusion.unet import init_params
from stitch_jax.envs import probe
from stitch_jax.estimators import DWM
from stitch_jax.reward import TrueReward
from stitch_jax.suites.load import load_suite

UNTRAINED = DiffusionConfig(horizon=4, n_diffusion_steps=4, dim=8, dim_mults=(1,), steps=1)
TARGETS = probe.linear_gaussian_params([[-0.6, -1.0], [-0.3, -0.4]], [0.0, 0.1], np.log([0.2, 0.5]))


def untrained_diffusion(config=UNTRAINED):
    params = jax.jit(lambda k: init_params(make_model(config, 3), k))(jax.random.PRNGKey(0))
    return TrainedDiffusion(config=config, obs_dim=2, act_dim=1, params=params,
                            schedule=cosine_schedule(config.n_diffusion_steps),
                            normalizer=Normalizer(jnp.array([0.3, -0.2, 0.1]), jnp.array([0.5, 0.4, 0.8])))


def test_actions_are_target_policy_draws_at_the_generated_states():
    task = probe.make_probe()
    est = DWM(untrained_diffusion(), TrueReward(task.true_reward), probe.PROBE_POLICY, horizon=10, gamma=0.9,
              task=task)
    gain, offset, std = np.array([-0.5, 0.8]), 0.2, 0.5
    params = probe.linear_gaussian_params(gain, offset, np.log(std))
    init = jax.vmap(task.reset)(jax.random.split(jax.random.PRNGKey(1), 64)).obs
    rollouts = jax.jit(est.rollouts)  # one program for both policies (same param shapes)
    rows, alive = rollouts(est.diffusion, params, init, jax.random.PRNGKey(2))
    assert rows.shape == (64, 10, 3) and alive.shape == (64, 10) and alive.all()  # 4 chunks of 3 rows, cut at 10
    np.testing.assert_allclose(rows[:, 0, :2], init, atol=1e-6)
    residual = np.asarray(rows[..., 2] - (rows[..., :2] @ gain + offset)).ravel()
    se = std / np.sqrt(residual.size)
    assert abs(residual.mean()) < 4 * se and abs(residual.std() / std - 1) < 0.1
    deterministic = probe.linear_gaussian_params(gain, offset, -20.0)
    rows, _ = rollouts(est.diffusion, deterministic, init, jax.random.PRNGKey(2))
    np.testing.assert_allclose(rows[..., 2], rows[..., :2] @ gain + offset, atol=1e-4)


def test_all_terminal_value_is_the_first_reward_in_closed_form():
    task = probe.make_probe()
    n = 4000
    est = DWM(untrained_diffusion(), TrueReward(task.true_reward), probe.PROBE_POLICY, horizon=5, gamma=task.gamma,
              n_samples=n, task=task, is_terminal=lambda o: jnp.ones(o.shape[:-1], bool))
    samples = est.estimate_samples(TARGETS, jax.random.PRNGKey(3))[0]
    se = samples.std(axis=1) / np.sqrt(n)
    np.testing.assert_array_less(np.abs(samples.mean(axis=1) - probe.probe_value(TARGETS, horizon=1)), 4 * se)


def test_bad_inputs_raise():
    data, _ = probe.probe_dataset(200, jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match="horizon"):
        DWM.fit(data, probe.PROBE_POLICY, jax.random.PRNGKey(0), diffusion=untrained_diffusion(),
                reward=lambda o, a: o[..., 0])
    with pytest.raises(ValueError, match="n_samples"):
        DWM(untrained_diffusion(), TrueReward(probe.true_reward), probe.PROBE_POLICY, horizon=5, gamma=0.9,
            n_samples=0, task=probe.make_probe())
    with pytest.raises(TypeError, match="diffusion"):
        DWM.fit(data, probe.PROBE_POLICY, jax.random.PRNGKey(0), task=probe.make_probe(), reward="true",
                diffusion=object())


PROBE_CONFIG = DiffusionConfig(horizon=8, n_diffusion_steps=8, predict_epsilon=False, dim=16, dim_mults=(1, 2),
                               learning_rate=2e-3, lr_schedule="cosine", warmup_steps=50, batch_size=64, steps=800,
                               ema_decay=0.99, block_steps=400, checkpoint_every=0)


def test_probe_values_close_to_exact_v_pi():
    """Trained window model (T = 8: 3 chunks of 7 rows for H = 20). Tolerance 0.6 (≈ 6 % of V^π): the Monte Carlo
    SE of 500 rollouts is ≈ 0.07, and a small denoiser trained for 800 steps slightly under-disperses the
    generated states (measured: +0.1 to +0.5 on these targets, larger for the noisier one), which raises the
    value of a quadratic-cost task. The two targets are 1.4 apart and must keep their order."""
    data, _ = probe.probe_dataset(20_000, jax.random.PRNGKey(0))
    est = DWM.fit(data, probe.PROBE_POLICY, jax.random.PRNGKey(1), task=probe.make_probe(), reward="true",
                  diffusion=PROBE_CONFIG, n_samples=500, progress=False)
    values = est.estimate(TARGETS, jax.random.PRNGKey(2))[0]
    exact = probe.probe_value(TARGETS)
    np.testing.assert_allclose(values, exact, atol=0.6)
    assert values[0] - values[1] > 0.5


def test_pendulum_suite_end_to_end():
    """All 10 pendulum targets with the exact reward; an 8-row window model (10 training steps), 29 chained chunks
    for H = 200. Every step's reward is <= 0, so every value is."""
    suite = load_suite("pendulum")
    config = DiffusionConfig(horizon=8, n_diffusion_steps=2, predict_epsilon=False, dim=8, dim_mults=(1,),
                             batch_size=8, steps=10, block_steps=10, checkpoint_every=0)
    est = DWM.fit(suite.dataset(2_000), suite.policy, jax.random.PRNGKey(0), task=suite.task, reward="true",
                  diffusion=config, n_samples=2, progress=False)
    values = est.estimate(suite.target_params, jax.random.PRNGKey(1))
    assert values.shape == (1, suite.n_targets) and np.isfinite(values).all() and np.all(values <= 0)

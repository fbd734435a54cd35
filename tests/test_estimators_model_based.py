"""MBR: model-based rollouts in a learned dynamics ensemble, checked against the probe task's exact V^π.

The probe estimator is the default `MBR.fit` (learned dynamics and learned reward). Tolerance on the probe. The
probe's dynamics are linear-Gaussian (noise std 0.1), which the Gaussian delta
ensemble can represent exactly, so with 20k transitions the model error is small; the remaining error is Monte
Carlo: with 2000 rollouts the standard error of the value is about 0.03 (return std ≈ 1.4). The targets stay inside
the behavior data's support (gains between the behavior's and a stronger stabiliser), where the generated states are
not clipped. We allow 0.25 (≈ 8 SE, 2–3 % of V^π): far below the 2.1 gap between the two targets.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from stitch_jax import metrics
from stitch_jax.envs import probe
from stitch_jax.estimators import MBR
from stitch_jax.estimators.model_based import DeltaEnsemble
from stitch_jax.policies.gaussian import GaussianPolicy
from stitch_jax.reward import TrueReward
from stitch_jax.suites.load import load_suite

TARGETS = probe.linear_gaussian_params([[-0.6, -1.0], [-0.3, -0.4]], [0.0, 0.1], np.log([0.2, 0.5]))
N_SAMPLES = 2000


@pytest.fixture(scope="module")
def probe_fit():
    data, _ = probe.probe_dataset(20_000, jax.random.PRNGKey(0))
    est = MBR.fit(data, probe.PROBE_POLICY, jax.random.PRNGKey(1), task=probe.make_probe(), n_samples=N_SAMPLES,
                  progress=False)
    return data, est


def test_probe_values_match_exact_v_pi(probe_fit):
    _, est = probe_fit
    exact = probe.probe_value(TARGETS)
    assert exact[0] - exact[1] > 1.0
    values = est.estimate(TARGETS, jax.random.PRNGKey(2), trials=2)
    assert values.shape == (2, 2) and np.isfinite(values).all()
    np.testing.assert_allclose(values, np.broadcast_to(exact, (2, 2)), atol=0.25)
    assert not np.allclose(values[0], values[1])  # trials differ by key only
    np.testing.assert_array_equal(values, est.estimate(TARGETS, jax.random.PRNGKey(2), trials=2))


def test_ensemble_learns_the_linear_gaussian_step(probe_fit):
    data, est = probe_fit
    obs = jnp.asarray(data.observations[:500])
    act = jnp.asarray(data.actions[:500])
    mean, std = est.dynamics.members(obs, act)
    want = np.asarray(obs) @ probe.A_MATRIX.T + np.asarray(act) @ probe.B_MATRIX.T - np.asarray(obs)
    assert mean.shape == (est.dynamics.n_members, 500, 2)
    error = np.asarray(mean) - want[None]
    assert np.sqrt(np.mean(error**2)) < 0.2 * probe.NOISE_STD  # mean step error well inside the noise
    np.testing.assert_allclose(np.median(np.asarray(std)), probe.NOISE_STD, rtol=0.2)


def test_termination_counts_only_the_transition_into_it(probe_fit):
    """Every generated state terminal: the return is the first reward, E = V^π at H = 1 (closed form)."""
    _, est = probe_fit
    task = probe.make_probe()
    dead = MBR(est.dynamics, TrueReward(task.true_reward), probe.PROBE_POLICY, horizon=task.horizon,
               gamma=task.gamma, n_samples=N_SAMPLES, task=task, is_terminal=lambda o: jnp.ones(o.shape[:-1], bool))
    samples = dead.estimate_samples(TARGETS, jax.random.PRNGKey(3))[0]
    se = samples.std(axis=1) / np.sqrt(N_SAMPLES)
    np.testing.assert_array_less(np.abs(samples.mean(axis=1) - probe.probe_value(TARGETS, horizon=1)), 4 * se)


def test_bad_inputs_raise(probe_fit):
    data, est = probe_fit
    with pytest.raises(ValueError, match="horizon"):
        MBR.fit(data, probe.PROBE_POLICY, jax.random.PRNGKey(0), reward=lambda o, a: o[..., 0])
    with pytest.raises(ValueError, match="reward='learned'"):
        MBR.fit(data, probe.PROBE_POLICY, jax.random.PRNGKey(0), task=probe.make_probe(), reward="learned")
    wrong_policy = GaussianPolicy(2, 1, hidden=(4,), squash=None).init_stack(jax.random.PRNGKey(0), 2)
    with pytest.raises(ValueError, match="hidden_0"):
        est.estimate(wrong_policy, jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match="obs_dim"):
        MBR.fit(data, GaussianPolicy(3, 1), jax.random.PRNGKey(0), task=probe.make_probe())
    with pytest.raises(ValueError, match="steps"):
        DeltaEnsemble.fit(data, jax.random.PRNGKey(0), steps=0)


def test_pendulum_suite_end_to_end():
    """All 10 pendulum targets, the exact reward, dynamics from 10k transitions with short training."""
    suite = load_suite("pendulum")
    data = suite.dataset(10_000)
    est = MBR.fit(data, suite.policy, jax.random.PRNGKey(0), task=suite.task, reward="true", progress=False,
                  n_samples=32, dynamics_kwargs=dict(steps=500))
    values = est.estimate(suite.target_params, jax.random.PRNGKey(1))
    assert values.shape == (1, suite.n_targets) and np.isfinite(values).all()
    # one step's reward lies in [−(π² + 0.1·8² + 0.004), 0]
    assert np.all(values <= 0) and np.all(values >= -16.28 * (1 - suite.task.gamma**200) / (1 - suite.task.gamma))
    assert metrics.spearman(suite.oracle_values, values[0]) > 0.8

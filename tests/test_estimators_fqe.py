"""FQE and DR (horizon-indexed twin critics) on the probe task against its exact V^π; critic pieces; bad input."""

import jax
import numpy as np
import pytest

from stitch_jax.envs import probe
from stitch_jax.estimators.dr import DR
from stitch_jax.estimators.fqe import FQE, CriticConfig, horizon_sum

TASK, POLICY = probe.make_probe(), probe.PROBE_POLICY
TARGETS = probe.linear_gaussian_params([[-0.3, -0.4], [-0.5, -0.6], [-0.1, -0.3]], [0.0, 0.1, -0.1],
                                       np.log([0.6, 0.5, 0.45]))
# Tolerance: exact values are 8.96, 9.77, 9.48. With the default 2000 critic steps the errors here were at most
# 0.2 (FQE +0.09/-0.04/-0.04, DR -0.01/+0.01/+0.20), and the critics' SGD noise moved values by about ±0.15
# between seeds; 0.35 is under 4% of V. The ranking check is the sharper one (the closest pair is 0.29 apart).
TOLERANCE = 0.35


@pytest.fixture(scope="module")
def logged():
    data, behavior = probe.probe_dataset(20_000, jax.random.PRNGKey(0))  # 1000 episodes of 20 steps
    return data, (POLICY, behavior)


@pytest.mark.parametrize("cls", [FQE, DR])
def test_values_land_near_the_exact_ones(logged, cls):
    data, behavior = logged
    exact = probe.probe_value(TARGETS)
    estimator = cls.fit(data, POLICY, jax.random.PRNGKey(1), task=TASK, behavior=behavior)
    values = estimator.estimate(TARGETS, jax.random.PRNGKey(2))[0]
    assert values.shape == (3,)
    assert np.all(np.abs(values - exact) < TOLERANCE), (values, exact)
    np.testing.assert_array_equal(np.argsort(values), np.argsort(exact))


def test_horizon_sum_and_config_checks():
    np.testing.assert_allclose(horizon_sum(np.array([0, 1, 3]), 0.5), [0.0, 1.0, 1.75], rtol=1e-6)
    np.testing.assert_allclose(horizon_sum(np.array([0, 4]), 1.0), [0.0, 4.0])
    for bad in ({"polyak": 0.0}, {"steps": 0}, {"twin": "max"}, {"activation": "cube"}):
        with pytest.raises(ValueError):
            CriticConfig(5, **bad)


def test_bad_inputs_raise(logged):
    data, behavior = logged
    with pytest.raises(ValueError, match="gamma is needed"):
        FQE.fit(data, POLICY, jax.random.PRNGKey(0), horizon=5)
    with pytest.raises(ValueError, match="n_init"):
        FQE.fit(data, POLICY, jax.random.PRNGKey(0), task=TASK, n_init=0)
    with pytest.raises(ValueError, match="n_action_samples"):
        DR.fit(data, POLICY, jax.random.PRNGKey(0), task=TASK, behavior=behavior, n_action_samples=0)
    with pytest.raises(TypeError, match="Transitions"):
        FQE.fit({"observations": data.observations}, POLICY, jax.random.PRNGKey(0), task=TASK)

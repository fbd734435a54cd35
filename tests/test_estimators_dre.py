"""DRE (time-indexed kernel density ratios) on the probe task against its exact V^π; kernel pieces; bad input."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from stitch_jax.envs import probe
from stitch_jax.estimators.dre import DRE, laplace_kernel, median_distance

TASK, POLICY = probe.make_probe(), probe.PROBE_POLICY
TARGETS = probe.linear_gaussian_params([[-0.3, -0.4], [-0.5, -0.6], [-0.1, -0.3]], [0.0, 0.1, -0.1],
                                       np.log([0.6, 0.5, 0.45]))
# Tolerance: exact values are 8.96, 9.77, 9.48. With the default 3000 steps the errors here were +0.36/+0.48/+0.40
# (a shared upward shift; over other seeds and targets 0.1-0.45, and under 0.25 with 6000 steps: minibatch MMD
# noise and kernel smoothing); 0.6 is about 6% of V. The ranking check (closest pair 0.29 apart) holds because
# the error is mostly a common shift.
TOLERANCE = 0.6


def test_values_land_near_the_exact_ones():
    data, _ = probe.probe_dataset(20_000, jax.random.PRNGKey(0))
    exact = probe.probe_value(TARGETS)
    values = DRE.fit(data, POLICY, jax.random.PRNGKey(1), task=TASK).estimate(TARGETS, jax.random.PRNGKey(2))[0]
    assert np.all(np.abs(values - exact) < TOLERANCE), (values, exact)
    np.testing.assert_array_equal(np.argsort(values), np.argsort(exact))


def test_kernel_and_bandwidth():
    x = jnp.array([[0.0, 0.0], [3.0, 4.0]])
    y = jnp.array([[0.0, 0.0]])
    np.testing.assert_allclose(laplace_kernel(x, y, 2.0)[:, 0], [1.0, np.exp(-2.5)], rtol=1e-5)
    np.testing.assert_allclose(median_distance(np.array([[0.0], [1.0], [3.0]])), 2.0)


def test_bad_inputs_raise():
    data, _ = probe.probe_dataset(200, jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match="bandwidth"):
        DRE.fit(data, POLICY, jax.random.PRNGKey(0), task=TASK, bandwidth=-1.0)
    with pytest.raises(ValueError, match="n_times"):
        DRE.fit(data, POLICY, jax.random.PRNGKey(0), task=TASK, n_times=0)

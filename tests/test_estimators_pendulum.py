"""Every baseline end to end on the committed pendulum suite (all 10 targets, behavior known, short training)."""

import jax
import numpy as np
import pytest

import stitch_jax.estimators as estimators
from stitch_jax.suites import load_suite

QUICK = {"Naive": {}, "PDIS": {}, "WPDIS": {}, "FQE": {"steps": 50}, "DR": {"steps": 50}, "DRE": {"steps": 50}}


@pytest.fixture(scope="module")
def suite_and_data():
    suite = load_suite("pendulum")
    return suite, suite.dataset(10_000)  # the recipe's dataset stream: 50 episodes of 200 steps


@pytest.mark.parametrize("name", sorted(QUICK))
def test_runs_on_the_pendulum_suite(suite_and_data, name):
    suite, data = suite_and_data
    estimator = getattr(estimators, name).fit(data, suite.policy, jax.random.PRNGKey(0), task=suite.task,
                                              behavior=(suite.policy, suite.behavior_params), progress=False,
                                              **QUICK[name])
    assert isinstance(estimator, estimators.Estimator) and estimator.name == name.lower()
    values = estimator.estimate(suite.target_params, jax.random.PRNGKey(1))
    assert values.shape == (1, suite.n_targets) and np.all(np.isfinite(values))


def test_naive_recovers_the_behavior_value(suite_and_data):
    """The logged episodes are behavior rollouts from the reset distribution: Naive is the behavior's own value,
    within 4 combined standard errors of the suite's behavior oracle."""
    suite, data = suite_and_data
    naive = estimators.Naive.fit(data, suite.policy, jax.random.PRNGKey(0), task=suite.task, resample=False)
    returns = naive.estimate_samples(suite.target_params, jax.random.PRNGKey(1))[0, 0]
    se = np.hypot(returns.std() / np.sqrt(returns.size), suite.behavior_se)
    assert returns.size == 50 and abs(returns.mean() - suite.behavior_value) < 4 * se

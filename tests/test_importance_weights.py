"""Importance weights in log space: PDIS, WPDIS and DR return numbers on data mixing two policies (behavior
cloned) in 768-step episodes, where the uncapped weights leave float32; where no cap binds, the estimates are the
product form's; the effective sample size has its known extremes."""

import dataclasses

import jax
import numpy as np

from stitch_jax.data import Transitions
from stitch_jax.envs import make_dataset, probe
from stitch_jax.estimators import DR, PDIS, WPDIS
from stitch_jax.estimators.logged import FLOAT32_LOG_MAX, logged_episodes
from stitch_jax.suites import load_suite

QUICK_CRITIC = {"steps": 20, "hidden": (16, 16), "n_action_samples": 1}


def test_a_mixture_of_behavior_and_best_target_data_in_768_step_episodes():
    """Episodes of 768 steps (the MJX tasks' horizon), half logged by the pendulum suite's behavior and half by its
    best target, the behavior cloned from all of them (what a user without the logging policy has): on the best
    target's own episodes the cumulative ratios to the clone pass e^88, beyond float32, and PDIS's reference
    per-step clip (−4, 2) alone allows e^1536. PDIS, WPDIS and DR still return numbers for the worst and the best
    target: PDIS and DR through their float32 cap, WPDIS through self-normalisation in log space (no cap)."""
    from stitch_jax.policies import fit_behavior_cloning

    suite = load_suite("pendulum")
    task = dataclasses.replace(suite.task, horizon=768, max_episode_steps=768)
    best = jax.tree.map(lambda x: x[-1], suite.target_params)
    data = Transitions.concatenate([make_dataset(task, suite.policy, p, 2 * 768, jax.random.PRNGKey(i))
                                    for i, p in enumerate((suite.behavior_params, best))])
    assert data.episodes().lengths.tolist() == [768] * 4
    clone = fit_behavior_cloning(data, jax.random.PRNGKey(0), hidden=(32,), steps=300, progress=False)
    targets = jax.tree.map(lambda x: x[np.array([0, 9])], suite.target_params)
    for cls, extra in ((PDIS, {}), (WPDIS, {}), (DR, QUICK_CRITIC)):
        estimator = cls.fit(data, suite.policy, jax.random.PRNGKey(1), task=task, behavior=clone, progress=False,
                            **extra)
        values = estimator.estimate(targets, jax.random.PRNGKey(2))
        assert values.shape == (1, 2) and np.all(np.isfinite(values)), (cls.__name__, values)
        largest = estimator.weight_diagnostics(targets)["max_log_weight"][1]
        assert largest > FLOAT32_LOG_MAX, (cls.__name__, largest)
        if cls is WPDIS:
            assert estimator.max_log_weight is None
        else:
            assert estimator.max_log_weight < FLOAT32_LOG_MAX - np.log(2 * estimator.episodes.n_episodes)
        if cls is PDIS:
            assert estimator.log_ratio_clip == (-4.0, 2.0)  # the reference clip, by default


def test_where_no_cap_binds_the_estimates_are_the_product_form():
    """On the probe task (unclipped ratios, 20 steps) the default caps of PDIS and DR lie above every weight (so
    they change nothing), and PDIS's per-episode values equal Σ_t γᵗ r_t Π_{k≤t} ρ_k as a float64 product."""
    task, policy = probe.make_probe(), probe.PROBE_POLICY
    targets = probe.linear_gaussian_params([[-0.5, -0.6], [-0.1, -0.3]], [0.1, -0.1], np.log([0.5, 0.45]))
    data, behavior = probe.probe_dataset(2_000, jax.random.PRNGKey(0))
    pdis = PDIS.fit(data, policy, jax.random.PRNGKey(1), task=task, behavior=(policy, behavior),
                    log_ratio_clip=None, resample=False)
    per_episode = pdis.estimate_samples(targets, jax.random.PRNGKey(2))[0]
    assert np.all(pdis.weight_diagnostics(targets)["max_log_weight"] < pdis.max_log_weight)  # the cap does not bind
    episodes = logged_episodes(data, task.horizon)
    obs, act = np.asarray(episodes.observations, np.float64), np.asarray(episodes.actions, np.float64)
    rewards, mask = np.asarray(episodes.rewards, np.float64), np.asarray(episodes.mask, np.float64)

    def density(p):  # the linear-Gaussian log-density in float64
        mean = obs @ p["mean"]["kernel"].astype(np.float64) + p["mean"]["bias"].astype(np.float64)
        log_std = p["log_std"]["bias"].astype(np.float64)
        return np.sum(-0.5 * ((act - mean) / np.exp(log_std)) ** 2 - log_std - 0.5 * np.log(2 * np.pi), axis=-1)

    ratios = np.exp(np.stack([density(jax.tree.map(lambda x: np.asarray(x[i]), targets)) for i in range(2)])
                    - density(jax.tree.map(np.asarray, behavior)))
    weights = np.cumprod(np.where(mask > 0, ratios, 1.0), axis=2)
    want = np.sum(weights * rewards * mask * task.gamma ** np.arange(mask.shape[1]), axis=2)
    np.testing.assert_allclose(per_episode, want, rtol=2e-4, atol=1e-4)

    dr = DR.fit(data, policy, jax.random.PRNGKey(1), task=task, behavior=(policy, behavior), **QUICK_CRITIC)
    assert np.all(dr.weight_diagnostics(targets)["max_log_weight"] < dr.max_log_weight)

    diagnostics = pdis.weight_diagnostics(jax.tree.map(lambda *x: np.stack(x), behavior, behavior))
    np.testing.assert_allclose(diagnostics["ess"], episodes.n_episodes, rtol=1e-5)  # equal weights: ESS = E
    np.testing.assert_array_equal(diagnostics["capped_fraction"], 0.0)
    capped = pdis.replace(max_log_weight=-1.0).weight_diagnostics(targets)
    assert np.all(capped["capped_fraction"] > 0)
    assert np.all((1.0 <= pdis.weight_diagnostics(targets)["ess"]) & (pdis.weight_diagnostics(targets)["ess"] < 100))

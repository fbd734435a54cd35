"""Naive, PDIS and WPDIS on the probe task, against its exact V^π; episode handling and bad inputs."""

import jax
import numpy as np
import pytest

from stitch_jax.envs import make_dataset, probe
from stitch_jax.estimators.importance import PDIS, WPDIS
from stitch_jax.estimators.logged import logged_episodes
from stitch_jax.estimators.naive import Naive

TASK, POLICY = probe.make_probe(), probe.PROBE_POLICY
# targets near the behavior (gain (-0.3, -0.4), σ 0.6) with σ <= 0.6, so importance weights have finite variance
TARGETS = probe.linear_gaussian_params([[-0.3, -0.4], [-0.5, -0.6], [-0.1, -0.3]], [0.0, 0.1, -0.1],
                                       np.log([0.6, 0.5, 0.45]))


@pytest.fixture(scope="module")
def logged():
    data, behavior = probe.probe_dataset(40_000, jax.random.PRNGKey(0))  # 2000 episodes of 20 steps
    return data, (POLICY, behavior)


def test_pdis_is_unbiased_on_a_short_horizon(logged):
    """Unclipped PDIS over all episodes (no resampling) at H = 3: within 4 standard errors of the exact V^π,
    while Naive, which ignores the target, misses some target by more than that."""
    data, behavior = logged
    exact = probe.probe_value(TARGETS, horizon=3)
    pdis = PDIS.fit(data, POLICY, jax.random.PRNGKey(1), task=TASK, behavior=behavior, horizon=3,
                    log_ratio_clip=None, resample=False)
    per_episode = pdis.estimate_samples(TARGETS, jax.random.PRNGKey(2))[0]          # [P, E]
    se = per_episode.std(axis=1) / np.sqrt(per_episode.shape[1])
    assert per_episode.shape == (3, 2000)
    assert np.all(np.abs(per_episode.mean(axis=1) - exact) < 4 * se), (per_episode.mean(axis=1), exact, se)
    naive = Naive.fit(data, POLICY, jax.random.PRNGKey(1), task=TASK, horizon=3, resample=False)
    naive_value = naive.estimate(TARGETS, jax.random.PRNGKey(2))[0]
    assert np.allclose(naive_value, naive_value[0])  # the same for every target
    assert np.max(np.abs(naive_value - exact) / se) > 4


def test_full_horizon_estimates_land_near_the_exact_values(logged):
    """H = 20 with 2000 episodes. Unclipped PDIS: within 4 standard errors (its per-episode spread). WPDIS: within
    4 bootstrap standard errors (spread over 8 resampled trials) plus 0.05 for its O(1/E) self-normalisation bias."""
    data, behavior = logged
    exact = probe.probe_value(TARGETS)
    pdis = PDIS.fit(data, POLICY, jax.random.PRNGKey(1), task=TASK, behavior=behavior, log_ratio_clip=None,
                    resample=False)
    per_episode = pdis.estimate_samples(TARGETS, jax.random.PRNGKey(2))[0]
    se = per_episode.std(axis=1) / np.sqrt(per_episode.shape[1])
    assert np.all(np.abs(per_episode.mean(axis=1) - exact) < 4 * se), (per_episode.mean(axis=1), exact, se)
    wpdis = WPDIS.fit(data, POLICY, jax.random.PRNGKey(1), task=TASK, behavior=behavior, log_ratio_clip=None)
    trials = wpdis.estimate(TARGETS, jax.random.PRNGKey(3), trials=8)              # [8, P]
    boot_se = trials.std(axis=0)
    assert np.all(boot_se > 0)  # resampling makes the trials differ
    assert np.all(np.abs(trials.mean(axis=0) - exact) < 4 * boot_se + 0.05), (trials.mean(axis=0), exact, boot_se)
    assert wpdis.log_ratio_clip is None and PDIS.fit(data, POLICY, jax.random.PRNGKey(1), task=TASK,
                                                     behavior=behavior).log_ratio_clip == (-4.0, 2.0)


def test_tight_clipping_pulls_pdis_towards_the_behavior_value(logged):
    """With log-ratios clipped to ±1e-3 the weights are ≈ 1, so PDIS ≈ Naive (the behavior's own value)."""
    data, behavior = logged
    key = jax.random.PRNGKey(4)
    clipped = PDIS.fit(data, POLICY, key, task=TASK, behavior=behavior, log_ratio_clip=(-1e-3, 1e-3),
                       resample=False).estimate(TARGETS, key)[0]
    naive = Naive.fit(data, POLICY, key, task=TASK, resample=False).estimate(TARGETS, key)[0]
    np.testing.assert_allclose(clipped, naive, rtol=0.03)


def test_behavior_cloning_stands_in_for_an_unknown_behavior(logged):
    """behavior=None clones a linear Gaussian from the data; its PDIS lands within 5% of the known-behavior PDIS."""
    data, behavior = logged
    key = jax.random.PRNGKey(6)
    known = PDIS.fit(data, POLICY, key, task=TASK, behavior=behavior, resample=False).estimate(TARGETS, key)[0]
    cloned = PDIS.fit(data, POLICY, key, task=TASK, resample=False, progress=False,
                      bc_kwargs={"hidden": (), "steps": 1500, "learning_rate": 1e-2}).estimate(TARGETS, key)[0]
    np.testing.assert_allclose(cloned, known, rtol=0.05)


def test_naive_is_the_mean_discounted_return_cut_at_the_horizon():
    """420 rows = 20 streams of 21 steps: 20 full 20-step episodes and 20 one-step cut-offs (timeouts, dropped)."""
    behavior = probe.linear_gaussian_params(probe.BEHAVIOR_GAIN, 0.0, probe.BEHAVIOR_LOG_STD)
    data = make_dataset(TASK, POLICY, behavior, 420, jax.random.PRNGKey(5), n_envs=20)
    episodes = data.episodes()
    assert sorted(set(episodes.lengths.tolist())) == [1, 20]
    full = episodes.lengths == 20
    gamma, H = 0.9, 7
    want = np.mean((episodes.rewards[full, :H] * gamma ** np.arange(H)).sum(axis=1))
    naive = Naive.fit(data, POLICY, jax.random.PRNGKey(0), horizon=H, gamma=gamma, resample=False)
    np.testing.assert_allclose(naive.estimate(TARGETS, jax.random.PRNGKey(0)), want, rtol=1e-5)
    assert logged_episodes(data, H).n_episodes == 20 and logged_episodes(data, 1).n_episodes == 40
    trials = Naive.fit(data, POLICY, jax.random.PRNGKey(0), task=TASK).estimate(TARGETS, jax.random.PRNGKey(1),
                                                                                   trials=2)
    assert trials.shape == (2, 3) and not np.allclose(trials[0], trials[1])


def test_bad_inputs_raise(logged):
    data, behavior = logged
    with pytest.raises(ValueError, match="horizon is needed"):
        Naive.fit(data, POLICY, jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match="obs_dim/act_dim"):
        PDIS.fit(data, probe.GaussianPolicy(3, 1), jax.random.PRNGKey(0), task=TASK, behavior=behavior)
    with pytest.raises(ValueError, match="log_ratio_clip"):
        WPDIS.fit(data, POLICY, jax.random.PRNGKey(0), task=TASK, behavior=behavior, log_ratio_clip=(2.0, -6.0))
    with pytest.raises(TypeError, match="behavior"):
        PDIS.fit(data, POLICY, jax.random.PRNGKey(0), task=TASK, behavior=POLICY)
    cut, _ = probe.probe_dataset(30, jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match="no complete episode"):
        Naive.fit(cut, POLICY, jax.random.PRNGKey(0), horizon=30, gamma=0.9)


def test_episode_log_prob_in_batches_equals_the_whole_array(logged, monkeypatch):
    """The batched density (`EPISODE_BATCH` episodes at a time, here 7 so the last batch is partial) equals the
    policy's log-density on all episodes at once, and PDIS gives the same estimate either way."""
    from stitch_jax.estimators import logged as logged_module

    data, (policy, params) = logged
    episodes = logged_episodes(data, 20)
    whole = np.where(episodes.mask > 0, policy.log_prob(params, episodes.observations, episodes.actions), 0.0)
    pdis = PDIS.fit(data, POLICY, jax.random.PRNGKey(1), task=TASK, behavior=(policy, params), horizon=20)
    reference = pdis.estimate(TARGETS, jax.random.PRNGKey(2), trials=2)
    monkeypatch.setattr(logged_module, "EPISODE_BATCH", 7)
    batched = logged_module.episode_log_prob(policy, params, episodes)
    assert batched.shape == whole.shape == (2000, 20)
    np.testing.assert_allclose(batched, whole, rtol=1e-6, atol=1e-6)
    small_batches = PDIS.fit(data, POLICY, jax.random.PRNGKey(1), task=TASK, behavior=(policy, params), horizon=20)
    np.testing.assert_allclose(small_batches.estimate(TARGETS, jax.random.PRNGKey(2), trials=2), reference,
                               rtol=1e-5, atol=1e-6)


def test_capped_log_weights_truncate_importance_sampling(logged):
    """`max_log_weight` caps every cumulative log-weight: known values on a small array; on 768 steps of the
    reference hi clip (2) the uncapped weights leave float32 and the capped ones stay finite; a cap above every
    probe weight leaves PDIS unchanged, and a cap of −30 (weights ≤ e^−30) drives it to 0; "ionides" is ½·log E.
    """
    import jax.numpy as jnp

    from stitch_jax.estimators.logged import cumulative_log_weights

    np.testing.assert_allclose(cumulative_log_weights(jnp.array([[1.0, 1.0, -3.0, 1.0]]), 1.5),
                               [[1.0, 1.5, -1.0, 0.0]])
    long = jnp.full((2, 768), 2.0)
    float32_max_log = np.log(np.finfo(np.float32).max)
    assert float(cumulative_log_weights(long, None).max()) > float32_max_log
    assert float(cumulative_log_weights(long, 80.0).max()) == 80.0 < float32_max_log
    data, behavior = logged
    key = jax.random.PRNGKey(5)
    fit = lambda cap: PDIS.fit(data, POLICY, key, task=TASK, behavior=behavior, log_ratio_clip=None,  # noqa: E731
                               max_log_weight=cap, resample=False).estimate(TARGETS, key)[0]
    uncapped = fit(None)
    np.testing.assert_allclose(fit(80.0), uncapped, rtol=1e-6)
    np.testing.assert_allclose(fit(-30.0), 0.0, atol=1e-9)
    assert np.all(np.abs(uncapped) > 1.0)
    assert PDIS.fit(data, POLICY, key, task=TASK, behavior=behavior,
                    max_log_weight="ionides").max_log_weight == pytest.approx(0.5 * np.log(2000))
    with pytest.raises(ValueError, match="max_log_weight"):
        PDIS.fit(data, POLICY, key, task=TASK, behavior=behavior, max_log_weight=200.0)

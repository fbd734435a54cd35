"""2-D toy (spec §8): dynamics, datasets, policies (per-row switching), and the two effects of the figures:
windowed stitching beats the full-trajectory model on the switching target; negative guidance vs target-only.

The effect tests train small models once per module (the figures' configs at smaller sizes) and measure with a
fixed seed; `stitch_jax.toy_figures.write_toy_figures` is the full-size run.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from stitch_jax.data import Transitions
from stitch_jax.envs import toy
from stitch_jax.policies import score


# ------------------------------------------------------------------ environment, datasets, policies

def test_step_moves_k_along_the_angle():
    obs = jnp.array([[0.0, 0.0], [1.0, 2.0]])
    angle = jnp.array([[0.0], [math.pi / 2]])
    np.testing.assert_allclose(toy.step(obs, angle), [[0.05, 0.0], [1.0, 2.05]], atol=1e-6)
    with pytest.raises(ValueError, match="an angle"):
        toy.step(obs, jnp.zeros((2, 2)))


def test_rollout_dataset_layout_and_deterministic_dynamics():
    data = toy.stitching_dataset(jax.random.PRNGKey(0), n_rollouts=30, length=128)
    assert isinstance(data, Transitions) and len(data) == 2 * 30 * 128
    assert (data.obs_dim, data.act_dim) == (2, 1)
    ep = data.episodes()
    assert ep.observations.shape == (60, 128, 2) and (ep.lengths == 128).all()
    assert ep.timeouts[:, -1].all() and not ep.timeouts[:, :-1].any() and not data.terminals.any()
    np.testing.assert_array_equal(ep.observations[:30, 0], 0.0)
    np.testing.assert_array_equal(ep.observations[30:, 0], [[0.0, 4.5]] * 30)
    # the stored (noisy) angle reproduces the next state exactly, and the states chain within episodes
    np.testing.assert_allclose(toy.step(data.observations, data.actions), data.next_observations, atol=1e-5)
    np.testing.assert_allclose(ep.observations[:, 1:], ep.next_observations[:, :-1], atol=1e-6)
    # logged angles: policy std 0.2 and heading noise 0.2 combine to sqrt(0.08)
    up, down = ep.actions[:30].ravel(), ep.actions[30:].ravel()
    assert abs(up.mean() - math.pi / 4) < 0.02 and abs(down.mean() + math.pi / 4) < 0.02
    assert abs(up.std() - math.sqrt(0.08)) < 0.01
    # the "X": up-right episodes end near (4.5, 4.5) (E cos(a+β) = cos(π/4)·e^{-0.04}), down-right near (4.5, 0)
    shrink = 127 * 0.05 * math.cos(math.pi / 4) * math.exp(-0.04)
    np.testing.assert_allclose(ep.observations[:30, -1].mean(0), [shrink, shrink], atol=0.15)
    np.testing.assert_allclose(ep.observations[30:, -1].mean(0), [shrink, 4.5 - shrink], atol=0.15)


def test_overlap_dataset_heading():
    data = toy.overlap_dataset(jax.random.PRNGKey(1), n_rollouts=200, length=64)
    ep = data.episodes()
    assert ep.observations.shape == (200, 64, 2)
    assert abs(float(data.actions.mean()) - math.pi / 100) < 0.01
    assert abs(float(toy.heading(ep.observations).mean()) - math.pi / 100) < 0.01


def test_angle_policy_exact_density_and_score():
    policy, params = toy.overlap_target()
    obs = jnp.zeros((3, 2))
    act = jnp.array([[0.0], [0.3], [-0.5]])
    mu, sigma = -math.pi / 100, 0.2
    expected = -0.5 * ((act[:, 0] - mu) / sigma) ** 2 - math.log(sigma) - 0.5 * math.log(2 * math.pi)
    np.testing.assert_allclose(policy.log_prob(params, obs, act), expected, rtol=1e-5)
    np.testing.assert_allclose(score(policy, params, obs, act), (mu - act) / sigma ** 2, rtol=1e-4)
    np.testing.assert_allclose(policy.mean_action(params, obs), np.full((3, 1), mu), rtol=1e-6)
    samples = policy.sample(params, jnp.zeros((20000, 2)), jax.random.PRNGKey(2))
    assert samples.shape == (20000, 1)
    assert abs(float(samples.mean()) - mu) < 0.01 and abs(float(samples.std()) - sigma) < 0.01
    logged = toy.logged_action_params(params)
    np.testing.assert_allclose(logged["sigma"], math.sqrt(0.08), rtol=1e-6)
    with pytest.raises(ValueError, match="sigma > 0"):
        toy.AnglePolicy.make_params(0.0, -1.0)
    with pytest.raises(ValueError, match=r"\(x, y\)"):
        policy.log_prob(params, jnp.zeros((3, 3)), act)


def test_switching_policy_decides_per_row():
    policy, params = toy.stitching_target()
    # a mixed batch: rows left and right of x = 2, with the same action
    obs = jnp.array([[0.0, 0.0], [2.5, 1.0], [1.99, 3.0], [2.0, 0.0], [4.0, 4.0]])
    act = jnp.full((5, 1), 0.1)
    left = np.array([True, False, True, False, False])
    up, down = toy.AnglePolicy(), toy.AnglePolicy()
    lp_up = np.asarray(up.log_prob(params["first"], obs, act))
    lp_down = np.asarray(down.log_prob(params["second"], obs, act))
    np.testing.assert_allclose(policy.log_prob(params, obs, act), np.where(left, lp_up, lp_down), rtol=1e-6)
    # one row at a time gives the same values (the reference's broadcast mixed rows here)
    rowwise = np.array([float(policy.log_prob(params, obs[i:i + 1], act[i:i + 1])[0]) for i in range(5)])
    np.testing.assert_allclose(policy.log_prob(params, obs, act), rowwise, rtol=1e-6)
    np.testing.assert_allclose(policy.mean_action(params, obs)[:, 0], np.where(left, math.pi / 4, -math.pi / 4),
                               rtol=1e-6)
    g = np.asarray(score(policy, params, obs, act))[:, 0]
    np.testing.assert_allclose(g, np.where(left, math.pi / 4 - 0.1, -math.pi / 4 - 0.1) / 0.04, rtol=1e-4)
    many = jnp.concatenate([jnp.zeros((4000, 2)), jnp.full((4000, 2), 3.0)])
    samples = np.asarray(policy.sample(params, many, jax.random.PRNGKey(3)))[:, 0]
    assert abs(samples[:4000].mean() - math.pi / 4) < 0.02 and abs(samples[4000:].mean() + math.pi / 4) < 0.02


def test_expected_path_is_a_caret():
    policy, params = toy.stitching_target()
    path = np.asarray(toy.expected_path(policy, params, jnp.zeros(2), 127))
    assert path.shape == (128, 2)
    top = path[:, 1].argmax()
    assert abs(path[top, 0] - 2.0) < 0.05 and abs(path[top, 1] - 2.0) < 0.05
    step = 0.05 * math.cos(math.pi / 4)
    np.testing.assert_allclose(path[-1], [127 * step, (2 * top - 127) * step], atol=1e-4)
    np.testing.assert_allclose(toy.heading(path), math.atan2(path[-1, 1], path[-1, 0]), rtol=1e-5)
    with pytest.raises(ValueError, match="L >= 2"):
        toy.heading(jnp.zeros((3, 1, 2)))


def test_rollout_bad_inputs():
    policy, params = toy.overlap_behavior()
    with pytest.raises(ValueError, match=r"\[N, 2\]"):
        toy.rollout(policy, params, jnp.zeros((3,)), jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match="length"):
        toy.rollout(policy, params, jnp.zeros((3, 2)), jax.random.PRNGKey(0), length=0)
    with pytest.raises(ValueError, match="n_rollouts"):
        toy.overlap_dataset(jax.random.PRNGKey(0), n_rollouts=0)


# ------------------------------------------------------------------ the two effects

SEED = 0
N_ROLLOUTS = 150
FULL_STEPS = 400
WINDOW_STEPS = 800


@pytest.fixture(scope="module")
def figures():
    from stitch_jax import toy_figures

    return toy_figures


@pytest.fixture(scope="module")
def stitching(figures):
    return figures.run_stitching(jax.random.PRNGKey(SEED), N_ROLLOUTS, FULL_STEPS, WINDOW_STEPS, samples=32,
                                 progress=False)


def test_windowed_stitching_beats_full_trajectory_model(figures, stitching):
    expected = stitching["expected"]
    full = figures.endpoint_distance(stitching["full"], expected)
    windowed = figures.endpoint_distance(stitching["windowed"], expected)
    print(f"endpoint distance to the target's expected endpoint: full {full:.3f}, windowed {windowed:.3f}")
    # the full model is a sound model of its data: from (0, 0) it follows the up-right line to about (4.4, 4.4)
    np.testing.assert_allclose(stitching["full"][:, -1].mean(0), [4.4, 4.4], atol=0.6)
    # ... and so cannot stitch: its endpoints stay ~5 from the target's (4.5, -0.5)
    assert full > 3.5
    # the windowed model turns down after the switch and ends far closer to the target's endpoint
    assert windowed < 0.5 * full
    assert float(np.mean(stitching["windowed"][:, -1, 1])) < 1.5
    assert figures.path_distance(stitching["windowed"], expected) < 0.5 * figures.path_distance(
        stitching["full"], expected)


def test_negative_guidance_heading_is_closer_to_the_target(figures):
    # same model config and data size as the stitching full model (one compilation for both)
    res = figures.run_overlap(jax.random.PRNGKey(SEED + 1), N_ROLLOUTS, FULL_STEPS, samples=256, progress=False,
                              extras=False)
    target = toy.OVERLAP_TARGET_MU
    no_neg = np.asarray(toy.heading(res["no_neg"][0]))
    neg = np.asarray(toy.heading(res["neg"][0]))
    se = math.hypot(no_neg.std() / math.sqrt(len(no_neg)), neg.std() / math.sqrt(len(neg)))
    print(f"mean heading: target only {no_neg.mean():+.4f}, with negative {neg.mean():+.4f}, target {target:+.4f}, "
          f"s.e. of the difference {se:.4f}")
    # both guided variants point below the behavior's heading (+pi/100), the negative one further, by > 3 s.e.
    assert no_neg.mean() < toy.OVERLAP_BEHAVIOR_MU and neg.mean() < no_neg.mean() - 3 * se
    assert abs(neg.mean() - target) < abs(no_neg.mean() - target) - 3 * se

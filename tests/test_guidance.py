"""Guidance semantics (spec §3): closed forms of the guide under the reference settings."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from stitch_jax.diffusion.guidance import GuidanceConfig, adaptive_factor, guide_actions, guide_direction
from conftest import unit_gaussian_score


def test_d4rl_closed_form():
    rng = np.random.default_rng(0)
    a = rng.normal(0, 2, (64, 3)).astype(np.float32)
    m_pi = rng.uniform(-1, 1, 3).astype(np.float32)
    m_beta = rng.uniform(-1, 1, 3).astype(np.float32)
    s = np.zeros((64, 5), np.float32)
    guide = guide_direction(GuidanceConfig.d4rl(), s, a, unit_gaussian_score(m_pi), unit_gaussian_score(m_beta))
    expected = 0.5 * (np.clip(m_pi - a, -1, 1) - np.clip(0.5 * (m_beta - a), -1, 1))
    np.testing.assert_allclose(guide, expected, rtol=1e-6, atol=1e-6)
    assert np.mean(np.abs(m_pi - a) > 1) > 0.2  # the clip is exercised


def test_d4rl_step_from_behavior_mean_lands_halfway():
    m_pi, m_beta = np.array([0.3, -0.2]), np.array([0.1, 0.1])
    a = m_beta[None].astype(np.float32)
    guide = guide_direction(GuidanceConfig.d4rl(), np.zeros((1, 2)), a, unit_gaussian_score(m_pi),
                            unit_gaussian_score(m_beta))
    np.testing.assert_allclose(a + guide, 0.5 * (m_pi + m_beta)[None], atol=1e-6)


def test_one_dim_normalised_scores_become_signs():
    a = np.array([[-2.0], [-0.5], [0.2], [0.9], [3.0]], np.float32)
    s = np.zeros((5, 3), np.float32)
    pend = guide_direction(GuidanceConfig.pendulum(), s, a, unit_gaussian_score(0.5), None)
    np.testing.assert_allclose(pend, 0.1 * np.sign(0.5 - a), atol=1e-6)
    acro = guide_direction(GuidanceConfig.acrobot(), s, a, unit_gaussian_score(1.0), unit_gaussian_score(-1.0))
    # ±1 between the two means, exactly 0 outside them (up to the 1e-6 in the normalisation)
    np.testing.assert_allclose(acro, 0.5 * (np.sign(1.0 - a) - np.sign(-1.0 - a)), atol=1e-5)
    np.testing.assert_allclose(np.asarray(acro)[[0, 4]], 0.0, atol=1e-5)


def test_row_normalisation_is_per_row_l2_over_action_dims():
    rng = np.random.default_rng(1)
    g = rng.normal(0, 5, (7, 4)).astype(np.float32)
    cfg = GuidanceConfig(action_scale=0.3, use_neg_grad=False, normalize_grad=True, clamp=False)
    guide = guide_direction(cfg, np.zeros((7, 2)), np.zeros((7, 4)), lambda o, a: jnp.asarray(g), None)
    np.testing.assert_allclose(guide, 0.3 * g / (np.linalg.norm(g, axis=-1, keepdims=True) + 1e-6), rtol=1e-6)
    # with negative guidance the behavior score is normalised too and then scaled by ratio
    gb = rng.normal(0, 5, (7, 4)).astype(np.float32)
    cfg = GuidanceConfig(action_scale=1.0, ratio=0.25, use_neg_grad=True, normalize_grad=True, clamp=False)
    guide = guide_direction(cfg, np.zeros((7, 2)), np.zeros((7, 4)), lambda o, a: jnp.asarray(g),
                            lambda o, a: jnp.asarray(gb))
    unit = lambda x: x / (np.linalg.norm(x, axis=-1, keepdims=True) + 1e-6)  # noqa: E731
    np.testing.assert_allclose(guide, unit(g) - 0.25 * unit(gb), rtol=1e-5, atol=1e-6)


def test_ratio_ignored_without_normalisation_reference_quirk():
    g, gb = jnp.array([[2.0, -1.0]]), jnp.array([[0.5, 4.0]])
    outs = [guide_direction(GuidanceConfig(action_scale=0.5, ratio=r, use_neg_grad=True, normalize_grad=False),
                            jnp.zeros((1, 1)), jnp.zeros((1, 2)), lambda o, a: g, lambda o, a: gb)
            for r in (0.1, 0.9)]
    np.testing.assert_allclose(outs[0], 0.5 * (g - gb))
    np.testing.assert_allclose(outs[1], outs[0])


def test_target_only_clamp_branch():
    g = jnp.array([[3.0, -0.2, -7.0]])
    cfg = GuidanceConfig(action_scale=2.0, l_inf=0.5, use_neg_grad=False, normalize_grad=True, clamp=True)
    guide = guide_direction(cfg, jnp.zeros((1, 1)), jnp.zeros((1, 3)), lambda o, a: g, None)
    np.testing.assert_allclose(guide, [[1.0, -0.4, -1.0]])


def test_adaptive_factor_endpoints():
    D = 256
    np.testing.assert_allclose(adaptive_factor(D - 1, D), 0.5 * (1 + np.cos(np.pi / D)), rtol=1e-6)
    assert float(adaptive_factor(D - 1, D)) > 0.9999
    np.testing.assert_allclose(adaptive_factor(0, D), 0.0, atol=1e-7)
    np.testing.assert_allclose(adaptive_factor(D // 2, D), 0.5, atol=1e-6)


def test_k_guide_repeats_recompute_scores_and_adaptive_scales_each():
    m_pi, scale, D, t = 0.8, 0.3, 10, 7
    cfg = GuidanceConfig(action_scale=scale, use_neg_grad=False, normalize_grad=False, clamp=False, k_guide=3,
                         adaptive=True)
    m = jnp.asarray(np.random.default_rng(2).normal(0, 1, (5, 4, 3)), jnp.float32)
    cond = jnp.full((5, 2), 9.0)
    out = guide_actions(cfg, m, cond, 2, unit_gaussian_score(m_pi), None, t, D)
    step = scale * float(adaptive_factor(t, D))
    # a_{k+1} = a_k + step (m_pi − a_k)  =>  m_pi − a_3 = (1 − step)^3 (m_pi − a_0)
    np.testing.assert_allclose(m_pi - out[..., 2], (1 - step) ** 3 * (m_pi - m[..., 2]), rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(out[:, 0, :2], cond)
    np.testing.assert_array_equal(out[:, 1:, :2], m[:, 1:, :2])


def test_condition_first_switch_changes_row0_state_seen_by_score():
    m = jnp.zeros((1, 3, 2)).at[0, 0, 0].set(5.0)
    cond = jnp.array([[-1.0]])
    state_as_target = lambda obs, act: obs - act  # noqa: E731  (pulls a towards s)
    base = dict(action_scale=1.0, use_neg_grad=False, normalize_grad=False, clamp=False)
    ours = guide_actions(GuidanceConfig(**base), m, cond, 1, state_as_target, None, 0, 4)
    ref = guide_actions(GuidanceConfig(**base, condition_first=False), m, cond, 1, state_as_target, None, 0, 4)
    assert float(ours[0, 0, 1]) == -1.0  # guided at the true s_0
    assert float(ref[0, 0, 1]) == 5.0  # reference: guided at the un-inpainted posterior-mean state
    np.testing.assert_array_equal(ours[0, 0, 0], -1.0)
    np.testing.assert_array_equal(ref[0, 0, 0], -1.0)


def test_unguided_only_conditions():
    m = jnp.ones((2, 3, 4))
    out = guide_actions(GuidanceConfig.unguided(), m, jnp.zeros((2, 2)), 2, None, None, 0, 4)
    np.testing.assert_array_equal(out[:, 0, :2], 0.0)
    np.testing.assert_array_equal(out[:, 0, 2:], 1.0)
    np.testing.assert_array_equal(out[:, 1:], 1.0)


def test_numbers_traced_switches_static():
    cfg = GuidanceConfig.d4rl()
    assert len(jax.tree_util.tree_leaves(cfg)) == 3
    traces = []

    @jax.jit
    def f(c, a):
        traces.append(1)
        return guide_direction(c, jnp.zeros_like(a), a, unit_gaussian_score(0.0), unit_gaussian_score(1.0))

    a = jnp.ones((2, 2))
    f(cfg, a)
    f(cfg.replace(action_scale=0.1, ratio=0.2, l_inf=3.0), a)
    assert len(traces) == 1
    f(cfg.replace(clamp=False), a)
    assert len(traces) == 2


def test_bad_config_and_missing_behavior_score():
    with pytest.raises(ValueError, match="k_guide"):
        GuidanceConfig(k_guide=-1)
    with pytest.raises(ValueError, match="l_inf"):
        GuidanceConfig(l_inf=0.0)
    with pytest.raises(ValueError, match="finite"):
        GuidanceConfig(action_scale=float("nan"))
    with pytest.raises(TypeError, match="clamp"):
        GuidanceConfig(clamp=1)
    with pytest.raises(ValueError, match="behavior_score"):
        guide_direction(GuidanceConfig.d4rl(), jnp.zeros((1, 1)), jnp.zeros((1, 1)), unit_gaussian_score(0.0), None)


def _tanh_policy_score():
    """Autodiff score of a small tanh-Gaussian policy (pre-tanh mean ≈ 0, std ≈ 0.3)."""
    from stitch_jax.policies.gaussian import GaussianPolicy
    from stitch_jax.policies.scores import score

    policy = GaussianPolicy(obs_dim=2, act_dim=1, hidden=(8,))
    params = policy.init(jax.random.PRNGKey(0))
    params["log_std"]["bias"] = jnp.full((1,), -1.2)
    params["log_std"]["kernel"] = jnp.zeros_like(params["log_std"]["kernel"])
    return lambda obs, act: score(policy, params, obs, act, mode="autodiff")


def test_autodiff_tanh_score_is_flat_past_the_clip():
    """The tanh-Gaussian's log-density is flat past its ±(1 − 1e-6) clip, so its autodiff guide is exactly 0 there
    (actions that left [-1, 1] are not pulled back) and non-zero inside."""
    target = _tanh_policy_score()
    s = jnp.zeros((4, 2))
    a = jnp.array([[1.3], [-1.0], [-2.0], [0.1]])
    base = dict(action_scale=0.2, use_neg_grad=False, normalize_grad=True, clamp=False)
    plain = np.asarray(guide_direction(GuidanceConfig(**base), s, a, target, None))
    np.testing.assert_array_equal(plain[:3], 0.0)
    assert abs(plain[3, 0]) > 0.1


def test_new_switches_default_to_todays_behaviour():
    new = GuidanceConfig()
    assert new.reconstruction_scale == 0.0

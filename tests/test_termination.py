"""The learned termination model: survival weights, the fitted probability, and StitchOPE's expected-termination
values with a known answer."""

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_sampler import S, exact_moments
from test_stitch_ope import D, GAMMA, T_GEN, analytic_estimator, healthy_probability

from stitch_jax.data.transitions import Transitions
from stitch_jax.diffusion.guidance import GuidanceConfig
from stitch_jax.estimators.stitch import StitchOPE
from stitch_jax.termination import TerminationModel, survival_weights


def test_survival_weights_are_the_products_of_the_earlier_keep_probabilities():
    p = jnp.array([[0.5, 0.5, 0.0, 1.0, 0.3], [0.0, 0.0, 0.0, 0.0, 0.0]])
    np.testing.assert_allclose(survival_weights(p), [[1.0, 0.5, 0.25, 0.25, 0.0], [1, 1, 1, 1, 1]], atol=1e-6)


def flagged_data(n=4000, obs_dim=2, seed=0):
    """obs ~ U(-1, 1)^obs_dim; a transition is terminal iff obs[0] > 0.5 (about a quarter of them)."""
    rng = np.random.default_rng(seed)
    obs = rng.uniform(-1, 1, (n, obs_dim)).astype(np.float32)
    act = rng.uniform(-1, 1, (n, 1)).astype(np.float32)
    terminal = obs[:, 0] > 0.5
    return Transitions(obs, act, np.zeros(n), obs, terminal, np.zeros(n, bool))


def test_fitted_probability_separates_terminal_from_healthy_rows_and_bad_data_is_refused():
    model = TerminationModel.fit(flagged_data(), jax.random.PRNGKey(0), n_members=2, max_epochs=15, patience=15)
    p = np.asarray(model.predict(jnp.array([[0.9, 0.0], [0.0, 0.3], [-0.8, -0.5]]), jnp.zeros((3, 1))))
    assert p.shape == (3,) and np.all((p >= 0) & (p <= 1))
    assert p[0] > 0.8 and p[1] < 0.1 and p[2] < 0.1
    data = flagged_data()
    none = Transitions(data.observations, data.actions, data.rewards, data.next_observations,
                       np.zeros(len(data), bool), data.timeouts)
    with pytest.raises(ValueError, match="both terminal and non-terminal"):
        TerminationModel.fit(none, jax.random.PRNGKey(0))


@flax.struct.dataclass
class ConstantTermination:
    p: jnp.ndarray

    def predict(self, obs, act):
        return jnp.full(obs.shape[:-1], self.p)


def test_stitch_values_with_a_constant_termination_probability():
    """Each generated row is healthy with probability h (the analytic denoiser) and each transition ends the rollout
    with probability c besides: with reward ≡ 1, E[return] = Σ_t γᵗ hᵗ (1 − c)ᵗ."""
    h = healthy_probability(*exact_moments(D))
    estimator, params = analytic_estimator("full")
    key = jax.random.PRNGKey(1)
    c = 0.2
    weighted = estimator.replace(termination_model=ConstantTermination(jnp.float32(c)))
    got = weighted.estimate(params, key, trials=1)
    expected = sum((GAMMA * h * (1 - c)) ** t for t in range(T_GEN))
    assert expected < sum((GAMMA * h) ** t for t in range(T_GEN)) - 0.5
    np.testing.assert_allclose(got, expected, atol=0.1)
    wrong_dims = TerminationModel.fit(flagged_data(400, obs_dim=S + 1), jax.random.PRNGKey(0), n_members=1, max_epochs=1)
    with pytest.raises(ValueError, match="termination_model has obs_dim/act_dim"):
        StitchOPE(estimator.diffusion, estimator.reward, estimator.target_policy, guidance=GuidanceConfig.unguided(),
                  T_gen=T_GEN, init_states=np.zeros((1, S), np.float32), termination_model=wrong_dims)

"""Reward model: recovers a known smooth reward, early stopping keeps the best epoch, clear errors."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from stitch_jax.data import Transitions
from stitch_jax.reward import RewardModel, TrueReward


def known_reward(obs, act):
    return -jnp.sum(obs ** 2, axis=-1) - 0.1 * jnp.sum(act ** 2, axis=-1)


def make_transitions(n, seed, obs_dim=3, act_dim=2, noise=0.0, offset=0.0):
    rng = np.random.default_rng(seed)
    obs = rng.uniform(-1.0, 1.0, (n, obs_dim)).astype(np.float32) + offset
    act = rng.uniform(-1.0, 1.0, (n, act_dim)).astype(np.float32)
    rew = np.asarray(known_reward(obs, act)) + noise * rng.standard_normal(n).astype(np.float32)
    timeouts = np.zeros(n, bool)
    timeouts[99::100] = True
    return Transitions(obs, act, rew, obs + 0.01, np.zeros(n, bool), timeouts)


@pytest.fixture(scope="module")
def fitted():
    data = make_transitions(2000, seed=0)
    model, history = RewardModel.fit_with_history(data, jax.random.PRNGKey(0), n_members=3, batch_size=64,
                                                  max_epochs=60, patience=15)
    return model, history


def r_squared(pred, true):
    pred, true = np.asarray(pred), np.asarray(true)
    return 1.0 - np.sum((pred - true) ** 2) / np.sum((true - true.mean()) ** 2)


def test_recovers_known_reward_on_held_out_data(fitted):
    model, _ = fitted
    test = make_transitions(2000, seed=1)
    pred = model.predict(test.observations, test.actions)
    assert pred.shape == (2000,)
    assert r_squared(pred, test.rewards) > 0.95
    # raw units: the mean prediction matches the mean reward, not its z-score
    assert abs(float(pred.mean()) - float(test.rewards.mean())) < 0.05


def test_ensemble_mean_and_batch_shapes(fitted):
    model, _ = fitted
    test = make_transitions(24, seed=2)
    obs = test.observations.reshape(4, 6, 3)
    act = test.actions.reshape(4, 6, 2)
    members = model.predict_members(obs, act)
    assert model.n_members == 3 and members.shape == (3, 4, 6)
    np.testing.assert_allclose(model.predict(obs, act), members.mean(0), rtol=1e-5, atol=1e-6)
    # the members differ (different inits and bootstrap resamples) but agree closely on this smooth target
    assert float(jnp.std(members, axis=0).max()) > 0.0
    # a pytree: usable as a jit argument
    jitted = jax.jit(lambda m, o, a: m.predict(o, a))(model, obs, act)
    np.testing.assert_allclose(jitted, model.predict(obs, act), rtol=1e-5, atol=1e-6)


def test_early_stopping_returns_best_validation_epoch():
    # a noisy target fitted by a wide net overfits: validation loss rises after its minimum
    data = make_transitions(200, seed=3, noise=0.5)
    model, history = RewardModel.fit_with_history(data, jax.random.PRNGKey(1), n_members=2, hidden=(128, 128),
                                                  batch_size=32, learning_rate=3e-3, max_epochs=300, patience=20,
                                                  val_fraction=0.3, bootstrap=False)
    val = history.val_loss
    assert val.shape[1] == 2
    np.testing.assert_array_equal(history.best_epoch, val.argmin(axis=0))
    # training stopped early, `patience` epochs after the last improvement of any member
    assert val.shape[0] < 300
    assert val.shape[0] - 1 == history.best_epoch.max() + 20
    # overfitting really happened, so keeping the best epoch matters
    assert (val[-1] > val.min(axis=0) * 1.05).all()
    # the returned params are the best epoch's: recompute the validation loss from the model itself
    n = len(data)
    n_val = int(round(n * 0.3))
    order = np.asarray(jax.random.permutation(jax.random.split(jax.random.PRNGKey(1), 4)[0], n))
    val_rows = order[:n_val]
    members = np.asarray(model.predict_members(data.observations[val_rows], data.actions[val_rows]))
    z_pred = (members - float(model.reward_mean)) / float(model.reward_std)
    z_true = (data.rewards[val_rows] - float(model.reward_mean)) / float(model.reward_std)
    returned_val = ((z_pred - z_true) ** 2).mean(axis=1)
    np.testing.assert_allclose(returned_val, val.min(axis=0), rtol=1e-3)


def test_true_reward_wrapper():
    wrapped = TrueReward(known_reward)
    obs, act = jnp.ones((5, 3)), jnp.ones((5, 2))
    np.testing.assert_allclose(wrapped.predict(obs, act), np.full(5, -3.2), rtol=1e-6)
    jitted = jax.jit(lambda w, o, a: w.predict(o, a))(wrapped, obs, act)
    np.testing.assert_allclose(jitted, np.full(5, -3.2), rtol=1e-6)
    with pytest.raises(ValueError, match="batch shape"):
        TrueReward(lambda o, a: jnp.zeros(3)).predict(obs, act)


def test_bad_inputs_raise_clear_errors(fitted):
    model, _ = fitted
    with pytest.raises(ValueError, match="obs_dim=3"):
        model.predict(jnp.zeros((4, 2)), jnp.zeros((4, 2)))
    with pytest.raises(ValueError, match="act_dim=2"):
        model.predict(jnp.zeros((4, 3)), jnp.zeros((4, 1)))
    with pytest.raises(ValueError, match="batch shape"):
        model.predict(jnp.zeros((4, 3)), jnp.zeros((5, 2)))
    with pytest.raises(ValueError, match="non-finite"):
        model.predict(jnp.full((4, 3), jnp.nan), jnp.zeros((4, 2)))
    with pytest.raises(TypeError, match="Transitions"):
        RewardModel.fit({"observations": np.zeros((10, 3))}, jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match="too few"):
        RewardModel.fit(make_transitions(2, seed=4), jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match="val_fraction"):
        RewardModel.fit(make_transitions(50, seed=4), jax.random.PRNGKey(0), val_fraction=1.5)
    with pytest.raises(ValueError, match="diverged"):
        RewardModel.fit(make_transitions(200, seed=5), jax.random.PRNGKey(0), learning_rate=1e30, max_epochs=3)

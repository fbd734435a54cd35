"""rollout_returns vs a step-by-step Python loop (pendulum; hopper with falls), real-physics termination agreement."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from stitch_jax.envs import make_task, rollout_returns
from stitch_jax.envs import rollout
from stitch_jax.policies import GaussianPolicy


def cheap_compile(fn, *args):
    """`jax.jit(fn)` compiled for `args` with XLA's cheap (unoptimised) backend: the reference loop's MJX
    step then compiles in about half the time of an optimised build (same numbers up to float rounding)."""
    options = {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True}
    return jax.jit(fn).lower(*args).compile(compiler_options=options)


def python_loop(task, policy, params, key, n_rollouts, horizon, gamma):
    """Reference: the keys of `rollout_returns`, one single-env step per Python iteration.

    Returns (returns [P, n], returns without stopping at termination [P, n], obs [P*n, H, S] after each step,
    done [P*n, H], first terminal step [P*n] or -1).
    """
    n_policies = jax.tree_util.tree_leaves(params)[0].shape[0]
    reset_keys, step_keys = rollout.rollout_keys(key, n_policies, n_rollouts, horizon)

    def act_and_step(state, policy_params, step_key):
        return task.step(state, policy.sample(policy_params, state.obs, step_key))

    reset = cheap_compile(task.reset, reset_keys[0, 0])
    first = jax.tree_util.tree_map(lambda x: x[0], params)
    step = cheap_compile(act_and_step, reset(reset_keys[0, 0]), first, step_keys[0, 0, 0])
    returns, unstopped = np.zeros((n_policies, n_rollouts)), np.zeros((n_policies, n_rollouts))
    first_end, all_obs, all_done = [], [], []
    for p in range(n_policies):
        policy_params = jax.tree_util.tree_map(lambda x: x[p], params)
        for i in range(n_rollouts):
            state, alive, end = reset(reset_keys[p, i]), True, -1
            for t in range(horizon):
                state = step(state, policy_params, step_keys[p, i, t])
                reward = gamma**t * float(state.reward)
                returns[p, i] += reward if alive else 0.0
                unstopped[p, i] += reward
                done = float(state.done) > 0
                end = t if alive and done else end
                alive = alive and not done
                all_obs.append(np.asarray(state.obs))
                all_done.append(done)
            first_end.append(end)
    n = n_policies * n_rollouts
    return (returns, unstopped, np.reshape(all_obs, (n, horizon, -1)), np.reshape(all_done, (n, horizon)),
            np.array(first_end))


def test_pendulum_matches_python_loop():
    task = make_task("pendulum")
    policy = GaussianPolicy(3, 1, hidden=(8,))
    params = policy.init_stack(jax.random.PRNGKey(0), 2)
    key = jax.random.PRNGKey(1)
    got = rollout_returns(task, policy, params, key, 3, horizon=7, gamma=0.9)
    want, _, _, _, _ = python_loop(task, policy, params, key, 3, 7, 0.9)
    assert got.shape == (2, 3) and got.dtype == jnp.float32
    np.testing.assert_allclose(got, want, rtol=1e-5)
    assert np.std(want) > 0.1  # policies x rollouts really differ
    cache = rollout._returns._cache_size()
    again = rollout_returns(task, policy, params, jax.random.PRNGKey(2), 3, horizon=7, gamma=0.5)
    assert rollout._returns._cache_size() == cache  # new key and gamma reuse the compiled program
    assert not np.allclose(again, got)
    np.testing.assert_array_equal(rollout_returns(task, policy, params, key, 3, horizon=7, gamma=0.9), got)


def test_bad_inputs():
    task = make_task("pendulum")
    policy = GaussianPolicy(3, 1, hidden=(8,))
    params = policy.init_stack(jax.random.PRNGKey(0), 2)
    key = jax.random.PRNGKey(0)
    with pytest.raises(ValueError, match="n_rollouts"):
        rollout_returns(task, policy, params, key, 0)
    with pytest.raises(ValueError, match="gamma"):
        rollout_returns(task, policy, params, key, 2, gamma=1.5)
    with pytest.raises(TypeError, match="horizon"):
        rollout_returns(task, policy, params, key, 2, horizon=2.5)
    with pytest.raises(ValueError, match="leading"):
        rollout_returns(task, policy, policy.init(key), key, 2)
    with pytest.raises(ValueError, match="obs_dim"):
        rollout_returns(task, GaussianPolicy(4, 1, hidden=(8,)), params, key, 2)
    with pytest.raises(TypeError, match="TaskSpec"):
        rollout_returns("pendulum", policy, params, key, 2)


HOPPER_H = 25


@pytest.fixture(scope="module")
def hopper_case():
    """Two random unsquashed policies with large actions (std e) on hopper: they fall within a few steps."""
    task = make_task("hopper")
    policy = GaussianPolicy(11, 3, hidden=(16,), squash=None)
    params = policy.init_stack(jax.random.PRNGKey(4), 2)
    params["log_std"]["bias"] = params["log_std"]["bias"] + 1.0
    key = jax.random.PRNGKey(5)
    return task, policy, params, key, python_loop(task, policy, params, key, 2, HOPPER_H, 0.99)


def test_hopper_termination_agrees_with_done_along_real_rollouts(hopper_case):
    task, _, _, _, (_, _, obs, done, first_end) = hopper_case
    np.testing.assert_array_equal(np.asarray(task.is_terminal(obs)), done)
    assert (first_end >= 0).any() and done.any() and not done[:, 0].all()


def test_hopper_matches_python_loop(hopper_case):
    task, policy, params, key, (want, unstopped, _, _, first_end) = hopper_case
    got = rollout_returns(task, policy, params, key, 2, horizon=HOPPER_H, gamma=0.99)
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-4)
    ended = first_end.reshape(2, 2) >= 0
    assert ended.any()
    # the rewards after a fall (healthy bonus included) are really excluded
    assert np.all(np.abs(np.asarray(got)[ended] - unstopped[ended]) > 0.5)


def falling_pendulum():
    """Pendulum that terminates once cos(theta) < 0.5: a task with falls for the price of pendulum's compile."""
    import dataclasses

    base = make_task("pendulum")

    def step(state, action):
        nxt = base.step(state, action)
        return nxt.replace(done=jnp.maximum(state.done, (nxt.obs[0] < 0.5).astype(jnp.float32)))

    return dataclasses.replace(base, name="falling_pendulum", step=step, is_terminal=lambda o: o[..., 0] < 0.5)


def test_trajectories_share_the_oracle_keys_and_termination():
    """rollout_trajectories with the key of rollout_returns: its discounted, alive-masked rewards are the oracle's
    returns, rows start at reset states, and a rollout is alive exactly up to the step into termination."""
    task = falling_pendulum()
    policy = GaussianPolicy(3, 1, hidden=(8,))
    params = policy.init_stack(jax.random.PRNGKey(3), 2)
    key, n, horizon = jax.random.PRNGKey(4), 8, 20
    traj = rollout.rollout_trajectories(task, policy, params, key, n, horizon)
    assert traj.states.shape == (2, n, horizon, 3) and traj.actions.shape == (2, n, horizon, 1)
    assert traj.rewards.shape == traj.alive.shape == (2, n, horizon)
    discounted = (task.gamma ** np.arange(horizon) * np.where(traj.alive, traj.rewards, 0.0)).sum(-1)
    np.testing.assert_allclose(discounted, rollout_returns(task, policy, params, key, n, horizon), rtol=1e-5)
    reset_keys, _ = rollout.rollout_keys(key, 2, n, horizon)
    np.testing.assert_allclose(traj.states[1, 2, 0], task.reset(reset_keys[1, 2]).obs, rtol=1e-6)
    alive, states = np.asarray(traj.alive), np.asarray(traj.states)
    assert alive[..., 0].all() and (~alive).any(), "some rollouts must fall within the horizon"
    fallen_next = np.concatenate([states[..., 1:, 0] < 0.5, np.zeros_like(alive[..., :1])], -1)
    # alive at t+1 <=> alive at t and the state after step t is healthy
    np.testing.assert_array_equal(alive[..., 1:], alive[..., :-1] & ~fallen_next[..., :-1])
    with pytest.raises(ValueError, match="n_rollouts"):
        rollout.rollout_trajectories(task, policy, params, key, 0, horizon)


def test_returns_of_a_chunk_get_the_keys_of_the_whole_call():
    """Policies first .. first+P-1 of a call over `total` policies, computed alone, get that call's rollouts."""
    task = make_task("pendulum")
    policy = GaussianPolicy(task.obs_dim, task.act_dim, hidden=(8,))
    params = jax.vmap(lambda k: policy.init(k))(jax.random.split(jax.random.PRNGKey(0), 5))
    key = jax.random.PRNGKey(1)
    whole = rollout_returns(task, policy, params, key, 3, horizon=20)
    take = lambda a, b: jax.tree.map(lambda x: x[a:b], params)  # noqa: E731
    for first in (0, 2, 3):
        np.testing.assert_allclose(rollout_returns(task, policy, take(first, first + 2), key, 3, horizon=20,
                                                   first=first, total=5), whole[first:first + 2], rtol=1e-6)
    assert not np.allclose(rollout_returns(task, policy, take(2, 4), key, 3, horizon=20), whole[2:4])
    with pytest.raises(ValueError, match="within total"):
        rollout_returns(task, policy, take(3, 5), key, 3, horizon=20, first=4, total=5)
    with pytest.raises(ValueError, match="needs `total`"):
        rollout_returns(task, policy, take(3, 5), key, 3, horizon=20, first=3)

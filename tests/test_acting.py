"""The one env unroll (envs/acting.py) on a counting env with known episodes: termination, truncation, resets."""

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from stitch_jax.envs.acting import unroll
from stitch_jax.envs.spec import TaskSpec


@flax.struct.dataclass
class Counter:
    obs: jax.Array
    reward: jax.Array
    done: jax.Array


def counter_step(state, action):
    """Position += action; reward = new position; terminal once the position reaches 3."""
    pos = state.obs + action
    return Counter(pos, pos[0], (pos[0] >= 3.0).astype(jnp.float32))


COUNTER = TaskSpec(name="counter", obs_dim=1, act_dim=1, horizon=8, gamma=1.0, max_episode_steps=8,
                   reset=lambda key: Counter(jnp.zeros(1), jnp.zeros(()), jnp.zeros(())), step=counter_step,
                   is_terminal=lambda obs: obs[..., 0] >= 3.0)


def start(positions):
    positions = jnp.asarray(positions, jnp.float32)
    return Counter(positions[:, None], jnp.zeros_like(positions), jnp.zeros_like(positions))


def push(obs, x):
    return jnp.ones_like(obs), x


def test_termination_resets_to_the_given_states_and_flags_the_step():
    (final, t), steps = unroll(COUNTER, push, start([0.0, 2.0]), jnp.zeros(2, jnp.int32), jnp.arange(5),
                               reset=start([0.0, -1.0]))
    np.testing.assert_array_equal(steps.obs[:, :, 0].T, [[0, 1, 2, 0, 1], [2, -1, 0, 1, 2]])
    np.testing.assert_array_equal(steps.next_obs[:, :, 0].T, [[1, 2, 3, 1, 2], [3, 0, 1, 2, 3]])
    np.testing.assert_array_equal(steps.terminal.T, [[0, 0, 1, 0, 0], [1, 0, 0, 0, 1]])
    assert not steps.truncated.any()
    np.testing.assert_array_equal(steps.reward.T, steps.next_obs[:, :, 0].T)
    np.testing.assert_array_equal(steps.extras, np.arange(5))  # the acting function's extras, per step
    np.testing.assert_array_equal(t, [2, 0])
    np.testing.assert_array_equal(final.obs[:, 0], [2, -1])


def test_time_limit_truncates_without_termination_and_counts_from_t():
    _, steps = unroll(COUNTER, push, start([-5.0, 1.0]), jnp.array([0, 1], jnp.int32), jnp.arange(4),
                      episode_length=2, reset=start([-5.0, -5.0]))
    np.testing.assert_array_equal(steps.truncated.T, [[0, 1, 0, 1], [1, 0, 1, 0]])
    np.testing.assert_array_equal(steps.obs[:, :, 0].T, [[-5, -4, -5, -4], [1, -5, -4, -5]])
    # a step that terminates at the limit is terminal, not truncated
    _, steps = unroll(COUNTER, push, start([1.0]), jnp.zeros(1, jnp.int32), jnp.arange(2), episode_length=2,
                      reset=start([0.0]))
    np.testing.assert_array_equal(steps.terminal[:, 0], [0, 1])
    np.testing.assert_array_equal(steps.truncated[:, 0], [0, 0])


def test_without_reset_envs_run_on_and_record_picks_fields():
    (final, t), rewards = unroll(COUNTER, push, start([2.0]), jnp.zeros(1, jnp.int32), jnp.arange(3),
                                 record=lambda step: step.reward)
    np.testing.assert_array_equal(rewards[:, 0], [3, 4, 5])
    np.testing.assert_array_equal(final.obs[:, 0], [5])
    np.testing.assert_array_equal(t, [0])  # every step is terminal past 3: t restarts, the state is kept


def test_callable_reset_gets_each_step_input():
    def reset(x):
        return start(jnp.full((1,), -10.0 * x, jnp.float32))

    _, steps = jax.jit(lambda s: unroll(COUNTER, push, s, jnp.zeros(1, jnp.int32), jnp.arange(1.0, 4.0),
                                        reset=reset))(start([2.0]))
    np.testing.assert_array_equal(steps.obs[:, 0, 0], [2, -10, -9])

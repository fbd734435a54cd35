"""Behavior datasets: many envs in parallel under a stochastic behavior policy, auto-reset, D4RL-style flags."""

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from stitch_jax.checks import positive_int
from stitch_jax.data.transitions import Transitions
from stitch_jax.envs.acting import unroll
from stitch_jax.envs.spec import TaskSpec, check_policy

MAX_ENVS = 1024


def default_n_envs(task: TaskSpec, n_transitions: int) -> int:
    """Parallel streams used by default: ceil(n / `max_episode_steps`), between 1 and MAX_ENVS, so that no stream
    runs longer than one episode's time limit (no 1-step fragments when n is not a multiple of it)."""
    return int(min(MAX_ENVS, max(1, math.ceil(n_transitions / task.max_episode_steps))))


@functools.partial(jax.jit, static_argnums=(0, 1, 2, 3))
def _collect(task, policy, n_envs, n_steps, params, key):
    """Streams `[n_envs, n_steps, ...]`: obs, act, reward, next_obs, terminal, timeout (episode time limit)."""
    k_reset, k_run = jax.random.split(key)
    states = jax.vmap(task.reset)(jax.random.split(k_reset, n_envs))

    def act(obs, step_key):
        return policy.sample(params, obs, jax.random.split(step_key)[0]), None

    def reset(step_key):
        return jax.vmap(task.reset)(jax.random.split(jax.random.split(step_key)[1], n_envs))

    def row(step):
        return (step.obs, step.action, step.reward, step.next_obs, step.terminal, step.truncated)

    _, rows = unroll(task, act, states, jnp.zeros((n_envs,), jnp.int32), jax.random.split(k_run, n_steps),
                     episode_length=task.max_episode_steps, reset=reset, record=row)
    return jax.tree_util.tree_map(lambda x: jnp.swapaxes(x, 0, 1), rows)


def make_dataset(task: TaskSpec, policy, behavior_params, n_transitions: int, key, *,
                 n_envs: int | None = None) -> Transitions:
    """Exactly `n_transitions` rows logged by `policy` (one policy's params) with stochastic actions.

    `n_envs` streams (default `default_n_envs`) run `ceil(n_transitions / n_envs)` steps each, in one jitted
    scan (vmapped envs). An episode ends at termination (`terminals`, the transition into the unhealthy state)
    or after `task.max_episode_steps` steps (`timeouts`); the env then resets. Rows are ordered stream by
    stream, so every episode is contiguous; the cut-off last episode of each stream (and of the final,
    possibly shortened stream) is marked `timeouts=True` as a time truncation, so episodes never cross and
    every row belongs to exactly one flagged episode. `next_observations` are the true next observations
    (never the reset ones). Deterministic given `key` and `n_envs`.
    """
    check_policy(task, policy)
    n_transitions = positive_int(n_transitions, "n_transitions")
    n_envs = default_n_envs(task, n_transitions) if n_envs is None else positive_int(n_envs, "n_envs")
    n_envs = min(n_envs, n_transitions)
    if hasattr(policy, "validate_params"):
        policy.validate_params(behavior_params, leading=())
    n_steps = math.ceil(n_transitions / n_envs)
    rows = _collect(task, policy, n_envs, n_steps, behavior_params, key)
    obs, act, rew, next_obs, term, timeout = (np.asarray(x) for x in rows)
    timeout = timeout.copy()
    timeout[:, -1] |= ~term[:, -1]

    def flat(x):
        return x.reshape((n_envs * n_steps,) + x.shape[2:])[:n_transitions]

    obs, act, rew, next_obs, term, timeout = map(flat, (obs, act, rew, next_obs, term, timeout))
    timeout[-1] |= ~term[-1]
    return Transitions(obs, act, rew, next_obs, term, timeout)

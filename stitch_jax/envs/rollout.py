"""Batched on-policy rollouts: discounted returns of P stacked policies x n rollouts in one jitted scan."""

import functools
import operator
from typing import NamedTuple

import jax
import jax.numpy as jnp

from stitch_jax.envs.registry import TaskSpec


def _leading_size(params) -> int:
    leaves = jax.tree_util.tree_leaves(params)
    if not leaves:
        raise ValueError("params has no array leaves")
    sizes = {jnp.shape(leaf)[0] if jnp.ndim(leaf) else None for leaf in leaves}
    if None in sizes or len(sizes) != 1:
        raise ValueError(f"params must stack P policies on a leading axis shared by every leaf; got leading sizes "
                         f"{sorted(str(s) for s in sizes)}")
    (size,) = sizes
    if size < 1:
        raise ValueError("params must hold at least one policy (leading axis P >= 1)")
    return int(size)


def check_policy(task: TaskSpec, policy) -> None:
    """Raise TypeError / ValueError when `task` is not a TaskSpec or `policy`'s dims differ from the task's."""
    if not isinstance(task, TaskSpec):
        raise TypeError(f"task must be a TaskSpec (see make_task), got {type(task).__name__}")
    if (policy.obs_dim, policy.act_dim) != (task.obs_dim, task.act_dim):
        raise ValueError(f"policy has obs_dim={policy.obs_dim}, act_dim={policy.act_dim} but task {task.name!r} has "
                         f"obs_dim={task.obs_dim}, act_dim={task.act_dim}")


def positive_int(value, what: str) -> int:
    """`value` as an int >= 1 (TypeError for non-integers, ValueError below 1)."""
    try:
        value = operator.index(value)
    except TypeError:
        raise TypeError(f"{what} must be an int, got {type(value).__name__}") from None
    if value < 1:
        raise ValueError(f"{what} must be >= 1, got {value}")
    return value


def rollout_keys(key, n_policies: int, n_rollouts: int, horizon: int):
    """Key scheme of `rollout_returns`: (reset keys `[P, n]`, action keys `[P, n, H]`).

    Rollout (p, i) gets `split(key, P*n)[p*n + i]`, split into (reset key, action key); the action key is
    split into `horizon` per-step keys for `policy.sample`.
    """
    keys = jax.random.split(key, n_policies * n_rollouts)
    pairs = jax.vmap(jax.random.split)(keys)
    step_keys = jax.vmap(lambda k: jax.random.split(k, horizon))(pairs[:, 1])
    shape = (n_policies, n_rollouts)
    return (pairs[:, 0].reshape(shape + pairs.shape[2:]),
            step_keys.reshape(shape + (horizon,) + step_keys.shape[2:]))


@functools.partial(jax.jit, static_argnums=(0, 1, 2, 3))
def _returns(task, policy, horizon, n_rollouts, params, key, gamma):
    """Envs run as one flat batch of P*n (one vmap: cheaper to compile); the policy is vmapped P x n."""
    n_policies = jax.tree_util.tree_leaves(params)[0].shape[0]
    n_envs = n_policies * n_rollouts
    reset_keys, step_keys = rollout_keys(key, n_policies, n_rollouts, horizon)
    states = jax.vmap(task.reset)(reset_keys.reshape((n_envs,) + reset_keys.shape[2:]))
    sample = jax.vmap(jax.vmap(policy.sample, in_axes=(None, 0, 0)), in_axes=(0, 0, 0))

    def body(carry, keys):
        state, alive, ret, discount = carry
        obs = state.obs.reshape(n_policies, n_rollouts, -1)
        actions = sample(params, obs, keys).reshape(n_envs, -1)
        nxt = jax.vmap(task.step)(state, actions)
        ret = ret + jnp.where(alive, discount * nxt.reward, 0.0)
        alive = alive & ~(jnp.asarray(nxt.done) > 0)
        return (nxt, alive, ret, discount * gamma), None

    init = (states, jnp.ones((n_envs,), bool), jnp.zeros((n_envs,), jnp.float32), jnp.float32(1.0))
    (_, _, ret, _), _ = jax.lax.scan(body, init, jnp.moveaxis(step_keys, 2, 0))
    return ret.reshape(n_policies, n_rollouts)


def rollout_returns(task: TaskSpec, policy, params, key, n_rollouts: int, horizon: int | None = None,
                    gamma: float | None = None) -> jax.Array:
    """Discounted returns `[P, n_rollouts]` of P policies (params stacked `[P, ...]`) with stochastic actions.

    R = sum_{t < H} gamma^t r_{t+1} over the transitions before termination: the reward of the transition into
    a terminal state counts, nothing after it. `horizon` (static, H) and `gamma` (traced) default to the task's.
    One jitted program per (task, policy, H, n_rollouts, param shapes), reused across calls. Keys: `rollout_keys`.
    """
    check_policy(task, policy)
    n_rollouts = positive_int(n_rollouts, "n_rollouts")
    horizon = positive_int(task.horizon if horizon is None else horizon, "horizon")
    gamma = float(task.gamma if gamma is None else gamma)
    if not 0.0 < gamma <= 1.0:
        raise ValueError(f"gamma must be in (0, 1], got {gamma}")
    n_policies = _leading_size(params)
    if hasattr(policy, "validate_params"):
        policy.validate_params(params, leading=(n_policies,))
    return _returns(task, policy, horizon, n_rollouts, params, key, jnp.float32(gamma))


class Trajectories(NamedTuple):
    """Real on-policy rollouts: states [P, n, H, S] (s_t, the state acted on at step t), actions [P, n, H, A],
    rewards [P, n, H] (r_{t+1}), alive [P, n, H] bool (no termination before step t)."""

    states: jax.Array
    actions: jax.Array
    rewards: jax.Array
    alive: jax.Array


@functools.partial(jax.jit, static_argnums=(0, 1, 2, 3))
def _record(task, policy, horizon, n_rollouts, params, key):
    """`rollout_trajectories` as one flat batch of P*n envs scanned over H steps (rows stacked [H, P*n, ...])."""
    n_policies = jax.tree_util.tree_leaves(params)[0].shape[0]
    n_envs = n_policies * n_rollouts
    reset_keys, step_keys = rollout_keys(key, n_policies, n_rollouts, horizon)
    states = jax.vmap(task.reset)(reset_keys.reshape((n_envs,) + reset_keys.shape[2:]))
    sample = jax.vmap(jax.vmap(policy.sample, in_axes=(None, 0, 0)), in_axes=(0, 0, 0))

    def body(carry, keys):
        state, alive = carry
        obs = state.obs.reshape(n_policies, n_rollouts, -1)
        actions = sample(params, obs, keys).reshape(n_envs, -1)
        nxt = jax.vmap(task.step)(state, actions)
        row = (state.obs, actions, nxt.reward, alive)
        return (nxt, alive & ~(jnp.asarray(nxt.done) > 0)), row

    _, rows = jax.lax.scan(body, (states, jnp.ones((n_envs,), bool)), jnp.moveaxis(step_keys, 2, 0))
    shape = (n_policies, n_rollouts, horizon)
    return Trajectories(*(jnp.moveaxis(x, 0, 1).reshape(shape + x.shape[2:]) for x in rows))


def rollout_trajectories(task: TaskSpec, policy, params, key, n_rollouts: int,
                         horizon: int | None = None) -> Trajectories:
    """States, actions, rewards and alive masks of P policies x n rollouts, with the keys of `rollout_returns`.

    Same environments, actions and termination rule as the oracle: with the same key, n and H,
    `sum_t gamma^t * rewards * alive` equals `rollout_returns(...)`. Stores `[P, n, H, ...]`: meant for a few
    rollouts (figures, checks), not for the oracle itself.
    """
    check_policy(task, policy)
    n_rollouts = positive_int(n_rollouts, "n_rollouts")
    horizon = positive_int(task.horizon if horizon is None else horizon, "horizon")
    n_policies = _leading_size(params)
    if hasattr(policy, "validate_params"):
        policy.validate_params(params, leading=(n_policies,))
    return _record(task, policy, horizon, n_rollouts, params, key)

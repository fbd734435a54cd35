"""Batched on-policy rollouts of P stacked policies x n rollouts in one jitted scan: discounted returns (the
oracle) and, for a few rollouts, the trajectories themselves."""

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp

from stitch_jax.checks import leading_size, positive_int
from stitch_jax.envs.acting import unroll
from stitch_jax.envs.spec import TaskSpec, check_policy


def rollout_keys(key, n_policies: int, n_rollouts: int, horizon: int, first=0, total: int | None = None):
    """Key scheme of `rollout_returns`: (reset keys `[P, n]`, action keys `[P, n, H]`).

    Rollout (p, i) gets `split(key, P*n)[p*n + i]`, split into (reset key, action key); the action key is
    split into `horizon` per-step keys for `policy.sample`. With `total` (static), the P policies are policies
    `first .. first + P - 1` (first may be traced) of a call over `total` policies and get that call's keys.
    """
    total = n_policies if total is None else total
    keys = jax.random.split(key, total * n_rollouts)
    if total != n_policies:
        keys = jax.lax.dynamic_slice_in_dim(keys, first * n_rollouts, n_policies * n_rollouts)
    pairs = jax.vmap(jax.random.split)(keys)
    step_keys = jax.vmap(lambda k: jax.random.split(k, horizon))(pairs[:, 1])
    shape = (n_policies, n_rollouts)
    return (pairs[:, 0].reshape(shape + pairs.shape[2:]),
            step_keys.reshape(shape + (horizon,) + step_keys.shape[2:]))


def _policy_steps(task, policy, horizon, n_rollouts, params, key, record, first=0, total=None):
    """`envs.acting.unroll` of P*n envs (one flat batch: one vmap, cheaper to compile; the policy vmapped P x n)
    over H steps without reset -> `record(step)` stacked `[H, P*n, ...]`; keys as `rollout_keys(..., first, total)`."""
    n_policies = jax.tree_util.tree_leaves(params)[0].shape[0]
    n_envs = n_policies * n_rollouts
    reset_keys, step_keys = rollout_keys(key, n_policies, n_rollouts, horizon, first, total)
    states = jax.vmap(task.reset)(reset_keys.reshape((n_envs,) + reset_keys.shape[2:]))
    sample = jax.vmap(jax.vmap(policy.sample, in_axes=(None, 0, 0)), in_axes=(0, 0, 0))

    def act(obs, keys):
        return sample(params, obs.reshape(n_policies, n_rollouts, -1), keys).reshape(n_envs, -1), None

    _, steps = unroll(task, act, states, jnp.zeros((n_envs,), jnp.int32), jnp.moveaxis(step_keys, 2, 0),
                      record=record)
    return steps


@functools.partial(jax.jit, static_argnums=(0, 1, 2, 3, 8))
def _returns(task, policy, horizon, n_rollouts, params, key, gamma, first, total):
    steps = _policy_steps(task, policy, horizon, n_rollouts, params, key,
                          lambda step: (step.reward, step.terminal), first, total)

    def accumulate(carry, step):
        alive, ret, discount = carry
        reward, terminal = step
        ret = ret + jnp.where(alive, discount * reward, 0.0)
        return (alive & ~terminal, ret, discount * gamma), None

    n_envs = steps[0].shape[1]
    init = (jnp.ones((n_envs,), bool), jnp.zeros((n_envs,), jnp.float32), jnp.float32(1.0))
    (_, ret, _), _ = jax.lax.scan(accumulate, init, steps)
    return ret.reshape(-1, n_rollouts)


def _check_arguments(task, policy, params, n_rollouts, horizon) -> tuple[int, int]:
    """Validated (n_rollouts, horizon) of a `rollout_returns` / `rollout_trajectories` call."""
    check_policy(task, policy)
    n_rollouts = positive_int(n_rollouts, "n_rollouts")
    horizon = positive_int(task.horizon if horizon is None else horizon, "horizon")
    n_policies = leading_size(params)
    if hasattr(policy, "validate_params"):
        policy.validate_params(params, leading=(n_policies,))
    return n_rollouts, horizon


def rollout_returns(task: TaskSpec, policy, params, key, n_rollouts: int, horizon: int | None = None,
                    gamma: float | None = None, *, first: int = 0, total: int | None = None) -> jax.Array:
    """Discounted returns `[P, n_rollouts]` of P policies (params stacked `[P, ...]`) with stochastic actions.

    R = sum_{t < H} gamma^t r_{t+1} over the transitions before termination: the reward of the transition into
    a terminal state counts, nothing after it. `horizon` (static, H) and `gamma` (traced) default to the task's.
    One jitted program per (task, policy, H, n_rollouts, param shapes, total), reused across calls. Keys:
    `rollout_keys`; with `total`, the P policies are policies first .. first + P - 1 of a call over `total`
    policies and get that call's keys (a long oracle computed in chunks, `first` not recompiling).
    """
    n_rollouts, horizon = _check_arguments(task, policy, params, n_rollouts, horizon)
    gamma = float(task.gamma if gamma is None else gamma)
    if not 0.0 < gamma <= 1.0:
        raise ValueError(f"gamma must be in (0, 1], got {gamma}")
    n_policies = leading_size(params)
    if total is not None and not (isinstance(first, int) and 0 <= first and first + n_policies <= total):
        raise ValueError(f"policies first={first!r} .. first + {n_policies} - 1 do not lie within total={total!r}")
    if total is None and first != 0:
        raise ValueError("rollout_returns: `first` needs `total`")
    return _returns(task, policy, horizon, n_rollouts, params, key, jnp.float32(gamma), jnp.int32(first),
                    None if total is None or total == n_policies else int(total))


class Trajectories(NamedTuple):
    """Real on-policy rollouts: states [P, n, H, S] (s_t, the state acted on at step t), actions [P, n, H, A],
    rewards [P, n, H] (r_{t+1}), alive [P, n, H] bool (no termination before step t)."""

    states: jax.Array
    actions: jax.Array
    rewards: jax.Array
    alive: jax.Array


@functools.partial(jax.jit, static_argnums=(0, 1, 2, 3))
def _record(task, policy, horizon, n_rollouts, params, key):
    """`rollout_trajectories` from the rows `[H, P*n, ...]` of `_policy_steps`."""
    obs, actions, rewards, terminal = _policy_steps(task, policy, horizon, n_rollouts, params, key,
                                                    lambda step: (step.obs, step.action, step.reward, step.terminal))
    before = jnp.concatenate([jnp.zeros_like(terminal[:1]), terminal[:-1]], axis=0)
    alive = jnp.cumsum(before, axis=0) == 0
    shape = (-1, n_rollouts, horizon)
    return Trajectories(*(jnp.moveaxis(x, 0, 1).reshape(shape + x.shape[2:]) for x in (obs, actions, rewards, alive)))


def rollout_trajectories(task: TaskSpec, policy, params, key, n_rollouts: int,
                         horizon: int | None = None) -> Trajectories:
    """States, actions, rewards and alive masks of P policies x n rollouts, with the keys of `rollout_returns`.

    Same environments, actions and termination rule as the oracle: with the same key, n and H,
    `sum_t gamma^t * rewards * alive` equals `rollout_returns(...)`. Stores `[P, n, H, ...]`: meant for a few
    rollouts (figures, checks), not for the oracle itself.
    """
    n_rollouts, horizon = _check_arguments(task, policy, params, n_rollouts, horizon)
    return _record(task, policy, horizon, n_rollouts, params, key)

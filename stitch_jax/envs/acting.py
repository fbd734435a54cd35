"""The one batched env unroll: N envs stepped in a `lax.scan`, with optional auto-reset at episode ends.

Used by the oracle (`rollout.py`, no reset), behavior-data collection (`collect.py`, a fresh reset per step key)
and PPO (`training/ppo.py`, one batch of fresh states per unroll).
"""

from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp

from stitch_jax.envs.spec import TaskSpec


class Step(NamedTuple):
    """One env step of N envs: `obs [N, S]` acted on, `action [N, A]`, `reward [N]`, `next_obs [N, S]` (the true
    next observation, before any reset), `terminal [N]` (transition into termination), `truncated [N]` (episode
    time limit reached without termination), `extras` (whatever the acting function returned beside the action)."""

    obs: jax.Array
    action: jax.Array
    reward: jax.Array
    next_obs: jax.Array
    terminal: jax.Array
    truncated: jax.Array
    extras: Any


def select_states(mask, new, old):
    """Per env `i`: `new[i]` where `mask[i]`, else `old[i]`, for state pytrees with leaves `[N, ...]`."""
    return jax.tree_util.tree_map(
        lambda a, b: jnp.where(mask.reshape(mask.shape + (1,) * (a.ndim - 1)), a, b), new, old)


def unroll(task: TaskSpec, act: Callable, states, t, xs, *, episode_length: int | None = None, reset=None,
           record: Callable = lambda step: step):
    """Step N envs once per element of `xs` (a pytree with a leading time axis T) -> ((states', t'), records).

    - `act(obs [N, S], x) -> (actions [N, A], extras)` with `x` the scan slice of `xs` (e.g. a step key).
    - `t [N]` int32: steps into the current episode; an episode ends at termination (`done > 0`) or when it
      reaches `episode_length` steps (None: never truncated). `t` restarts at 0 after an end.
    - `reset`: None (no reset: envs continue from their next state, callers mask), a state pytree `[N, ...]`
      that ended envs restart from, or `fn(x) -> state pytree [N, ...]` called every step.
    - `record(step: Step) -> pytree` picks what is stacked over time (default: the whole `Step`) -> `[T, N, ...]`.
    """

    def body(carry, x):
        states, t = carry
        actions, extras = act(states.obs, x)
        nxt = jax.vmap(task.step)(states, actions)
        terminal = jnp.asarray(nxt.done) > 0
        t = t + 1
        limit = jnp.zeros_like(terminal) if episode_length is None else t >= episode_length
        truncated = limit & ~terminal
        end = terminal | truncated
        if reset is None:
            after = nxt
        else:
            after = select_states(end, reset(x) if callable(reset) else reset, nxt)
        step = Step(states.obs, actions, nxt.reward, nxt.obs, terminal, truncated, extras)
        return (after, jnp.where(end, 0, t)), record(step)

    return jax.lax.scan(body, (states, t), xs)

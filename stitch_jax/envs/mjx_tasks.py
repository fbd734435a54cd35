"""Brax locomotion tasks on the MJX backend (hopper, walker2d, halfcheetah) as `TaskSpec`s.

Observations (brax, `exclude_current_positions_from_observation=True`): `[q[1:], clip(qd, -10, 10)]` for
halfcheetah, and for hopper / walker2d the same with `obs[0]` = torso height `x.pos[0, 2]` (brax writes it in
place of the rootz joint value) and `obs[1]` = torso angle `q[2]`. Termination (`done`) in brax:

- hopper: unhealthy unless `0.7 < z`, `|q[2]| < 0.2` and every entry of `(q[2:], qd)` lies in
  `healthy_state_range`. Brax's default range (-100, 100) applies to the *unclipped* velocities, which the
  observation does not contain, so we build hopper with `healthy_state_range=(-inf, inf)`: that bound becomes
  "all finite" and the termination is computable from the observation. (Under the default, velocities above
  100 never occur while the hopper is healthy; the D4RL reference's obs-based check is equally blind to them.)
  The one case the observation cannot show is an infinite, non-NaN velocity, clipped to ±10 in the obs.
- walker2d: unhealthy unless `0.8 < z < 2.0` and `-1 < q[2] < 1` (NaN compares false: unhealthy).
- halfcheetah: never terminates.

The original STITCH-OPE code tests generated states with its own predicates
(`opelab/examples/d4rl/main_full.py`, `get_environment_specific_functions`), `MJXTask.reference_is_terminal`:

- hopper: terminated unless all finite, every |s[2:]| < 100, height s[0] > 0.7 and |angle s[1]| < 0.2 (the
  |s[2:]| < 100 clause is the one ours lacks: `hopper_reference_is_terminal`);
- walker2d: terminated unless all finite, 0.8 < s[0] < 2.0 and |s[1]| < 1.0 (ours does not test the entries
  s[2:] for finiteness: `walker2d_reference_is_terminal`);
- halfcheetah: never, as ours.

Actions in [-1, 1]^A are passed to brax unchanged (MJX clamps ctrl to the actuators' ctrlrange; the control
cost uses the raw action). The reward depends on the x-displacement over the step, which the observation does
not contain, so `true_reward` is None. Horizon 768, gamma 0.99, dataset episodes of at most 1000 steps.

`MJX_TASKS` is the one table of these tasks: adding one is an `MJXTask` entry (plus its termination test).
"""

import dataclasses
from typing import Callable

import jax
import jax.numpy as jnp

from stitch_jax.envs.spec import TaskSpec


def any_clause(clauses: dict):
    """OR of a clause dict's bool arrays (all of one shape): the termination flag of `*_termination_clauses`."""
    flags = list(clauses.values())
    out = flags[0]
    for flag in flags[1:]:
        out = out | flag
    return out


def hopper_termination_clauses(obs) -> dict:
    """`obs [..., 11]` -> {clause: bool `[...]`}, each the failure of one healthy condition of hopper."""
    return {"state bound (non-finite)": ~jnp.all(jnp.isfinite(obs), axis=-1),
            "height <= 0.7": ~(obs[..., 0] > 0.7),
            "|angle| >= 0.2": ~((obs[..., 1] > -0.2) & (obs[..., 1] < 0.2))}


def hopper_is_terminal(obs):
    """`obs [..., 11]` -> bool `[...]`: NOT(all finite, height > 0.7, |angle| < 0.2)."""
    return any_clause(hopper_termination_clauses(obs))


def walker2d_termination_clauses(obs) -> dict:
    """`obs [..., 17]` -> {clause: bool `[...]`}, each the failure of one healthy condition of walker2d."""
    return {"height outside (0.8, 2.0)": ~((obs[..., 0] > 0.8) & (obs[..., 0] < 2.0)),
            "|angle| >= 1": ~((obs[..., 1] > -1.0) & (obs[..., 1] < 1.0))}


def walker2d_is_terminal(obs):
    """`obs [..., 17]` -> bool `[...]`: NOT(0.8 < height < 2.0, -1 < angle < 1)."""
    return any_clause(walker2d_termination_clauses(obs))


def hopper_reference_is_terminal(obs):
    """The original code's hopper test, `obs [..., 11]` -> bool `[...]`: NOT(all finite, all |s[2:]| < 100,
    height > 0.7, |angle| < 0.2)."""
    healthy = (jnp.all(jnp.isfinite(obs), axis=-1) & jnp.all(jnp.abs(obs[..., 2:]) < 100.0, axis=-1)
               & (obs[..., 0] > 0.7) & (jnp.abs(obs[..., 1]) < 0.2))
    return ~healthy


def walker2d_reference_is_terminal(obs):
    """The original code's walker2d test, `obs [..., 17]` -> bool `[...]`: NOT(all finite, 0.8 < height < 2.0,
    |angle| < 1.0)."""
    healthy = (jnp.all(jnp.isfinite(obs), axis=-1) & (obs[..., 0] > 0.8) & (obs[..., 0] < 2.0)
               & (jnp.abs(obs[..., 1]) < 1.0))
    return ~healthy


def halfcheetah_is_terminal(obs):
    """Halfcheetah never terminates: False for every `obs [..., 17]`."""
    return jnp.zeros(jnp.shape(obs)[:-1], bool)


@dataclasses.dataclass(frozen=True)
class MJXTask:
    """One table entry: brax environment `brax_name` built with `brax_kwargs` on backend 'mjx', its termination
    predicate on observations (and, for diagnostics, its named clauses: `is_terminal` is their OR; None for a task
    that never terminates), the original STITCH-OPE code's predicate `reference_is_terminal` (None: the same as
    `is_terminal`), evaluation `horizon`, discount `gamma` and dataset episode limit."""

    brax_name: str
    is_terminal: Callable
    brax_kwargs: tuple = ()
    termination_clauses: Callable | None = None
    reference_is_terminal: Callable | None = None
    horizon: int = 768
    gamma: float = 0.99
    max_episode_steps: int = 1000


MJX_TASKS = {
    "hopper": MJXTask("hopper", hopper_is_terminal,
                      brax_kwargs=(("healthy_state_range", (-float("inf"), float("inf"))),),
                      termination_clauses=hopper_termination_clauses,
                      reference_is_terminal=hopper_reference_is_terminal),
    "walker2d": MJXTask("walker2d", walker2d_is_terminal, termination_clauses=walker2d_termination_clauses,
                        reference_is_terminal=walker2d_reference_is_terminal),
    "halfcheetah": MJXTask("halfcheetah", halfcheetah_is_terminal),
}


def termination_clauses(task_name: str) -> Callable | None:
    """The named termination clauses `fn(obs [..., S]) -> {clause: bool [...]}` of task `task_name`, or None when
    the task has none (never terminates, or not an MJX task)."""
    entry = MJX_TASKS.get(task_name)
    return None if entry is None else entry.termination_clauses


def _strong(tree):
    """Drop weak types so reset and step return identical pytree types (no retrace, clean scan carries)."""
    return jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype=jnp.result_type(x)), tree)


def brax_env(name: str):
    """A fresh brax environment for task `name`, backend 'mjx', with the kwargs documented above."""
    if name not in MJX_TASKS:
        raise ValueError(f"unknown MJX task {name!r}; known: {', '.join(MJX_TASKS)}")
    from brax import envs

    entry = MJX_TASKS[name]
    return envs.get_environment(entry.brax_name, backend="mjx", **dict(entry.brax_kwargs))


def make_mjx_task(name: str) -> TaskSpec:
    """TaskSpec of the `MJX_TASKS` entry `name` (hopper 11/3, walker2d 17/6, halfcheetah 17/6) on backend 'mjx'."""
    env = brax_env(name)
    entry = MJX_TASKS[name]

    def reset(key):
        return _strong(env.reset(key))

    def step(state, action):
        return _strong(env.step(state, action))

    obs_dim = jax.eval_shape(reset, jax.random.PRNGKey(0)).obs.shape[-1]
    return TaskSpec(name=name, obs_dim=int(obs_dim), act_dim=int(env.action_size), horizon=entry.horizon,
                    gamma=entry.gamma, max_episode_steps=entry.max_episode_steps, reset=reset, step=step,
                    is_terminal=entry.is_terminal, true_reward=None)

"""The task table: `make_task(name)` for every name in `TASKS` (the MJX table plus the pure-JAX tasks)."""

import functools

from stitch_jax.envs.acrobot import make_acrobot
from stitch_jax.envs.mjx_tasks import MJX_TASKS, make_mjx_task
from stitch_jax.envs.pendulum import make_pendulum
from stitch_jax.envs.spec import TaskSpec

TERMINATIONS = ("task", "reference")
"""Termination predicates of generated states: the task's own, or the original STITCH-OPE code's
(`reference_is_terminal`)."""

PURE_JAX_TASKS = {"pendulum": make_pendulum, "acrobot": make_acrobot}
"""Tasks written in pure JAX: name -> builder returning its TaskSpec."""

TASKS = tuple(MJX_TASKS) + tuple(PURE_JAX_TASKS)


@functools.lru_cache(maxsize=None)
def make_task(name: str) -> TaskSpec:
    """The task called `name`, one of `TASKS` (brax MJX tasks import brax on first use)."""
    if name in MJX_TASKS:
        return make_mjx_task(name)
    if name in PURE_JAX_TASKS:
        return PURE_JAX_TASKS[name]()
    raise ValueError(f"unknown task {name!r}; known tasks: {', '.join(TASKS)}")


def reference_is_terminal(name: str):
    """The original STITCH-OPE code's termination predicate `fn(obs [..., S]) -> bool [...]` for task `name`: the
    MJX table's `reference_is_terminal` (`stitch_jax.envs.mjx_tasks`), else the task's own `is_terminal` (the
    original's pendulum and acrobot never terminate, as ours)."""
    if name in MJX_TASKS:
        entry = MJX_TASKS[name]
        return entry.reference_is_terminal or entry.is_terminal
    if name in PURE_JAX_TASKS:
        return make_task(name).is_terminal
    raise ValueError(f"no reference termination for task {name!r}; known tasks: {', '.join(TASKS)}")

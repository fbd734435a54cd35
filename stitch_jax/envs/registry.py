"""The task table: `make_task(name)` for every name in `TASKS` (the MJX table plus the pure-JAX tasks)."""

import functools

from stitch_jax.envs.acrobot import make_acrobot
from stitch_jax.envs.mjx_tasks import MJX_TASKS, make_mjx_task
from stitch_jax.envs.pendulum import make_pendulum
from stitch_jax.envs.spec import TaskSpec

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

"""Task registry: `TaskSpec` (dims, horizons, discount, single-env reset/step, termination on observations)."""

import dataclasses
import functools
from typing import Any, Callable, Optional

TASKS = ("hopper", "walker2d", "halfcheetah", "pendulum", "acrobot")
MJX_TASKS = ("hopper", "walker2d", "halfcheetah")


@dataclasses.dataclass(frozen=True)
class TaskSpec:
    """One evaluation task; functions act on a single (unbatched) env, callers vmap.

    - `reset(key) -> EnvState`, `step(state, action [A]) -> EnvState`: EnvState is a pytree with `.obs [S]`,
      `.reward` (reward of the transition into this state) and `.done` (float, 1.0 once terminated).
      Actions live in [-1, 1]^A.
    - `is_terminal(obs [..., S]) -> bool [...]`: equals the env's `done` flag of the state with that observation.
    - `true_reward`: None, or `fn(obs [..., S], act [..., A]) -> [...]` when the reward is exact from (s, a).
    - `horizon`: evaluation horizon of rollouts; `max_episode_steps`: dataset episode time limit.

    Instances are hashable (compared by identity of their functions), so they serve as static jit arguments;
    `make_task` returns the same instance for the same name.
    """

    name: str
    obs_dim: int
    act_dim: int
    horizon: int
    gamma: float
    max_episode_steps: int
    reset: Callable[[Any], Any]
    step: Callable[[Any, Any], Any]
    is_terminal: Callable[[Any], Any]
    true_reward: Optional[Callable[[Any, Any], Any]] = None


@functools.lru_cache(maxsize=None)
def make_task(name: str) -> TaskSpec:
    """The task called `name`, one of `TASKS` (brax MJX tasks import brax on first use)."""
    if name == "pendulum":
        from stitch_jax.envs.pendulum import make_pendulum

        return make_pendulum()
    if name == "acrobot":
        from stitch_jax.envs.acrobot import make_acrobot

        return make_acrobot()
    if name in MJX_TASKS:
        from stitch_jax.envs.mjx_tasks import make_mjx_task

        return make_mjx_task(name)
    raise ValueError(f"unknown task {name!r}; known tasks: {', '.join(TASKS)}")

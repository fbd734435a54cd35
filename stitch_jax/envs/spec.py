"""`TaskSpec`: what every evaluation task provides (dims, horizons, discount, single-env reset/step, termination)."""

import dataclasses
from typing import Any, Callable, Optional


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


def check_policy(task: TaskSpec, policy) -> None:
    """Raise TypeError / ValueError when `task` is not a TaskSpec or `policy`'s dims differ from the task's."""
    if not isinstance(task, TaskSpec):
        raise TypeError(f"task must be a TaskSpec (see make_task), got {type(task).__name__}")
    if (policy.obs_dim, policy.act_dim) != (task.obs_dim, task.act_dim):
        raise ValueError(f"policy has obs_dim={policy.obs_dim}, act_dim={policy.act_dim} but task {task.name!r} has "
                         f"obs_dim={task.obs_dim}, act_dim={task.act_dim}")

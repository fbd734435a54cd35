"""Tasks (MJX and pure-JAX), batched rollouts, behavior datasets, the 2-D toy."""

from stitch_jax._lazy import lazy_namespace

__getattr__, __dir__ = lazy_namespace(__name__, {
    "TaskSpec": "registry", "make_task": "registry", "TASKS": "registry",
    "rollout_returns": "rollout", "rollout_trajectories": "rollout", "Trajectories": "rollout",
    "make_dataset": "dataset",
    "toy": "toy",
})

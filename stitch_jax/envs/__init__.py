"""Tasks (MJX and pure-JAX), the batched env unroll, oracle rollouts, behavior datasets, the 2-D toy."""

from stitch_jax._lazy import lazy_namespace

__getattr__, __dir__ = lazy_namespace(__name__, {
    "TaskSpec": "spec",
    "make_task": "registry", "TASKS": "registry",
    "unroll": "acting",
    "rollout_returns": "rollout", "rollout_trajectories": "rollout", "Trajectories": "rollout",
    "make_dataset": "collect",
    "toy": "toy",
})

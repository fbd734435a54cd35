"""Tasks (MJX and pure-JAX), batched rollouts, behavior datasets, the benchmark suite, the 2-D toy."""

from stitch_jax._lazy import lazy_namespace

__getattr__, __dir__ = lazy_namespace(__name__, {
    "TaskSpec": "registry", "make_task": "registry", "TASKS": "registry",
    "rollout_returns": "rollout",
    "make_dataset": "dataset",
    "build_suite": "suite", "load_suite": "suite", "Suite": "suite", "select_ladder": "suite",
    "toy": "toy",
})

"""`Suite` and `load_suite`: a committed benchmark suite (targets, behavior, oracle values, dataset recipe)."""

from __future__ import annotations

import dataclasses
import json
import pathlib
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from stitch_jax.suites.recipe import DEFAULT_ROOT, RECIPE_VERSION, stream_key

ARTIFACTS = ("policies", "behavior", "oracle.json", "normalizer.json", "recipe.json")


@dataclasses.dataclass(frozen=True)
class Suite:
    """A loaded suite. `target_params` leaves are `[n_targets, ...]`, ordered by `oracle_values` (ascending)."""

    task: Any
    policy: Any
    target_params: dict
    behavior_params: dict
    oracle_values: np.ndarray
    oracle_se: np.ndarray
    behavior_value: float
    behavior_se: float
    oracle: dict
    normalizer: dict
    recipe: dict
    path: pathlib.Path

    @property
    def n_targets(self) -> int:
        return int(self.oracle_values.size)

    def dataset(self, n_transitions: int | None = None, key=None):
        """The behavior dataset (Transitions), regenerated from the recipe: default size and the dataset stream of
        the recipe seed; the same arguments give the same data."""
        from stitch_jax.envs.collect import make_dataset

        n = int(n_transitions or self.recipe["dataset_transitions"])
        key = stream_key(self.recipe["seed"], "dataset") if key is None else key
        return make_dataset(self.task, self.policy, self.behavior_params, n, key)


def load_suite(task_name: str, root=None) -> Suite:
    """Load `root/<task_name>/` (default root: the committed suites shipped in the package, `DEFAULT_ROOT`; a
    relative root is read from the working directory); FileNotFoundError naming each missing artifact, ValueError
    on a recipe version mismatch or inconsistent artifacts."""
    from stitch_jax import checkpoint
    from stitch_jax.envs.registry import make_task
    from stitch_jax.policies.gaussian import GaussianPolicy

    path = pathlib.Path(DEFAULT_ROOT if root is None else root) / task_name
    out = "" if root is None else f" --out {root}"
    rebuild = f"rebuild with `python -m stitch_jax suite --task {task_name}{out}`"
    if not path.is_dir():
        raise FileNotFoundError(f"no suite for task {task_name!r} at {path}; {rebuild}")
    missing = [a for a in ARTIFACTS if not (path / a).exists()]
    if missing:
        raise FileNotFoundError(f"suite {task_name!r} at {path} is missing artifact(s) {', '.join(missing)}; "
                                f"{rebuild}")
    recipe = json.loads((path / "recipe.json").read_text())
    if recipe.get("version") != RECIPE_VERSION:
        raise ValueError(f"suite {task_name!r} at {path} has recipe version {recipe.get('version')!r}, this code "
                         f"reads version {RECIPE_VERSION}; {rebuild}")
    if recipe.get("task") != task_name:
        raise ValueError(f"suite at {path} was built for task {recipe.get('task')!r}, not {task_name!r}")
    task = make_task(task_name)
    policy = GaussianPolicy(**recipe["policy"])
    oracle = json.loads((path / "oracle.json").read_text())
    n = len(oracle["mean"])
    if len(oracle["se"]) != n or n != len(recipe["ladder"]["targets"]):
        raise ValueError(f"suite {task_name!r} at {path}: oracle.json has {n} means and {len(oracle['se'])} standard "
                         f"errors for {len(recipe['ladder']['targets'])} targets in recipe.json; {rebuild}")
    key = jax.random.PRNGKey(0)
    targets, _ = checkpoint.restore(path / "policies", like=jax.eval_shape(lambda: policy.init_stack(key, n)))
    behavior, _ = checkpoint.restore(path / "behavior", like=jax.eval_shape(lambda: policy.init(key)))
    return Suite(task=task, policy=policy, target_params=jax.tree.map(jnp.asarray, targets),
                 behavior_params=jax.tree.map(jnp.asarray, behavior),
                 oracle_values=np.asarray(oracle["mean"], np.float64), oracle_se=np.asarray(oracle["se"], np.float64),
                 behavior_value=float(oracle["behavior_mean"]), behavior_se=float(oracle["behavior_se"]),
                 oracle=oracle, normalizer=json.loads((path / "normalizer.json").read_text()), recipe=recipe,
                 path=path)

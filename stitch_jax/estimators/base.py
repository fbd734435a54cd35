"""The one estimator interface, and shared checks on stacked target-policy parameters.

Every off-policy estimator is fitted once (to the offline dataset, and whatever models it needs), then answers

    estimator.estimate(target_params, key, trials=K) -> np.ndarray [K, P]

for a stack of P target policies (`target_params`: one params pytree with a leading axis [P, ...] on every leaf, all
of the estimator's `target_policy` architecture). Trials differ only by key: the same key gives the same values.
The horizon and discount are fixed at fit time. Each estimator documents its assumptions (known behavior policy or
a behavior-cloned one, need for target densities or only scores, learned or true reward, termination model).
"""

from typing import Protocol, runtime_checkable

import jax
import numpy as np


@runtime_checkable
class Estimator(Protocol):
    """An off-policy estimator: `name`, the static `target_policy` it evaluates, and `estimate`."""

    name: str
    target_policy: object

    def estimate(self, target_params, key, trials: int = 1) -> np.ndarray:
        """Values `[trials, P]` of the P stacked target policies, one row per trial key."""
        ...


def check_trials(trials) -> int:
    """`trials` as a positive int, else ValueError."""
    if isinstance(trials, bool) or not isinstance(trials, (int, np.integer)) or trials < 1:
        raise ValueError(f"trials must be a positive int, got {trials!r}")
    return int(trials)


def num_policies(policy, params) -> int:
    """P of stacked params `[P, ...]` for `policy`, validated; ValueError naming the mismatch.

    Uses `policy.validate_params(params, leading=(None,))` when the policy provides it, otherwise compares every
    leaf's shape with one policy's params from `policy.init` (evaluated abstractly, no compute).
    """
    leaves = jax.tree_util.tree_leaves(params)
    if not leaves:
        raise ValueError(f"target params for {type(policy).__name__} have no array leaves")
    if callable(getattr(policy, "validate_params", None)):
        leading = policy.validate_params(params, leading=(None,))
        return int(leading[0])
    sizes = {np.shape(leaf)[0] if np.ndim(leaf) else None for leaf in leaves}
    if len(sizes) != 1 or None in sizes:
        raise ValueError(f"target params need one shared leading policy axis [P, ...]; leading sizes {sizes}")
    if callable(getattr(policy, "init", None)):
        template = jax.eval_shape(policy.init, jax.random.PRNGKey(0))
        want, want_def = jax.tree_util.tree_flatten(template)
        got, got_def = jax.tree_util.tree_flatten(params)
        if want_def != got_def:
            raise ValueError(f"target params structure {got_def} does not match {type(policy).__name__}'s "
                             f"{want_def}")
        for i, (w, g) in enumerate(zip(want, got)):
            if tuple(np.shape(g))[1:] != tuple(w.shape):
                raise ValueError(f"target params leaf {i} has shape {tuple(np.shape(g))}, expected "
                                 f"(P,) + {tuple(w.shape)} for {type(policy).__name__}")
    return int(sizes.pop())

"""Naive: the mean discounted return of the logged episodes, cut at the evaluation horizon (spec §6, "Naive").

V̂ = mean over complete logged episodes i of Σ_{t < min(L_i, H)} γᵗ r_it. It ignores the target policy (every
target gets the behavior's value), so it is the "no correction" reference point.

Hyperparameters: `resample` (default True): each (trial, policy) bootstrap-resamples the E complete episodes with
replacement from its key, so trials differ; False uses every episode once (all trials equal).
Assumptions: episodes start from the initial-state distribution; incomplete episodes (cut by a timeout before H)
are dropped (`stitch_jax.estimators.logged`). Differs from the reference, which averages full episodes of up to
1000 steps regardless of the evaluation horizon (spec §10.11).
"""

from __future__ import annotations

import jax.numpy as jnp

from stitch_jax.estimators.base import BatchedEstimator, check_inputs, first_nonfinite, resolve_horizon_gamma
from stitch_jax.estimators.logged import discounts, logged_episodes, resample_indices


class Naive(BatchedEstimator):
    """Mean discounted logged return (see the module doc). Per-sample values: one per resampled episode `[E]`."""

    name = "naive"
    bad_what = "episode"

    def __init__(self, episodes, target_policy, *, horizon: int, gamma: float, resample: bool = True):
        self.episodes, self.target_policy = episodes, target_policy
        self.horizon, self.gamma, self.resample = int(horizon), float(gamma), bool(resample)

    @classmethod
    def fit(cls, transitions, target_policy, key, *, task=None, behavior=None, horizon=None, gamma=None,
            progress: bool = True, resample: bool = True) -> "Naive":
        """Cut the complete logged episodes at H (`behavior`, `key` and `progress` are unused: nothing is learned)."""
        check_inputs(transitions, target_policy, task)
        horizon, gamma = resolve_horizon_gamma(task, horizon, gamma)
        return cls(logged_episodes(transitions, horizon), target_policy, horizon=horizon, gamma=gamma,
                   resample=resample)

    def model_tree(self):
        return self.episodes

    def dynamic_args(self):
        return self.gamma

    def sample_values(self, episodes, gamma, params, key):
        returns = jnp.sum(episodes.rewards * episodes.mask * discounts(episodes.mask.shape[1], gamma), axis=1)
        values = returns[resample_indices(key, episodes.n_episodes, self.resample)]
        return values, first_nonfinite(values)

"""Per-decision importance sampling, plain (PDIS) and weighted (WPDIS), on the logged episodes (spec §6, "IS").

With per-step log-ratios ℓ_it = log π(a_it|s_it) − log β(a_it|s_it) (full densities of both policies, tanh
Jacobians included; each optionally clipped to [lo, hi]) and cumulative weights w_it = exp(Σ_{k≤t} ℓ_ik):

    PDIS:  V̂ = (1/E) Σ_i Σ_{t<T_i} γᵗ w_it r_it
    WPDIS: V̂ = Σ_t γᵗ Σ_i w_it r_it / Σ_i w_it

over the E complete episodes cut at H (T_i = min(L_i, H)). In WPDIS an episode that terminated before t stays
in the denominator with its weight frozen at termination and reward 0 (the absorbing-state convention, which
keeps WPDIS consistent when episodes terminate); the reference instead normalises over survivors only (spec §6),
which conditions on survival. Without termination the two agree.

Weights live in log space: w_it is the sum Σ_{k≤t} ℓ_ik, exponentiated only where it multiplies a reward, so
where no cap binds the estimate is the product form up to float rounding. WPDIS self-normalises per step
(Precup, Sutton & Singh 2000, "Eligibility traces for off-policy policy evaluation", ICML) as a softmax of the
cumulative log-weights over the episodes, which is finite for any weights. PDIS, which is not normalised, stays
finite through truncation of the cumulative weights (Ionides 2008, "Truncated importance sampling", J. Comput.
Graph. Stat. 17(2)): the per-step clip alone does not bound a product over hundreds of steps (hi = 2 over 768
steps allows e^1536, and a behavior-cloned β on data that mixes several policies gives ratios far from 1).

Hyperparameters: `log_ratio_clip` — "reference" (default: PDIS (−4, 2), WPDIS (−6, 2), the reference values), a
pair (lo, hi), or None for the unbiased, unclipped estimators. `max_log_weight`: a cap on every cumulative
log-weight Σ_{k≤t} ℓ_ik (`logged.cumulative_log_weights`): "auto" (default: "float32" for PDIS, None for WPDIS),
"float32" (the loosest cap that keeps the estimate inside float32, `logged.float32_log_weight_cap` with the
largest episode Σ_t |r_it|: it binds only where the uncapped PDIS would be non-finite or within a factor 2E of
it), "ionides" (½·log E: weights at most √E, the truncation of Ionides 2008), a number, or None (no cap: a
weight beyond float32 range is reported as a non-finite value).
`resample` (default True): each (trial, policy) bootstrap-resamples the E episodes with replacement from its key;
False uses every episode once. Per-sample values: PDIS gives one per resampled episode `[E]`; WPDIS, being
self-normalised, gives the single estimate `[1]`.
Assumptions: the behavior policy is known (`behavior=(policy, params)`) or behavior-cloned from the data, and both
policies have normalised densities; timeouts are not terminals; incomplete episodes are dropped.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from stitch_jax.estimators.base import BatchedEstimator, check_inputs, first_nonfinite, resolve_horizon_gamma
from stitch_jax.estimators.logged import (check_clip, check_max_log_weight, cumulative_log_weights, discounts,
                                         episode_log_prob, log_ratios, logged_episodes, resample_indices,
                                         resolve_behavior, weight_diagnostics)
from stitch_jax.keys import as_prng_key


class _ImportanceSampling(BatchedEstimator):
    """Shared fit and weights of PDIS and WPDIS."""

    reference_clip = None
    auto_max_log_weight = None
    """What `max_log_weight="auto"` (the default) means for this estimator."""
    bad_what = "episode"

    def __init__(self, episodes, behavior_log_prob, target_policy, *, horizon: int, gamma: float,
                 log_ratio_clip="reference", max_log_weight="auto", resample: bool = True):
        self.episodes, self.behavior_log_prob, self.target_policy = episodes, behavior_log_prob, target_policy
        self.horizon, self.gamma, self.resample = int(horizon), float(gamma), bool(resample)
        reference = isinstance(log_ratio_clip, str) and log_ratio_clip == "reference"
        self.log_ratio_clip = check_clip(self.reference_clip if reference else log_ratio_clip)
        if isinstance(max_log_weight, str) and max_log_weight == "auto":
            max_log_weight = self.auto_max_log_weight
        episode_abs_rewards = float(jnp.max(jnp.sum(jnp.abs(episodes.rewards) * episodes.mask, axis=1)))
        self.max_log_weight = check_max_log_weight(max_log_weight, episodes.n_episodes, episode_abs_rewards)

    @classmethod
    def fit(cls, transitions, target_policy, key, *, task=None, behavior=None, horizon=None, gamma=None,
            progress: bool = True, log_ratio_clip="reference", max_log_weight="auto", resample: bool = True,
            bc_kwargs: dict | None = None):
        """Cut the complete episodes at H and evaluate the behavior log-density on them once. `key` is used only
        for behavior cloning (when `behavior` is None, with `bc_kwargs`)."""
        check_inputs(transitions, target_policy, task)
        horizon, gamma = resolve_horizon_gamma(task, horizon, gamma)
        if not getattr(target_policy, "has_density", True):
            raise ValueError(f"{cls.__name__} needs a target policy with a normalised density (has_density)")
        behavior_policy, behavior_params = resolve_behavior(transitions, behavior, as_prng_key(key), progress=progress,
                                                            bc_kwargs=bc_kwargs)
        episodes = logged_episodes(transitions, horizon)
        behavior_log_prob = episode_log_prob(behavior_policy, behavior_params, episodes)
        return cls(episodes, behavior_log_prob, target_policy, horizon=horizon, gamma=gamma,
                   log_ratio_clip=log_ratio_clip, max_log_weight=max_log_weight, resample=resample)

    def model_tree(self):
        return self.episodes, self.behavior_log_prob

    def dynamic_args(self):
        return self.gamma

    def weight_diagnostics(self, target_params) -> dict:
        """Effective sample size and capped fraction of the weights, per target `[P]` (`logged.weight_diagnostics`)."""
        return weight_diagnostics(self.target_policy, target_params, self.behavior_log_prob, self.episodes,
                                  self.log_ratio_clip, self.max_log_weight)

    def _resampled_log_weights(self, models, params, key):
        """Cumulative log-weights `[E, T]` (frozen after an episode's last row), rewards and mask, resampled."""
        episodes, behavior_log_prob = models
        log_ratio = log_ratios(self.target_policy, params, behavior_log_prob, episodes, self.log_ratio_clip)
        index = resample_indices(key, episodes.n_episodes, self.resample)
        log_w = cumulative_log_weights(log_ratio, self.max_log_weight)
        return log_w[index], episodes.rewards[index], episodes.mask[index]


class PDIS(_ImportanceSampling):
    """Per-decision importance sampling (see the module doc). Reference log-ratio clip (−4, 2)."""

    name = "pdis"
    reference_clip = (-4.0, 2.0)
    auto_max_log_weight = "float32"

    def sample_values(self, models, gamma, params, key):
        log_w, rewards, mask = self._resampled_log_weights(models, params, key)
        values = jnp.sum(jnp.exp(log_w) * rewards * mask * discounts(mask.shape[1], gamma), axis=1)
        return values, first_nonfinite(values)


class WPDIS(_ImportanceSampling):
    """Weighted (self-normalised) per-decision importance sampling (see the module doc). Reference clip (−6, 2)."""

    name = "wpdis"
    reference_clip = (-6.0, 2.0)

    def sample_values(self, models, gamma, params, key):
        log_w, rewards, mask = self._resampled_log_weights(models, params, key)
        normalised = jax.nn.softmax(log_w, axis=0)
        value = jnp.sum(discounts(mask.shape[1], gamma) * jnp.sum(normalised * rewards * mask, axis=0))
        values = value[None]
        return values, first_nonfinite(values)

"""Per-decision doubly robust estimation with the FQE critics (spec §6, "DR").

For each complete logged episode i cut at H, with per-step ratios ρ_it = π(a_it|s_it)/β(a_it|s_it) (full
densities, optionally log-clipped), cumulative weights w_it = Π_{k≤t} ρ_ik (w_{i,−1} = 1) and the
horizon-indexed critic of `stitch_jax.estimators.fqe` (steps to go H − t at row t):

    V̂ = (1/E) Σ_i Σ_{t<T_i} γᵗ [ w_it (r_it − Q_{H−t}(s_it, a_it)) + w_{i,t−1} V_{H−t}(s_it) ],
    V_{H−t}(s) = mean over `n_action_samples` actions a ~ π(s) of Q_{H−t}(s, a).

It is unbiased when either the weights or the critic are exact; with a finite horizon the time index makes the
critic's control variate match each row's remaining horizon. After a true terminal nothing is added (the
critic's target already stops there); timeouts are not terminals; incomplete episodes are dropped.

Training and batching: the critics train inside `sample_values` exactly as in FQE (same keywords and defaults,
see `critic_hyperparameters`), one pair per (trial, policy); the DR terms are computed for every episode once,
then `resample` (default True) bootstrap-resamples the episodes per (trial, policy). Per-sample values: one per
resampled episode `[E]`. The critic is evaluated on `EPISODE_BATCH` episodes at a time (memory and speed only).
Weights live in log space (cumulative sums of log-ratios, exponentiated only where they multiply a term), so
where no cap binds the estimate is the product form up to float rounding. They stay finite through truncation
of the cumulative weights, as for PDIS (Ionides 2008, "Truncated importance sampling", J. Comput. Graph. Stat.
17(2); the truncated-weight DR of Jiang & Li 2016, "Doubly robust off-policy value evaluation for reinforcement
learning", ICML): over hundreds of steps, or with a behavior-cloned β on data that mixes several policies, the
uncapped weights leave float32.
Hyperparameters: the FQE critic keywords; `log_ratio_clip` (default None: unclipped, as the reference DR);
`max_log_weight` (a cap on every cumulative log-weight: default "float32", the loosest cap that keeps the estimate
inside float32, `logged.float32_log_weight_cap` with every row's reward and two critic values bounded by
max|r| · (1 + 2·`CRITIC_MARGIN`·H); "ionides" (½·log E), a number, or None: no cap, a weight beyond float32 is
reported as a non-finite value); `n_action_samples` (default 2); `resample`.
Assumptions: the behavior policy is known (`behavior=(policy, params)`) or behavior-cloned (`bc_kwargs`); both
policies have normalised densities.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from stitch_jax.estimators.base import BatchedEstimator, check_inputs, first_nonfinite, resolve_horizon_gamma
from stitch_jax.estimators.fqe import CriticConfig, CriticData, critic_hyperparameters, critic_q, train_critics
from stitch_jax.estimators.logged import (check_clip, check_max_log_weight, cumulative_log_weights, discounts,
                                         episode_log_prob, log_ratios, logged_episodes, resample_indices,
                                         resolve_behavior, weight_diagnostics)
from stitch_jax.keys import as_prng_key

CRITIC_MARGIN = 4.0
"""How far beyond the exact bound G_H · max|r| the critic's |Q| may stray in the "float32" weight cap (its output is
trained towards targets inside that bound, not clipped to it)."""
EPISODE_BATCH = 25
"""Episodes whose critic values are computed at once (a `lax.map` over batches of them): it bounds the critic's
intermediates to [trials·P, 25·T, hidden] instead of [trials·P, E·T, hidden]; the values do not depend on it."""


class DR(BatchedEstimator):
    """Per-decision doubly robust estimator with horizon-indexed FQE critics (see the module doc)."""

    name = "dr"
    bad_what = "episode"

    def __init__(self, data: CriticData, episodes, behavior_log_prob, target_policy, config: CriticConfig, *,
                 gamma: float, log_ratio_clip=None, max_log_weight="float32", n_action_samples: int = 2,
                 resample: bool = True):
        self.data, self.episodes, self.behavior_log_prob = data, episodes, behavior_log_prob
        self.target_policy, self.config, self.gamma = target_policy, config, float(gamma)
        self.log_ratio_clip, self.resample = check_clip(log_ratio_clip), bool(resample)
        reward_bound = float(jnp.max(jnp.abs(data.rewards)))
        term_bound = episodes.mask.shape[1] * reward_bound * (1.0 + 2.0 * CRITIC_MARGIN * config.horizon)
        self.max_log_weight = check_max_log_weight(max_log_weight, episodes.n_episodes, term_bound)
        if isinstance(n_action_samples, bool) or not isinstance(n_action_samples, (int, np.integer)) \
                or n_action_samples < 1:
            raise ValueError(f"n_action_samples must be a positive int, got {n_action_samples!r}")
        self.n_action_samples = int(n_action_samples)

    @classmethod
    def fit(cls, transitions, target_policy, key, *, task=None, behavior=None, horizon=None, gamma=None,
            progress: bool = True, log_ratio_clip=None, max_log_weight="float32", n_action_samples: int = 2,
            resample: bool = True, bc_kwargs: dict | None = None, **critic_kwargs) -> "DR":
        """Cut the complete episodes at H, evaluate the behavior log-density once (cloning it when `behavior` is
        None, with `key`) and prepare the critic data; critics train in `estimate`."""
        check_inputs(transitions, target_policy, task)
        horizon, gamma = resolve_horizon_gamma(task, horizon, gamma)
        if not getattr(target_policy, "has_density", True):
            raise ValueError("DR needs a target policy with a normalised density (has_density)")
        config = CriticConfig(horizon, **critic_hyperparameters(**critic_kwargs))
        behavior_policy, behavior_params = resolve_behavior(transitions, behavior, as_prng_key(key),
                                                            progress=progress, bc_kwargs=bc_kwargs)
        episodes = logged_episodes(transitions, horizon)
        behavior_log_prob = episode_log_prob(behavior_policy, behavior_params, episodes)
        return cls(CriticData.from_transitions(transitions), episodes, behavior_log_prob, target_policy, config,
                   gamma=gamma, log_ratio_clip=log_ratio_clip, max_log_weight=max_log_weight,
                   n_action_samples=n_action_samples, resample=resample)

    def model_tree(self):
        return self.data, self.episodes, self.behavior_log_prob

    def dynamic_args(self):
        return self.gamma

    def weight_diagnostics(self, target_params) -> dict:
        """Effective sample size and capped fraction of the weights, per target `[P]` (`logged.weight_diagnostics`)."""
        return weight_diagnostics(self.target_policy, target_params, self.behavior_log_prob, self.episodes,
                                  self.log_ratio_clip, self.max_log_weight)

    def sample_values(self, models, gamma, params, key):
        data, episodes, behavior_log_prob = models
        k_train, k_act, k_resample = jax.random.split(key, 3)
        critic = train_critics(self.config, data, gamma, self.target_policy, params, k_train)
        E, T = episodes.mask.shape
        to_go = self.config.horizon - jnp.arange(T)
        log_w = cumulative_log_weights(
            log_ratios(self.target_policy, params, behavior_log_prob, episodes, self.log_ratio_clip),
            self.max_log_weight)
        w = jnp.exp(log_w)
        w_prev = jnp.exp(jnp.concatenate([jnp.zeros((E, 1)), log_w[:, :-1]], axis=1))
        weighted = discounts(T, gamma) * episodes.mask

        def episode_value(rows):
            """One episode's DR sum from its rows `[T, ...]`, V from `n_action_samples` actions drawn with its key."""
            obs, act, rewards, w, w_prev, weighted, k_episode = rows
            q_logged = critic_q(self.config, critic, data, gamma, obs, act, to_go)
            sampled = jax.vmap(lambda k: self.target_policy.sample(params, obs, k))(
                jax.random.split(k_episode, self.n_action_samples))  # [n_action_samples, T, A]
            v = jax.vmap(lambda a: critic_q(self.config, critic, data, gamma, obs, a, to_go))(sampled).mean(0)
            return jnp.sum((w * (rewards - q_logged) + w_prev * v) * weighted)

        rows = (episodes.observations, episodes.actions, episodes.rewards, w, w_prev, weighted,
                jax.random.split(k_act, E))
        per_episode = jax.lax.map(episode_value, rows, batch_size=min(EPISODE_BATCH, E))
        values = per_episode[resample_indices(k_resample, E, self.resample)]
        return values, first_nonfinite(values)

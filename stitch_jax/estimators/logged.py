"""What the baseline estimators share: the evaluation horizon and discount, the behavior policy, and the logged
episodes cut at the horizon.

Conventions (every baseline follows them, matching the oracle `rollout_returns`):
- H and γ default to `task.horizon` / `task.gamma`; without a task both must be given (ValueError otherwise;
  `stitch_jax.estimators.base.resolve_horizon_gamma`).
- Logged episodes are `transitions.episodes()` cut at H steps. An episode is *complete* when it reaches H steps
  or ends in a true terminal; an episode cut short by a timeout before H steps (a time-limit truncation, e.g. the
  cut-off last episode of each logging stream) is dropped by the episode-based estimators, since its missing tail
  would bias their returns. Timeouts are never terminals.
- The behavior policy is `(policy, params)` when known, else behavior-cloned from the data.
"""

from __future__ import annotations

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from stitch_jax.data.transitions import Transitions


def resolve_behavior(transitions, behavior, key, *, progress: bool = True, bc_kwargs: dict | None = None):
    """`behavior` = (policy, params) validated, or None: behavior cloning (`fit_behavior_cloning(**bc_kwargs)`)."""
    if behavior is None:
        from stitch_jax.policies.bc import fit_behavior_cloning

        return fit_behavior_cloning(transitions, key, progress=progress, **(bc_kwargs or {}))
    if not (isinstance(behavior, (tuple, list)) and len(behavior) == 2):
        raise TypeError(f"behavior must be a (policy, params) pair or None, got {type(behavior).__name__}")
    policy, params = behavior
    if (policy.obs_dim, policy.act_dim) != (transitions.obs_dim, transitions.act_dim):
        raise ValueError(f"behavior policy has obs_dim/act_dim {(policy.obs_dim, policy.act_dim)}, the transitions "
                         f"{(transitions.obs_dim, transitions.act_dim)}")
    if callable(getattr(policy, "validate_params", None)):
        policy.validate_params(params)
    if not getattr(policy, "has_density", True):
        raise ValueError(f"behavior policy {type(policy).__name__} has no normalised density (has_density=False)")
    return policy, jax.tree_util.tree_map(jnp.asarray, params)


@flax.struct.dataclass
class LoggedEpisodes:
    """Complete logged episodes cut at the horizon: `observations [E, T, S]`, `actions [E, T, A]`, `rewards [E, T]`,
    `mask [E, T]` (float32, 1 on real rows), with T = min(H, longest episode). Padding rows are zeros."""

    observations: jax.Array
    actions: jax.Array
    rewards: jax.Array
    mask: jax.Array

    @property
    def n_episodes(self) -> int:
        return self.mask.shape[0]


def logged_episodes(transitions: Transitions, horizon: int) -> LoggedEpisodes:
    """The complete episodes of `transitions` cut at `horizon` steps (see the module doc); ValueError if none."""
    episodes = transitions.episodes()
    last = np.clip(episodes.lengths - 1, 0, None)
    ended_terminal = episodes.terminals[np.arange(len(last)), last]
    complete = (episodes.lengths >= horizon) | ended_terminal
    if not complete.any():
        raise ValueError(f"no complete episode: every one of the {len(complete)} logged episodes is cut by a timeout "
                         f"before the horizon H={horizon} (longest {int(episodes.lengths.max())} steps); use a "
                         f"shorter horizon or longer episodes")
    T = int(min(horizon, episodes.lengths[complete].max()))

    def take(x):
        return jnp.asarray(x[complete, :T])

    return LoggedEpisodes(take(episodes.observations), take(episodes.actions), take(episodes.rewards),
                          take(episodes.mask.astype(np.float32)))


def discounts(T: int, gamma) -> jax.Array:
    """γ^t for t < T, `[T]` float32 (γ may be traced)."""
    return jnp.asarray(gamma, jnp.float32) ** jnp.arange(T, dtype=jnp.float32)


def resample_indices(key, n: int, resample: bool) -> jax.Array:
    """`[n]` episode indices: n draws with replacement (bootstrap) when `resample`, else 0..n−1."""
    if resample:
        return jax.random.randint(key, (n,), 0, n)
    return jnp.arange(n)


EPISODE_BATCH = 256
"""Episodes whose policy densities are computed at once (a `lax.map` over batches of them): it bounds the policy
network's intermediates to [trials·P, 256, T, hidden] instead of [trials·P, E, T, hidden] (148 GiB on the hopper
suite's 11,360 episodes × 10 targets × 5 trials); the values do not depend on it."""


def episode_log_prob(policy, params, episodes: LoggedEpisodes) -> jax.Array:
    """log π(a_t|s_t) `[E, T]` (0 on padding), `EPISODE_BATCH` episodes at a time."""
    def rows_log_prob(rows):
        return policy.log_prob(params, *rows)

    log_prob = jax.lax.map(rows_log_prob, (episodes.observations, episodes.actions),
                           batch_size=min(EPISODE_BATCH, episodes.n_episodes))
    return jnp.where(episodes.mask > 0, log_prob, 0.0)


def log_ratios(target_policy, target_params, behavior_log_prob, episodes: LoggedEpisodes, clip) -> jax.Array:
    """Per-step log π(a_t|s_t) − log β(a_t|s_t) `[E, T]` (0 on padding), each clipped to `clip` = (lo, hi) or None.

    `behavior_log_prob [E, T]` is precomputed at fit time (it does not depend on the target).
    """
    log_ratio = episode_log_prob(target_policy, target_params, episodes) - behavior_log_prob
    if clip is not None:
        log_ratio = jnp.clip(log_ratio, clip[0], clip[1])
    return jnp.where(episodes.mask > 0, log_ratio, 0.0)


def cumulative_log_weights(log_ratio: jax.Array, max_log_weight) -> jax.Array:
    """Cumulative log-weights Σ_{k≤t} ℓ_k along axis 1 of `log_ratio [E, T]`, capped at `max_log_weight` (None: not
    capped). The weights stay in log space: a product of T ratios is this sum, exponentiated only where it is used.
    The cap is truncated importance sampling (Ionides 2008, J. Comput. Graph. Stat. 17(2); Bottou et al. 2013,
    JMLR 14, clip weights at a constant): weights above e^max are set to e^max, which trades a bias towards the
    behavior for finite variance and keeps weights inside float32 on long horizons."""
    log_w = jnp.cumsum(log_ratio, axis=1)
    return log_w if max_log_weight is None else jnp.minimum(log_w, max_log_weight)


FLOAT32_LOG_MAX = float(np.log(np.finfo(np.float32).max))


def float32_log_weight_cap(n_episodes: int, term_bound: float) -> float:
    """The largest cap C on the cumulative log-weights for which E episodes' weighted sums stay inside float32:
    with each episode's unweighted terms summing to at most `term_bound` in absolute value and every weight at most
    e^C, the sum over E episodes is at most E · term_bound · e^C ≤ float32 max / 2, so
    C = log(float32 max / 2) − log E − log max(term_bound, 1) (the floor keeps every weight itself finite, so that
    a weight times a zero term is 0, not NaN). A cap this high binds only where the uncapped weights would put the
    estimate within a factor 2E of float32's limit (or beyond it, as over hundreds of steps)."""
    return FLOAT32_LOG_MAX - float(np.log(2.0 * n_episodes)) - float(np.log(max(float(term_bound), 1.0)))


def check_max_log_weight(max_log_weight, n_episodes: int, term_bound: float):
    """`max_log_weight` as None, a finite float ≤ 80 (e^80 ≈ 5.5e34 leaves float32 room, 3.4e38, for an episode's
    Σ|r_t| up to ~6000), "ionides": ½·log E for E episodes, i.e. weights truncated at √E times the unit mean
    weight (Ionides 2008), or "float32": `float32_log_weight_cap(E, term_bound)`, the loosest cap that keeps the
    estimate finite; ValueError otherwise."""
    if max_log_weight is None:
        return None
    if isinstance(max_log_weight, str) and max_log_weight == "ionides":
        return 0.5 * float(np.log(n_episodes))
    if isinstance(max_log_weight, str) and max_log_weight == "float32":
        return float32_log_weight_cap(n_episodes, term_bound)
    if isinstance(max_log_weight, bool) or not isinstance(max_log_weight, (int, float)) \
            or not -np.inf < float(max_log_weight) <= 80.0:
        raise ValueError(f"max_log_weight must be None, \"ionides\", \"float32\" or a finite number <= 80, got "
                         f"{max_log_weight!r}")
    return float(max_log_weight)


def weight_diagnostics(target_policy, target_params, behavior_log_prob, episodes: LoggedEpisodes, clip,
                       max_log_weight) -> dict:
    """How far importance weights can be trusted, per stacked target policy `[P]` (numpy):

    - `ess`: the effective sample size (Σ_i w_i)² / Σ_i w_i² of the E episodes' final cumulative weights (Kong
      1992; Owen 2013, "Monte Carlo theory, methods and examples", §9.3), computed in log space: E when every
      weight is equal, 1 when one episode carries all the weight;
    - `capped_fraction`: the fraction of logged rows whose cumulative log-weight exceeds `max_log_weight`, i.e.
      where truncation changed the weight (0 without a cap);
    - `max_log_weight`: the largest cumulative log-weight before the cap (above `FLOAT32_LOG_MAX`, ≈ 88.7, that
      weight is not a float32 number).
    """
    def one(params):
        log_ratio = log_ratios(target_policy, params, behavior_log_prob, episodes, clip)
        log_w = jnp.cumsum(log_ratio, axis=1)
        final = log_w[:, -1]  # the cumulative weight is frozen after each episode's last row
        if max_log_weight is None:
            capped = jnp.zeros(())
        else:
            final = jnp.minimum(final, max_log_weight)
            capped = jnp.sum((log_w > max_log_weight) * episodes.mask) / jnp.sum(episodes.mask)
        ess = jnp.exp(2.0 * jax.nn.logsumexp(final) - jax.nn.logsumexp(2.0 * final))
        return ess, capped, jnp.max(log_w)

    found = jax.device_get(jax.lax.map(one, target_params))
    return {key: np.asarray(value, np.float64) for key, value in zip(("ess", "capped_fraction", "max_log_weight"),
                                                                       found)}


def check_clip(clip):
    """`clip` as None or a float pair (lo, hi) with lo < hi; ValueError otherwise."""
    if clip is None:
        return None
    if not (isinstance(clip, (tuple, list)) and len(clip) == 2) or not float(clip[0]) < float(clip[1]):
        raise ValueError(f"log_ratio_clip must be None, \"reference\" or a pair (lo, hi) with lo < hi, got {clip!r}")
    return float(clip[0]), float(clip[1])


def initial_state_sampler(task, transitions):
    """(pool, sample(pool, key, n) -> [n, S]): the task's reset distribution, else the dataset's episode starts."""
    if task is not None:
        return (), lambda pool, key, n: jax.vmap(task.reset)(jax.random.split(key, n)).obs
    starts = jnp.asarray(transitions.observations[transitions.episode_starts()])
    return starts, lambda pool, key, n: pool[jax.random.randint(key, (n,), 0, pool.shape[0])]

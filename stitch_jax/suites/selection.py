"""Choosing a suite's ladder and behavior policy from policy values: pure numpy, no JAX.

`screen_candidates` picks which snapshots get the expensive oracle from cheap screening values; `select_ladder`
picks `n` evenly spread targets and `select_behavior` the "medium" policy from the candidates' oracle values;
`gap_ratio` is the spread rule a committed ladder must meet (largest gap / median gap between neighbours).
"""

import numpy as np


def check_values(values, n: int) -> np.ndarray:
    """`values` as a finite 1-D float64 array of at least `n >= 2` entries that are not all equal, else ValueError."""
    values = np.asarray(values, np.float64)
    if values.ndim != 1:
        raise ValueError(f"values must be 1-D [K], got shape {values.shape}")
    if not np.isfinite(values).all():
        raise ValueError(f"values must be finite; first bad index {int(np.argmax(~np.isfinite(values)))}")
    if n < 2 or values.size < n:
        raise ValueError(f"need 2 <= n <= len(values), got n={n}, len(values)={values.size}")
    if np.ptp(values) == 0:
        raise ValueError("all values are equal: no ladder spans a range")
    return values


def select_ladder(values, n: int = 10) -> np.ndarray:
    """Indices of `n` distinct entries of `values [K]` with values as evenly spread as possible, ascending.

    The first and last are the minimum and the maximum; in between, entries are matched in order to the evenly
    spaced targets t_k = min + k (max − min)/(n − 1), choosing the increasing sequence that minimises
    Σ (v − t_k)² (exact dynamic programme over the sorted values, O(n K²)). Returns int `[n]`, values
    non-decreasing.
    """
    values = check_values(values, int(n))
    order = np.argsort(values, kind="stable")
    v = values[order]
    m = v.size
    targets = np.linspace(v[0], v[-1], n)
    cost = np.full((n, m), np.inf)
    back = np.zeros((n, m), np.int64)
    cost[0, 0] = (v[0] - targets[0]) ** 2
    for k in range(1, n):
        best_prev = np.minimum.accumulate(cost[k - 1])  # best_prev[j] = min over i <= j
        arg_prev = np.zeros(m, np.int64)
        for j in range(1, m):
            arg_prev[j] = j if cost[k - 1, j] < best_prev[j - 1] else arg_prev[j - 1]
        cost[k, 1:] = best_prev[:-1] + (v[1:] - targets[k]) ** 2
        back[k, 1:] = arg_prev[:-1]
    picks = [m - 1]
    for k in range(n - 1, 0, -1):
        picks.append(back[k, picks[-1]])
    return order[np.array(picks[::-1])]


def select_behavior(values, fraction: float = 1.0 / 3.0, exclude=()) -> int:
    """Index of the entry of `values [K]` closest to min + fraction (max − min) ("medium": fraction 1/3), skipping
    the indices in `exclude` (the ladder, so the behavior policy is not also a target); min/max over all K."""
    values = check_values(values, 2)
    if not 0.0 <= fraction <= 1.0:
        raise ValueError(f"fraction must be in [0, 1], got {fraction}")
    distance = np.abs(values - (values.min() + fraction * np.ptp(values)))
    distance[np.asarray(exclude, np.int64)] = np.inf
    if np.isinf(distance).all():
        raise ValueError(f"every one of the {values.size} entries is excluded")
    return int(np.argmin(distance))


def screen_candidates(values, n: int = 10, per_target: int = 3, behavior_fraction: float | None = None,
                      per_behavior: int = 0) -> np.ndarray:
    """Sorted distinct indices: for each of `n` evenly spaced levels between min and max of `values [K]`, the
    `per_target` entries nearest to it (argmin and argmax always included), plus the `per_behavior` entries nearest
    to min + behavior_fraction (max − min), so the behavior is chosen among oracle-evaluated policies near its level.
    `per_target` grows until there are at least n + 1 candidates (a ladder of n plus a behavior policy), or all K."""
    values = check_values(values, int(n))
    if int(per_target) < 1:
        raise ValueError(f"per_target must be >= 1, got {per_target}")
    if int(per_behavior) < 0 or (per_behavior and behavior_fraction is None):
        raise ValueError(f"per_behavior must be >= 0 and needs behavior_fraction, got {per_behavior}, "
                         f"{behavior_fraction}")
    levels = np.linspace(values.min(), values.max(), int(n))
    nearest = np.argsort(np.abs(values[None, :] - levels[:, None]), axis=1, kind="stable")  # [n, K]
    extra = [np.argmin(values), np.argmax(values)]
    if per_behavior:
        level = values.min() + float(behavior_fraction) * np.ptp(values)
        extra += np.argsort(np.abs(values - level), kind="stable")[:int(per_behavior)].tolist()
    for c in range(int(per_target), values.size + 1):
        picked = np.union1d(nearest[:, :c].ravel(), extra)
        if picked.size > n or picked.size == values.size:
            return picked.astype(np.int64)
    return np.arange(values.size)


def gap_ratio(values) -> float:
    """Largest gap between neighbouring sorted `values` over their median gap (1.0 for an even ladder)."""
    gaps = np.diff(np.sort(np.asarray(values, np.float64)))
    if gaps.size < 1 or np.median(gaps) <= 0:
        raise ValueError(f"need at least two distinct values with a positive median gap, got {values!r}")
    return float(gaps.max() / np.median(gaps))

"""OPE metrics on policy values: log-RMSE, Spearman rank correlation, Regret@k, mean ± standard error.

Values are normalised by the true values' range over the target set, `(v − V_min) / (V_max − V_min)`, as in
the reference protocol (spec §7). Estimates come as `[K, P]` (trials × policies).
"""

import numpy as np
import scipy.stats


def _check(true_values, estimates):
    true_values = np.asarray(true_values, np.float64)
    estimates = np.atleast_2d(np.asarray(estimates, np.float64))
    if true_values.ndim != 1 or true_values.size < 2:
        raise ValueError(f"true values must be [P] with P >= 2, got shape {true_values.shape}")
    if estimates.shape[-1] != true_values.size:
        raise ValueError(f"estimates {estimates.shape} do not match {true_values.size} policies")
    if not (np.isfinite(true_values).all() and np.isfinite(estimates).all()):
        raise ValueError("true values and estimates must be finite")
    if np.ptp(true_values) == 0:
        raise ValueError("true values are all equal: normalised metrics are undefined")
    return true_values, estimates


def normalize_values(values, true_values):
    """Map values onto the true values' range: `(v − min(true)) / (max(true) − min(true))`."""
    true_values = np.asarray(true_values, np.float64)
    return (np.asarray(values, np.float64) - true_values.min()) / np.ptp(true_values)


def log_rmse(true_values, estimates) -> float:
    """Pooled `ln sqrt(mean over trials and policies of normalised squared error)` (the reference's number)."""
    true_values, estimates = _check(true_values, estimates)
    err = normalize_values(estimates, true_values) - normalize_values(true_values, true_values)
    return float(np.log(np.sqrt(np.mean(err ** 2))))


def spearman(true_values, estimate) -> float:
    """Spearman rank correlation between true values `[P]` and one trial's estimates `[P]`; a constant estimate
    carries no ranking and scores 0."""
    true_values, estimate = _check(true_values, estimate)
    if np.ptp(estimate[0]) == 0:
        return 0.0
    return float(scipy.stats.spearmanr(true_values, estimate[0]).statistic)


def regret_at_k(true_values, estimate, k: int = 1) -> float:
    """`max(true_norm) − max(true_norm over the k policies ranked highest by the estimate)`."""
    true_values, estimate = _check(true_values, estimate)
    if not 1 <= k <= true_values.size:
        raise ValueError(f"k must be in 1..{true_values.size}, got {k}")
    true_norm = normalize_values(true_values, true_values)
    top = np.argsort(-estimate[0], kind="stable")[:k]
    return float(true_norm.max() - true_norm[top].max())


def _mean_se(x) -> dict:
    x = np.asarray(x, np.float64)
    se = float(x.std(ddof=1) / np.sqrt(x.size)) if x.size > 1 else float("nan")
    return {"mean": float(x.mean()), "se": se}


def summarize(true_values, estimates, top_k: int = 2) -> dict:
    """Per-trial metrics with mean ± standard error over trials, plus the pooled log-RMSE.

    Returns a JSON-ready dict: `log_rmse_pooled`, and `{mean, se}` of per-trial `log_rmse`, `spearman`,
    `regret_at_1`, `regret_at_k`, plus per-policy mean/SE of the raw estimates.
    """
    true_values, estimates = _check(true_values, estimates)
    per_trial = {
        "log_rmse": [log_rmse(true_values, e[None]) for e in estimates],
        "spearman": [spearman(true_values, e) for e in estimates],
        "regret_at_1": [regret_at_k(true_values, e, 1) for e in estimates],
        f"regret_at_{top_k}": [regret_at_k(true_values, e, top_k) for e in estimates],
    }
    summary = {"log_rmse_pooled": log_rmse(true_values, estimates), "trials": int(estimates.shape[0])}
    summary.update({name: _mean_se(v) for name, v in per_trial.items()})
    summary["per_trial"] = per_trial
    summary["per_policy"] = {"true": true_values.tolist(), "estimate_mean": estimates.mean(0).tolist(),
                             "estimate_se": (estimates.std(0, ddof=1) / np.sqrt(len(estimates))).tolist()
                             if len(estimates) > 1 else [float("nan")] * true_values.size}
    return summary

import numpy as np
import pytest
import scipy.stats

from stitch_jax import metrics

TRUE = np.array([0.0, 10.0, 20.0, 30.0, 40.0])


def test_perfect_estimates():
    s = metrics.summarize(TRUE, np.stack([TRUE + 1e-9, TRUE - 1e-9]))
    assert s["spearman"]["mean"] == pytest.approx(1.0)
    assert s["regret_at_1"]["mean"] == 0.0 and s["regret_at_2"]["mean"] == 0.0
    assert s["log_rmse_pooled"] < -15


def test_log_rmse_known_value():
    # every estimate off by 4 on a range of 40 -> normalised error 0.1 -> ln(0.1)
    assert metrics.log_rmse(TRUE, TRUE + 4.0) == pytest.approx(np.log(0.1))


def test_regret_and_spearman_known_values():
    est = np.array([0.0, 10.0, 20.0, 50.0, 30.0])  # ranks policy 3 first (true 30 of max 40)
    assert metrics.regret_at_k(TRUE, est, 1) == pytest.approx(0.25)
    assert metrics.regret_at_k(TRUE, est, 2) == 0.0
    assert metrics.spearman(TRUE, est) == pytest.approx(scipy.stats.spearmanr(TRUE, est).statistic)
    assert metrics.spearman(TRUE, -TRUE) == pytest.approx(-1.0)


def test_summary_mean_and_se_over_trials():
    est = np.stack([TRUE + 4.0, TRUE - 4.0, TRUE + 8.0])
    s = metrics.summarize(TRUE, est)
    per = [np.log(0.1), np.log(0.1), np.log(0.2)]
    assert s["log_rmse"]["mean"] == pytest.approx(np.mean(per))
    assert s["log_rmse"]["se"] == pytest.approx(np.std(per, ddof=1) / np.sqrt(3))
    assert s["trials"] == 3 and len(s["per_policy"]["estimate_mean"]) == 5


def test_bad_inputs():
    with pytest.raises(ValueError, match="do not match 5 policies"):
        metrics.summarize(TRUE, np.ones((2, 4)))
    with pytest.raises(ValueError, match="finite"):
        metrics.log_rmse(TRUE, np.full(5, np.nan))
    with pytest.raises(ValueError, match="all equal"):
        metrics.log_rmse(np.ones(3), np.ones(3))

"""experiments/sweeps/seed_table.py: mean ± SE over denoiser seeds and paired differences, on hand-made results."""

import json
import math

import pytest
from experiment_scripts import load_script


def load_seed_table():
    return load_script("sweeps/seed_table.py")


def write_run(root, name, rows):
    """A results.json in root/name with one record per (estimator, log_rmse, spearman, regret)."""
    estimators = {est: {"metrics": {"log_rmse": {"mean": lr}, "spearman": {"mean": sp}, "regret_at_1": {"mean": rg}},
                        "fit_s": 1.0, "compile_s": 2.0, "estimate_s": 3.0} for est, lr, sp, rg in rows}
    (root / name).mkdir()
    (root / name / "results.json").write_text(json.dumps({"estimators": estimators}))


def test_means_ses_and_paired_differences_over_seeds(tmp_path):
    table = load_seed_table()
    write_run(tmp_path, "base_s1", [("stitch", -2.0, 0.9, 0.1), ("fqe", -1.5, 0.8, 0.2)])
    write_run(tmp_path, "base_s2", [("stitch", -1.0, 0.7, 0.3), ("fqe", -1.7, 0.8, 0.2)])
    write_run(tmp_path, "lever_s1", [("stitch", -2.5, 1.0, 0.0)])
    write_run(tmp_path, "lever_s2", [("stitch", -1.1, 0.6, 0.2)])
    write_run(tmp_path, "not_a_seed_run", [("stitch", 0.0, 0.0, 0.0)])
    entries = {e["setting"]: e for e in table.summarise(table.collect(tmp_path), "base")}
    assert set(entries) == {"base", "fqe", "lever"}
    assert entries["base"]["log_rmse"] == pytest.approx((-1.5, 0.5))  # SE = sd / sqrt(2) = 0.7071 / 1.4142
    assert entries["fqe"]["log_rmse"] == pytest.approx((-1.6, 0.1))
    assert entries["lever"]["delta_log_rmse"] == pytest.approx((-0.3, 0.2))  # Δ = -0.5, -0.1
    assert entries["base"]["delta_log_rmse"] is None
    assert entries["lever"]["log_rmse_per_seed"] == [-2.5, -1.1]
    markdown = table.markdown(list(entries.values()), "base")
    assert "| lever | 1,2 | -2.500 / -1.100 | -1.800 ± 0.700 |" in markdown
    assert "-0.300 ± 0.200" in markdown and "1 / 2 / 3 |" in markdown
    one = table.mean_se([4.0])
    assert one[0] == 4.0 and math.isnan(one[1])
    with pytest.raises(SystemExit, match="no <setting>_s<seed>"):
        table.main([str(tmp_path / "empty")])

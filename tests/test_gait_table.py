"""experiments/diagnosis/gait_table.py: alive-weighted velocity and reward per step, on a hand-made diagnosis."""

import json

import numpy as np
import pytest
from experiment_scripts import load_script


def load_gait_table():
    return load_script("diagnosis/gait_table.py")


def write_diagnosis(root, task="hopper"):
    """One target, T = 4: generated rollouts all alive at 1 m/s; real ones half alive after step 1 at 2 m/s."""
    T, S_A = 4, 14
    gen_mean, real_mean = np.zeros((1, T, S_A)), np.zeros((1, T, S_A))
    gen_mean[..., 5], real_mean[..., 5] = 1.0, 2.0
    real_mean[0, 0, 5] = 4.0  # the first step counts with weight 1, the later ones with 0.5
    gen_alive, real_alive = np.ones((1, T)), np.array([[1.0, 0.5, 0.5, 0.5]])
    gen_reward = np.full((1, T), 2.0)            # 2 per alive step, every rollout alive
    real_reward = np.array([[3.0, 1.5, 1.5, 1.5]])  # 3 per alive step, averaged with the ended rollouts' 0
    np.savez(root / "arrays.npz", gen_mean=gen_mean, real_mean=real_mean, gen_alive=gen_alive, real_alive=real_alive,
             gen_reward=gen_reward, real_reward=real_reward)
    target = {"target": 0, "oracle": 10.0, "estimate": 8.0, "real_value": 9.5, "terminated_gen": 0.0,
              "terminated_real": 0.5, "length_gen_mean": 4.0, "length_real_mean": 2.5}
    (root / "summary.json").write_text(json.dumps({"task": task, "targets": [target]}))


def test_velocity_and_reward_are_weighted_by_the_alive_fraction(tmp_path):
    gait = load_gait_table()
    write_diagnosis(tmp_path)
    assert gait.main([str(tmp_path), "--steps", "4"]) == 0
    row = json.loads((tmp_path / "gait.json").read_text())["targets"][0]
    assert row["velocity_gen"] == pytest.approx(1.0)
    assert row["velocity_real"] == pytest.approx((4.0 + 3 * 0.5 * 2.0) / 2.5)  # 2.8
    assert row["reward_per_step_gen"] == pytest.approx(2.0)
    assert row["reward_per_step_real"] == pytest.approx(3.0)
    assert "| 0 | 10.0 | 8.0 | 9.5 | 0.00 / 0.50 | 4 / 2 | 1.00 / 2.80 | 2.00 / 3.00 |" in (
        tmp_path / "gait.md").read_text()
    # the first step only: the real rollouts' 4 m/s
    gait.main([str(tmp_path), "--steps", "1"])
    assert json.loads((tmp_path / "gait.json").read_text())["targets"][0]["velocity_real"] == pytest.approx(4.0)


def test_refuses_unknown_tasks_and_missing_inputs(tmp_path):
    gait = load_gait_table()
    write_diagnosis(tmp_path, task="pendulum")
    with pytest.raises(ValueError, match="no forward-velocity index for task 'pendulum'"):
        gait.main([str(tmp_path)])
    with pytest.raises(SystemExit):
        gait.main([str(tmp_path / "missing")])

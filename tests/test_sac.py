"""SAC: replay ring, squashed log-density, config checks, time limits are not terminals, resume, pendulum learning."""

import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from stitch_jax.envs import make_task, rollout_returns
from stitch_jax.training.replay import ReplayBuffer
from stitch_jax.training.sac import SACConfig, _SAC, train_sac
from stitch_jax.training.snapshot_training import TrainingInterrupted, _init, _run_chunk

SHORT = SACConfig(total_steps=8 * 750, num_envs=8, gradient_steps=8, hidden=(32, 32), critic_hidden=(32, 32),
                  batch_size=64, replay_size=6000, warmup_steps=800, actor_learning_rate=1e-3,
                  critic_learning_rate=1e-3, alpha_learning_rate=1e-3)
TINY = SACConfig(total_steps=4 * 16, num_envs=4, gradient_steps=2, hidden=(8, 8), critic_hidden=(8, 8),
                 batch_size=8, replay_size=64, warmup_steps=8, episode_length=5)


def test_replay_ring_overwrites_the_oldest_rows():
    buf = ReplayBuffer.create(5, obs_dim=2, act_dim=1)
    for start in (0, 3, 6):  # rows 0..8 into 5 slots: 5..8 overwrite 0..3
        obs = jnp.arange(start, start + 3, dtype=jnp.float32)[:, None] * jnp.ones((1, 2))
        buf = buf.add(obs, obs[:, :1], obs[:, 0], obs + 0.5, jnp.zeros(3))
    np.testing.assert_array_equal(np.asarray(buf.reward), [5, 6, 7, 8, 4])
    assert int(buf.cursor) == 4 and int(buf.size) == 5
    batch = buf.sample(jax.random.PRNGKey(0), 200)
    assert set(np.asarray(batch["reward"]).tolist()) == {4.0, 5.0, 6.0, 7.0, 8.0}
    np.testing.assert_array_equal(np.asarray(batch["next_obs"][:, 0]), np.asarray(batch["reward"]) + 0.5)
    half = ReplayBuffer.create(10, 2, 1).add(obs, obs[:, :1], obs[:, 0], obs, jnp.zeros(3))
    assert set(np.asarray(half.sample(jax.random.PRNGKey(1), 100)["reward"]).tolist()) == {6.0, 7.0, 8.0}
    with pytest.raises(ValueError, match="capacity 2"):
        ReplayBuffer.create(2, 2, 1).add(obs, obs[:, :1], obs[:, 0], obs, jnp.zeros(3))


def test_sampled_log_prob_is_the_policy_density():
    """log π of SAC's reparameterised samples (from u) equals GaussianPolicy.log_prob at a = tanh(u)."""
    task = make_task("pendulum")
    sac = _SAC(task, TINY)
    params = sac.policy.init(jax.random.PRNGKey(0))
    obs = jax.random.normal(jax.random.PRNGKey(1), (64, task.obs_dim))
    act, logp = sac.sample_with_log_prob(params, obs, jax.random.PRNGKey(2))
    inside = np.abs(np.asarray(act[:, 0])) < 0.99  # atanh(a) in float32 loses digits next to ±1
    assert inside.sum() > 32
    np.testing.assert_allclose(np.asarray(logp)[inside], np.asarray(sac.policy.log_prob(params, obs, act))[inside],
                               rtol=1e-4, atol=1e-4)


def test_config_validation_and_round_trip():
    assert SACConfig.from_dict(SHORT.to_dict()) == SHORT
    assert (SHORT.num_updates, SHORT.steps_per_update) == (750, 8)
    with pytest.raises(ValueError, match="less than one update"):
        SACConfig(total_steps=4, num_envs=8, warmup_steps=0)
    with pytest.raises(ValueError, match="replay_size = 4 is smaller"):
        SACConfig(num_envs=8, replay_size=4)
    with pytest.raises(ValueError, match="warmup_steps"):
        SACConfig(total_steps=100, warmup_steps=100)
    with pytest.raises(ValueError, match="tau"):
        SACConfig(tau=0.0)
    with pytest.raises(ValueError, match="SACConfig.batch_size"):
        SACConfig(batch_size=0)
    with pytest.raises(ValueError, match="activation"):
        SACConfig(activation="sigmoid")
    with pytest.raises(ValueError, match="unknown SACConfig fields"):
        SACConfig.from_dict({"lr": 1.0})


def test_time_limits_are_stored_as_non_terminal():
    """Pendulum never terminates: its 5-step episodes end by truncation only, so every stored terminal flag is 0,
    and each stored next observation is the true one: the next row's observation, except after an episode's last
    step, where the env restarted from a reset state."""
    sac = _SAC(make_task("pendulum"), TINY)
    state, n_done = _init(sac, jax.random.PRNGKey(0)), 0
    for _ in range(4):  # the chunks of test_resume_equals_uninterrupted (compiled once)
        state, _, ret_sum, n = _run_chunk(sac, state, 4)
        n_done += int(n)
    assert n_done == 4 * 3 and np.isfinite(float(ret_sum))  # 16 steps per env: three whole 5-step episodes each
    replay = jax.tree.map(np.asarray, state.replay)
    assert int(replay.size) == 64 and not replay.terminal.any()
    obs, next_obs = replay.obs.reshape(16, 4, -1), replay.next_obs.reshape(16, 4, -1)  # [update, env, S]
    jump = np.abs(obs[1:] - next_obs[:-1]).max(axis=(1, 2))
    ends = np.array([4, 9, 14])
    assert (np.delete(jump, ends) == 0).all() and (jump[ends] > 1e-3).all(), jump


def _run(tmp_path, **kwargs):
    return train_sac(make_task("pendulum"), TINY, jax.random.PRNGKey(3), snapshot_every=4, progress=False,
                     checkpoint_dir=tmp_path, **kwargs)


def test_resume_equals_uninterrupted(tmp_path):
    want = train_sac(make_task("pendulum"), TINY, jax.random.PRNGKey(3), snapshot_every=4, progress=False)
    with pytest.raises(TrainingInterrupted, match="update 4/16"):
        _run(tmp_path / "run", deadline=time.perf_counter())
    got = _run(tmp_path / "run")
    again = _run(tmp_path / "run")  # a finished run reloads its final checkpoint and trains no further
    for result in (got, again):
        jax.tree.map(np.testing.assert_array_equal, want[:2], result[:2])
        for name in ("update", "env_steps", "mean_return", "episodes"):
            np.testing.assert_array_equal(getattr(want[2], name), getattr(result[2], name))
    assert want[2].update.tolist() == [0, 4, 8, 12, 16] and want[2].env_steps.tolist() == [0, 16, 32, 48, 64]
    assert want[2].episodes.tolist() == [0, 0, 4, 4, 4]  # 5-step episodes end at updates 5, 10, 15
    with pytest.raises(ValueError, match="another run.*sac"):
        train_sac(make_task("pendulum"), TINY.replace(tau=0.01), jax.random.PRNGKey(3), snapshot_every=4,
                  progress=False, checkpoint_dir=tmp_path / "run")


def test_sac_improves_pendulum_return():
    """Initial (random) vs final policy after 6,000 env steps: the oracle value rises by > 150 and > 5 SE."""
    task = make_task("pendulum")
    _, snapshots, log = train_sac(task, SHORT, jax.random.PRNGKey(0), snapshot_every=375, progress=False)
    assert log.update.tolist() == [0, 375, 750] and np.isnan(log.mean_return[0])
    first_last = jax.tree.map(lambda x: x[jnp.array([0, 2])], snapshots)
    returns = np.asarray(rollout_returns(task, SHORT.policy(task), first_last, jax.random.PRNGKey(5), 64))
    mean = returns.mean(1)
    se = returns.std(1) / np.sqrt(returns.shape[1])
    assert mean[1] > mean[0] + 150.0 and mean[1] - mean[0] > 5 * np.hypot(*se), (mean, se)

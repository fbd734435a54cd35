"""Shared pieces of the estimators that score synthetic rollouts of a learned model (MBR, PGD, DWM).

- `fit_reward`: the reward that scores generated rows — a fitted `RewardModel` (default), the task's exact
  `true_reward` (`reward="true"`), or a given reward object / function;
- `load_or_train_diffusion`: a trained denoiser from a TrainedDiffusion, a run directory or a DiffusionConfig;
- `initial_state_pool` / `draw_initial_states`: initial states from `task.reset` when a task is given (the
  oracle's distribution), else uniformly from the dataset's episode-start observations;
- `alive_from_healthy`: the alive mask of `rollout_returns` — alive[t] iff s_1 .. s_t are all healthy (the
  initial state is never checked; callers mark row 0 healthy), so with
  `stitch_jax.diffusion.stitching.discounted_returns` the return counts the transition into termination and nothing
  after it.
"""

import os

import jax
import jax.numpy as jnp
import numpy as np

from stitch_jax.estimators.base import check_inputs, resolve_horizon_gamma
from stitch_jax.keys import as_prng_key


FAST_REWARD = dict(n_members=2, max_epochs=4, steps_per_epoch=250, patience=2)
"""Default `RewardModel.fit` settings of these estimators (1000 Adam steps per member; the RewardModel defaults
train up to 200 epochs): enough for the smooth rewards of the demo and probe tasks, and fast on a CPU."""


def fit_reward(reward, transitions, task, key, *, progress: bool, reward_kwargs: dict | None):
    """The reward object (`predict(obs [..., S], act [..., A]) -> [...]`) for `reward` = None / "true" / given.

    None fits a `RewardModel` with `FAST_REWARD` updated by `reward_kwargs`.
    """
    from stitch_jax.reward import RewardModel, TrueReward

    if reward is None:
        return RewardModel.fit(transitions, key, progress=progress, **{**FAST_REWARD, **(reward_kwargs or {})})
    if isinstance(reward, str):
        if reward != "true" or task is None or task.true_reward is None:
            raise ValueError(f"reward={reward!r}: only 'true' is known, and it needs a task with a true_reward")
        return TrueReward(task.true_reward)
    return as_reward(reward)


def as_reward(reward):
    """`reward` with a `predict(obs, act)` method as it is, a function fn(obs, act) as a `TrueReward`; else TypeError."""
    from stitch_jax.reward import TrueReward

    if callable(getattr(reward, "predict", None)):
        return reward
    if callable(reward):
        return TrueReward(reward)
    raise TypeError(f"reward must be None, 'true', an object with predict(obs, act) or a function fn(obs, act); got "
                    f"{type(reward).__name__}")


def load_or_train_diffusion(diffusion, transitions, key, *, progress: bool, who: str):
    """A TrainedDiffusion from a TrainedDiffusion, a run directory or a DiffusionConfig (trained here)."""
    from stitch_jax.diffusion.config import DiffusionConfig
    from stitch_jax.diffusion.train import load_trained_diffusion, train_diffusion

    if isinstance(diffusion, (str, os.PathLike)):
        diffusion = load_trained_diffusion(diffusion)
    elif isinstance(diffusion, DiffusionConfig):
        diffusion = train_diffusion(diffusion, transitions, key, progress=progress)
    if not all(hasattr(diffusion, name) for name in ("obs_dim", "act_dim", "config", "params")):
        raise TypeError(f"{who}: diffusion must be a TrainedDiffusion, a run directory or a DiffusionConfig; got "
                        f"{type(diffusion).__name__}")
    if (diffusion.obs_dim, diffusion.act_dim) != (transitions.obs_dim, transitions.act_dim):
        raise ValueError(f"{who}: diffusion model dims {(diffusion.obs_dim, diffusion.act_dim)} do not match the "
                         f"transitions {(transitions.obs_dim, transitions.act_dim)}")
    return diffusion


def fit_denoiser_estimator(cls, transitions, target_policy, key, *, task, horizon, gamma, progress: bool, diffusion,
                           reward, reward_kwargs: dict | None, who: str, **kwargs):
    """The shared `fit` of the denoiser-based baselines (PGD, DWM): check the inputs, resolve H and γ, fit the reward
    (`fit_reward`), train or load the denoiser (`load_or_train_diffusion`), and build `cls(...)` with the dataset's
    initial-state pool; `kwargs` go to `cls`."""
    check_inputs(transitions, target_policy, task, who)
    horizon, gamma = resolve_horizon_gamma(task, horizon, gamma, who)
    k_diff, k_reward = jax.random.split(as_prng_key(key))
    reward = fit_reward(reward, transitions, task, k_reward, progress=progress, reward_kwargs=reward_kwargs)
    diffusion = load_or_train_diffusion(diffusion, transitions, k_diff, progress=progress, who=who)
    return cls(diffusion, reward, target_policy, horizon=horizon, gamma=gamma, task=task,
               init_states=initial_state_pool(transitions, task), **kwargs)


def initial_state_pool(transitions, task):
    """None when the task's reset is used, else the dataset's episode-start observations `[E, S]` (float32)."""
    if task is not None:
        return None
    return jnp.asarray(transitions.observations[transitions.episode_starts()], jnp.float32)


def draw_initial_states(task, pool, key, n: int):
    """`[n, S]` raw initial states: `task.reset` observations, or uniform draws from `pool [E, S]`."""
    if task is not None:
        return jax.vmap(task.reset)(jax.random.split(key, n)).obs
    return pool[jax.random.randint(key, (n,), 0, pool.shape[0])]


def alive_from_healthy(healthy):
    """`healthy [..., T]` bool per row -> alive `[..., T]`: True iff rows 0 .. t are all healthy."""
    return jnp.cumprod(healthy.astype(jnp.int32), axis=-1).astype(bool)


def first_bad_step(values_per_step, counted):
    """First step t at which any counted entry of `values_per_step [N, T, ...]` is non-finite, else -1 (int32 [])."""
    finite = jnp.isfinite(values_per_step).reshape(values_per_step.shape[:2] + (-1,)).all(-1)
    bad = (counted & ~finite).any(axis=0)
    return jnp.where(bad.any(), jnp.argmax(bad), -1).astype(jnp.int32)

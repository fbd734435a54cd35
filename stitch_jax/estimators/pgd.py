"""PGD: policy-guided diffusion (Jackson et al. 2024) as STITCH-OPE compares it — one long window, no stitching.

Model. The same trajectory denoiser as STITCH (`stitch_jax.diffusion`: TemporalUNet over rows [s_t, a_t],
`train_diffusion`), trained on longer windows (default T = 32 rows).

Generation. Each rollout is ONE window of L rows, L = H rounded up to a multiple of 2^(len(dim_mults) − 1)
(pendulum: H = 200, L = 200; probe: H = 20, L = 20), sampled by `sample_chunk` with row 0's state fixed to an
initial state from `task.reset` (else a dataset episode start) and only the target policy's score as guidance
(`GuidanceConfig` with `use_neg_grad=False`; no behavior term). Rows t >= H are dropped. The horizon is reached
without any stitching: the U-Net is fully convolutional (its parameters do not depend on the window length), so
the model trained on T-row windows denoises an L-row window directly, as PGD's own U-Net samples sequences longer
than its training windows. Consequence: when L > T the model must extrapolate beyond the temporal context it
was trained on, and everything after the first ~T rows is generated without ever having been trained on
trajectories that long — the long-horizon failure mode the paper contrasts with stitching. Set `config.horizon`
= H to train on full-length windows instead (only possible when episodes are at least H long).

Value. Mean over samples of Σ_{t<H} γᵗ r̂(s_t, a_t) over alive rows (alive[t] iff s_1 .. s_t are healthy under
the task's termination predicate — the initial state is not checked, as in `rollout_returns`; the transition
into termination counts), with r̂ a fitted `RewardModel` (default) or the task's exact reward (`reward="true"`).

What it estimates. The row-normalised target score pulls every action towards the policy's mean action at every
denoising step, so most of π's action noise is removed: for a stochastic target the estimate tracks the value of
its mean action rather than V^π (`tests/test_estimators_pgd.py` checks this on the probe task).

Differences from PGD's code (spec §9.3): DDPM with the STITCH denoiser instead of EDM; rewards from a reward
model instead of generated reward channels; the first state is inpainted (PGD samples it freely); guidance is
STITCH's (posterior mean, row-normalised score) rather than a gradient normalised over the whole trajectory.
"""

import math
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from stitch_jax.diffusion.config import DiffusionConfig
from stitch_jax.diffusion.guidance import GuidanceConfig
from stitch_jax.diffusion.sampler import sample_chunk
from stitch_jax.diffusion.stitching import discounted_returns
from stitch_jax.estimators.base import BatchedEstimator, resolve_horizon_gamma
from stitch_jax.estimators.synthetic import (alive_from_healthy, draw_initial_states, first_bad_step,
                                             fit_denoiser_estimator)
from stitch_jax.policies.scores import MODES, score

PGD_CONFIG = DiffusionConfig(horizon=32, n_diffusion_steps=8, predict_epsilon=False, dim=16, dim_mults=(1, 2, 4),
                             learning_rate=2e-3, lr_schedule="cosine", warmup_steps=50, batch_size=16, steps=400,
                             ema_decay=0.99, block_steps=200, checkpoint_every=0)
"""Default PGD denoiser: 32-row windows, 8 denoising steps, a small U-Net and a short run (CPU-fast defaults)."""

PGD_GUIDANCE = GuidanceConfig(action_scale=0.3, ratio=0.0, use_neg_grad=False, normalize_grad=True, clamp=False,
                              l_inf=1.0, k_guide=1, adaptive=False)
"""Default guidance: the target term of the STITCH demo's settings (row-normalised score, scale 0.3), nothing else."""


def sample_length(horizon: int, dim_mults) -> int:
    """L: the horizon rounded up to a multiple of the U-Net's down-sampling factor 2^(len(dim_mults) − 1)."""
    factor = 2 ** (len(dim_mults) - 1)
    return factor * math.ceil(horizon / factor)


class PGD(BatchedEstimator):
    """Policy-guided diffusion without stitching (see the module doc). Build with `PGD.fit`, or directly:

    diffusion: TrainedDiffusion; reward: object with `predict(obs, act)`; target_policy: the static policy
    object; horizon H and gamma; guidance: GuidanceConfig without negative guidance (default `PGD_GUIDANCE`);
    n_samples windows per policy and trial; score_mode for the target score ("autodiff", "reference",
    "diffusion"); task (reset distribution, termination) or init_states `[M, S]`; is_terminal overrides the
    task's predicate; unroll of the denoising scan. Memory: [D+1, trials·P·n_samples, L, S+A] float32 of noise.
    """

    name = "pgd"
    bad_what = "step"

    def __init__(self, diffusion, reward, target_policy, *, horizon: int, gamma: float,
                 guidance: GuidanceConfig | None = None, n_samples: int = 16, score_mode: str = "autodiff",
                 task=None, init_states=None, is_terminal: Callable | None = None, unroll: int = 1):
        self.guidance = PGD_GUIDANCE if guidance is None else guidance
        if not isinstance(self.guidance, GuidanceConfig):
            raise TypeError(f"guidance must be a GuidanceConfig, got {type(self.guidance).__name__}")
        if self.guidance.use_neg_grad:
            raise ValueError("PGD guides with the target score only: guidance.use_neg_grad must be False")
        if score_mode not in MODES:
            raise ValueError(f"unknown score mode {score_mode!r}; expected one of {MODES}")
        if task is None and init_states is None:
            raise ValueError("PGD needs a task (reset distribution) or init_states [M, S]")
        if isinstance(n_samples, bool) or not isinstance(n_samples, (int, np.integer)) or n_samples < 1:
            raise ValueError(f"n_samples must be a positive int, got {n_samples!r}")
        self.horizon, self.gamma = resolve_horizon_gamma(task, horizon, gamma, "PGD")
        self.length = sample_length(self.horizon, diffusion.config.dim_mults)
        self.diffusion = diffusion.replace(config=diffusion.config.replace(horizon=self.length))
        self.reward, self.target_policy, self.task = reward, target_policy, task
        self.n_samples, self.score_mode, self.unroll = int(n_samples), score_mode, int(unroll)
        self.init_states = None if init_states is None else jnp.asarray(init_states, jnp.float32)
        self.is_terminal = is_terminal if is_terminal is not None else (task.is_terminal if task else None)

    @classmethod
    def fit(cls, transitions, target_policy, key, *, task=None, behavior=None, horizon=None, gamma=None,
            progress: bool = True, diffusion=PGD_CONFIG, reward=None, reward_kwargs: dict | None = None,
            **kwargs) -> "PGD":
        """Train (or load) the denoiser and fit the reward; `behavior` is not used (no negative guidance).

        diffusion: a DiffusionConfig (trained here; default `PGD_CONFIG`), a TrainedDiffusion or a run directory.
        reward: None (RewardModel), "true" (the task's exact reward) or a reward object / function. Other
        keywords go to `PGD(...)`.
        """
        return fit_denoiser_estimator(cls, transitions, target_policy, key, task=task, horizon=horizon, gamma=gamma,
                                      progress=progress, diffusion=diffusion, reward=reward,
                                      reward_kwargs=reward_kwargs, who="PGD", **kwargs)

    def model_tree(self):
        return (self.diffusion, self.reward, self.init_states)

    def dynamic_args(self):
        return (self.guidance, self.gamma)

    def sample_values(self, models, dynamic, params, key):
        """Returns `[N]` of one policy's windows and the first row with a non-finite state, action or reward."""
        diffusion, reward, pool = models
        guidance, gamma = dynamic
        k_init, k_sample = jax.random.split(key)
        init = draw_initial_states(self.task, pool, k_init, self.n_samples)

        def target_score(obs, act):
            return score(self.target_policy, params, obs, act, mode=self.score_mode)

        window = sample_chunk(diffusion, init, k_sample, target_score, None, guidance, unroll=self.unroll)
        rows = window[:, :self.horizon]
        states, actions = rows[..., :diffusion.obs_dim], rows[..., diffusion.obs_dim:]
        healthy = jnp.ones(rows.shape[:2], bool) if self.is_terminal is None else ~self.is_terminal(states)
        healthy = healthy.at[:, 0].set(True)  # the initial state is not checked (as in rollout_returns)
        alive = alive_from_healthy(healthy)
        rewards = reward.predict(states, actions)
        checked = jnp.concatenate([rows, rewards[..., None]], axis=-1)
        return discounted_returns(rewards, alive, gamma), first_bad_step(checked, alive)

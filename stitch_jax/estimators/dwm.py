"""DWM: a diffusion world model (Ding et al. 2024) as in the STITCH-OPE rebuttal — the diffusion model predicts the
states, the target policy supplies the actions, no score guidance.

Model. The same joint window denoiser as STITCH (`stitch_jax.diffusion`: TemporalUNet over rows [s_t, a_t],
`train_diffusion`; default T = 8 rows).

Generation of one window (one `sample_chunk` call, row 0's state fixed to the conditioning state). At every
denoising step, after the posterior mean μ of x_{t−1} is computed and mapped to raw units, its action channels
are REPLACED by the target policy's action at μ's states: a = policy.sample(params, s, k_chunk), a
reparameterised draw whose noise ε is fixed for the whole chunk (the same key at every denoising step), so the
actions track the states as they are denoised and, at the last step (t = 0, no noise added), every action is
exactly a draw a_t ~ π(·|s_t) at the final states. Then noise is added as usual (x = μ + σ_t z), so the denoiser
sees actions at the noise level of x_{t−1}. The states are the model's, conditioned on those actions; no score
gradient is used. (Implemented with the STITCH guidance code: `guide = π-action − a` at action_scale 1,
unnormalised, which moves each action exactly onto the policy's.)

Horizon. Windows are chained on the last state like STITCH (`stitch_jax.diffusion.stitching`): ceil(H / (T − 1))
chunks, each contributing its first T − 1 rows, its row T − 1 state conditioning the next chunk (fresh noise and
a fresh action key per chunk). Alive mask and value as in STITCH: alive[t] iff s_1 .. s_t are healthy, and the
value is the mean of Σ_{t<H} γᵗ r̂(s_t, a_t) over alive rows with r̂ a fitted `RewardModel` (default) or the task's
exact reward (`reward="true"`). As in `rollout_returns`, the initial state itself is never checked (reset
states are healthy); row 0 of every later chunk (the previous chunk's last state) is. A terminated rollout restarts later chunks from its initial state (values stay
finite; those rows are not counted).
"""

from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from stitch_jax.diffusion.config import DiffusionConfig
from stitch_jax.diffusion.guidance import GuidanceConfig
from stitch_jax.diffusion.sampler import sample_chunk
from stitch_jax.diffusion.stitching import discounted_returns, num_chunks
from stitch_jax.estimators.base import BatchedEstimator, resolve_horizon_gamma
from stitch_jax.estimators.synthetic import (alive_from_healthy, draw_initial_states, first_bad_step,
                                             fit_denoiser_estimator)

DWM_CONFIG = DiffusionConfig(horizon=8, n_diffusion_steps=16, predict_epsilon=False, dim=16, dim_mults=(1, 2, 4),
                             learning_rate=2e-3, lr_schedule="cosine", warmup_steps=50, batch_size=64, steps=800,
                             ema_decay=0.99, block_steps=200, checkpoint_every=0)
"""Default DWM denoiser: the STITCH demo's window model (T = 8) with 16 denoising steps and a short run (on the
pendulum suite, 500 steps with 8 denoising steps gave Spearman 0.18 instead of 0.61). DWM can also reuse STITCH's
trained window model: `DWM.fit(..., diffusion=trained)`."""

REPLACE_ACTIONS = GuidanceConfig(action_scale=1.0, ratio=0.0, use_neg_grad=False, normalize_grad=False, clamp=False,
                                 l_inf=1.0, k_guide=1, adaptive=False, condition_first=True)
"""The guidance settings under which a "score" of (policy action − a) replaces the actions exactly."""


class DWM(BatchedEstimator):
    """Diffusion world model with target-policy actions (see the module doc). Build with `DWM.fit`, or directly:

    diffusion: TrainedDiffusion (window T >= 2, as every DiffusionConfig); reward: object with `predict(obs, act)`; target_policy: the
    static policy object (needs `sample(params, obs, key)`); horizon H and gamma; n_samples rollouts per policy
    and trial; task (reset distribution, termination) or init_states `[M, S]`; is_terminal overrides the task's
    predicate; unroll of the denoising scan.
    """

    name = "dwm"
    bad_what = "step"

    def __init__(self, diffusion, reward, target_policy, *, horizon: int, gamma: float, n_samples: int = 32,
                 task=None, init_states=None, is_terminal: Callable | None = None, unroll: int = 1):
        if task is None and init_states is None:
            raise ValueError("DWM needs a task (reset distribution) or init_states [M, S]")
        if isinstance(n_samples, bool) or not isinstance(n_samples, (int, np.integer)) or n_samples < 1:
            raise ValueError(f"n_samples must be a positive int, got {n_samples!r}")
        self.horizon, self.gamma = resolve_horizon_gamma(task, horizon, gamma, "DWM")
        self.diffusion, self.reward, self.target_policy, self.task = diffusion, reward, target_policy, task
        self.n_samples, self.unroll = int(n_samples), int(unroll)
        self.init_states = None if init_states is None else jnp.asarray(init_states, jnp.float32)
        self.is_terminal = is_terminal if is_terminal is not None else (task.is_terminal if task else None)

    @classmethod
    def fit(cls, transitions, target_policy, key, *, task=None, behavior=None, horizon=None, gamma=None,
            progress: bool = True, diffusion=DWM_CONFIG, reward=None, reward_kwargs: dict | None = None,
            **kwargs) -> "DWM":
        """Train (or load) the denoiser and fit the reward; `behavior` is not used.

        diffusion: a DiffusionConfig (trained here; default `DWM_CONFIG`), a TrainedDiffusion (e.g. STITCH's) or
        a run directory. reward: None (RewardModel), "true" (the task's exact reward) or a reward object /
        function. Other keywords go to `DWM(...)`.
        """
        return fit_denoiser_estimator(cls, transitions, target_policy, key, task=task, horizon=horizon, gamma=gamma,
                                      progress=progress, diffusion=diffusion, reward=reward,
                                      reward_kwargs=reward_kwargs, who="DWM", **kwargs)

    def model_tree(self):
        return (self.diffusion, self.reward, self.init_states)

    def dynamic_args(self):
        return self.gamma

    def rollouts(self, diffusion, params, init_states, key):
        """Chained windows of one policy from raw `init_states [N, S]` -> (rows [N, H, S+A], alive [N, H])."""
        S, T = diffusion.obs_dim, diffusion.config.horizon

        def chunk(carry, inputs):
            cond, alive = carry
            chunk_key, first = inputs
            k_noise, k_act = jax.random.split(chunk_key)

            def replace(obs, act):
                return self.target_policy.sample(params, obs, k_act) - act

            window = sample_chunk(diffusion, cond, k_noise, replace, None, REPLACE_ACTIONS, unroll=self.unroll)
            rows = window[:, :T - 1]
            healthy = jnp.ones(rows.shape[:2], bool) if self.is_terminal is None else ~self.is_terminal(rows[..., :S])
            healthy = healthy.at[:, 0].set(healthy[:, 0] | first)  # the initial state is not checked (as the oracle)
            alive_rows = alive[:, None] & alive_from_healthy(healthy)
            next_cond = jnp.where(alive_rows[:, -1:], window[:, T - 1, :S], init_states)
            return (next_cond, alive_rows[:, -1]), (rows, alive_rows)

        n = init_states.shape[0]
        n_chunks = num_chunks(self.horizon, T)
        inputs = (jax.random.split(key, n_chunks), jnp.arange(n_chunks) == 0)
        _, (rows, alive) = jax.lax.scan(chunk, (init_states, jnp.ones((n,), bool)), inputs)
        rows = jnp.swapaxes(rows, 0, 1).reshape(n, -1, rows.shape[-1])[:, :self.horizon]
        return rows, jnp.swapaxes(alive, 0, 1).reshape(n, -1)[:, :self.horizon]

    def sample_values(self, models, gamma, params, key):
        """Returns `[N]` of one policy's rollouts and the first row with a non-finite state, action or reward."""
        diffusion, reward, pool = models
        k_init, k_roll = jax.random.split(key)
        init = draw_initial_states(self.task, pool, k_init, self.n_samples)
        rows, alive = self.rollouts(diffusion, params, init, k_roll)
        S = diffusion.obs_dim
        rewards = reward.predict(rows[..., :S], rows[..., S:])
        checked = jnp.concatenate([rows, rewards[..., None]], axis=-1)
        return discounted_returns(rewards, alive, gamma), first_bad_step(checked, alive)

"""STITCH-OPE: off-policy values from guided, stitched diffusion rollouts scored by a reward model (spec §3–4).

For each target policy and trial, `n_samples` initial states are drawn (the task's reset distribution when a
task is given, else the dataset's episode-start states), `stitch` generates rollouts of T_gen rows guided by the
target policy's score (and, with negative guidance, against the behavior policy's score; each window by the
DDPM chain over all D denoising steps, or by DDIM over K < D of them with `sampler`), and the value is the
mean over samples of Σ_{t<T_gen} γᵗ r̂(s_t, a_t) over alive rows (`stitch_jax.diffusion.stitching` defines alive;
`returns="reference"` reproduces the official code's sum, which drops the transition into termination and the
last step).

All target policies × trials run in one jitted, vmapped call, compiled once per (trials, P) and cached on the
instance (`stitch_jax.estimators.base.BatchedEstimator`). Trial k uses `fold_in(key, k)` and policy p within it
`fold_in(trial_key, p)`, so a trial's values do not depend on how many trials or policies are evaluated with it.

Assumptions: the behavior policy is known (or behavior-cloned by `fit`) and only its score is used; target
policies need a score (`stitch_jax.policies.score` mode "autodiff" needs a density, "reference" only a mean
action, "diffusion" a DiffusionPolicy); the reward is learned from the dataset unless a true reward is given;
termination uses the task's predicate on generated raw states (none without a task or `is_terminal`), or with
`termination="reference"` the original code's (`stitch_jax.envs.registry.reference_is_terminal`).

Dynamics guidance (`GuidanceConfig.dynamics_scale = λ > 0`, off by default): the generated states of every
denoising step move toward a learned dynamics model's prediction (`stitch_jax.diffusion.dynamics_guidance`);
`fit` trains the model, a `DeltaEnsemble` (`stitch_jax.estimators.model_based`), whose members' mean step is used.

`StitchOPE.fit(..., preset="original")` sets every switch that reproduces the original code's numerics
(`stitch_jax.estimators.stitch_preset`).
"""

from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from stitch_jax.data.normalize import Normalizer
from stitch_jax.diffusion.config import DiffusionConfig
from stitch_jax.diffusion.guidance import GuidanceConfig
from stitch_jax.diffusion.sampler import SamplerConfig, check_x0_bounds, uses_box
from stitch_jax.diffusion.stitching import Rollouts, discounted_returns, stitch
from stitch_jax.envs.registry import TERMINATIONS, reference_is_terminal
from stitch_jax.estimators.base import BatchedEstimator
from stitch_jax.estimators.stitch_preset import get_preset
from stitch_jax.estimators.synthetic import as_reward, load_or_train_diffusion
from stitch_jax.keys import as_prng_key
from stitch_jax.policies.scores import MODES, score

RETURNS = ("full", "reference")


def first_nonfinite_step(rollouts: Rollouts, rewards):
    """First step index with a non-finite state, action or counted reward in any sample, else T_gen.

    Checks alive rows and the row of termination (its state is generated too); `[N, T_gen]` inputs -> int32 [].
    """
    alive = rollouts.alive
    checked = jnp.concatenate([jnp.ones_like(alive[:, :1]), alive[:, :-1]], axis=1) | alive
    finite = (jnp.isfinite(rollouts.states).all(-1) & jnp.isfinite(rollouts.actions).all(-1)
              & (jnp.isfinite(rewards) | ~alive))
    bad = checked & ~finite
    T_gen = alive.shape[1]
    steps = jnp.where(bad.any(axis=1), jnp.argmax(bad, axis=1), T_gen)
    return jnp.min(steps).astype(jnp.int32)


class StitchOPE(BatchedEstimator):
    """STITCH-OPE estimator for stacked target policies of one architecture (see the module doc).

    diffusion: a TrainedDiffusion. reward: anything with `predict(obs [..., S], act [..., A]) -> [...]` (RewardModel,
    TrueReward) or a function `fn(obs, act)`. target_policy: the static policy object (policy protocol).
    behavior: `(policy, params)`, needed when `guidance.use_neg_grad`. guidance: GuidanceConfig (default the
    reference D4RL settings). T_gen (default: the task's horizon), n_samples rollouts per policy and trial, gamma
    (default: the task's, else 0.99). score_mode: "autodiff" (true log-density gradient), "reference" (mean
    action − a) or "diffusion", for the target; behavior_score_mode defaults to the same. task: a TaskSpec
    (initial states from `task.reset`, termination from `task.is_terminal`). init_states `[M, S]`: the pool of
    initial states used when there is no task (e.g. dataset episode starts). is_terminal overrides the task's.
    termination: "task" (the task's `is_terminal`, default) or "reference" (the original code's predicate for the
    task, `reference_is_terminal`; needs a task and no `is_terminal`).
    returns: "full" (count the transition into termination) or "reference".
    sampler: SamplerConfig (default
    DDPM over all D steps; `SamplerConfig(method="ddim", steps=K, eta=0.0)` for K denoiser calls per chunk, the
    guidance rescaled to the step size as `stitch_jax.diffusion.guidance` says; `clip_denoised=True` clips x̂₀ to
    `x0_bounds`, `clip_actions=True` the guided actions to its action columns). x0_bounds: the clip box `[2, S+A]`
    (raw units, lower and upper per column), needed with `sampler.clip_denoised` or `clip_actions` and only then
    (`check_x0_bounds`); `fit` sets it to the dataset's per-column range; kept as `self.x0_bounds` (fitted state,
    float32, None without either clip). dynamics: a `DeltaEnsemble` (its `mean_next` is the model of dynamics
    guidance), needed with `guidance.dynamics_scale > 0` and only then (a constructor argument: the ensemble is not
    rebuilt when the guidance changes). unroll: unroll of the denoising
    scan (performance only).

    Settings are fixed at construction, except `guidance`, `sampler` and `gamma`, which are passed to the compiled
    program on every call: a new `gamma`, new guidance numbers or a new `sampler.eta` reuse it, new guidance
    switches or a new sampler method / steps compile a new one.
    Memory: each chunk draws its noise at once, [K+1, trials·P·n_samples, T, S+A] float32 (K = D for DDPM).
    """

    name = "stitch"
    bad_what = "step"
    compiled_attributes = BatchedEstimator.compiled_attributes + ("_rollouts",)

    def __init__(self, diffusion, reward, target_policy, *, behavior=None, guidance: GuidanceConfig | None = None,
                 T_gen: int | None = None, n_samples: int = 50, gamma: float | None = None,
                 score_mode: str = "autodiff", behavior_score_mode: str | None = None, task=None,
                 init_states=None, is_terminal: Callable | None = None, returns: str = "full",
                 sampler: SamplerConfig | None = None, x0_bounds=None, unroll: int = 1,
                 termination: str = "task", dynamics=None):
        S, A = diffusion.obs_dim, diffusion.act_dim
        self.guidance = GuidanceConfig.d4rl() if guidance is None else guidance
        if not isinstance(self.guidance, GuidanceConfig):
            raise TypeError(f"guidance must be a GuidanceConfig, got {type(self.guidance).__name__}")
        self.sampler = SamplerConfig() if sampler is None else sampler
        if not isinstance(self.sampler, SamplerConfig):
            raise TypeError(f"sampler must be a SamplerConfig, got {type(self.sampler).__name__}")
        self.sampler.n_steps(diffusion.config.n_diffusion_steps)
        self.x0_bounds = check_x0_bounds(x0_bounds, self.sampler, S + A)
        if self.guidance.dynamics_scale > 0 and dynamics is None:
            raise ValueError(f"dynamics guidance (guidance.dynamics_scale = {self.guidance.dynamics_scale}) needs "
                             f"dynamics=<DeltaEnsemble> (StitchOPE.fit trains one)")
        if dynamics is not None and not callable(getattr(dynamics, "mean_next", None)):
            raise TypeError(f"dynamics must be a DeltaEnsemble (with mean_next), got {type(dynamics).__name__}")
        self.dynamics = dynamics
        for who, policy in (("target_policy", target_policy), ("behavior policy", behavior and behavior[0])):
            if policy is not None and (policy.obs_dim, policy.act_dim) != (S, A):
                raise ValueError(f"{who} has obs_dim/act_dim {(policy.obs_dim, policy.act_dim)}, the diffusion "
                                 f"model {(S, A)}")
        if self.guidance.use_neg_grad and behavior is None:
            raise ValueError("negative guidance (guidance.use_neg_grad) needs behavior=(policy, params)")
        if behavior is not None and callable(getattr(behavior[0], "validate_params", None)):
            behavior[0].validate_params(behavior[1])
        behavior_score_mode = score_mode if behavior_score_mode is None else behavior_score_mode
        for mode in (score_mode, behavior_score_mode):
            if mode not in MODES:
                raise ValueError(f"unknown score mode {mode!r}; expected one of {MODES}")
        if returns not in RETURNS:
            raise ValueError(f"returns must be one of {RETURNS}, got {returns!r}")
        if termination not in TERMINATIONS:
            raise ValueError(f"termination must be one of {TERMINATIONS}, got {termination!r}")
        if termination == "reference" and (task is None or is_terminal is not None):
            raise ValueError("termination='reference' is the original code's predicate for the task: it needs a task "
                             "and no is_terminal" + ("" if task is None else f" (is_terminal was given for task "
                                                                           f"{task.name!r})"))
        if task is not None and (task.obs_dim, task.act_dim) != (S, A):
            raise ValueError(f"task {task.name!r} has obs_dim/act_dim {(task.obs_dim, task.act_dim)}, the diffusion "
                             f"model {(S, A)}")
        T_gen = T_gen if T_gen is not None else (task.horizon if task is not None else None)
        if isinstance(T_gen, bool) or not isinstance(T_gen, (int, np.integer)) or T_gen < 1:
            raise ValueError(f"T_gen must be a positive int (or given by the task's horizon), got {T_gen!r}")
        if isinstance(n_samples, bool) or not isinstance(n_samples, (int, np.integer)) or n_samples < 1:
            raise ValueError(f"n_samples must be a positive int, got {n_samples!r}")
        gamma = gamma if gamma is not None else (task.gamma if task is not None else 0.99)
        if not 0.0 < float(gamma) <= 1.0:
            raise ValueError(f"gamma must lie in (0, 1], got {gamma!r}")
        if task is None:
            if init_states is None:
                raise ValueError("StitchOPE needs a task (reset distribution) or init_states [M, S]")
            init_states = np.asarray(init_states, np.float32)
            if init_states.ndim != 2 or init_states.shape[0] < 1 or init_states.shape[1] != S:
                raise ValueError(f"init_states must have shape [M, {S}] (obs_dim of the diffusion model), got "
                                 f"{init_states.shape}")
            if not np.isfinite(init_states).all():
                raise ValueError(f"init_states has a non-finite value in row "
                                 f"{int(np.argmax(~np.isfinite(init_states).all(1)))}")
        elif init_states is not None:
            raise ValueError("give either a task (initial states from task.reset) or init_states, not both")

        self.diffusion, self.reward, self.target_policy = diffusion, as_reward(reward), target_policy
        self.behavior = behavior
        self.T_gen, self.n_samples, self.gamma = int(T_gen), int(n_samples), float(gamma)
        self.score_mode, self.behavior_score_mode = score_mode, behavior_score_mode
        self.task, self.returns, self.unroll = task, returns, int(unroll)
        self.init_states = None if init_states is None else jnp.asarray(init_states)
        self.termination = termination
        if termination == "reference":
            self.is_terminal = reference_is_terminal(task.name)
        else:
            self.is_terminal = is_terminal if is_terminal is not None else (task.is_terminal if task else None)

    # ------------------------------------------------------------------ construction from data
    @classmethod
    def fit(cls, transitions, target_policy, key, *, diffusion, reward=None, behavior=None, task=None,
            guidance: GuidanceConfig | None = None, progress: bool = True, reward_kwargs: dict | None = None,
            bc_kwargs: dict | None = None, preset=None, dynamics_kwargs: dict | None = None,
            **kwargs) -> "StitchOPE":
        """Fit what is missing from `transitions` and build the estimator.

        diffusion: a TrainedDiffusion, a run directory (latest checkpoint, `load_trained_diffusion`) or a
        DiffusionConfig (trained here with `train_diffusion`). reward: None (fit a RewardModel), "reference" (the
        original code's reward model, `RewardModel.fit_reference`), "true" (the task's `true_reward`), or a reward
        object / function; `reward_kwargs` go to the fit. behavior: `(policy, params)` or None
        (behavior cloning with `fit_behavior_cloning`, only when negative guidance needs it). Without a task,
        initial states are the dataset's episode-start observations. preset: None, or a preset's name ("original")
        or StitchPreset, whose keywords and config fields are set (conflicting explicit ones are a ValueError;
        `stitch_jax.estimators.stitch_preset`). With `sampler.clip_denoised` or `clip_actions` and no
        `x0_bounds`, the clip box is the dataset's per-column range (`Normalizer.column_bounds`: states over
        observations and next observations). With `guidance.dynamics_scale > 0` and no `dynamics`, a
        `DeltaEnsemble` is fitted (`DeltaEnsemble.fit(**dynamics_kwargs)`, on its own key). Other keywords go to
        `StitchOPE(...)`.
        """
        guidance = GuidanceConfig.d4rl() if guidance is None else guidance
        if preset is not None:
            preset = get_preset(preset)
            kwargs = preset.merge_keywords({"reward": reward, **kwargs})
            reward = kwargs.pop("reward")
            guidance = preset.apply("guidance", guidance)
            kwargs["sampler"] = preset.apply("sampler", kwargs.get("sampler") or SamplerConfig())
            if isinstance(diffusion, DiffusionConfig):
                diffusion = preset.apply("diffusion", diffusion)
        k_diff, k_reward, k_bc = jax.random.split(as_prng_key(key), 3)
        diffusion = load_or_train_diffusion(diffusion, transitions, k_diff, progress=progress, who="StitchOPE")
        if preset is not None:
            preset.check_denoiser(diffusion)
        if reward is None:
            from stitch_jax.reward import RewardModel

            reward = RewardModel.fit(transitions, k_reward, progress=progress, **(reward_kwargs or {}))
        elif isinstance(reward, str) and reward == "reference":
            from stitch_jax.reward import RewardModel

            reward = RewardModel.fit_reference(transitions, k_reward, **(reward_kwargs or {}))
        elif isinstance(reward, str):
            if reward != "true" or task is None or task.true_reward is None:
                raise ValueError(f"reward={reward!r}: only 'reference' and 'true' are known, and 'true' needs a task "
                                 f"with a true_reward")
            reward = task.true_reward
        if behavior is None and guidance.use_neg_grad:
            from stitch_jax.policies.bc import fit_behavior_cloning

            behavior = fit_behavior_cloning(transitions, k_bc, progress=progress, **(bc_kwargs or {}))
        if task is None:
            kwargs.setdefault("init_states", transitions.observations[transitions.episode_starts()])
        if guidance.dynamics_scale > 0 and kwargs.get("dynamics") is None:
            from stitch_jax.estimators.model_based import DeltaEnsemble

            kwargs["dynamics"] = DeltaEnsemble.fit(transitions, jax.random.fold_in(as_prng_key(key), 4),
                                                   progress=progress, **(dynamics_kwargs or {}))
        elif dynamics_kwargs:
            raise ValueError("dynamics_kwargs given without dynamics guidance (guidance.dynamics_scale = 0): no "
                             "dynamics model is fitted")
        sampler = kwargs.get("sampler")
        if sampler is not None and uses_box(sampler) and kwargs.get("x0_bounds") is None:
            kwargs["x0_bounds"] = Normalizer.column_bounds(transitions)
        return cls(diffusion, reward, target_policy, behavior=behavior, guidance=guidance, task=task, **kwargs)

    # ------------------------------------------------------------------ the per-(trial, policy) program
    def model_tree(self):
        return (self.diffusion, self.reward, None if self.behavior is None else self.behavior[1], self.init_states,
                self.x0_bounds, self.dynamics)

    def dynamic_args(self):
        """Guidance numbers, the sampler's eta and γ, float32 on every call: new values reuse the compiled program."""
        return (self.guidance, self.sampler, self.gamma)

    def stitch_inputs(self, models, params, key):
        """What one policy's stitching starts from: (initial states [N, S] drawn from the task's reset or the pool,
        the stitching key, the target score, the behavior score or None), for `params` of one policy and one key."""
        _, _, behavior_params, pool = models[:4]
        k_init, k_stitch = jax.random.split(key)
        if self.task is not None:
            init = jax.vmap(self.task.reset)(jax.random.split(k_init, self.n_samples)).obs
        else:
            init = pool[jax.random.randint(k_init, (self.n_samples,), 0, pool.shape[0])]

        def target_score(obs, act):
            return score(self.target_policy, params, obs, act, mode=self.score_mode)

        behavior_score = None
        if self.behavior is not None:
            def behavior_score(obs, act):
                return score(self.behavior[0], behavior_params, obs, act, mode=self.behavior_score_mode)
        return init, k_stitch, target_score, behavior_score

    def clip_box(self, models, sampler: SamplerConfig):
        """The clip box `stitch` gets: the fitted `x0_bounds [2, S+A]` (from `models`) when `sampler` clips x̂₀ or
        the guided actions, else None."""
        return models[4] if uses_box(sampler) else None

    @staticmethod
    def dynamics_model(ensemble, guidance: GuidanceConfig):
        """The `dynamics(obs, act) -> next obs` that `stitch` gets: the ensemble's `mean_next` under dynamics
        guidance, else None."""
        if guidance.dynamics_scale == 0:
            return None
        if ensemble is None:
            raise ValueError(f"dynamics guidance (guidance.dynamics_scale = {guidance.dynamics_scale}) needs the "
                             f"estimator built with dynamics=<DeltaEnsemble> (StitchOPE.fit with that guidance)")
        return ensemble.mean_next

    def _one(self, models, dynamic, params, key):
        """Per-sample returns [N], first non-finite step [] (T_gen if none) and rollouts of one policy and key."""
        diffusion, reward, ensemble = models[0], models[1], models[5]
        guidance, sampler, gamma = dynamic
        init, k_stitch, target_score, behavior_score = self.stitch_inputs(models, params, key)
        rollouts = stitch(diffusion, init, k_stitch, self.T_gen, target_score, behavior_score, guidance,
                          self.is_terminal, sampler=sampler, x0_bounds=self.clip_box(models, sampler),
                          unroll=self.unroll, dynamics=self.dynamics_model(ensemble, guidance))
        rewards = reward.predict(rollouts.states, rollouts.actions)
        returns = discounted_returns(rewards, rollouts.alive, gamma, reference=self.returns == "reference")
        return returns, first_nonfinite_step(rollouts, rewards), rollouts

    def sample_values(self, models, dynamic, params, key):
        returns, first_bad, _ = self._one(models, dynamic, params, key)
        return returns, jnp.where(first_bad < self.T_gen, first_bad, -1)

    def _sample_rollouts(self, model_arrays, dynamic, target_params, keys):
        """keys [P, 2] -> rollouts of each policy with its key, arrays [P, N, T_gen, ...]."""
        models = self._program_state()[1](model_arrays)
        return jax.vmap(lambda p, k: self._one(models, dynamic, p, k)[2])(target_params, keys)

    # ------------------------------------------------------------------ public API
    def rollouts(self, target_params, key) -> Rollouts:
        """The rollouts of one trial (trial index 0 of `estimate` with the same key): arrays `[P, N, T_gen, ...]`."""
        model_arrays, dynamic, target_params, keys = self._args(target_params, key, 1)
        if "_rollouts" not in self.__dict__:
            self._rollouts = jax.jit(self._sample_rollouts)
        return self._rollouts(model_arrays, dynamic, target_params, keys[0])

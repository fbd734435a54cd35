"""One guided reverse diffusion process over a window of T rows, conditioned on its first state (spec §3).

DDPM (the default, `SamplerConfig()`: every one of the D training steps):

    x_{D-1} ~ N(0, I) [n, T, S+A];  x[:, 0, :S] = c          (c = normalised conditioning state)
    for t = D-1 .. 0 (one lax.scan step each, schedule arrays indexed by t):
        μ, σ = posterior mean / std of x_{t-1} given x_t      (denoise_mean; x̂₀ not clipped)
        m = guide_actions(U(μ))                              (raw units; s_0 re-imposed)
        (action clip, SamplerConfig.clip_actions: m's actions clipped to the box's action columns)
        (dynamics guidance, GuidanceConfig.dynamics_scale > 0: m's states follow the dynamics model, see
         dynamics_guidance.py)
        (reconstruction guidance, GuidanceConfig.reconstruction_scale > 0: N(m) += its push, see reconstruction.py)
        x = N(m) + σ·z,  z ~ N(0, I), no noise at t = 0;  x[:, 0, :S] = c
    return U(x) with row 0's state set to the raw conditioning state exactly

DDIM (`SamplerConfig(method="ddim", steps=K, eta=η)`): the same loop over the K levels τ_K = D−1 > … > τ_1 of
`stitch_jax.diffusion.ddim` (one denoiser call each), μ and σ of the DDIM step from τ_j to τ_{j−1} in place of
the posterior's, and the guide weighted by `span_weights` (the training steps the step spans; see
`stitch_jax.diffusion.guidance`). K = D with η = 1 is the DDPM chain up to float rounding; η = 0 is
deterministic given the initial noise. Either prediction mode (epsilon or x0) of the denoiser works.
Reconstruction guidance is implemented for DDPM only.

Each step is a named function, `ddpm_step` or `ddim_step` (the chunk's fixed inputs as a `ChunkContext`, x_t and
the step's inputs -> a `SamplerStep`), and `sample_chunk` scans one of them. `sample_chunk(..., record=fn)`
also returns `fn(step)` of every step, stacked along a leading `[K]` axis (Diffuser's `return_chain`, with the
record chosen by the caller), so a diagnosis reads the sampler's own steps instead of a copy of them.

x̂₀ clipping (`SamplerConfig(clip_denoised=True)` with `x0_bounds=[lo, hi]` given to the sampling function; off by
default, as in the reference's `clip_denoised=False`): at every step the denoiser's clean estimate x̂₀ is clipped,
per column, to the box [lo, hi] (raw units `[2, S+A]`, in practice the dataset's range: `StitchOPE.fit` fits it)
before μ is formed, and in DDIM ε̂ is recomputed from the clipped x̂₀. It is the DDPM sampler's x̂₀ clip (Ho et al.
2020, §3.3, to the data's [−1, 1]), with the data's box in place of [−1, 1]: a generated state cannot leave the range
of the logged states, so an out-of-range window cannot condition the next chunk and compound. The switch is a
setting, the box is data: `check_x0_bounds` checks the pair.

Action clipping (`SamplerConfig(clip_actions=True)`, same box; off by default, the reference does not bound the
guided actions): at every step, after policy guidance and before dynamics guidance, the guided mean's actions are
clipped to the box's action columns (the dataset's action range, inside the MJX tasks' [−1, 1], where the
actuators clamp ctrl anyway). The guide can push an action past the range, where the tanh-Gaussian score is 0
and nothing pulls it back; the dynamics model and the reward model would then be queried outside their data, and
the real system would not see that action at all. Clipping is the projection of each step onto the feasible set,
as in projected diffusion sampling (Christopher, Baek and Fioretto 2024, "Constrained synthesis with projected
diffusion models").
"""

import contextlib
import dataclasses
import math
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from stitch_jax.diffusion.ddim import DDIMSteps, ddim_steps, ddim_timesteps, ddim_update
from stitch_jax.diffusion.dynamics_guidance import Dynamics, follow_dynamics
from stitch_jax.diffusion.guidance import GuidanceConfig, Score, guide_actions, span_weights
from stitch_jax.diffusion.losses import denoise_mean
from stitch_jax.diffusion.reconstruction import reconstruction_step
from stitch_jax.diffusion.unet import COMPUTE_DTYPES
from stitch_jax.dict_config import DictConfig

METHODS = ("ddpm", "ddim")
MATMUL_PRECISIONS = ("default", "highest")


@struct.dataclass
class SamplerConfig(DictConfig):
    """Reverse-process settings. `method` and `steps` are static (a new value compiles a new program), `eta` is
    traced.

    method: "ddpm" (ancestral sampling over all D training steps, the default) or "ddim". steps: the number K of
    DDIM steps (1 ≤ K ≤ D), None = all D; "ddpm" takes None only. eta: DDIM noise scale in [0, 1] (0:
    deterministic; 1 with K = D: DDPM); "ddpm" takes 0 only. clip_denoised (static): clip x̂₀ to the box
    `x0_bounds` that the sampling function is given (see the module doc). clip_actions (static): clip the guided
    mean's actions to that box's action columns at every step, before dynamics guidance (see the module doc).
    matmul_dtype (static): the operand type of the denoiser's matmuls while sampling ("float32", the default, or
    "bfloat16": bfloat16 operands, float32 accumulation). The parameters stay float32.
    matmul_precision (static): the precision of every float32 matmul and convolution of the chunk (the denoiser's
    and the scores'): "default" (XLA's default, which on recent NVIDIA GPUs may run float32 products as TF32) or
    "highest" (full float32, `jax.default_matmul_precision("highest")` around the chunk; with matmul_dtype
    "float32" only). On a CPU both give the same numbers.
    """

    method: str = struct.field(pytree_node=False, default="ddpm")
    steps: int | None = struct.field(pytree_node=False, default=None)
    eta: float = 0.0
    clip_denoised: bool = struct.field(pytree_node=False, default=False)
    clip_actions: bool = struct.field(pytree_node=False, default=False)
    matmul_dtype: str = struct.field(pytree_node=False, default="float32")
    matmul_precision: str = struct.field(pytree_node=False, default="default")

    def __post_init__(self):
        if self.method not in METHODS:
            raise ValueError(f"SamplerConfig.method must be one of {METHODS}, got {self.method!r}")
        if self.steps is not None and (isinstance(self.steps, bool) or not isinstance(self.steps, int)
                                       or self.steps < 1):
            raise ValueError(f"SamplerConfig.steps must be a positive int or None (all D steps), got {self.steps!r}")
        if self.method == "ddpm" and self.steps is not None:
            raise ValueError(f"SamplerConfig: method 'ddpm' runs all D steps (steps=None); steps={self.steps} "
                             f"needs method='ddim'")
        if isinstance(self.eta, (bool, str)):
            raise ValueError(f"SamplerConfig.eta must be a number in [0, 1], got {self.eta!r}")
        if isinstance(self.eta, (int, float)):  # not when traced
            if not (math.isfinite(self.eta) and 0.0 <= self.eta <= 1.0):
                raise ValueError(f"SamplerConfig.eta must lie in [0, 1], got {self.eta!r}")
            if self.method == "ddpm" and self.eta != 0.0:
                raise ValueError(f"SamplerConfig.eta is a DDIM setting; method 'ddpm' takes eta=0, got {self.eta!r}")

        if self.matmul_dtype not in COMPUTE_DTYPES:
            raise ValueError(f"SamplerConfig.matmul_dtype must be one of {COMPUTE_DTYPES}, got {self.matmul_dtype!r}")
        if self.matmul_precision not in MATMUL_PRECISIONS:
            raise ValueError(f"SamplerConfig.matmul_precision must be one of {MATMUL_PRECISIONS}, got "
                             f"{self.matmul_precision!r}")
        if self.matmul_precision == "highest" and self.matmul_dtype != "float32":
            raise ValueError(f"SamplerConfig.matmul_precision='highest' is full float32, which contradicts "
                             f"matmul_dtype={self.matmul_dtype!r}")
        for name in ("clip_denoised", "clip_actions"):
            if not isinstance(getattr(self, name), bool):
                raise TypeError(f"SamplerConfig.{name} must be a bool, got {getattr(self, name)!r}")

    @classmethod
    def from_dict(cls, d: dict) -> "SamplerConfig":
        if isinstance(d, dict) and "x0_bounds" in d:
            raise ValueError("SamplerConfig has no x0_bounds field: the x̂₀ clip box is fitted by StitchOPE.fit from "
                             "the dataset (or passed to the sampling function as x0_bounds=); the config keeps only "
                             "the switch clip_denoised")
        return super().from_dict(d)

    def n_steps(self, n_diffusion_steps: int) -> int:
        """Denoiser calls per chunk for a model of D = `n_diffusion_steps` training steps; ValueError if K > D."""
        if self.steps is None:
            return n_diffusion_steps
        if self.steps > n_diffusion_steps:
            raise ValueError(f"SamplerConfig.steps={self.steps} exceeds the denoiser's n_diffusion_steps = "
                             f"{n_diffusion_steps}")
        return self.steps


def uses_box(sampler: SamplerConfig) -> bool:
    """Whether `sampler` clips to a box (`clip_denoised` or `clip_actions`), i.e. needs `x0_bounds`."""
    return sampler.clip_denoised or sampler.clip_actions


def check_x0_bounds(x0_bounds, sampler: SamplerConfig, transition_dim: int):
    """The clip box for `sampler`: float32 `[2, transition_dim = S+A]` (raw units, row 0 the lower and row 1 the
    upper bound per column) with `clip_denoised` or `clip_actions`, None without. ValueError when such a sampler has
    no box, the box has another shape, a concrete box is not finite or has lower > upper somewhere, or a box comes
    without either switch (it would be ignored)."""
    if not uses_box(sampler):
        if x0_bounds is not None:
            raise ValueError("x0_bounds given but SamplerConfig.clip_denoised and clip_actions are off: the box would "
                             "be ignored; pass SamplerConfig(clip_denoised=True) or no x0_bounds")
        return None
    if x0_bounds is None:
        switch = "clip_denoised" if sampler.clip_denoised else "clip_actions"
        raise ValueError(f"SamplerConfig.{switch} needs x0_bounds of shape (2, {transition_dim}) (raw units; "
                         "StitchOPE.fit takes them from the dataset)")
    if tuple(np.shape(x0_bounds)) != (2, transition_dim):
        raise ValueError(f"x0_bounds must have shape (2, {transition_dim}) (lower, upper per S+A column), got "
                         f"{tuple(np.shape(x0_bounds))}")
    if not isinstance(x0_bounds, jax.core.Tracer):
        bounds = np.asarray(x0_bounds, np.float64)
        if not np.isfinite(bounds).all():
            raise ValueError(f"x0_bounds must be finite; columns "
                             f"{np.flatnonzero(~np.isfinite(bounds).all(0)).tolist()} are not")
        if (bounds[0] > bounds[1]).any():
            raise ValueError(f"x0_bounds must have lower <= upper in every column; columns "
                             f"{np.flatnonzero(bounds[0] > bounds[1]).tolist()} have lower > upper")
    return jnp.asarray(x0_bounds, jnp.float32)


def _check_cond_states(cond_states, obs_dim: int):
    cond_states = jnp.asarray(cond_states)
    if cond_states.ndim != 2 or cond_states.shape[-1] != obs_dim:
        raise ValueError(f"cond_states must have shape [n, {obs_dim}] (obs_dim of the diffusion model), "
                         f"got {tuple(cond_states.shape)}")
    return cond_states


class SamplerStep(NamedTuple):
    """One denoising step of a chunk, as `sample_chunk`'s `record` sees it. Windows are `[n, T, S+A]` in normalised
    units (`diffusion.normalizer.unnormalize` gives raw ones).

    t: the step's level (int32 `[]`: DDPM t = D−1 .. 0, DDIM τ_K .. τ_1). x: its input x_t (row 0's state
    conditioned). mean: the mean of x_{t−1} the denoiser gives, before guidance. guided: that mean after guidance
    (`mean` itself without guidance). push: the reconstruction-guidance push, None when that is off. noise: the noise added, σ z (0 at
    DDPM's t = 0). x_next: x_{t−1} = guided + push + noise with row 0's state conditioned. cond_states: the chunk's
    raw conditioning states `[n, S]`.
    """

    t: jax.Array
    x: jax.Array
    mean: jax.Array
    guided: jax.Array
    push: jax.Array | None
    noise: jax.Array
    x_next: jax.Array
    cond_states: jax.Array


@dataclasses.dataclass(frozen=True)
class ChunkContext:
    """What every denoising step of one chunk shares (`sample_chunk_from_noise` checks and builds it).

    diffusion: the TrainedDiffusion; model: its denoiser module at the sampler's matmul dtype; cond_states `[n, S]`
    raw and cond `[n, S]` normalised; the scores, `guidance` and `dynamics` as in `sample_chunk`; x0_clip
    `[2, S+A]`: the normalised bounds of x̂₀, None: no clip; action_box `[2, A]`: the raw bounds of the guided
    mean's actions, None: no clip.
    """

    diffusion: Any
    model: Any
    cond_states: jax.Array
    cond: jax.Array
    target_score: Score | None
    behavior_score: Score | None
    guidance: GuidanceConfig
    x0_clip: jax.Array | None
    dynamics: Dynamics | None = None
    action_box: jax.Array | None = None

    def condition(self, x):
        """`x [n, T, S+A]` (normalised) with row 0's state set to the conditioning state."""
        return x.at[:, 0, :self.diffusion.obs_dim].set(self.cond)

    def guide(self, mu, t, weight):
        """The guided mean (normalised; `guidance.guide_actions`, then the action clip with an `action_box`, then
        `follow_dynamics` with a dynamics scale, in raw units), `mu` itself without any of them."""
        g, d = self.guidance, self.diffusion
        if not g.enabled and g.dynamics_scale == 0 and self.action_box is None:
            return mu
        m = d.normalizer.unnormalize(mu)
        if g.enabled:
            m = guide_actions(g, m, self.cond_states, d.obs_dim, self.target_score, self.behavior_score, t,
                              d.config.n_diffusion_steps, weight=weight)
        if self.action_box is not None:
            m = m.at[..., d.obs_dim:].set(jnp.clip(m[..., d.obs_dim:], self.action_box[0], self.action_box[1]))
        if g.dynamics_scale > 0:
            m = follow_dynamics(m.at[:, 0, :d.obs_dim].set(self.cond_states), self.dynamics, d.obs_dim,
                                g.dynamics_scale)
        return d.normalizer.normalize(m)


def ddpm_step(ctx: ChunkContext, x, t, noise) -> SamplerStep:
    """One guided DDPM step from level `t` (int32 `[]`): x_t `[n, T, S+A]` and its noise draw z (both normalised)
    -> the step, `x_next` = x_{t−1}. Posterior mean and std, then the guide (with reconstruction guidance plus its
    push), then σ z (none at t = 0)."""
    d, guidance = ctx.diffusion, ctx.guidance
    push = None
    if guidance.enabled and guidance.reconstruction_scale > 0:
        mean, sigma, push = reconstruction_step(d, x, t, ctx.cond_states, ctx.target_score, ctx.behavior_score,
                                                guidance, model=ctx.model)
        guided = ctx.guide(mean, t, None)
        moved = guided + push
    else:
        mean, sigma = denoise_mean(ctx.model, d.params, d.schedule, x, jnp.full((x.shape[0],), t, jnp.int32),
                                   d.config.predict_epsilon, x0_clip=ctx.x0_clip)
        guided = moved = ctx.guide(mean, t, None)
    noise = jnp.where(t > 0, sigma, 0.0) * noise
    return SamplerStep(t, x, mean, guided, push, noise, ctx.condition(moved + noise), ctx.cond_states)


def ddim_step(ctx: ChunkContext, x, step: DDIMSteps, weight, noise) -> SamplerStep:
    """One guided DDIM step from level τ_j to τ_{j−1}: x `[n, T, S+A]` and noise z (normalised), `step` its
    `DDIMSteps` scalars, `weight` its guidance weight (`span_weights`) -> the step, `x_next` = mean + guide + σ z."""
    d = ctx.diffusion
    out = ctx.model.apply(d.params, x, jnp.full((x.shape[0],), step.t, jnp.int32))
    mean, sigma = ddim_update(x, out, step, d.config.predict_epsilon, x0_clip=ctx.x0_clip)
    guided = ctx.guide(mean, step.t, weight)
    noise = sigma * noise
    return SamplerStep(step.t, x, mean, guided, None, noise, ctx.condition(guided + noise), ctx.cond_states)


def sample_chunk(diffusion, cond_states, key, target_score: Score | None, behavior_score: Score | None,
                 guidance: GuidanceConfig, *, sampler: SamplerConfig | None = None, x0_bounds=None,
                 unroll: int = 1, record: Callable[[SamplerStep], Any] | None = None,
                 dynamics: Dynamics | None = None):
    """Sample n windows `[n, T, S+A]` in raw units, row 0's state fixed to `cond_states [n, S]` (raw).

    `diffusion` is a TrainedDiffusion (config.horizon T, config.n_diffusion_steps D, config.predict_epsilon,
    obs_dim S, act_dim A, params, schedule, normalizer over S+A, model). Scores take raw `(obs [..., S],
    act [..., A])` and return `[..., A]`; they are not called when `guidance.k_guide == 0`. `sampler` (default
    DDPM) picks the reverse process (`ddpm_step` or `ddim_step`, scanned); `x0_bounds [2, S+A]` (raw units) is the
    x̂₀ clip box, needed with `sampler.clip_denoised` and only then (`check_x0_bounds`); `dynamics(obs [..., S],
    act [..., A]) -> next obs [..., S]` (raw) is the model of dynamics guidance, needed with
    `guidance.dynamics_scale > 0` and only then; `unroll` is passed to the scan over its K steps. All the chunk's
    noise is one draw `[K+1, n, T, S+A]` from `key` (`sample_chunk_from_noise`).
    Jittable and vmappable; the same key gives the same windows.

    `record(step: SamplerStep) -> pytree`, evaluated inside the scan at every step: returns `(windows, records)`
    with the records stacked along a leading `[K]` axis in sampling order. None (default): the windows alone, and
    the same program as without the argument.
    """
    sampler = SamplerConfig() if sampler is None else sampler
    n_steps = sampler.n_steps(diffusion.config.n_diffusion_steps)
    n = _check_cond_states(cond_states, diffusion.obs_dim).shape[0]
    shape = (n_steps + 1, n, diffusion.config.horizon, diffusion.obs_dim + diffusion.act_dim)
    # all the chunk's noise in one draw, so the scan body launches no random-number kernels
    noise = jax.random.normal(key, shape, jnp.float32)
    return sample_chunk_from_noise(diffusion, cond_states, noise, target_score, behavior_score, guidance,
                                   sampler=sampler, x0_bounds=x0_bounds, unroll=unroll, record=record,
                                   dynamics=dynamics)


def sample_chunk_from_noise(diffusion, cond_states, noise, target_score: Score | None, behavior_score: Score | None,
                            guidance: GuidanceConfig, *, sampler: SamplerConfig | None = None, x0_bounds=None,
                            unroll: int = 1, record: Callable[[SamplerStep], Any] | None = None,
                            dynamics: Dynamics | None = None):
    """`sample_chunk` with its noise given: `noise [K+1, n, T, S+A]`, row 0 the initial x, row k the k-th step's."""
    sampler = SamplerConfig() if sampler is None else sampler
    if record is not None and not callable(record):
        raise TypeError(f"record must be a function of a SamplerStep or None, got {type(record).__name__}")
    S, A = diffusion.obs_dim, diffusion.act_dim
    T, D = diffusion.config.horizon, diffusion.config.n_diffusion_steps
    K = sampler.n_steps(D)
    cond_states = _check_cond_states(cond_states, S)
    if guidance.enabled and target_score is None:
        raise ValueError("guided sampling (k_guide > 0) needs a target_score")
    if guidance.dynamics_scale > 0 and not callable(dynamics):
        raise ValueError(f"dynamics guidance (GuidanceConfig.dynamics_scale = {guidance.dynamics_scale}) needs "
                         f"dynamics(obs, act) -> next obs, got {dynamics!r}")
    if guidance.dynamics_scale == 0 and dynamics is not None:
        raise ValueError("a dynamics model was given but GuidanceConfig.dynamics_scale is 0: it would be ignored; set "
                         "dynamics_scale > 0 or pass no dynamics")
    reconstruct = guidance.enabled and guidance.reconstruction_scale > 0
    if reconstruct and uses_box(sampler):
        raise ValueError("x̂₀ and action clipping (SamplerConfig.clip_denoised, clip_actions) are not implemented with "
                         "reconstruction guidance (GuidanceConfig.reconstruction_scale > 0)")
    if reconstruct and sampler.method != "ddpm":
        raise ValueError(f"reconstruction guidance (GuidanceConfig.reconstruction_scale > 0) needs the DDPM sampler, "
                         f"got method {sampler.method!r}")
    n = cond_states.shape[0]
    if noise.shape != (K + 1, n, T, S + A):
        raise ValueError(f"noise must have shape {(K + 1, n, T, S + A)} (steps + 1, n, T, S + A), got "
                         f"{tuple(noise.shape)}")
    normalizer = diffusion.normalizer
    x0_bounds = check_x0_bounds(x0_bounds, sampler, S + A)
    x0_clip = None if not sampler.clip_denoised else normalizer.normalize(x0_bounds)
    action_box = None if not sampler.clip_actions else x0_bounds[:, S:]
    cond = normalizer.take(0, S).normalize(cond_states)
    model = diffusion.model
    if sampler.matmul_dtype != "float32":
        model = model.clone(compute_dtype=sampler.matmul_dtype)
    ctx = ChunkContext(diffusion, model, cond_states, cond, target_score, behavior_score, guidance, x0_clip,
                       dynamics, action_box)

    if sampler.method == "ddpm":
        step_fn, steps = ddpm_step, (jnp.arange(D - 1, -1, -1, dtype=jnp.int32), noise[1:])
    else:
        weights = span_weights(ddim_timesteps(D, K), D, guidance.adaptive)[::-1].copy()
        step_fn, steps = ddim_step, (ddim_steps(diffusion.schedule, K, sampler.eta), jnp.asarray(weights), noise[1:])

    def body(x, inputs):
        step = step_fn(ctx, x, *inputs)
        return step.x_next, None if record is None else record(step)

    with contextlib.ExitStack() as precision:
        if sampler.matmul_precision == "highest":
            precision.enter_context(jax.default_matmul_precision("highest"))
        x, records = jax.lax.scan(body, ctx.condition(noise[0]), steps, unroll=unroll)
    window = normalizer.unnormalize(x).at[:, 0, :S].set(cond_states)
    return window if record is None else (window, records)

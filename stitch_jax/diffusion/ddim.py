"""DDIM reverse steps (Song, Meng & Ermon 2021, eq. 12) on an evenly spaced sub-sequence of the D training steps.

Sub-sequence ("trailing" spacing, Lin et al. 2024, "Common diffusion noise schedules and sample steps are
flawed", table 2): K steps τ_j = ⌊j·D/K⌋ − 1, j = 1..K. τ_K = D − 1, so the chain starts from pure noise as
DDPM's does; each step spans Δ_j = τ_j − τ_{j−1} ≈ D/K training steps (τ_0 = −1); K = D gives every step.

One step from level t = τ_j to level s = τ_{j−1} (after the last step s = −1 with ᾱ_s = 1):

    x̂₀ = predict_x0(x_t);  ε̂ = network output (epsilon mode) or (x_t − √ᾱ_t x̂₀) / √(1 − ᾱ_t) (x0 mode)
    r = 1 − ᾱ_t/ᾱ_s = −expm1(Σ_{s<u≤t} log(1 − β_u))
    σ² = η² (1 − ᾱ_s) r / (1 − ᾱ_t)
    mean = √ᾱ_s x̂₀ + √(1 − ᾱ_s − σ²) ε̂,   x_s = mean + σ z

with 1 − ᾱ_s − σ² = (1 − ᾱ_s) [(1 − η²)(1 − ᾱ_t) + η² ᾱ_t (1 − ᾱ_s)/ᾱ_s] / (1 − ᾱ_t), a sum of non-negative
terms for 0 ≤ η ≤ 1 (no cancellation in float32; r via expm1 for the same reason). η = 0 is the deterministic
DDIM. With η = 1 and a step of one training step (s = t − 1), σ² = β_t (1 − ᾱ_{t−1})/(1 − ᾱ_t) is the DDPM
posterior variance and the mean equals the DDPM posterior mean c1 x̂₀ + c2 x_t (Song et al. 2021, §4.1), so
K = D, η = 1 is the DDPM ancestral sampler up to float rounding. The last step has σ = 0 and returns x̂₀.
All per-step arrays are computed from the (traced) schedule inside the jitted program.

Accuracy: the update is first order in the step size. For Gaussian data and an exact denoiser (tests/test_ddim.py)
the mean is exact at any K, but each coarse step shrinks the spread: with η = 0 over D = 32 the output std falls
short of the data's (stds 0.4–0.9) by 4–6 % at K = 32, 7–11 % at K = 16 and 27–39 % at K = 4; the DDPM chain's
(η = 1, K = D = 32) by 7–11 %.
"""

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from stitch_jax.checks import check_int
from stitch_jax.diffusion.schedule import Schedule


class DDIMSteps(NamedTuple):
    """Per-step arrays `[K]`, in sampling order (t = τ_K first): level t, √ᾱ_t, √(1 − ᾱ_t), √(1/ᾱ_t),
    √(1/ᾱ_t − 1), √ᾱ_s, √(1 − ᾱ_s − σ²) and σ of each step."""

    t: jnp.ndarray
    sqrt_abar_t: jnp.ndarray
    sqrt_one_minus_abar_t: jnp.ndarray
    sqrt_recip_abar_t: jnp.ndarray
    sqrt_recipm1_abar_t: jnp.ndarray
    sqrt_abar_s: jnp.ndarray
    direction_coef: jnp.ndarray
    sigma: jnp.ndarray


def ddim_timesteps(n_steps: int, n_sampler_steps: int) -> np.ndarray:
    """The K levels τ_j = ⌊j·D/K⌋ − 1, j = 1..K, ascending int32 `[K]` (D = n_steps, K = n_sampler_steps ≤ D)."""
    D = check_int(n_steps, "ddim_timesteps: n_steps")
    K = check_int(n_sampler_steps, "ddim_timesteps: n_sampler_steps")
    if K > D:
        raise ValueError(f"ddim_timesteps: n_sampler_steps must be <= n_steps = {D} (the training steps), got {K}")
    return (np.arange(1, K + 1) * D // K - 1).astype(np.int32)


def ddim_steps(schedule: Schedule, n_sampler_steps: int, eta) -> DDIMSteps:
    """Per-step arrays of the K-step DDIM chain over `schedule`'s D steps, in sampling order; `eta` may be traced."""
    levels = ddim_timesteps(schedule.n_steps, n_sampler_steps)[::-1].copy()
    previous = np.concatenate([levels[1:], [-1]]).astype(np.int32)
    has_previous = previous >= 0  # False at the last step (s = −1, ᾱ_s = 1)
    s = np.maximum(previous, 0)
    abar = jnp.square(schedule.sqrt_alphas_cumprod)
    one_minus_abar = jnp.square(schedule.sqrt_one_minus_alphas_cumprod)
    abar_t, one_minus_t = abar[levels], one_minus_abar[levels]
    abar_s = jnp.where(has_previous, abar[s], 1.0)
    sqrt_abar_s = jnp.where(has_previous, schedule.sqrt_alphas_cumprod[s], 1.0)
    one_minus_s = jnp.where(has_previous, one_minus_abar[s], 0.0)
    log_abar = jnp.cumsum(jnp.log1p(-schedule.betas))
    r = -jnp.expm1(log_abar[levels] - jnp.where(has_previous, log_abar[s], 0.0))
    eta2 = jnp.square(jnp.asarray(eta, jnp.float32))
    variance = eta2 * one_minus_s * r / one_minus_t
    direction_var = one_minus_s * ((1 - eta2) * one_minus_t + eta2 * abar_t * one_minus_s / abar_s) / one_minus_t
    return DDIMSteps(t=jnp.asarray(levels), sqrt_abar_t=schedule.sqrt_alphas_cumprod[levels],
                     sqrt_one_minus_abar_t=schedule.sqrt_one_minus_alphas_cumprod[levels],
                     sqrt_recip_abar_t=schedule.sqrt_recip_alphas_cumprod[levels],
                     sqrt_recipm1_abar_t=schedule.sqrt_recipm1_alphas_cumprod[levels],
                     sqrt_abar_s=sqrt_abar_s, direction_coef=jnp.sqrt(direction_var), sigma=jnp.sqrt(variance))


def ddim_update(x_t, model_out, step: DDIMSteps, predict_epsilon: bool, x0_clip=None):
    """Mean and std of one DDIM step: `x_t, model_out [B, T, C]` and one step's scalars (`DDIMSteps` entries
    `[]`) -> (`mean [B, T, C]`, `sigma []`). `x0_clip [2, C]` (normalised bounds) clips x̂₀ per column and ε̂ is
    recomputed from the clipped x̂₀; None (default): no clip, as in the DDPM sampler."""
    if predict_epsilon:
        eps = model_out
        x0 = step.sqrt_recip_abar_t * x_t - step.sqrt_recipm1_abar_t * eps  # as `losses.predict_x0`
    else:
        x0 = model_out
        eps = (x_t - step.sqrt_abar_t * x0) / step.sqrt_one_minus_abar_t
    if x0_clip is not None:
        x0 = jnp.clip(x0, x0_clip[0], x0_clip[1])
        eps = (x_t - step.sqrt_abar_t * x0) / step.sqrt_one_minus_abar_t
    return step.sqrt_abar_s * x0 + step.direction_coef * eps, step.sigma

"""Reconstruction guidance: the guide also moves the states of the noisy window, through the denoiser.

Guiding the posterior mean's actions (`guidance.guide_actions`) leaves its states where the denoiser put them, so
the states answer to the guided actions only through later denoiser calls; for targets unlike the behavior the
generated states stay behavior-like (experiments/results/diagnosis/). With `GuidanceConfig.reconstruction_scale
= c > 0`, every denoising step also moves the posterior mean μ of x_{t−1} along the gradient, with respect to
x_t, of the guide's objective evaluated on the denoiser's clean estimate x̂₀(x_t):

    v = [0 (states), guide_direction(U(x̂₀)) · std_a (actions)]     (raw-unit guide, chain rule through U)
    g = J_{x̂₀}(x_t)ᵀ v,   row 0's state entries set to 0 (they are conditioned)
    μ ← μ + c · g / (‖g‖ over the S+A entries of each row + 1e-6)     (normalised units, every step, t = 0 too)

so the states move the way the denoiser couples them to the actions. `guide_direction` is the configured guide
(target score, negative behavior score, normalisation / clamp), evaluated at U(x̂₀) with row 0's
state set to the conditioning state; the adaptive factor is not applied to the push.

Reconstruction guidance: Ho et al. 2022 ("Video diffusion models", §3.1, the fix for the incoherence of
conditioning by replacement), Chung et al. 2023 ("Diffusion posterior sampling for general noisy inverse
problems"). Cost: one vector-Jacobian product of the denoiser per step.
"""

import jax
import jax.numpy as jnp

from stitch_jax.diffusion.guidance import GuidanceConfig, Score, guide_direction
from stitch_jax.diffusion.losses import posterior_mean, predict_x0


def reconstruction_step(diffusion, x, t, cond_states, target_score: Score, behavior_score: Score | None,
                        guidance: GuidanceConfig, *, model=None):
    """One denoising step's posterior mean, std and push: x [n, T, S+A] normalised, t the (traced) step index,
    cond_states [n, S] raw -> (μ [n, T, S+A] as `denoise_mean`'s, σ [] its std, push [n, T, S+A] normalised).
    `model` (default `diffusion.model`) is the denoiser module applied to `diffusion.params`."""
    model = diffusion.model if model is None else model
    S = diffusion.obs_dim
    normalizer, schedule = diffusion.normalizer, diffusion.schedule
    steps = jnp.full((x.shape[0],), t, jnp.int32)

    def clean_estimate(x_t):
        out = model.apply(diffusion.params, x_t, steps)
        return predict_x0(schedule, x_t, steps, out, diffusion.config.predict_epsilon)

    x0, pullback = jax.vjp(clean_estimate, x)
    mu = posterior_mean(schedule, x0, x, steps)
    sigma = jnp.exp(0.5 * schedule.posterior_log_variance_clipped[t])
    raw = normalizer.unnormalize(x0).at[:, 0, :S].set(cond_states)
    guide = guide_direction(guidance, raw[..., :S], raw[..., S:], target_score, behavior_score)
    v = jnp.concatenate([jnp.zeros_like(raw[..., :S]), guide * normalizer.std[S:]], axis=-1)
    (g,) = pullback(v)
    g = g.at[:, 0, :S].set(0.0)
    push = guidance.reconstruction_scale * g / (jnp.linalg.norm(g, axis=-1, keepdims=True) + 1e-6)
    return mu, sigma, push

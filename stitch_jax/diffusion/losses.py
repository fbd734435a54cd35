"""DDPM forward process, training loss and posterior mean of the reverse step (spec §2.2). All pure.

Shapes: windows `[B, T, C]` with C = S + A (row = [s_t, a_t], states first), diffusion steps `t [B]` int in
[0, D). Row 0's state part is the conditioning c: it is inpainted into the noisy input, and the network output
there is replaced by the target, so those entries add zero loss and no gradient. (The reference writes c into
the output instead; in epsilon mode that adds a constant with no gradient to the reported loss, §10.14. The
gradients are identical.)
"""

import jax
import jax.numpy as jnp
import numpy as np

from stitch_jax.diffusion.config import DiffusionConfig
from stitch_jax.diffusion.schedule import Schedule


def _at(arr, t):
    """Gather per-sample schedule values: `arr [D]`, `t [B]` -> `[B, 1, 1]`."""
    return arr[t][:, None, None]


def q_sample(schedule: Schedule, x0, t, noise):
    """Forward process x_t = sqrt(abar_t) x0 + sqrt(1 - abar_t) noise. `x0, noise [B,T,C]`, `t [B]` -> `[B,T,C]`."""
    return _at(schedule.sqrt_alphas_cumprod, t) * x0 + _at(schedule.sqrt_one_minus_alphas_cumprod, t) * noise


def predict_x0(schedule: Schedule, x_t, t, model_out, predict_epsilon: bool):
    """x0 estimate from the network output: sqrt(1/abar) x_t - sqrt(1/abar - 1) eps, or the output itself (x0 mode).

    No clipping. `x_t, model_out [B,T,C]`, `t [B]` -> `[B,T,C]`.
    """
    if not predict_epsilon:
        return model_out
    return _at(schedule.sqrt_recip_alphas_cumprod, t) * x_t - _at(schedule.sqrt_recipm1_alphas_cumprod, t) * model_out


def posterior_mean(schedule: Schedule, x0, x_t, t):
    """Mean of q(x_{t-1} | x_t, x0) = c1_t x0 + c2_t x_t. `[B,T,C]` -> `[B,T,C]`."""
    return _at(schedule.posterior_mean_coef1, t) * x0 + _at(schedule.posterior_mean_coef2, t) * x_t


def denoise_mean(model, params, schedule: Schedule, x_t, t, predict_epsilon: bool, x0_clip=None):
    """Reverse-step mean and std of x_{t-1} given x_t: `x_t [B,T,C]`, `t [B]` -> (`mean [B,T,C]`, `std [B,1,1]`).

    std = exp(0.5 * clipped posterior log variance) (about 1e-10 at t = 0; samplers add no noise there).
    `x0_clip [2, C]` (normalised lower / upper bounds) clips x̂₀ per column before the posterior mean; None: no clip.
    """
    out = model.apply(params, x_t, t)
    x0 = predict_x0(schedule, x_t, t, out, predict_epsilon)
    if x0_clip is not None:
        x0 = jnp.clip(x0, x0_clip[0], x0_clip[1])
    std = jnp.exp(0.5 * _at(schedule.posterior_log_variance_clipped, t))
    return posterior_mean(schedule, x0, x_t, t), std


def loss_weights(horizon: int, obs_dim: int, transition_dim: int, action_weight: float, loss_discount: float):
    """Per-entry loss weights `[T, C]`: discount^h / mean_h(discount^h) for every column, row 0's actions set to
    `action_weight`."""
    discounts = np.asarray(loss_discount, np.float64) ** np.arange(horizon)
    w = np.repeat((discounts / discounts.mean())[:, None], transition_dim, axis=1)
    w[0, obs_dim:] = action_weight
    return jnp.asarray(w, jnp.float32)


def loss(params, model, schedule: Schedule, config: DiffusionConfig, x0, obs_dim: int, key):
    """Weighted MSE denoising loss on normalised windows `x0 [B,T,C]` -> scalar.

    t ~ U{0..D-1} and noise ~ N(0, I) per sample from `key`; the target is noise (epsilon mode) or x0.
    """
    if x0.ndim != 3 or x0.shape[1] != config.horizon:
        raise ValueError(f"loss: x0 must be [B, {config.horizon}, C], got {x0.shape}")
    if not 0 < obs_dim < x0.shape[2]:
        raise ValueError(f"loss: obs_dim must be in (0, C={x0.shape[2]}), got {obs_dim}")
    if schedule.n_steps != config.n_diffusion_steps:
        raise ValueError(f"loss: schedule has {schedule.n_steps} steps, config.n_diffusion_steps is "
                         f"{config.n_diffusion_steps}")
    batch = x0.shape[0]
    k_t, k_noise = jax.random.split(key)
    t = jax.random.randint(k_t, (batch,), 0, config.n_diffusion_steps)
    noise = jax.random.normal(k_noise, x0.shape, x0.dtype)
    cond = x0[:, 0, :obs_dim]
    x_t = q_sample(schedule, x0, t, noise).at[:, 0, :obs_dim].set(cond)
    out = model.apply(params, x_t, t)
    target = noise if config.predict_epsilon else x0
    out = out.at[:, 0, :obs_dim].set(target[:, 0, :obs_dim])
    w = loss_weights(config.horizon, obs_dim, x0.shape[2], config.action_weight, config.loss_discount)
    return jnp.mean(w * jnp.square(out - target))

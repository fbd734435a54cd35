"""DDPM cosine noise schedule (Nichol & Dhariwal), all per-step arrays `[D]` precomputed in float32."""

import math

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from stitch_jax.checks import positive_int


@flax.struct.dataclass
class Schedule:
    """All DDPM quantities for steps t = 0..D-1, each a float32 array `[D]`."""
    betas: jax.Array
    alphas: jax.Array
    alphas_cumprod: jax.Array
    alphas_cumprod_prev: jax.Array
    sqrt_alphas_cumprod: jax.Array
    sqrt_one_minus_alphas_cumprod: jax.Array
    sqrt_recip_alphas_cumprod: jax.Array
    sqrt_recipm1_alphas_cumprod: jax.Array
    posterior_variance: jax.Array
    posterior_log_variance_clipped: jax.Array
    posterior_mean_coef1: jax.Array
    posterior_mean_coef2: jax.Array

    @property
    def n_steps(self) -> int:
        return self.betas.shape[0]


def cosine_schedule(D: int, s: float = 0.008) -> Schedule:
    """Cosine schedule: abar(i) = cos^2(((i/D + s)/(1 + s)) pi/2) / abar(0), beta_t = 1 - abar(t+1)/abar(t).

    Betas are clipped to [0, 0.999] and rounded to float32 (as the reference does); the derived arrays are
    computed in float64 from those betas and stored as float32 jnp arrays. The posterior log variance is clipped
    at 1e-20.
    """
    D = positive_int(D, "cosine_schedule: D")
    if not (isinstance(s, (int, float)) and math.isfinite(s) and s >= 0):
        raise ValueError(f"cosine_schedule: s must be a finite float >= 0, got {s!r}")
    i = np.arange(D + 1, dtype=np.float64)
    abar = np.cos(((i / D) + s) / (1 + s) * np.pi / 2) ** 2
    abar = abar / abar[0]
    betas = np.clip(1 - abar[1:] / abar[:-1], 0, 0.999).astype(np.float32).astype(np.float64)
    alphas = 1 - betas
    ac = np.cumprod(alphas)
    ac_prev = np.concatenate([[1.0], ac[:-1]])
    post_var = betas * (1 - ac_prev) / (1 - ac)
    arrays = dict(
        betas=betas,
        alphas=alphas,
        alphas_cumprod=ac,
        alphas_cumprod_prev=ac_prev,
        sqrt_alphas_cumprod=np.sqrt(ac),
        sqrt_one_minus_alphas_cumprod=np.sqrt(1 - ac),
        sqrt_recip_alphas_cumprod=np.sqrt(1 / ac),
        sqrt_recipm1_alphas_cumprod=np.sqrt(1 / ac - 1),
        posterior_variance=post_var,
        posterior_log_variance_clipped=np.log(np.maximum(post_var, 1e-20)),
        posterior_mean_coef1=betas * np.sqrt(ac_prev) / (1 - ac),
        posterior_mean_coef2=(1 - ac_prev) * np.sqrt(alphas) / (1 - ac),
    )
    return Schedule(**{k: jnp.asarray(v, jnp.float32) for k, v in arrays.items()})

"""State-conditioned diffusion policy: a small MLP action denoiser ε_φ(a_k, k, s) with a DDPM cosine schedule.

Actions live in [-1, 1]^A. The policy has no tractable density (`log_prob` raises); its score is the denoiser's
at the smallest noise level, ∇ₐ log π(a|s) ≈ −ε_φ(a, k=0, s)/σ₀ with σ₀ = sqrt(1 − ᾱ₀) (spec §5; the reference's
"t = 1" in its 1-based step count).

Sampling is ancestral DDPM with the reverse variance of Analytic-DPM (Bao et al., 2022):
σ_k² = β̃_k + c_k² · Var[a₀ | a_k], where c_k is the posterior-mean coefficient of x̂₀ and Var[a₀ | a_k] per step and
action dim is estimated after training from the denoiser's mean squared ε (`calibrate`). With the plain
DDPM variance β̃_k alone, 32 steps under-disperse narrow action distributions (an exact denoiser of N(μ, 0.1²)
samples with std ≈ 0.073); with the calibrated variance the chain is exact for Gaussian π(·|s).

Params: `{"params": <flax.linen denoiser params>, "x0_var": [D, A]}`; the policy object is static.
"""

from __future__ import annotations

import dataclasses

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from stitch_jax.checks import check_last_dim, positive_int
from stitch_jax.diffusion.schedule import cosine_schedule
from stitch_jax.diffusion.unet import sinusoidal_embedding
from stitch_jax.policies.base import StackedParams, fold_input_normalization, register_static
from stitch_jax.policies.bc import fit_minibatch, obs_actions
from stitch_jax.progress import ProgressArg


class NoDensityError(NotImplementedError, ValueError):
    """Raised by `log_prob` of policies without a tractable density (catchable as either base class)."""


class ActionDenoiser(nn.Module):
    """ε_φ(a_k `[..., A]`, k int `[...]`, s `[..., S]`) -> `[..., A]`; leading dims broadcast."""

    act_dim: int
    hidden: tuple[int, ...]
    emb_dim: int

    @nn.compact
    def __call__(self, act, k, obs):
        batch = jnp.broadcast_shapes(act.shape[:-1], obs.shape[:-1], jnp.shape(k))
        t = nn.Dense(2 * self.emb_dim, name="k_embed_0")(sinusoidal_embedding(k, self.emb_dim))
        t = nn.Dense(self.emb_dim, name="k_embed_1")(nn.silu(t))
        c = nn.Dense(self.emb_dim, name="obs_embed")(obs)
        parts = [act, t, c]
        x = jnp.concatenate([jnp.broadcast_to(p, batch + p.shape[-1:]) for p in parts], axis=-1)
        for i, width in enumerate(self.hidden):
            x = nn.silu(nn.Dense(width, name=f"hidden_{i}")(x))
        return nn.Dense(self.act_dim, name="out")(x)


@register_static
@dataclasses.dataclass(frozen=True)
class DiffusionPolicy(StackedParams):
    """DDPM policy over actions in [-1, 1]^A with `n_diffusion_steps` cosine-schedule steps (policy protocol)."""

    obs_dim: int
    act_dim: int
    hidden: tuple[int, ...] = (256, 256)
    emb_dim: int = 64
    n_diffusion_steps: int = 32

    has_density = False  # the policy protocol's flag: no tractable log_prob (IS-type estimators reject it)

    def __post_init__(self):
        object.__setattr__(self, "hidden", tuple(int(h) for h in self.hidden))
        for name in ("obs_dim", "act_dim", "emb_dim", "n_diffusion_steps"):
            object.__setattr__(self, name, positive_int(getattr(self, name), f"DiffusionPolicy.{name}"))
        if self.emb_dim % 2:
            raise ValueError(f"DiffusionPolicy.emb_dim must be even, got {self.emb_dim}")
        for h in self.hidden:
            positive_int(h, f"DiffusionPolicy hidden width (of {self.hidden})")

    @property
    def model(self) -> ActionDenoiser:
        return ActionDenoiser(self.act_dim, self.hidden, self.emb_dim)

    @property
    def alphas_cumprod(self) -> jax.Array:
        """ᾱ_k `[n_diffusion_steps]` float32."""
        return cosine_schedule(self.n_diffusion_steps).alphas_cumprod

    # ------------------------------------------------------------------ parameters
    def init(self, key: jax.Array) -> dict:
        """Fresh params: denoiser weights and `x0_var = 0` (plain DDPM variance until `calibrate`)."""
        dummy = (jnp.zeros((1, self.act_dim)), jnp.zeros((1,), jnp.int32), jnp.zeros((1, self.obs_dim)))
        net = jax.jit(self.model.init)(key, *dummy)
        return {"params": net["params"], "x0_var": jnp.zeros((self.n_diffusion_steps, self.act_dim), jnp.float32)}

    # ------------------------------------------------------------------ denoiser and its uses
    def epsilon(self, params: dict, act_k, k, obs) -> jax.Array:
        """Predicted noise ε_φ(a_k `[..., A]`, k int `[...]`, s `[..., S]`) -> `[..., A]`."""
        act_k = check_last_dim(act_k, self.act_dim, "act")
        obs = check_last_dim(obs, self.obs_dim, "obs")
        return self.model.apply({"params": params["params"]}, act_k, jnp.asarray(k, jnp.int32), obs)

    def score(self, params: dict, obs, act) -> jax.Array:
        """∇ₐ log π(a|s) ≈ −ε_φ(a, k=0, s)/sqrt(1 − ᾱ₀); obs `[..., S]`, act `[..., A]` -> `[..., A]`."""
        sigma0 = jnp.sqrt(1.0 - self.alphas_cumprod[0])
        return -self.epsilon(params, act, 0, obs) / sigma0

    def loss(self, params: dict, obs, act, key: jax.Array) -> jax.Array:
        """ε-prediction DDPM loss on a batch obs `[B, S]`, act `[B, A]` with k ~ U{0..D-1}. Scalar."""
        k_step, k_noise = jax.random.split(key)
        k = jax.random.randint(k_step, act.shape[:-1], 0, self.n_diffusion_steps)
        noise = jax.random.normal(k_noise, act.shape, jnp.float32)
        abar = self.alphas_cumprod[k][..., None]
        act_k = jnp.sqrt(abar) * act + jnp.sqrt(1.0 - abar) * noise
        return jnp.mean((self.epsilon(params, act_k, k, obs) - noise) ** 2)

    def calibrate(self, params: dict, obs, act, key: jax.Array) -> dict:
        """Params with `x0_var [D, A]` = Var[a₀ | a_k] estimated on data obs `[n, S]`, act `[n, A]` (Analytic-DPM).

        Var[a₀ | a_k] ≈ (1 − ᾱ_k)/ᾱ_k · (1 − E[ε_φ(a_k, k, s)²]) per dim, clipped to [0, Var[a₀]] (the data's
        action variance bounds the mean conditional variance); the expectation runs over the rows and one fresh
        noise draw per row and step.
        """
        obs = check_last_dim(obs, self.obs_dim, "obs")
        act = check_last_dim(act, self.act_dim, "act")
        abar = self.alphas_cumprod

        def mean_eps_sq(inputs):
            k, key_k = inputs
            act_k = jnp.sqrt(abar[k]) * act + jnp.sqrt(1.0 - abar[k]) * jax.random.normal(key_k, act.shape)
            return jnp.mean(self.epsilon(params, act_k, k, obs) ** 2, axis=tuple(range(act.ndim - 1)))

        steps = jnp.arange(self.n_diffusion_steps)
        eps_sq = jax.lax.map(mean_eps_sq, (steps, jax.random.split(key, self.n_diffusion_steps)))
        x0_var = jnp.clip((1.0 - abar[:, None]) / abar[:, None] * (1.0 - eps_sq), 0.0, jnp.var(act, axis=0))
        return {**params, "x0_var": x0_var}

    def _reverse(self, params: dict, obs, act_init, key: jax.Array, noise_scale: float) -> jax.Array:
        """Ancestral sampling from a_{D-1} = act_init with variance β̃_k + c_k² x0_var_k; x̂₀ clipped to [-1, 1]."""
        abar = self.alphas_cumprod
        abar_prev = jnp.concatenate([jnp.ones((1,)), abar[:-1]])
        betas = 1.0 - abar / abar_prev
        coef_x0 = betas * jnp.sqrt(abar_prev) / (1.0 - abar)
        coef_xt = (1.0 - abar_prev) * jnp.sqrt(1.0 - betas) / (1.0 - abar)
        post_var = (betas * (1.0 - abar_prev) / (1.0 - abar))[:, None] + coef_x0[:, None] ** 2 * params["x0_var"]
        post_std = jnp.sqrt(post_var)  # [D, A]

        def step(act, inputs):
            k, key_k = inputs
            eps = self.epsilon(params, act, k, obs)
            x0 = jnp.clip((act - jnp.sqrt(1.0 - abar[k]) * eps) / jnp.sqrt(abar[k]), -1.0, 1.0)
            z = jax.random.normal(key_k, act.shape, jnp.float32)
            return coef_x0[k] * x0 + coef_xt[k] * act + noise_scale * post_std[k] * z, None

        ks = jnp.arange(self.n_diffusion_steps - 1, -1, -1)
        act, _ = jax.lax.scan(step, act_init, (ks, jax.random.split(key, self.n_diffusion_steps)))
        return jnp.clip(act, -1.0, 1.0)

    def sample(self, params: dict, obs, key: jax.Array) -> jax.Array:
        """One action per row of obs `[..., S]` -> `[..., A]` in [-1, 1] (ancestral sampling, a `lax.scan`)."""
        obs = check_last_dim(obs, self.obs_dim, "obs")
        k_init, k_steps = jax.random.split(key)
        act_init = jax.random.normal(k_init, obs.shape[:-1] + (self.act_dim,), jnp.float32)
        return self._reverse(params, obs, act_init, k_steps, 1.0)

    def mean_action(self, params: dict, obs) -> jax.Array:
        """Deterministic proxy of the mean `[..., A]`: the reverse chain from a = 0 with the noise switched off.

        For a Gaussian π(·|s) and an exact denoiser this chain of posterior means returns E[a₀ | a_{D-1} = 0],
        i.e. the conditional mean up to the O(sqrt(ᾱ_{D-1})) leftover signal; in general a deterministic,
        mode-seeking summary of π(·|s).
        """
        obs = check_last_dim(obs, self.obs_dim, "obs")
        act_init = jnp.zeros(obs.shape[:-1] + (self.act_dim,), jnp.float32)
        return self._reverse(params, obs, act_init, jax.random.PRNGKey(0), 0.0)

    def log_prob(self, params: dict, obs, act):
        """Not available: raises NoDensityError (a NotImplementedError and ValueError)."""
        raise NoDensityError(
            "DiffusionPolicy has no tractable log-density log π(a|s); estimators that need densities "
            "(importance sampling, DR, ...) cannot use it. Its score is available via score(params, obs, act).")



def train_diffusion_policy(
    data,
    key: jax.Array,
    steps: int = 20_000,
    *,
    hidden: tuple[int, ...] = (256, 256),
    emb_dim: int = 64,
    n_diffusion_steps: int = 32,
    batch_size: int = 256,
    learning_rate: float = 3e-4,
    calibration_rows: int = 8192,
    progress: ProgressArg = True,
) -> tuple[DiffusionPolicy, dict]:
    """Behavior-clone a DiffusionPolicy on `Transitions` or an (obs [N,S], act [N,A]) pair; act must be in [-1,1].

    Observations are standardised for training and the standardisation is folded into the observation
    embedding, so the returned params act on raw observations. The reverse variance is then calibrated on up
    to `calibration_rows` rows (`DiffusionPolicy.calibrate`). Returns (policy, params).
    """
    obs, act = obs_actions(data)
    outside = np.abs(act).max(axis=1) > 1.0
    if outside.any():
        i = int(np.argmax(outside))
        raise ValueError(f"DiffusionPolicy actions must lie in [-1, 1]; row {i} has {act[i].tolist()}")
    policy = DiffusionPolicy(obs.shape[1], act.shape[1], hidden=hidden, emb_dim=emb_dim,
                             n_diffusion_steps=n_diffusion_steps)
    mean = obs.mean(axis=0)
    std = np.maximum(obs.std(axis=0), 1e-6)

    def loss_fn(params, batch, k):
        o, a = batch
        return policy.loss(params, o, a, k)

    k_init, k_fit, k_rows, k_cal = jax.random.split(key, 4)
    params, _ = fit_minibatch(
        loss_fn, policy.init(k_init), ((obs - mean) / std, act), k_fit, steps=steps, batch_size=batch_size,
        learning_rate=learning_rate, progress=progress, desc="diffusion policy BC")
    net = params["params"]
    params = {**params, "params": {**net, "obs_embed": fold_input_normalization(net["obs_embed"], mean, std)}}
    rows = jax.random.permutation(k_rows, obs.shape[0])[:calibration_rows]
    return policy, jax.jit(policy.calibrate)(params, obs[rows], act[rows], k_cal)

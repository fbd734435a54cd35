"""Policy action scores ∇ₐ log π(a|s) used for guidance (spec §3, "which score is used")."""

from __future__ import annotations

import jax
import jax.numpy as jnp

MODES = ("autodiff", "reference", "diffusion")


def _check(policy, obs, act) -> tuple[jax.Array, jax.Array]:
    obs = jnp.asarray(obs, jnp.float32)
    act = jnp.asarray(act, jnp.float32)
    if obs.ndim < 1 or obs.shape[-1] != policy.obs_dim:
        raise ValueError(f"obs must have shape [..., {policy.obs_dim}], got {obs.shape}")
    if act.ndim < 1 or act.shape[-1] != policy.act_dim:
        raise ValueError(f"act must have shape [..., {policy.act_dim}], got {act.shape}")
    try:
        batch = jnp.broadcast_shapes(obs.shape[:-1], act.shape[:-1])
    except ValueError as err:
        raise ValueError(f"obs {obs.shape} and act {act.shape} have incompatible leading dims") from err
    return obs, jnp.broadcast_to(act, batch + (policy.act_dim,))


def default_mode(policy) -> str:
    """"diffusion" for policies exposing `score` (DiffusionPolicy), else "autodiff"."""
    return "diffusion" if callable(getattr(policy, "score", None)) else "autodiff"


def score(policy, params, obs, act, mode: str | None = None) -> jax.Array:
    """∇ₐ log π(a|s) for obs `[..., S]`, act `[..., A]` (leading dims broadcast) -> `[..., A]`.

    Modes:
    - "autodiff": `jax.grad` of the policy's true per-row `log_prob` w.r.t. the action (rows are independent, so
      the gradient of the row sum is the per-row gradient). Needs a tractable density (`has_density`).
      For a tanh-Gaussian the log-density clips a to ±(1−1e-6), so the score is 0 outside that range.
    - "reference": mean_action(s) − a, the official code's unit-variance Gaussian around the (squashed) policy
      mean (`log_prob_extended`); reproduces the reference's numbers.
    - "diffusion": the policy's own `score(params, obs, act)`, for DiffusionPolicy (−ε_φ(a, k=0, s)/σ₀).

    `mode=None` picks "diffusion" for policies with a `score` method and "autodiff" otherwise.
    Unknown modes, or modes the policy cannot provide, raise ValueError.
    """
    if mode is None:
        mode = default_mode(policy)
    if mode not in MODES:
        raise ValueError(f"unknown score mode {mode!r}; expected one of {MODES}")
    obs, act = _check(policy, obs, act)
    if mode == "autodiff":
        if not getattr(policy, "has_density", True):
            raise ValueError(
                f"score mode 'autodiff' needs a tractable log-density, which {type(policy).__name__} does not "
                "have; use mode='diffusion' or 'reference'")
        return jax.grad(lambda a: jnp.sum(policy.log_prob(params, obs, a)))(act)
    if mode == "reference":
        return policy.mean_action(params, obs) - act
    if not callable(getattr(policy, "score", None)):
        raise ValueError(
            f"score mode 'diffusion' needs a policy with a score(params, obs, act) method (DiffusionPolicy); "
            f"{type(policy).__name__} has none")
    return policy.score(params, obs, act)

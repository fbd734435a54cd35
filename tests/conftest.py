"""Shared test setup: CPU jax, and helpers several test files use (`from conftest import ...`)."""

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax.numpy as jnp  # noqa: E402  (after the platform choice)


def unit_gaussian_score(mean):
    """The reference's "score" ∇ₐ log N(a; mean(s), I) = mean(s) − a, here with a state-independent mean."""
    return lambda obs, act: jnp.broadcast_to(jnp.asarray(mean, jnp.float32), act.shape) - act

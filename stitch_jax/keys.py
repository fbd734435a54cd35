"""PRNG key normalisation shared by the training and estimation entry points."""

import jax
import jax.numpy as jnp


class InvalidKeyError(TypeError, ValueError):
    """A key that is not a `jax.random.PRNGKey` (both a TypeError and a ValueError, so either `except` catches it)."""


def as_prng_key(key) -> jax.Array:
    """A raw uint32 `[2]` key from a `jax.random.PRNGKey` or a typed `jax.random.key`."""
    key = jnp.asarray(key)
    if jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key):
        key = jax.random.key_data(key)
    if key.shape != (2,) or key.dtype != jnp.uint32:
        raise InvalidKeyError(
            f"key must be a jax.random.PRNGKey (uint32 [2]), got dtype {key.dtype} shape {key.shape}")
    return key

"""Small pure-function MLPs (params: a list of {"kernel": [in, out], "bias": [out]}) for critics and weight nets."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

ACTIVATIONS = {"relu": jax.nn.relu, "tanh": jnp.tanh, "leaky_relu": jax.nn.leaky_relu, "silu": jax.nn.silu}


def mlp_init(key, sizes: tuple[int, ...], last_scale: float = 1.0) -> list:
    """Params of an MLP with layer widths `sizes` = (in, hidden..., out): LeCun-normal kernels, zero biases; the
    last kernel is multiplied by `last_scale` (a small value starts the output near 0)."""
    keys = jax.random.split(key, len(sizes) - 1)
    layers = []
    for i, (k, n_in, n_out) in enumerate(zip(keys, sizes[:-1], sizes[1:])):
        scale = last_scale if i == len(sizes) - 2 else 1.0
        layers.append({"kernel": scale * jax.random.normal(k, (n_in, n_out), jnp.float32) / math.sqrt(n_in),
                       "bias": jnp.zeros((n_out,), jnp.float32)})
    return layers


def mlp_apply(params: list, x, activation: str = "relu") -> jax.Array:
    """`x [..., in]` -> `[..., out]`; hidden layers use `activation`, the last layer is linear."""
    act = ACTIVATIONS[activation]
    for layer in params[:-1]:
        x = act(x @ layer["kernel"] + layer["bias"])
    return x @ params[-1]["kernel"] + params[-1]["bias"]


def check_activation(activation: str) -> str:
    if activation not in ACTIVATIONS:
        raise ValueError(f"activation must be one of {sorted(ACTIVATIONS)}, got {activation!r}")
    return activation

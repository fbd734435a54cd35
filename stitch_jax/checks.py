"""Argument checks shared by every module: one wording, one error type per kind of mistake."""

import math
import operator

import jax
import jax.numpy as jnp
import numpy as np


class ArgumentError(TypeError, ValueError):
    """A bad argument value or type; catchable as either TypeError or ValueError."""


def check_int(value, what: str, minimum: int = 1) -> int:
    """`value` as a Python int >= `minimum`; ArgumentError naming `what` for bools, non-integers or smaller values.

    Accepts ints and NumPy integers (anything with `__index__`); rejects floats, even integral ones.
    """
    bound = "a positive integer" if minimum == 1 else f"an integer >= {minimum}"
    if isinstance(value, bool):
        raise ArgumentError(f"{what} must be {bound}, got {value!r}")
    try:
        value = operator.index(value)
    except TypeError:
        raise ArgumentError(f"{what} must be {bound}, got {value!r} ({type(value).__name__})") from None
    if value < minimum:
        raise ArgumentError(f"{what} must be {bound}, got {value}")
    return value


def positive_int(value, what: str) -> int:
    """`check_int(value, what, minimum=1)`."""
    return check_int(value, what, minimum=1)


def check_float(value, what: str, positive: bool = False) -> float:
    """`value` as a finite Python float (> 0 with `positive`); ArgumentError naming `what` otherwise (bools too)."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)) \
            or not math.isfinite(value):
        raise ArgumentError(f"{what} must be a finite number, got {value!r}")
    if positive and value <= 0:
        raise ArgumentError(f"{what} must be > 0, got {value!r}")
    return float(value)


def format_shape(shape: tuple) -> str:
    """(4, '*', 3) -> "(4, *, 3)" (`*` = any size), for error messages."""
    return "(" + ", ".join(str(d) for d in shape) + ("," if len(shape) == 1 else "") + ")"


def check_last_dim(x, dim: int, what: str) -> jax.Array:
    """`x` as float32 `[..., dim]`; ValueError naming `what` otherwise."""
    x = jnp.asarray(x, jnp.float32)
    if x.ndim < 1 or x.shape[-1] != dim:
        raise ValueError(f"{what} must have shape [..., {dim}], got {x.shape}")
    return x


def leading_size(params) -> int:
    """The leading axis P >= 1 shared by every leaf of a stacked pytree; ValueError otherwise."""
    leaves = jax.tree_util.tree_leaves(params)
    if not leaves:
        raise ValueError("params has no array leaves")
    sizes = {jnp.shape(leaf)[0] if jnp.ndim(leaf) else None for leaf in leaves}
    if None in sizes or len(sizes) != 1:
        raise ValueError(f"params must stack P policies on a leading axis shared by every leaf; got leading sizes "
                         f"{sorted(str(s) for s in sizes)}")
    (size,) = sizes
    if size < 1:
        raise ValueError("params must hold at least one policy (leading axis P >= 1)")
    return int(size)

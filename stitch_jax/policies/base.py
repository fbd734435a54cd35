"""The policy protocol every policy class follows, and the parameter helpers they share.

A policy object is static (a frozen, hashable dataclass registered as a leafless pytree, so it passes through
`jax.jit` / `vmap` as an ordinary argument); its parameters are a pytree of arrays, a ladder of P policies the
same pytree with a leading axis `[P, ...]` on every leaf.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import jax
import jax.numpy as jnp

from stitch_jax.checks import format_shape, positive_int


@runtime_checkable
class Policy(Protocol):
    """What estimators, rollouts and scores use: dims, `has_density` (True when `log_prob` is a normalised
    density), params init / check, and the per-row functions on obs `[..., S]`, act `[..., A]`."""

    obs_dim: int
    act_dim: int
    has_density: bool

    def init(self, key: jax.Array) -> dict: ...

    def init_stack(self, key: jax.Array, n: int) -> dict: ...

    def validate_params(self, params, leading: tuple = ()) -> tuple[int, ...]: ...

    def sample(self, params, obs, key: jax.Array) -> jax.Array: ...

    def mean_action(self, params, obs) -> jax.Array: ...

    def log_prob(self, params, obs, act) -> jax.Array: ...


class StackedParams:
    """Mixin giving a policy class with `init(key)` the shared `init_stack` and `validate_params`."""

    def init_stack(self, key: jax.Array, n: int) -> dict:
        """`n` independently initialised policies stacked on a leading axis: every leaf is `[n, ...]`."""
        n = positive_int(n, "init_stack's n")
        return jax.vmap(self.init)(jax.random.split(key, n))

    def validate_params(self, params, leading: tuple = ()) -> tuple[int, ...]:
        """Check `params` matches this policy with leading batch axes `leading` (ints, or None = any size).

        Returns the leading shape found. Raises ValueError naming the first bad leaf with expected vs got shape.
        """
        expected = jax.eval_shape(self.init, jax.random.PRNGKey(0))
        return check_param_shapes(params, expected, leading, repr(self))


def register_static(cls):
    """Class decorator: register `cls` as a pytree with no leaves (the instance is its own static aux data)."""
    jax.tree_util.register_pytree_node(cls, lambda p: ((), p), lambda p, _: p)
    return cls


def check_param_shapes(params, expected, leading: tuple, owner: str) -> tuple[int, ...]:
    """Check every leaf of `params` has shape `leading + expected_leaf.shape` (same tree as `expected`).

    `leading` holds ints or None (any size, but the same on every leaf). Returns the leading shape found;
    raises ValueError naming missing/extra leaves or the first leaf with the wrong shape (expected vs got).
    """
    leading = tuple(leading)
    want_leaves = jax.tree_util.tree_flatten_with_path(expected)[0]
    got_leaves = jax.tree_util.tree_flatten_with_path(params)[0]
    want_paths = [jax.tree_util.keystr(p) for p, _ in want_leaves]
    got_paths = [jax.tree_util.keystr(p) for p, _ in got_leaves]
    if want_paths != got_paths:
        missing = sorted(set(want_paths) - set(got_paths))
        extra = sorted(set(got_paths) - set(want_paths))
        raise ValueError(f"params do not match {owner}: missing leaves {missing}, unexpected leaves {extra}")
    found = None
    for (path, want), (_, got) in zip(want_leaves, got_leaves):
        shape, want = tuple(getattr(got, "shape", ())), tuple(want.shape)
        lead = shape[: len(shape) - len(want)]
        ok = (
            len(shape) == len(leading) + len(want)
            and shape[len(leading):] == want
            and all(w is None or w == g for w, g in zip(leading, lead))
            and (found is None or lead == found)
        )
        if not ok:
            want_lead = found if found is not None else tuple("*" if w is None else w for w in leading)
            raise ValueError(f"params{jax.tree_util.keystr(path)} has shape {shape}, expected "
                             f"{format_shape(want_lead + want)} for {owner}")
        found = lead
    return found


def fold_input_normalization(layer: dict, mean, std) -> dict:
    """Dense layer acting on `(x − mean) / std` -> the equal layer acting on raw x (exact up to float rounding).

    kernel `[..., D, H]`, bias `[..., H]`; `mean`, `std` `[..., D]` or `[D]` (leading axes broadcast, so stacked
    params `[P, ...]` fold in one call): W' = W · (1/std)[:, None], b' = b − (mean · 1/std) @ W.
    """
    kernel, bias = layer["kernel"], layer["bias"]
    scale = jnp.broadcast_to(1.0 / std, kernel.shape[:-1])
    shift = jnp.broadcast_to(mean, kernel.shape[:-1]) * scale
    return {**layer, "kernel": kernel * scale[..., None], "bias": bias - jnp.einsum("...s,...sh->...h", shift, kernel)}

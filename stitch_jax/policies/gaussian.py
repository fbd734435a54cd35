"""Gaussian and tanh-Gaussian MLP policies with a state-dependent log-std head.

The policy object is static (a frozen, hashable dataclass registered as a leafless pytree, so it can be passed
through `jax.jit`/`vmap` as an ordinary argument); its parameters are a plain dict pytree

    {"hidden_0": {"kernel": [S, H0], "bias": [H0]}, ..., "mean": {"kernel": [H, A], "bias": [A]},
     "log_std": {"kernel": [H, A], "bias": [A]}}

A ladder of P policies is the same dict with a leading axis `[P, ...]` on every leaf (see `init_stack`); evaluate
it with `jax.vmap(policy.log_prob, in_axes=(0, None, None))` etc.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Callable

import jax
import jax.numpy as jnp

ACTION_CLIP = 1.0 - 1e-6
"""Squashed actions are clipped to ±ACTION_CLIP before atanh in `log_prob`."""

_ACTIVATIONS: dict[str, Callable[[jax.Array], jax.Array]] = {
    "relu": jax.nn.relu,
    "tanh": jnp.tanh,
    "elu": jax.nn.elu,
    "gelu": jax.nn.gelu,
    "silu": jax.nn.silu,
    "swish": jax.nn.silu,
}
_SQUASHES = ("tanh", None)
_LOG_2PI = math.log(2.0 * math.pi)


def format_shape(shape: tuple) -> str:
    """(4, '*', 3) -> "(4, *, 3)" (`*` = any size), for error messages."""
    return "(" + ", ".join(str(d) for d in shape) + ("," if len(shape) == 1 else "") + ")"


def check_last_dim(x, dim: int, what: str) -> jax.Array:
    """`x` as float32 `[..., dim]`; ValueError naming `what` otherwise."""
    x = jnp.asarray(x, jnp.float32)
    if x.ndim < 1 or x.shape[-1] != dim:
        raise ValueError(f"{what} must have shape [..., {dim}], got {x.shape}")
    return x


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


@dataclasses.dataclass(frozen=True)
class GaussianPolicy:
    """π(a|s) = N(μ(s), diag σ(s)²), optionally squashed by tanh into [-1, 1]^A.

    `apply` gives the pre-squash mean and log-std; log σ is clipped to [log_std_min, log_std_max].
    """

    obs_dim: int
    act_dim: int
    hidden: tuple[int, ...] = (256, 256)
    squash: str | None = "tanh"
    activation: str = "relu"
    log_std_min: float = -20.0
    log_std_max: float = 2.0

    has_density = True  # the policy protocol's flag: log_prob is a true, normalised density

    def __post_init__(self):
        object.__setattr__(self, "hidden", tuple(int(h) for h in self.hidden))
        if int(self.obs_dim) < 1 or int(self.act_dim) < 1:
            raise ValueError(f"obs_dim and act_dim must be >= 1, got obs_dim={self.obs_dim}, act_dim={self.act_dim}")
        object.__setattr__(self, "obs_dim", int(self.obs_dim))
        object.__setattr__(self, "act_dim", int(self.act_dim))
        if any(h < 1 for h in self.hidden):
            raise ValueError(f"hidden widths must be >= 1, got {self.hidden}")
        if self.squash not in _SQUASHES:
            raise ValueError(f"squash must be one of {_SQUASHES}, got {self.squash!r}")
        if self.activation not in _ACTIVATIONS:
            raise ValueError(f"activation must be one of {sorted(_ACTIVATIONS)}, got {self.activation!r}")
        if not self.log_std_min < self.log_std_max:
            raise ValueError(f"need log_std_min < log_std_max, got {self.log_std_min} >= {self.log_std_max}")

    # ------------------------------------------------------------------ parameters
    def _layer_sizes(self) -> list[tuple[str, int, int]]:
        widths = (self.obs_dim,) + self.hidden
        layers = [(f"hidden_{i}", widths[i], widths[i + 1]) for i in range(len(self.hidden))]
        layers += [("mean", widths[-1], self.act_dim), ("log_std", widths[-1], self.act_dim)]
        return layers

    def init(self, key: jax.Array) -> dict:
        """Fresh params: LeCun-normal kernels, zero biases (the log-std head starts at log σ ≈ 0)."""
        layers = self._layer_sizes()
        keys = jax.random.split(key, len(layers))
        params = {}
        for k, (name, n_in, n_out) in zip(keys, layers):
            kernel = jax.random.normal(k, (n_in, n_out), jnp.float32) / math.sqrt(n_in)
            params[name] = {"kernel": kernel, "bias": jnp.zeros((n_out,), jnp.float32)}
        return params

    def init_stack(self, key: jax.Array, n: int) -> dict:
        """`n` independently initialised policies stacked on a leading axis: every leaf is `[n, ...]`."""
        if int(n) < 1:
            raise ValueError(f"init_stack needs n >= 1, got {n}")
        return jax.vmap(self.init)(jax.random.split(key, int(n)))

    def validate_params(self, params, leading: tuple = ()) -> tuple[int, ...]:
        """Check `params` matches this policy with leading batch axes `leading` (ints, or None = any size).

        Returns the leading shape found. Raises ValueError naming the first bad leaf with expected vs got shape.
        """
        expected = jax.eval_shape(self.init, jax.random.PRNGKey(0))
        return check_param_shapes(params, expected, leading, repr(self))

    # ------------------------------------------------------------------ forward pass
    def apply(self, params: dict, obs) -> tuple[jax.Array, jax.Array]:
        """obs `[..., S]` -> (mean `[..., A]`, log_std `[..., A]`), both pre-squash; log_std clipped."""
        h = check_last_dim(obs, self.obs_dim, "obs")
        act_fn = _ACTIVATIONS[self.activation]
        for i in range(len(self.hidden)):
            layer = params[f"hidden_{i}"]
            h = act_fn(h @ layer["kernel"] + layer["bias"])
        mean = h @ params["mean"]["kernel"] + params["mean"]["bias"]
        log_std = h @ params["log_std"]["kernel"] + params["log_std"]["bias"]
        return mean, jnp.clip(log_std, self.log_std_min, self.log_std_max)

    def log_prob(self, params: dict, obs, act) -> jax.Array:
        """log π(a|s) summed over action dims; obs `[..., S]`, act `[..., A]` (broadcast) -> `[...]`.

        tanh squash: a is clipped to ±(1−1e-6), u = atanh(a) and
        log π(a|s) = Σ_d [log N(u_d; μ_d, σ_d) − log(1 − a_d²)], where the Jacobian term is evaluated as
        log1p(−a) + log1p(a) (= log(1 − a²) without the cancellation of 1 − a² near |a| = 1), and
        atanh(a) = ½(log1p(a) − log1p(−a)). With the clip the log-density stays finite at a = ±1 (and its
        gradient w.r.t. a is zero outside the clip range).
        """
        act = check_last_dim(act, self.act_dim, "act")
        mean, log_std = self.apply(params, obs)
        if self.squash == "tanh":
            a = jnp.clip(act, -ACTION_CLIP, ACTION_CLIP)
            log1p_pos, log1p_neg = jnp.log1p(a), jnp.log1p(-a)
            u = 0.5 * (log1p_pos - log1p_neg)
            log_jac = log1p_pos + log1p_neg
        else:
            u, log_jac = act, 0.0
        z = (u - mean) * jnp.exp(-log_std)
        per_dim = -0.5 * z**2 - log_std - 0.5 * _LOG_2PI - log_jac
        return jnp.sum(per_dim, axis=-1)

    def sample(self, params: dict, obs, key: jax.Array) -> jax.Array:
        """One action per row of obs `[..., S]` -> `[..., A]` (in [-1, 1] when squashed)."""
        mean, log_std = self.apply(params, obs)
        u = mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape, jnp.float32)
        return jnp.tanh(u) if self.squash == "tanh" else u

    def mean_action(self, params: dict, obs) -> jax.Array:
        """Deterministic action `[..., A]`: tanh(μ(s)) if squashed, else μ(s)."""
        mean, _ = self.apply(params, obs)
        return jnp.tanh(mean) if self.squash == "tanh" else mean


jax.tree_util.register_pytree_node(GaussianPolicy, lambda p: ((), p), lambda p, _: p)

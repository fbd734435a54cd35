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

from stitch_jax.checks import check_last_dim, positive_int
from stitch_jax.policies.base import StackedParams, register_static

ACTION_CLIP = 1.0 - 1e-6
"""Squashed actions are clipped to ±ACTION_CLIP before atanh in `log_prob`."""

ACTIVATIONS: dict[str, Callable[[jax.Array], jax.Array]] = {
    "relu": jax.nn.relu,
    "tanh": jnp.tanh,
    "elu": jax.nn.elu,
    "gelu": jax.nn.gelu,
    "silu": jax.nn.silu,
    "swish": jax.nn.silu,
}
"""Hidden-layer activations by name (policies and PPO's critic)."""
_SQUASHES = ("tanh", None)
LOG_2PI = math.log(2.0 * math.pi)


def gaussian_log_density(u, mean, log_std, log_jac=0.0) -> jax.Array:
    """Σ_d [log N(u_d; μ_d, σ_d) − log_jac_d] over the last axis: u, mean, log_std `[..., A]` -> `[...]`.

    With the default `log_jac = 0` this is the diagonal Gaussian's log-density (PPO's pre-squash density).
    """
    z = (u - mean) * jnp.exp(-log_std)
    return jnp.sum(-0.5 * z**2 - log_std - 0.5 * LOG_2PI - log_jac, axis=-1)


def gaussian_entropy(log_std) -> jax.Array:
    """Entropy of the diagonal Gaussian with log σ `[..., A]` -> `[...]`."""
    return jnp.sum(log_std + 0.5 * (1.0 + LOG_2PI), axis=-1)


def squashed_gaussian_log_prob(mean, log_std, act, squash: str | None) -> jax.Array:
    """log π(a|s) of N(mean, diag exp(log_std)²), squashed by tanh when `squash == "tanh"`; all `[..., A]` -> `[...]`.

    tanh squash: a is clipped to ±(1−1e-6), u = atanh(a) and
    log π(a|s) = Σ_d [log N(u_d; μ_d, σ_d) − log(1 − a_d²)], where the Jacobian term is evaluated as
    log1p(−a) + log1p(a) (= log(1 − a²) without the cancellation of 1 − a² near |a| = 1), and
    atanh(a) = ½(log1p(a) − log1p(−a)). With the clip the log-density stays finite at a = ±1 (and its
    gradient w.r.t. a is zero outside the clip range).
    """
    if squash == "tanh":
        a = jnp.clip(act, -ACTION_CLIP, ACTION_CLIP)
        log1p_pos, log1p_neg = jnp.log1p(a), jnp.log1p(-a)
        u = 0.5 * (log1p_pos - log1p_neg)
        log_jac = log1p_pos + log1p_neg
    else:
        u, log_jac = act, 0.0
    return gaussian_log_density(u, mean, log_std, log_jac)


def squashed_gaussian_sample(mean, log_std, key: jax.Array, squash: str | None) -> jax.Array:
    """One draw `[..., A]` of N(mean, diag exp(log_std)²), passed through tanh when `squash == "tanh"`."""
    u = mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape, jnp.float32)
    return jnp.tanh(u) if squash == "tanh" else u


@register_static
@dataclasses.dataclass(frozen=True)
class GaussianPolicy(StackedParams):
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
        object.__setattr__(self, "obs_dim", positive_int(self.obs_dim, "GaussianPolicy.obs_dim"))
        object.__setattr__(self, "act_dim", positive_int(self.act_dim, "GaussianPolicy.act_dim"))
        for h in self.hidden:
            positive_int(h, f"GaussianPolicy hidden width (of {self.hidden})")
        if self.squash not in _SQUASHES:
            raise ValueError(f"squash must be one of {_SQUASHES}, got {self.squash!r}")
        if self.activation not in ACTIVATIONS:
            raise ValueError(f"activation must be one of {sorted(ACTIVATIONS)}, got {self.activation!r}")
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

    # ------------------------------------------------------------------ forward pass
    def apply(self, params: dict, obs) -> tuple[jax.Array, jax.Array]:
        """obs `[..., S]` -> (mean `[..., A]`, log_std `[..., A]`), both pre-squash; log_std clipped."""
        h = check_last_dim(obs, self.obs_dim, "obs")
        act_fn = ACTIVATIONS[self.activation]
        for i in range(len(self.hidden)):
            layer = params[f"hidden_{i}"]
            h = act_fn(h @ layer["kernel"] + layer["bias"])
        mean = h @ params["mean"]["kernel"] + params["mean"]["bias"]
        log_std = h @ params["log_std"]["kernel"] + params["log_std"]["bias"]
        return mean, jnp.clip(log_std, self.log_std_min, self.log_std_max)

    def log_prob(self, params: dict, obs, act) -> jax.Array:
        """log π(a|s) summed over action dims; obs `[..., S]`, act `[..., A]` (broadcast) -> `[...]`
        (`squashed_gaussian_log_prob` of the head's mean and log-std)."""
        act = check_last_dim(act, self.act_dim, "act")
        mean, log_std = self.apply(params, obs)
        return squashed_gaussian_log_prob(mean, log_std, act, self.squash)

    def sample(self, params: dict, obs, key: jax.Array) -> jax.Array:
        """One action per row of obs `[..., S]` -> `[..., A]` (in [-1, 1] when squashed)."""
        mean, log_std = self.apply(params, obs)
        return squashed_gaussian_sample(mean, log_std, key, self.squash)

    def mean_action(self, params: dict, obs) -> jax.Array:
        """Deterministic action `[..., A]`: tanh(μ(s)) if squashed, else μ(s)."""
        mean, _ = self.apply(params, obs)
        return jnp.tanh(mean) if self.squash == "tanh" else mean


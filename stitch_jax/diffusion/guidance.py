"""Policy guidance of the reverse diffusion process (spec §3).

At every denoising step the posterior mean m = U(μθ(x_t, t)) of x_{t-1}, mapped to raw (unnormalised) units, is
moved along the target policy's score and, optionally, against the behavior policy's score:

    gp = ∇ₐ log π(a|s),  gb = ∇ₐ log β(a|s)              (at (s, a) = rows of m; states held constant)
    normalize_grad and not clamp:  g ← g / (‖g‖₂ over action dims of that row + 1e-6)   (for gp and gb)
    use_neg_grad:
        normalize_grad and clamp:  guide = clip(gp, ±l_inf) − clip(ratio·gb, ±l_inf)
        normalize_grad, no clamp:  guide = gp − ratio·gb
        normalize_grad off:        guide = gp − gb          (ratio is ignored, as in the reference)
    no neg grad:
        guide = clip(gp, ±l_inf) if (normalize_grad and clamp) else gp
    guide ← action_scale · (½(1 + cos(π(D − t)/D)) if adaptive else 1) · guide
    actions ← actions + guide;  row 0's state ← conditioning state

repeated `k_guide` times, both scores recomputed at the updated m each time. The guide is applied in raw action
units at every step including the last (t = 0), with no variance scaling.

Fewer-step samplers (DDIM over K < D levels, `stitch_jax.diffusion.sampler`). A step from level τ_j to τ_{j−1}
replaces the Δ_j = τ_j − τ_{j−1} training steps u = τ_{j−1}+1 .. τ_j, at each of which the D-step chain moves the
actions by action_scale · f(u) · guide (f the adaptive factor, or 1). The fewer-step chain applies the guide once
per step with the weight w_j = Σ_u f(u) (`span_weights`) in place of f(t): the explicit-Euler step of the same
guidance drift over the step's span (the score held at the step's start), so the total guidance Σ_j w_j equals
the D-step chain's Σ_t f(t) for any K. The reference's guidance has no variance scaling, so the variance-scaled
rescaling of classifier guidance for DDIM (Dhariwal & Nichol 2021, Alg. 2: ε̂ − √(1−ᾱ_t) s ∇ log p) would not
reduce to it at K = D; this one does, exactly (w = f(t) when every Δ_j = 1).

The `ratio`-ignored-without-normalisation quirk is the reference's behaviour and is kept so that its numbers can
be reproduced. So is the order of operations in the clamp branch (the ratio is applied before clipping).

One deliberate difference, behind a switch: with `condition_first=True` (default) the conditioning state is
imposed on m *before* the first score evaluation, so row 0's action is guided by the policies at the true state
s_0. The reference (`condition_first=False`) evaluates the first repetition at the un-inpainted posterior mean,
whose row-0 state is not s_0.

Off by default: `reconstruction_scale = c > 0`, reconstruction guidance: the guide also moves the states through
the denoiser's Jacobian (`stitch_jax.diffusion.reconstruction`; DDPM sampler); `dynamics_scale = λ > 0`, dynamics
guidance: the states move toward a learned dynamics model's prediction from the row before
(`stitch_jax.diffusion.dynamics_guidance`; the sampler needs the model).
"""

import math
from typing import Callable

import jax.numpy as jnp
import numpy as np
from flax import struct

Score = Callable[[jnp.ndarray, jnp.ndarray], jnp.ndarray]
"""`score(obs [..., S], act [..., A]) -> ∇ₐ log π(act | obs) [..., A]`."""

@struct.dataclass
class GuidanceConfig:
    """Guidance hyperparameters. Numbers are traced (sweeps don't recompile); switches are static.

    `k_guide = 0` disables policy guidance (plain conditional sampling; the scores are never evaluated).
    `reconstruction_scale` (static, >= 0; 0 = off): see the module doc. `dynamics_scale` (static, in [0, 1]; 0 =
    off): dynamics guidance, applied with or without policy guidance (see the module doc).
    """

    action_scale: float = 0.5
    ratio: float = 0.5
    use_neg_grad: bool = struct.field(pytree_node=False, default=True)
    normalize_grad: bool = struct.field(pytree_node=False, default=True)
    clamp: bool = struct.field(pytree_node=False, default=True)
    l_inf: float = 1.0
    k_guide: int = struct.field(pytree_node=False, default=1)
    adaptive: bool = struct.field(pytree_node=False, default=False)
    condition_first: bool = struct.field(pytree_node=False, default=True)
    reconstruction_scale: float = struct.field(pytree_node=False, default=0.0)
    dynamics_scale: float = struct.field(pytree_node=False, default=0.0)

    def __post_init__(self):
        for name in ("use_neg_grad", "normalize_grad", "clamp", "adaptive", "condition_first"):
            if not isinstance(getattr(self, name), bool):
                raise TypeError(f"GuidanceConfig.{name} must be a bool, got {getattr(self, name)!r}")
        if isinstance(self.k_guide, bool) or not isinstance(self.k_guide, int) or self.k_guide < 0:
            raise ValueError(f"GuidanceConfig.k_guide must be an int >= 0, got {self.k_guide!r}")
        for name in ("action_scale", "ratio", "l_inf"):
            value = getattr(self, name)
            if isinstance(value, (int, float)) and not math.isfinite(value):
                raise ValueError(f"GuidanceConfig.{name} must be finite, got {value!r}")
        if isinstance(self.l_inf, (int, float)) and self.clamp and self.normalize_grad and self.l_inf <= 0:
            raise ValueError(f"GuidanceConfig.l_inf must be > 0 when clamping, got {self.l_inf!r}")
        r = self.reconstruction_scale
        if isinstance(r, bool) or not isinstance(r, (int, float)) or not math.isfinite(r) or r < 0:
            raise ValueError(f"GuidanceConfig.reconstruction_scale must be a finite number >= 0, got {r!r}")
        lam = self.dynamics_scale
        if isinstance(lam, bool) or not isinstance(lam, (int, float)) or not 0.0 <= lam <= 1.0:
            raise ValueError(f"GuidanceConfig.dynamics_scale must be a number in [0, 1] (0: off), got {lam!r}")

    @property
    def enabled(self) -> bool:
        return self.k_guide > 0

    @classmethod
    def d4rl(cls, **overrides) -> "GuidanceConfig":
        """Reference D4RL settings (hopper/walker/cheetah): scale 0.5, ratio 0.5, negative guidance, clamp ±1."""
        return cls(**{**dict(action_scale=0.5, ratio=0.5, l_inf=1.0, use_neg_grad=True, normalize_grad=True,
                             clamp=True, k_guide=1, adaptive=False), **overrides})

    @classmethod
    def pendulum(cls, **overrides) -> "GuidanceConfig":
        """Reference pendulum settings: scale 0.1, no negative guidance, unit-norm rows (no clamp)."""
        return cls(**{**dict(action_scale=0.1, ratio=1.0, use_neg_grad=False, normalize_grad=True, clamp=False,
                             k_guide=1, adaptive=False), **overrides})

    @classmethod
    def acrobot(cls, **overrides) -> "GuidanceConfig":
        """Reference acrobot settings: scale 0.5, negative guidance with ratio 1, unit-norm rows (no clamp)."""
        return cls(**{**dict(action_scale=0.5, ratio=1.0, use_neg_grad=True, normalize_grad=True, clamp=False,
                             k_guide=1, adaptive=False), **overrides})

    @classmethod
    def unguided(cls) -> "GuidanceConfig":
        """No guidance: the reverse process samples the behavior data distribution."""
        return cls(action_scale=0.0, ratio=0.0, k_guide=0, use_neg_grad=False)


def adaptive_factor(t, n_steps: int):
    """Cosine step-size factor ½(1 + cos(π(D − t)/D)): ≈1 at t = D−1, 0 at t = 0."""
    return 0.5 * (1.0 + jnp.cos(jnp.pi * (n_steps - t) / n_steps))


def span_weights(levels, n_steps: int, adaptive: bool) -> np.ndarray:
    """Guidance weight of each step of a sub-sampled chain (see the module doc): ascending levels `[K]`
    (τ_1 < … < τ_K = D − 1, ints) -> float32 `[K]`, w_j = Σ_{u=τ_{j−1}+1}^{τ_j} f(u), τ_0 = −1."""
    levels = np.asarray(levels)
    if levels.ndim != 1 or levels.size == 0 or levels[-1] != n_steps - 1 or levels[0] < 0 \
            or (np.diff(levels) <= 0).any():
        raise ValueError(f"span_weights: levels must ascend from >= 0 to n_steps - 1 = {n_steps - 1}, got {levels}")
    u = np.arange(n_steps, dtype=np.float64)
    f = 0.5 * (1.0 + np.cos(np.pi * (n_steps - u) / n_steps)) if adaptive else np.ones(n_steps)
    total = np.concatenate([[0.0], np.cumsum(f)])
    return (total[levels + 1] - total[np.concatenate([[0], levels[:-1] + 1])]).astype(np.float32)


def _unit_rows(g):
    return g / (jnp.linalg.norm(g, axis=-1, keepdims=True) + 1e-6)


def guide_direction(guidance: GuidanceConfig, states, actions, target_score: Score,
                    behavior_score: Score | None):
    """One guidance vector, `action_scale` included and the adaptive factor not: `[..., A]` raw action units.

    states [..., S], actions [..., A] (raw); `behavior_score` is only called when `use_neg_grad`.
    """
    g = guidance
    gp = target_score(states, actions)
    if g.normalize_grad and not g.clamp:
        gp = _unit_rows(gp)
    if g.use_neg_grad:
        if behavior_score is None:
            raise ValueError("GuidanceConfig.use_neg_grad=True needs a behavior_score")
        gb = behavior_score(states, actions)
        if g.normalize_grad and g.clamp:
            guide = jnp.clip(gp, -g.l_inf, g.l_inf) - jnp.clip(g.ratio * gb, -g.l_inf, g.l_inf)
        elif g.normalize_grad:
            guide = gp - g.ratio * _unit_rows(gb)
        else:
            guide = gp - gb
    elif g.normalize_grad and g.clamp:
        guide = jnp.clip(gp, -g.l_inf, g.l_inf)
    else:
        guide = gp
    return g.action_scale * guide


def guide_actions(guidance: GuidanceConfig, m, cond_states, obs_dim: int, target_score: Score,
                  behavior_score: Score | None, t, n_steps: int, *, weight=None):
    """Guide a posterior mean. m [n, T, S+A] raw, cond_states [n, S] raw, t the (traced) step index.

    `weight` (a fewer-step chain's `span_weights` entry, may be traced) replaces the step's factor f(t) (the
    adaptive factor, or 1). Returns m with guided actions and row 0's state set to `cond_states`. With
    `k_guide = 0` only the conditioning is imposed.
    """
    def condition(x):
        return x.at[:, 0, :obs_dim].set(cond_states)

    if guidance.condition_first:
        m = condition(m)
    if weight is not None:
        scale = weight
    else:
        scale = adaptive_factor(t, n_steps) if guidance.adaptive else 1.0
    for _ in range(guidance.k_guide):
        states, actions = m[..., :obs_dim], m[..., obs_dim:]
        guide = scale * guide_direction(guidance, states, actions, target_score, behavior_score)
        m = condition(jnp.concatenate([states, actions + guide], axis=-1))
    return condition(m)

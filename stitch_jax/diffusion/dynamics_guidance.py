"""Dynamics guidance: the states of each denoising step's guided mean are moved toward a learned dynamics model's
one-step prediction from the row before, so that the generated states follow the guided actions.

Policy guidance (`guidance.guide_actions`) moves a window's actions; its states answer to them only through later
denoiser calls, which were trained on the behavior's (state, action) pairs. On hopper the generated rollouts of
targets far from the behavior keep a behavior-like gait: imposing a target's own mean action at every denoising
step leaves the value of the three best targets at the same plateau (experiments/results/diagnosis/). With
`GuidanceConfig.dynamics_scale = λ > 0` and a dynamics model f(s, a) -> s' (raw units; `StitchOPE` uses the
mean over a `DeltaEnsemble`'s members, `stitch_jax.estimators.model_based`), every denoising step, after the
action guide, sets

    s_{t+1} ← (1 − λ) s_{t+1} + λ f(s_t, a_t)        t = 0 .. T−2, all rows at once from the mean's s_t, a_t

in raw units (row 0's state stays the conditioning state), at every level including the last (t = 0, no noise),
so λ = 1 ends each window on the model's predictions from its own pre-correction states and λ < 1 on a blend
of the denoiser's states and the model's. The correction is a relaxation step of the consistency constraint
s_{t+1} = f(s_t, a_t) (Jacobi order: one batched model call per level), the constraint a forward model imposes
on a trajectory model: Diffuser's samples need not be dynamically feasible (Janner et al. 2022, "Planning with
diffusion for flexible behavior synthesis", §3), and diffusion world models that keep the policy's actions in the
loop (Rigter et al. 2024, "World models via policy-guided trajectory diffusion") make the generated states answer
to them.
"""

from typing import Callable

import jax.numpy as jnp

Dynamics = Callable[[jnp.ndarray, jnp.ndarray], jnp.ndarray]
"""`dynamics(obs [..., S], act [..., A]) -> next obs [..., S]`, raw units."""


def follow_dynamics(m, dynamics: Dynamics, obs_dim: int, scale):
    """`m [n, T, S+A]` (raw) with states 1 .. T−1 moved by `scale` (λ) toward `dynamics` of the row before (see the
    module doc); row 0 and every action unchanged."""
    states, actions = m[..., :obs_dim], m[..., obs_dim:]
    predicted = dynamics(states[:, :-1], actions[:, :-1])
    if predicted.shape != states[:, 1:].shape:
        raise ValueError(f"dynamics(obs {states[:, :-1].shape}, act {actions[:, :-1].shape}) must return next states "
                         f"of shape {states[:, 1:].shape}, got {predicted.shape}")
    moved = states[:, 1:] + scale * (predicted - states[:, 1:])
    return jnp.concatenate([jnp.concatenate([states[:, :1], moved], axis=1), actions], axis=-1)

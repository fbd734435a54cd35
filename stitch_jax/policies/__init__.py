"""Policies: Gaussian / tanh-Gaussian MLPs, diffusion policies, scores, behavior cloning."""

from stitch_jax._lazy import lazy_namespace

__getattr__, __dir__ = lazy_namespace(__name__, {
    "Policy": "base",
    "GaussianPolicy": "gaussian",
    "score": "scores",
    "DiffusionPolicy": "diffusion_policy", "train_diffusion_policy": "diffusion_policy",
    "fit_behavior_cloning": "bc",
})

"""Policies: Gaussian / tanh-Gaussian MLPs, your own (`from_apply`), diffusion policies, scores, behavior cloning."""

from stitch_jax._lazy import lazy_namespace

__getattr__, __dir__ = lazy_namespace(__name__, {
    "Policy": "base",
    "from_apply": "adapter", "stack_params": "adapter", "load_params": "adapter", "load_stacked_params": "adapter",
    "GaussianPolicy": "gaussian",
    "score": "scores",
    "DiffusionPolicy": "diffusion_policy", "train_diffusion_policy": "diffusion_policy",
    "fit_behavior_cloning": "bc",
})

"""Trajectory diffusion: temporal U-Net, DDPM schedule, training, guided sampling and stitching."""

from stitch_jax._lazy import lazy_namespace

__getattr__, __dir__ = lazy_namespace(__name__, {
    "TemporalUNet": "unet",
    "cosine_schedule": "schedule", "Schedule": "schedule",
    "DiffusionConfig": "config",
    "q_sample": "losses", "loss": "losses", "denoise_mean": "losses",
    "train_diffusion": "train", "TrainedDiffusion": "train", "DiffusionTrainState": "train",
    "load_trained_diffusion": "train", "export_trained_diffusion": "train",
    "GuidanceConfig": "guidance",
    "sample_chunk": "sampler", "SamplerConfig": "sampler", "SamplerStep": "sampler",
    "ddpm_step": "sampler", "ddim_step": "sampler",
    "stitch": "stitching", "Rollouts": "stitching",
})

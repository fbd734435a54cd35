"""RL trainers that build policy ladders: PPO, SAC (ring replay buffer), the resumable snapshot loop they share."""

from stitch_jax._lazy import lazy_namespace

__getattr__, __dir__ = lazy_namespace(__name__, {
    "PPOConfig": "ppo", "train_ppo": "ppo",
    "SACConfig": "sac", "train_sac": "sac",
    "ReplayBuffer": "replay",
    "TrainingInterrupted": "snapshot_training",
})

"""`DiffusionConfig`: every setting of the trajectory diffusion model and its training, validated on creation.

Defaults are the reference hopper model (spec §2, §12): T = 8, D = 256, epsilon prediction, dim 32 with
dim_mults (1, 2, 4, 8), Adam 3e-4 on the reference's half-cosine schedule, batch 128, 500k steps, EMA 0.995.
"""

import dataclasses

from stitch_jax.checks import check_float, check_int
from stitch_jax.data.windows import WINDOW_RULES
from stitch_jax.dict_config import DictConfig
from stitch_jax.diffusion.unet import CONV_IMPLS, validate_unet_args

LR_SCHEDULES = ("constant", "cosine", "half_cosine")

# Fields that change how training is executed but not what it computes: a run may be resumed with other values.
EXECUTION_FIELDS = ("block_steps", "checkpoint_every", "scan_unroll", "conv")


@dataclasses.dataclass(frozen=True)
class DiffusionConfig(DictConfig):
    """Diffusion model + training settings (hashable, so it can be a static jit argument).

    horizon: window length T; n_diffusion_steps: D; predict_epsilon: epsilon (True) or x0 (False) target;
    action_weight: loss weight of row 0's actions; loss_discount: per-row loss weight discount^h (normalised to
    mean 1); dim, dim_mults, kernel_size, attention: U-Net shape; learning_rate and lr_schedule:
    "constant", "cosine" (to 0 at `steps`) or "half_cosine" (to lr/2 at `steps`: the reference's
    CosineAnnealingLR with T_max = 2 x training length), after `warmup_steps` of linear warm-up;
    batch_size, steps, ema_decay (0 = no EMA), seed; window_stride: stride between training windows;
    windows: which windows are drawn, "episode" (every window inside one episode, the default) or "reference" (the
    original trainer's rule: windows holding a terminal or timeout flag are dropped; `stitch_jax.data.windows`).
    Execution only: block_steps (steps per jitted scan between progress updates), checkpoint_every (steps; 0 =
    only at the end), scan_unroll (lax.scan unroll), conv ("einsum" or "lax" convolutions).
    """
    horizon: int = 8
    n_diffusion_steps: int = 256
    predict_epsilon: bool = True
    action_weight: float = 1.0
    loss_discount: float = 1.0
    dim: int = 32
    dim_mults: tuple = (1, 2, 4, 8)
    kernel_size: int = 5
    attention: bool = False
    learning_rate: float = 3e-4
    lr_schedule: str = "half_cosine"
    warmup_steps: int = 0
    batch_size: int = 128
    steps: int = 500_000
    ema_decay: float = 0.995
    seed: int = 0
    window_stride: int = 1
    windows: str = "episode"
    block_steps: int = 1000
    checkpoint_every: int = 10_000
    scan_unroll: int = 1
    conv: str = "einsum"

    def __post_init__(self):
        if isinstance(self.dim_mults, list):
            object.__setattr__(self, "dim_mults", tuple(self.dim_mults))
        for name in ("horizon", "n_diffusion_steps", "dim", "kernel_size", "batch_size", "window_stride",
                     "block_steps", "scan_unroll"):
            check_int(getattr(self, name), f"DiffusionConfig.{name}", minimum=1)
        for name in ("warmup_steps", "steps", "seed", "checkpoint_every"):
            check_int(getattr(self, name), f"DiffusionConfig.{name}", minimum=0)
        for name in ("predict_epsilon", "attention"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"DiffusionConfig.{name} must be a bool, got {getattr(self, name)!r}")
        for name in ("loss_discount", "learning_rate"):
            check_float(getattr(self, name), f"DiffusionConfig.{name}", positive=True)
        check_float(self.action_weight, "DiffusionConfig.action_weight")
        if self.action_weight < 0:
            raise ValueError(f"DiffusionConfig.action_weight must be >= 0, got {self.action_weight!r}")
        check_float(self.ema_decay, "DiffusionConfig.ema_decay")
        if not 0.0 <= self.ema_decay < 1.0:
            raise ValueError(f"DiffusionConfig.ema_decay must be in [0, 1), got {self.ema_decay!r}")
        if self.lr_schedule not in LR_SCHEDULES:
            raise ValueError(f"DiffusionConfig.lr_schedule must be one of {LR_SCHEDULES}, got {self.lr_schedule!r}")
        if self.windows not in WINDOW_RULES:
            raise ValueError(f"DiffusionConfig.windows must be one of {WINDOW_RULES}, got {self.windows!r}")
        if self.conv not in CONV_IMPLS:
            raise ValueError(f"DiffusionConfig.conv must be one of {CONV_IMPLS}, got {self.conv!r}")
        if self.horizon < 2:
            raise ValueError(f"DiffusionConfig.horizon must be >= 2 (row 0 is the conditioning), got {self.horizon}")
        try:
            validate_unet_args(self.horizon, 1, self.dim, self.dim_mults, self.kernel_size, self.conv)
        except ValueError as err:
            raise ValueError(f"DiffusionConfig: {err}") from None

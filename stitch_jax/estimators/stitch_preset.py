"""Named settings of `StitchOPE.fit` (`preset=`): "original" reproduces the numerics of the original STITCH-OPE code.

A preset is plain data, `StitchPreset`: the `StitchOPE.fit` keywords it sets and the fields it sets in the
GuidanceConfig, SamplerConfig and DiffusionConfig. `PRESETS["original"].to_dict()` lists them. Each one is a
switch of its own with today's behaviour as its default, so any of them can also be set alone.

The "original" preset, entry by entry (paths in the repository `STITCH-OPE/stitch-ope`):

- keywords
  - `score_mode="reference"`, `behavior_score_mode="reference"`: the guide's target and behavior terms are the
    gradients of log N(a; tanh μ(s), I), i.e. tanh μ(s) − a (`opelab/core/baselines/diffusion/diffusion.py`
    `gradlog`, which calls `log_prob_extended` of `opelab/core/policy.py` because the D4RL configs run with
    `tanh_action: false`, `opelab/core/baselines/diffuser.py`).
  - `termination="reference"`: its termination tests of generated states (`opelab/examples/d4rl/main_full.py`
    `get_environment_specific_functions`; hopper adds all |s[2:]| < 100; `stitch_jax.envs.mjx_tasks`).
  - `returns="reference"`: a rollout ending at `end` sums γᵗ r̂ for t ≤ end − 2
    (`opelab/core/baselines/diffuser.py` `Diffuser.evaluate`).
  - `reward="reference"`: one 64-64 MLP on raw inputs, 1000 Adam steps at lr 1e-3 on batches of 32, fitted on a
    resample of half the rows (`opelab/core/data.py` `train_reward_estimator`, `opelab/core/reward.py`;
    `stitch_jax.reward.RewardModel.fit_reference`).
- guidance: `condition_first=False`, the first repetition's scores at the posterior mean before the conditioning
  state is re-imposed (`diffusion.py` `default_sample_fn`).
- sampler: `clip_denoised=False`, no x̂₀ clip (`GaussianDiffusion(clip_denoised=False)` in `diffuser.py`);
  `clip_actions=False`, guided actions are not clipped to the action box (`default_sample_fn` adds the guide to
  the posterior mean and nothing bounds it); `matmul_precision="highest"`, float32 products throughout the chunk
  (PyTorch's default for its linear layers).
- diffusion: `windows="reference"`, training windows that hold a terminal or timeout flag are dropped
  (`opelab/examples/d4rl/diffusion_trainer.py` `extract_valid_trajectories_v2`).

Conflicts. A keyword given to `StitchOPE.fit` with another value than the preset's is a ValueError naming it
(`reward=None` counts as not given). In a given GuidanceConfig / SamplerConfig / DiffusionConfig, a field that
holds its class default counts as not given and takes the preset's value; one set to anything else that differs
from the preset is a ValueError. (The eval-config runner checks the fields its JSON names instead, so there an
explicit default that contradicts the preset is an error too.) A trained denoiser whose config differs from the
preset's diffusion fields is a ValueError: it was trained on other windows.

Not covered (settings of an eval config, not switches): the denoiser's training length and architecture, the
guidance numbers, the number of samples.
"""

import dataclasses
from typing import Mapping

SECTIONS = ("keywords", "guidance", "sampler", "diffusion")


@dataclasses.dataclass(frozen=True)
class StitchPreset:
    """A named setting: `keywords` (StitchOPE.fit keywords), and the fields it sets in the `guidance`, `sampler` and
    `diffusion` configs. See the module doc for how it is applied."""

    name: str
    keywords: Mapping = dataclasses.field(default_factory=dict)
    guidance: Mapping = dataclasses.field(default_factory=dict)
    sampler: Mapping = dataclasses.field(default_factory=dict)
    diffusion: Mapping = dataclasses.field(default_factory=dict)

    def to_dict(self) -> dict:
        """`{"name": ..., section: {field: value}}`, JSON-ready copies."""
        return {"name": self.name, **{section: dict(getattr(self, section)) for section in SECTIONS}}

    def check(self, section: str, given: Mapping, where: str = "") -> None:
        """ValueError naming the first entry of `given` (explicitly given values of `section`) that the preset sets
        to another value. `where` prefixes the names in the message (e.g. "fit.stitch.sampler.")."""
        for name, value in getattr(self, section).items():
            if name in given and given[name] != value:
                raise ValueError(f"preset {self.name!r} sets {where}{name}={value!r}, but {name}={given[name]!r} was "
                                 f"given: leave {name} out or drop the preset")

    def merge_keywords(self, kwargs: Mapping) -> dict:
        """`kwargs` (StitchOPE.fit keywords) with the preset's keywords set; an explicit conflicting one (not None)
        is a ValueError."""
        self.check("keywords", {k: v for k, v in kwargs.items() if v is not None})
        return {**kwargs, **self.keywords}

    def apply(self, section: str, config):
        """`config` (a GuidanceConfig, SamplerConfig or DiffusionConfig for `section`) with the preset's fields set.
        Its fields that differ from their class default count as given: a conflicting one is a ValueError."""
        defaults = {f.name: f.default for f in dataclasses.fields(config)}
        given = {name: getattr(config, name) for name in getattr(self, section)
                 if getattr(config, name) != defaults[name]}
        self.check(section, given, f"{type(config).__name__}.")
        return config.replace(**getattr(self, section))

    def check_denoiser(self, diffusion) -> None:
        """ValueError unless the trained denoiser's config has the preset's diffusion fields (a field its config
        lacks counts as the DiffusionConfig default)."""
        from stitch_jax.diffusion.config import DiffusionConfig

        defaults = DiffusionConfig()
        for name, value in self.diffusion.items():
            trained = getattr(diffusion.config, name, getattr(defaults, name))
            if trained != value:
                raise ValueError(f"preset {self.name!r} needs a denoiser trained with {name}={value!r}; the one given "
                                 f"was trained with {name}={trained!r}. Train it under the preset (a DiffusionConfig "
                                 f"or the eval config's diffusion path with fit.stitch.preset) or drop the preset")


ORIGINAL = StitchPreset(
    name="original",
    keywords={"score_mode": "reference", "behavior_score_mode": "reference", "termination": "reference",
              "returns": "reference", "reward": "reference"},
    guidance={"condition_first": False},
    sampler={"clip_denoised": False, "clip_actions": False, "matmul_precision": "highest"},
    diffusion={"windows": "reference"},
)
"""The original STITCH-OPE code's numerics (see the module doc for the source of each entry)."""

PRESETS = {ORIGINAL.name: ORIGINAL}


def get_preset(preset) -> StitchPreset:
    """`preset` as a StitchPreset: one already, or the name of one in `PRESETS` (ValueError naming the known ones)."""
    if isinstance(preset, StitchPreset):
        return preset
    if not isinstance(preset, str) or preset not in PRESETS:
        raise ValueError(f"unknown StitchOPE preset {preset!r}; known: {', '.join(PRESETS)}")
    return PRESETS[preset]

"""`SuiteRecipe`: everything that determines a benchmark suite, its per-task defaults, and its random streams."""

from __future__ import annotations

import dataclasses

import jax

from stitch_jax.paths import SUITES
from stitch_jax.training.ppo import PPOConfig
from stitch_jax.training.sac import SACConfig

RECIPE_VERSION = 1
DEFAULT_ROOT = SUITES
"""Where suites are built and loaded by default: the committed suites shipped in the package."""
STREAMS = {"ppo": 0, "screen": 1, "oracle": 2, "dataset": 3}
"""Each random stream's key is `fold_in(PRNGKey(seed), stream)`; "ppo" is the trainer's stream (PPO or SAC)."""


def stream_key(seed: int, stream: str):
    """The PRNG key of one named random stream of a suite seed (ppo, screen, oracle, dataset)."""
    return jax.random.fold_in(jax.random.PRNGKey(int(seed)), STREAMS[stream])


@dataclasses.dataclass(frozen=True)
class SuiteRecipe:
    """Everything that determines a suite. `eval_horizon=None` uses the task's horizon (768 MJX, 200 pendulum).

    The policies come from one trainer: PPO (`ppo`) or SAC (`sac`); exactly one of the two configs is set (neither:
    PPO with the default `PPOConfig`). `snapshot_every` counts the trainer's updates (PPO: rollout + epochs; SAC:
    one batched env step + its gradient steps). `screen_rollouts` rollouts rank every snapshot; `oracle_rollouts`
    rollouts evaluate the candidates (`candidates_per_target` per ladder level plus `behavior_candidates` nearest to
    the behavior level, see `screen_candidates`), from which ladder and behavior are chosen. `max_ppo_seconds`
    stops the trainer (PPO or SAC) after the first snapshot chunk past that wall time (recipe.json records the
    updates done: rebuild exactly with `max_ppo_updates` set to that count and `max_ppo_seconds=None`);
    `max_ppo_updates` stops after that many updates. Both None: all of the trainer's `total_steps`.
    """

    task: str
    seed: int = 0
    ppo: PPOConfig | None = None
    snapshot_every: int = 4
    n_targets: int = 10
    behavior_fraction: float = 1.0 / 3.0
    screen_rollouts: int = 64
    candidates_per_target: int = 3
    behavior_candidates: int = 0
    oracle_rollouts: int = 200
    dataset_transitions: int = 100_000
    eval_horizon: int | None = None
    max_ppo_seconds: float | None = None
    max_ppo_updates: int | None = None
    version: int = RECIPE_VERSION
    sac: SACConfig | None = None

    def __post_init__(self):
        if self.ppo is not None and self.sac is not None:
            raise ValueError("SuiteRecipe takes one trainer: set either ppo or sac, not both")
        if self.ppo is None and self.sac is None:
            object.__setattr__(self, "ppo", PPOConfig())
        for name in ("snapshot_every", "screen_rollouts", "candidates_per_target", "oracle_rollouts",
                     "dataset_transitions"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"SuiteRecipe.{name} must be >= 1, got {getattr(self, name)}")
        if self.behavior_candidates < 0:
            raise ValueError(f"SuiteRecipe.behavior_candidates must be >= 0, got {self.behavior_candidates}")
        if self.n_targets < 2:
            raise ValueError(f"SuiteRecipe.n_targets must be >= 2, got {self.n_targets}")
        if self.eval_horizon is not None and self.eval_horizon < 1:
            raise ValueError(f"SuiteRecipe.eval_horizon must be >= 1 or None, got {self.eval_horizon}")
        n_updates = self.training.num_updates
        if self.max_ppo_updates is not None and not 1 <= self.max_ppo_updates <= n_updates:
            raise ValueError(f"SuiteRecipe.max_ppo_updates must be in [1, {n_updates}], got {self.max_ppo_updates}")
        n_snap = (self.max_ppo_updates or n_updates) // self.snapshot_every + 1
        if n_snap <= self.n_targets:
            raise ValueError(f"{n_updates} {self.trainer.upper()} updates with snapshot_every={self.snapshot_every} "
                             f"give {n_snap} snapshots, fewer than n_targets + 1 = {self.n_targets + 1} "
                             "(ladder and behavior)")

    @property
    def trainer(self) -> str:
        """'ppo' or 'sac': which trainer makes the snapshots."""
        return "ppo" if self.ppo is not None else "sac"

    @property
    def training(self) -> PPOConfig | SACConfig:
        """The trainer's config (`ppo` or `sac`)."""
        return self.ppo if self.ppo is not None else self.sac

    def to_dict(self) -> dict:
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        d["ppo"] = None if self.ppo is None else self.ppo.to_dict()
        d["sac"] = None if self.sac is None else self.sac.to_dict()
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "SuiteRecipe":
        """Inverse of `to_dict`; fields added since a recipe was written take their defaults (a recipe without
        `sac` is a PPO recipe)."""
        d = dict(d)
        if d.get("version") != RECIPE_VERSION:
            raise ValueError(f"suite recipe version {d.get('version')!r} is not the supported {RECIPE_VERSION}; "
                             "rebuild the suite")
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"unknown SuiteRecipe fields {unknown}")
        for name, config in (("ppo", PPOConfig), ("sac", SACConfig)):
            if d.get(name) is not None:
                d[name] = config.from_dict(d[name])
        return cls(**d)


# Measured on one H100 (experiments/results/gpu/ppo_sweep_hopper.json): γ = 0.997 with 8 epochs of 32 minibatches
# reaches a 3,400 training return on hopper in 8.8 M steps (~100 s); γ = 0.97 (the previous recipe) plateaus at ~540.
_LOCOMOTION_PPO = PPOConfig(total_steps=244 * 2048 * 20, num_envs=2048, unroll_length=20, num_epochs=8,
                            num_minibatches=32, hidden=(256, 256), value_hidden=(256, 256), activation="tanh",
                            learning_rate=3e-4, gamma=0.997, gae_lambda=0.95, ent_coef=1e-2, reward_scale=0.05,
                            normalize_observations=True)
_MJX_PPO = {
    "hopper": _LOCOMOTION_PPO,
    "walker2d": dataclasses.replace(_LOCOMOTION_PPO, total_steps=366 * 2048 * 20),
}
# Standard SAC (256 × 256 ReLU MLPs, batch 256, Adam 3e-4, τ = 0.005, γ = 0.99, UTD 1) with few envs: brax
# halfcheetah on MJX steps fastest per env step at small batches on a CPU. Measured on the 2-core CPU (~190 env
# steps/s): the training return passes 4,000 at 88 k env steps (~8 min); 150 k steps leave a 1.7× margin.
_MJX_SAC = {
    "halfcheetah": SACConfig(total_steps=150_000, num_envs=8, gradient_steps=8, hidden=(256, 256),
                             critic_hidden=(256, 256), activation="relu", batch_size=256, replay_size=150_000,
                             warmup_steps=5_000),
}
_MJX_SNAPSHOT_EVERY = {"hopper": 2, "walker2d": 4, "halfcheetah": 500}


def default_recipe(task: str, seed: int = 0) -> SuiteRecipe:
    """The committed recipe for `task`.

    pendulum: ≈1M PPO steps (64 envs × 64 steps × 240 updates, ≈1 min on a 2-core CPU), 121 snapshots screened
    with 64 rollouts, 3 candidates per level, oracle with 500 rollouts (cheap on CPU), dataset 100k transitions
    (500 episodes of 200 steps).
    acrobot: ≈2M PPO steps (64 envs × 64 steps × 480 updates, learning rate 1e-4, ≈75 s on a 2-core CPU) with a
    snapshot after every update — the swing-up is learnt within the first ~40 updates, so the lower half of the
    ladder needs that density (every 2nd update at 3e-4 left the 1/3 level with no candidate near it) — 481
    snapshots screened with 64 rollouts, 3 candidates per level plus 4 near the behavior level, oracle with 500
    rollouts, dataset 100k transitions.
    MJX tasks: PPO from `_MJX_PPO` (hopper 10 M steps, walker2d 15 M; 93–123 snapshots), SAC from `_MJX_SAC`
    (halfcheetah 150 k steps, 8 envs, a snapshot every 4,000 env steps: 39 snapshots), each snapshot screened with
    32 rollouts, 2 candidates per level plus 4 near the behavior level (≤ 26 policies × 200 rollouts × 768 steps
    for the oracle), dataset 1M transitions (like D4RL medium).
    """
    if task == "pendulum":
        ppo = PPOConfig(total_steps=240 * 64 * 64, num_envs=64, unroll_length=64, num_epochs=10, num_minibatches=8,
                        hidden=(64, 64), value_hidden=(64, 64), activation="tanh", learning_rate=3e-4, gamma=0.99,
                        gae_lambda=0.95, reward_scale=0.1)
        return SuiteRecipe(task, seed, ppo, snapshot_every=2, screen_rollouts=64, candidates_per_target=3,
                           oracle_rollouts=500, dataset_transitions=100_000)
    if task == "acrobot":
        ppo = PPOConfig(total_steps=480 * 64 * 64, num_envs=64, unroll_length=64, num_epochs=10, num_minibatches=8,
                        hidden=(64, 64), value_hidden=(64, 64), activation="tanh", learning_rate=1e-4, gamma=0.99,
                        gae_lambda=0.95, reward_scale=0.1)
        return SuiteRecipe(task, seed, ppo, snapshot_every=1, screen_rollouts=64, candidates_per_target=3,
                           behavior_candidates=4, oracle_rollouts=500, dataset_transitions=100_000)
    if task not in _MJX_SNAPSHOT_EVERY:
        from stitch_jax.envs.registry import TASKS

        raise ValueError(f"unknown task {task!r}; known tasks: {', '.join(TASKS)}")
    return SuiteRecipe(task, seed, _MJX_PPO.get(task), snapshot_every=_MJX_SNAPSHOT_EVERY[task], screen_rollouts=32,
                       candidates_per_target=2, behavior_candidates=4, oracle_rollouts=200,
                       dataset_transitions=1_000_000, sac=_MJX_SAC.get(task))

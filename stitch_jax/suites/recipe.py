"""`SuiteRecipe`: everything that determines a benchmark suite, its per-task defaults, and its random streams."""

from __future__ import annotations

import dataclasses

import jax

from stitch_jax.policies.ppo import PPOConfig

RECIPE_VERSION = 1
DEFAULT_ROOT = "experiments/suite"
STREAMS = {"ppo": 0, "screen": 1, "oracle": 2, "dataset": 3}
"""Each random stream's key is `fold_in(PRNGKey(seed), stream)`."""


def stream_key(seed: int, stream: str):
    """The PRNG key of one named random stream of a suite seed (ppo, screen, oracle, dataset)."""
    return jax.random.fold_in(jax.random.PRNGKey(int(seed)), STREAMS[stream])


@dataclasses.dataclass(frozen=True)
class SuiteRecipe:
    """Everything that determines a suite. `eval_horizon=None` uses the task's horizon (768 MJX, 200 pendulum).

    `screen_rollouts` rollouts rank every snapshot; `oracle_rollouts` rollouts evaluate the candidates
    (`candidates_per_target` per ladder level plus `behavior_candidates` nearest to the behavior level, see
    `screen_candidates`), from which ladder and behavior are chosen. `max_ppo_seconds` stops PPO after the first
    snapshot chunk past that wall time (recipe.json records the updates done: rebuild exactly with
    `max_ppo_updates` set to that count and `max_ppo_seconds=None`); `max_ppo_updates` stops after that many
    updates. Both None: all of `ppo.total_steps`.
    """

    task: str
    seed: int = 0
    ppo: PPOConfig = PPOConfig()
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

    def __post_init__(self):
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
        if self.max_ppo_updates is not None and not 1 <= self.max_ppo_updates <= self.ppo.num_updates:
            raise ValueError(f"SuiteRecipe.max_ppo_updates must be in [1, {self.ppo.num_updates}], "
                             f"got {self.max_ppo_updates}")
        n_snap = (self.max_ppo_updates or self.ppo.num_updates) // self.snapshot_every + 1
        if n_snap <= self.n_targets:
            raise ValueError(f"{self.ppo.num_updates} PPO updates with snapshot_every={self.snapshot_every} give "
                             f"{n_snap} snapshots, fewer than n_targets + 1 = {self.n_targets + 1} "
                             "(ladder and behavior)")

    def to_dict(self) -> dict:
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        d["ppo"] = self.ppo.to_dict()
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "SuiteRecipe":
        """Inverse of `to_dict`; fields added since a recipe was written take their defaults."""
        d = dict(d)
        if d.get("version") != RECIPE_VERSION:
            raise ValueError(f"suite recipe version {d.get('version')!r} is not the supported {RECIPE_VERSION}; "
                             "rebuild the suite")
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"unknown SuiteRecipe fields {unknown}")
        d["ppo"] = PPOConfig.from_dict(d["ppo"])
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
    # brax's halfcheetah PPO settings (γ = 0.95, 8 epochs × 32 minibatches), 8192 envs for throughput.
    "halfcheetah": PPOConfig(total_steps=305 * 8192 * 20, num_envs=8192, unroll_length=20, num_epochs=8,
                             num_minibatches=32, hidden=(256, 256), value_hidden=(256, 256), activation="tanh",
                             learning_rate=3e-4, gamma=0.95, gae_lambda=0.95, ent_coef=1e-3, reward_scale=0.1,
                             normalize_observations=True),
}
_MJX_SNAPSHOT_EVERY = {"hopper": 2, "walker2d": 4, "halfcheetah": 3}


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
    MJX tasks: PPO from `_MJX_PPO` (hopper 10 M steps, walker2d 15 M, halfcheetah 50 M, not yet run), 93–123 snapshots each
    screened with 32 rollouts, 2 candidates per level plus 4 near the behavior level (≤ 26 policies × 200 rollouts
    × 768 steps for the oracle), dataset 1M transitions (like D4RL medium).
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
    if task not in _MJX_PPO:
        from stitch_jax.envs.registry import TASKS

        raise ValueError(f"unknown task {task!r}; known tasks: {', '.join(TASKS)}")
    return SuiteRecipe(task, seed, _MJX_PPO[task], snapshot_every=_MJX_SNAPSHOT_EVERY[task], screen_rollouts=32,
                       candidates_per_target=2, behavior_candidates=4, oracle_rollouts=200,
                       dataset_transitions=1_000_000)

"""Benchmark suites: a PPO policy ladder, a "medium" behavior policy, a shared oracle, and the dataset recipe.

`build_suite(recipe, out_root)`
1. trains PPO on the task, keeping snapshots along training (snapshot 0 = the initial, near-random policy);
2. screens every snapshot with `screen_rollouts` rollouts;
3. takes as candidates the `candidates_per_target` snapshots whose screened values are nearest to each of the
   `n_targets` evenly spaced levels between the worst and best screened value (`screen_candidates`), and evaluates
   them with the oracle (`oracle_rollouts` rollouts each at the evaluation horizon, discount γ) — screening values
   are too noisy (and the best of many is biased upwards) to pick the ladder from directly;
4. picks the ladder from the candidates' oracle values (`select_ladder`: distinct, evenly spread, worst to best)
   and the behavior policy among the other candidates (`select_behavior`: nearest to one third of the range);
5. generates the behavior dataset to record its normaliser statistics, and writes `out_root/<task>/`:

    policies/        orbax checkpoint of the target params, stacked [n_targets, ...], ordered by oracle value
    behavior/        orbax checkpoint of the behavior params
    oracle.json      per-target and behavior mean discounted return, standard error, n, horizon, gamma
    normalizer.json  mean/std over concat(obs, act) of the behavior dataset (D = S + A) and dataset summary
    recipe.json      recipe version, seeds, sizes, PPO config, snapshot indices, PPO training log, timings
    README.md        the ladder's table of true values

Datasets are not stored: `Suite.dataset()` regenerates them from the recipe's seed (`make_dataset`).
"About 1/3 of the best return" is defined on the min–max scale of the candidates' true values,
v_min + (v_max − v_min)/3 (v_min, v_max = worst and best target), because returns can be negative (pendulum),
where "a third of the best" means nothing.

Run `python -m stitch_jax suite --task pendulum` or `python -m stitch_jax.envs.suite --task pendulum`.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import pathlib
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from stitch_jax.policies.ppo import PPOConfig

RECIPE_VERSION = 1
ARTIFACTS = ("policies", "behavior", "oracle.json", "normalizer.json", "recipe.json")
DEFAULT_ROOT = "experiments/suite"
_STREAMS = {"ppo": 0, "screen": 1, "oracle": 2, "dataset": 3}
"""Each random stream's key is `fold_in(PRNGKey(seed), stream)`."""


def stream_key(seed: int, stream: str):
    """The PRNG key of one named random stream of a suite seed (ppo, screen, oracle, dataset)."""
    return jax.random.fold_in(jax.random.PRNGKey(int(seed)), _STREAMS[stream])


# ---------------------------------------------------------------------------------------------- selection
def _check_values(values, n: int) -> np.ndarray:
    values = np.asarray(values, np.float64)
    if values.ndim != 1:
        raise ValueError(f"values must be 1-D [K], got shape {values.shape}")
    if not np.isfinite(values).all():
        raise ValueError(f"values must be finite; first bad index {int(np.argmax(~np.isfinite(values)))}")
    if n < 2 or values.size < n:
        raise ValueError(f"need 2 <= n <= len(values), got n={n}, len(values)={values.size}")
    if np.ptp(values) == 0:
        raise ValueError("all values are equal: no ladder spans a range")
    return values


def select_ladder(values, n: int = 10) -> np.ndarray:
    """Indices of `n` distinct entries of `values [K]` with values as evenly spread as possible, ascending.

    The first and last are the minimum and the maximum; in between, entries are matched in order to the evenly
    spaced targets t_k = min + k (max − min)/(n − 1), choosing the increasing sequence that minimises
    Σ (v − t_k)² (exact dynamic programme over the sorted values, O(n K²)). Returns int `[n]`, values
    non-decreasing.
    """
    values = _check_values(values, int(n))
    order = np.argsort(values, kind="stable")
    v = values[order]
    m = v.size
    targets = np.linspace(v[0], v[-1], n)
    cost = np.full((n, m), np.inf)
    back = np.zeros((n, m), np.int64)
    cost[0, 0] = (v[0] - targets[0]) ** 2
    for k in range(1, n):
        best_prev = np.minimum.accumulate(cost[k - 1])  # best_prev[j] = min over i <= j
        arg_prev = np.zeros(m, np.int64)
        for j in range(1, m):
            arg_prev[j] = j if cost[k - 1, j] < best_prev[j - 1] else arg_prev[j - 1]
        cost[k, 1:] = best_prev[:-1] + (v[1:] - targets[k]) ** 2
        back[k, 1:] = arg_prev[:-1]
    picks = [m - 1]
    for k in range(n - 1, 0, -1):
        picks.append(back[k, picks[-1]])
    return order[np.array(picks[::-1])]


def select_behavior(values, fraction: float = 1.0 / 3.0, exclude=()) -> int:
    """Index of the entry of `values [K]` closest to min + fraction (max − min) ("medium": fraction 1/3), skipping
    the indices in `exclude` (the ladder, so the behavior policy is not also a target); min/max over all K."""
    values = _check_values(values, 2)
    if not 0.0 <= fraction <= 1.0:
        raise ValueError(f"fraction must be in [0, 1], got {fraction}")
    distance = np.abs(values - (values.min() + fraction * np.ptp(values)))
    distance[np.asarray(exclude, np.int64)] = np.inf
    if np.isinf(distance).all():
        raise ValueError(f"every one of the {values.size} entries is excluded")
    return int(np.argmin(distance))


def screen_candidates(values, n: int = 10, per_target: int = 3) -> np.ndarray:
    """Sorted distinct indices: for each of `n` evenly spaced levels between min and max of `values [K]`, the
    `per_target` entries nearest to it (argmin and argmax always included). `per_target` grows until there are at
    least n + 1 candidates (a ladder of n plus a behavior policy), or all K."""
    values = _check_values(values, int(n))
    if int(per_target) < 1:
        raise ValueError(f"per_target must be >= 1, got {per_target}")
    levels = np.linspace(values.min(), values.max(), int(n))
    nearest = np.argsort(np.abs(values[None, :] - levels[:, None]), axis=1, kind="stable")  # [n, K]
    for c in range(int(per_target), values.size + 1):
        picked = np.union1d(nearest[:, :c].ravel(), [np.argmin(values), np.argmax(values)])
        if picked.size > n or picked.size == values.size:
            return picked.astype(np.int64)
    return np.arange(values.size)


# ---------------------------------------------------------------------------------------------- recipe
@dataclasses.dataclass(frozen=True)
class SuiteRecipe:
    """Everything that determines a suite. `eval_horizon=None` uses the task's horizon (768 MJX, 200 pendulum).

    `screen_rollouts` rollouts rank every snapshot; `oracle_rollouts` rollouts evaluate the candidates
    (`candidates_per_target` per ladder level, see `screen_candidates`), from which ladder and behavior are chosen.
    `max_ppo_seconds` stops PPO after the first snapshot chunk past that wall time (recipe.json records the
    updates done: rebuild exactly with `max_ppo_updates` set to that count and `max_ppo_seconds=None`);
    `max_ppo_updates` stops after that many updates. Both None: all of `ppo.total_steps`.
    """

    task: str
    seed: int = 0
    ppo: PPOConfig = PPOConfig()
    snapshot_every: int = 4
    n_targets: int = 10
    behavior_fraction: float = 1.0 / 3.0
    screen_rollouts: int = 64
    candidates_per_target: int = 3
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
        d = dict(d)
        if d.get("version") != RECIPE_VERSION:
            raise ValueError(f"suite recipe version {d.get('version')!r} is not the supported {RECIPE_VERSION}; "
                             "rebuild the suite")
        d["ppo"] = PPOConfig.from_dict(d["ppo"])
        return cls(**d)


_MJX_PPO = PPOConfig(total_steps=912 * 2048 * 16, num_envs=2048, unroll_length=16, num_epochs=4, num_minibatches=8,
                     hidden=(256, 256), value_hidden=(256, 256), activation="tanh", learning_rate=3e-4, gamma=0.97,
                     gae_lambda=0.95, ent_coef=1e-3, reward_scale=0.1, normalize_observations=True)


def default_recipe(task: str, seed: int = 0) -> SuiteRecipe:
    """The committed recipe for `task`.

    pendulum: ≈1M PPO steps (64 envs × 64 steps × 240 updates, ≈1 min on a 2-core CPU), 121 snapshots screened
    with 64 rollouts, 3 candidates per level, oracle with 500 rollouts (cheap on CPU), dataset 100k transitions
    (500 episodes of 200 steps).
    MJX tasks: ≈29.9M PPO steps (2048 envs × 16 steps × 912 updates), 39 snapshots screened with 32 rollouts,
    2 candidates per level (≤ 20 policies × 200 rollouts × 768 steps for the oracle), PPO capped at 270 s
    (compile included), dataset 1M transitions (like D4RL medium).
    """
    if task == "pendulum":
        ppo = PPOConfig(total_steps=240 * 64 * 64, num_envs=64, unroll_length=64, num_epochs=10, num_minibatches=8,
                        hidden=(64, 64), value_hidden=(64, 64), activation="tanh", learning_rate=3e-4, gamma=0.99,
                        gae_lambda=0.95, reward_scale=0.1)
        return SuiteRecipe(task, seed, ppo, snapshot_every=2, screen_rollouts=64, candidates_per_target=3,
                           oracle_rollouts=500, dataset_transitions=100_000)
    from stitch_jax.envs.registry import MJX_TASKS, TASKS

    if task not in MJX_TASKS:
        raise ValueError(f"unknown task {task!r}; known tasks: {', '.join(TASKS)}")
    return SuiteRecipe(task, seed, _MJX_PPO, snapshot_every=24, screen_rollouts=32, candidates_per_target=2,
                       oracle_rollouts=200, dataset_transitions=1_000_000, max_ppo_seconds=270.0)


# ---------------------------------------------------------------------------------------------- build
def _mean_se(returns) -> tuple[np.ndarray, np.ndarray]:
    r = np.asarray(returns, np.float64)
    if not np.isfinite(r).all():
        raise ValueError("oracle rollouts produced non-finite returns")
    return r.mean(1), r.std(1, ddof=1) / math.sqrt(r.shape[1])


def _take(tree, idx):
    return jax.tree.map(lambda a: a[np.asarray(idx)], tree)


def _json_float(x):
    x = float(x)
    return x if math.isfinite(x) else None


def _readme(task: str, recipe: SuiteRecipe, oracle: dict, ladder: dict, timings: dict) -> str:
    rows = [f"# Suite `{task}`", "",
            f"Recipe version {recipe.version}, seed {recipe.seed}. PPO: {ladder['ppo_env_steps']:,} env steps "
            f"({ladder['ppo_updates']} updates, {ladder['n_snapshots']} snapshots screened with "
            f"{recipe.screen_rollouts} rollouts each, {len(ladder['candidates'])} candidates evaluated by the "
            f"oracle). Oracle: {oracle['n']} rollouts per policy, horizon {oracle['horizon']}, γ = {oracle['gamma']}; "
            "true value = mean discounted return ± standard error, with stochastic tanh-Gaussian actions. Training "
            "return: mean undiscounted return of the PPO training episodes that ended in the chunk of updates "
            "before the snapshot (– if none ended).", "",
            "| target | snapshot | PPO env steps | training return | screened value | true value ± SE |",
            "|---:|---:|---:|---:|---:|---:|"]
    names = [str(i) for i in range(len(ladder["targets"]))] + ["behavior"]
    snaps = ladder["targets"] + [ladder["behavior"]]
    values = list(zip(oracle["mean"], oracle["se"])) + [(oracle["behavior_mean"], oracle["behavior_se"])]
    for name, s, (v, e) in zip(names, snaps, values):
        rows.append(f"| {name} | {s} | {ladder['env_steps'][s]:,} | {_fmt(ladder['train_return'][s])} | "
                    f"{ladder['screen'][s]:.2f} | {v:.2f} ± {e:.2f} |")
    rows += ["", "Behavior: the non-target candidate whose true value is closest to v_min + (v_max − v_min)·"
             f"{recipe.behavior_fraction:.3g} (v_min, v_max: worst and best target). The dataset (not stored) is "
             f"regenerated with `load_suite(task).dataset()` ({recipe.dataset_transitions:,} transitions).", "",
             "Build wall times (s): " + ", ".join(f"{k} {v:.1f}" for k, v in timings.items()), ""]
    return "\n".join(rows)


def _fmt(x) -> str:
    return "–" if x is None or not math.isfinite(x) else f"{x:.1f}"


def build_suite(recipe: SuiteRecipe, out_root=DEFAULT_ROOT, progress: bool = True) -> "Suite":
    """Train, select, evaluate and write `out_root/<recipe.task>/`; returns the loaded `Suite`."""
    from stitch_jax import checkpoint
    from stitch_jax.data.normalize import Normalizer
    from stitch_jax.envs.dataset import make_dataset
    from stitch_jax.envs.registry import make_task
    from stitch_jax.envs.rollout import rollout_returns
    from stitch_jax.policies.ppo import train_ppo

    task = make_task(recipe.task)
    horizon = int(recipe.eval_horizon or task.horizon)
    gamma = float(task.gamma)
    policy = recipe.ppo.policy(task)
    timings = {}

    def timed(name, fn, *args, **kwargs):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn(*args, **kwargs))
        timings[name] = time.perf_counter() - t0
        return out

    _, snapshots, log = timed("ppo", train_ppo, task, recipe.ppo, stream_key(recipe.seed, "ppo"),
                              snapshot_every=recipe.snapshot_every, progress=progress,
                              max_seconds=recipe.max_ppo_seconds, max_updates=recipe.max_ppo_updates)
    n_snap = int(log.update.size)
    if n_snap <= recipe.n_targets:
        raise ValueError(f"PPO stopped after {n_snap} snapshots (max_ppo_seconds={recipe.max_ppo_seconds}), fewer "
                         f"than n_targets + 1 = {recipe.n_targets + 1}")
    screen = np.asarray(timed("screen", rollout_returns, task, policy, snapshots, stream_key(recipe.seed, "screen"),
                              recipe.screen_rollouts, horizon=horizon, gamma=gamma), np.float64).mean(1)
    candidates = screen_candidates(screen, recipe.n_targets, recipe.candidates_per_target)
    returns = timed("oracle", rollout_returns, task, policy, _take(snapshots, candidates),
                    stream_key(recipe.seed, "oracle"), recipe.oracle_rollouts, horizon=horizon, gamma=gamma)
    mean, se = _mean_se(returns)
    pos = select_ladder(mean, recipe.n_targets)
    b_pos = select_behavior(mean, recipe.behavior_fraction, exclude=pos)
    ladder_idx, behavior_idx = candidates[pos], int(candidates[b_pos])
    target_params = _take(snapshots, ladder_idx)
    behavior_params = _take(snapshots, behavior_idx)
    oracle = {"mean": mean[pos].tolist(), "se": se[pos].tolist(), "n": int(recipe.oracle_rollouts),
              "horizon": horizon, "gamma": gamma, "behavior_mean": float(mean[b_pos]),
              "behavior_se": float(se[b_pos]), "snapshots": ladder_idx.tolist(), "behavior_snapshot": behavior_idx}

    data = timed("dataset", make_dataset, task, policy, behavior_params, recipe.dataset_transitions,
                 stream_key(recipe.seed, "dataset"))
    norm = Normalizer.for_transitions(data)
    episodes = data.episodes()
    normalizer = {"mean": np.asarray(norm.mean).tolist(), "std": np.asarray(norm.std).tolist(),
                  "obs_dim": task.obs_dim, "act_dim": task.act_dim, "n_transitions": len(data),
                  "n_episodes": int(episodes.lengths.size), "n_terminals": int(np.asarray(data.terminals).sum()),
                  "mean_reward": float(np.asarray(data.rewards, np.float64).mean())}

    ladder = {"targets": ladder_idx.tolist(), "behavior": behavior_idx, "n_snapshots": n_snap,
              "candidates": candidates.tolist(), "candidate_mean": mean.tolist(), "candidate_se": se.tolist(),
              "ppo_updates": int(log.update[-1]), "ppo_env_steps": int(log.env_steps[-1]),
              "screen": screen.tolist(), "update": log.update.tolist(), "env_steps": log.env_steps.tolist(),
              "train_return": [_json_float(x) for x in log.mean_return], "train_episodes": log.episodes.tolist(),
              "train_wall_s": log.wall_s.tolist()}
    spec = _policy_spec(policy)
    record = {**recipe.to_dict(), "policy": spec, "ladder": ladder, "timings_s": timings,
              "streams": dict(_STREAMS), "jax_version": jax.__version__, "backend": jax.default_backend()}
    out = pathlib.Path(out_root) / recipe.task
    out.mkdir(parents=True, exist_ok=True)
    checkpoint.save(out / "policies", target_params, {"policy": spec, "snapshots": ladder_idx.tolist()})
    checkpoint.save(out / "behavior", behavior_params, {"policy": spec, "snapshot": behavior_idx})
    (out / "oracle.json").write_text(json.dumps(oracle, indent=2))
    (out / "normalizer.json").write_text(json.dumps(normalizer, indent=2))
    (out / "recipe.json").write_text(json.dumps(record, indent=2))
    (out / "README.md").write_text(_readme(recipe.task, recipe, oracle, ladder, timings))
    return load_suite(recipe.task, out_root)


def _policy_spec(policy) -> dict:
    return {"obs_dim": policy.obs_dim, "act_dim": policy.act_dim, "hidden": list(policy.hidden),
            "squash": policy.squash, "activation": policy.activation, "log_std_min": policy.log_std_min,
            "log_std_max": policy.log_std_max}


# ---------------------------------------------------------------------------------------------- load
@dataclasses.dataclass(frozen=True)
class Suite:
    """A loaded suite. `target_params` leaves are `[n_targets, ...]`, ordered by `oracle_values` (ascending)."""

    task: Any
    policy: Any
    target_params: dict
    behavior_params: dict
    oracle_values: np.ndarray
    oracle_se: np.ndarray
    behavior_value: float
    behavior_se: float
    oracle: dict
    normalizer: dict
    recipe: dict
    path: pathlib.Path

    @property
    def n_targets(self) -> int:
        return int(self.oracle_values.size)

    def dataset(self, n_transitions: int | None = None, key=None):
        """The behavior dataset (Transitions), regenerated from the recipe: default size and the dataset stream of
        the recipe seed; the same arguments give the same data."""
        from stitch_jax.envs.dataset import make_dataset

        n = int(n_transitions or self.recipe["dataset_transitions"])
        key = stream_key(self.recipe["seed"], "dataset") if key is None else key
        return make_dataset(self.task, self.policy, self.behavior_params, n, key)


def _resolve_root(root) -> pathlib.Path:
    """`root` as given, or — for a relative root missing from the working directory — under the source checkout."""
    root = pathlib.Path(root)
    in_checkout = pathlib.Path(__file__).resolve().parents[2] / root
    return in_checkout if not root.is_absolute() and not root.exists() and in_checkout.exists() else root


def load_suite(task_name: str, root=DEFAULT_ROOT) -> Suite:
    """Load `root/<task_name>/` (a relative `root` not found from the working directory is looked up in the
    source checkout); FileNotFoundError naming each missing artifact, ValueError on a recipe version mismatch or
    inconsistent artifacts."""
    from stitch_jax import checkpoint
    from stitch_jax.envs.registry import make_task
    from stitch_jax.policies.gaussian import GaussianPolicy

    path = _resolve_root(root) / task_name
    rebuild = f"rebuild with `python -m stitch_jax suite --task {task_name} --out {root}`"
    if not path.is_dir():
        raise FileNotFoundError(f"no suite for task {task_name!r} at {path}; {rebuild}")
    missing = [a for a in ARTIFACTS if not (path / a).exists()]
    if missing:
        raise FileNotFoundError(f"suite {task_name!r} at {path} is missing artifact(s) {', '.join(missing)}; "
                                f"{rebuild}")
    recipe = json.loads((path / "recipe.json").read_text())
    if recipe.get("version") != RECIPE_VERSION:
        raise ValueError(f"suite {task_name!r} at {path} has recipe version {recipe.get('version')!r}, this code "
                         f"reads version {RECIPE_VERSION}; {rebuild}")
    if recipe.get("task") != task_name:
        raise ValueError(f"suite at {path} was built for task {recipe.get('task')!r}, not {task_name!r}")
    task = make_task(task_name)
    policy = GaussianPolicy(**recipe["policy"])
    oracle = json.loads((path / "oracle.json").read_text())
    n = len(oracle["mean"])
    if len(oracle["se"]) != n or n != len(recipe["ladder"]["targets"]):
        raise ValueError(f"suite {task_name!r} at {path}: oracle.json has {n} means and {len(oracle['se'])} standard "
                         f"errors for {len(recipe['ladder']['targets'])} targets in recipe.json; {rebuild}")
    key = jax.random.PRNGKey(0)
    targets, _ = checkpoint.restore(path / "policies", like=jax.eval_shape(lambda: policy.init_stack(key, n)))
    behavior, _ = checkpoint.restore(path / "behavior", like=jax.eval_shape(lambda: policy.init(key)))
    return Suite(task=task, policy=policy, target_params=jax.tree.map(jnp.asarray, targets),
                 behavior_params=jax.tree.map(jnp.asarray, behavior),
                 oracle_values=np.asarray(oracle["mean"], np.float64), oracle_se=np.asarray(oracle["se"], np.float64),
                 behavior_value=float(oracle["behavior_mean"]), behavior_se=float(oracle["behavior_se"]),
                 oracle=oracle, normalizer=json.loads((path / "normalizer.json").read_text()), recipe=recipe,
                 path=path)


# ---------------------------------------------------------------------------------------------- CLI
def add_suite_arguments(parser: argparse.ArgumentParser) -> None:
    """`--task` (required), `--out`, `--seed` and size overrides of the default recipe."""
    parser.add_argument("--task", required=True, help="hopper, walker2d, halfcheetah or pendulum")
    parser.add_argument("--out", default=DEFAULT_ROOT, help=f"suite root; writes OUT/<task>/ (default {DEFAULT_ROOT})")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--total-steps", type=int, help="PPO env steps (default: the task's recipe)")
    parser.add_argument("--num-envs", type=int, help="PPO parallel envs")
    parser.add_argument("--snapshot-every", type=int, help="PPO updates between snapshots")
    parser.add_argument("--screen-rollouts", type=int)
    parser.add_argument("--candidates-per-target", type=int)
    parser.add_argument("--oracle-rollouts", type=int)
    parser.add_argument("--dataset-transitions", type=int)
    parser.add_argument("--eval-horizon", type=int, help="oracle horizon (default: the task's)")
    parser.add_argument("--max-ppo-seconds", type=float, help="cap on PPO wall time (<= 0: no cap)")
    parser.add_argument("--max-ppo-updates", type=int, help="stop PPO after this many updates")
    parser.add_argument("--no-progress", action="store_true")


def recipe_from_args(args) -> SuiteRecipe:
    """The default recipe of `args.task` with the command line's overrides applied."""
    recipe = default_recipe(args.task, args.seed)
    ppo = {k: v for k, v in (("total_steps", getattr(args, "total_steps", None)),
                             ("num_envs", getattr(args, "num_envs", None))) if v is not None}
    if ppo:
        recipe = dataclasses.replace(recipe, ppo=dataclasses.replace(recipe.ppo, **ppo))
    over = {k: getattr(args, k, None) for k in ("snapshot_every", "screen_rollouts", "candidates_per_target",
                                                "oracle_rollouts",
                                                "dataset_transitions", "eval_horizon", "max_ppo_seconds",
                                                "max_ppo_updates")}
    over = {k: v for k, v in over.items() if v is not None}
    if over.get("max_ppo_seconds", 1.0) <= 0:
        over["max_ppo_seconds"] = None
    return dataclasses.replace(recipe, **over)


def build_suite_cli(args) -> Suite:
    """Entry point of `python -m stitch_jax suite`: build and print the ladder table."""
    t0 = time.perf_counter()
    suite = build_suite(recipe_from_args(args), args.out, progress=not getattr(args, "no_progress", False))
    print((suite.path / "README.md").read_text())
    print(f"suite written to {suite.path} in {time.perf_counter() - t0:.1f} s")
    return suite


if __name__ == "__main__":
    _parser = argparse.ArgumentParser(description="build a benchmark suite")
    add_suite_arguments(_parser)
    build_suite_cli(_parser.parse_args())

"""Building a benchmark suite, resumably: policy ladder (PPO or SAC), screening, oracle, ladder and behavior,
dataset statistics.

`build_suite(recipe, out_root)`
1. trains the recipe's trainer (PPO or SAC) on the task, keeping snapshots along training (snapshot 0 = the
   initial, near-random policy);
2. screens every snapshot with `screen_rollouts` rollouts;
3. takes as candidates the `candidates_per_target` snapshots whose screened values are nearest to each of the
   `n_targets` evenly spaced levels between the worst and best screened value, plus the `behavior_candidates`
   nearest to the behavior level (`screen_candidates`), and evaluates them with the oracle (`oracle_rollouts`
   rollouts each at the evaluation horizon, discount γ) — screening values are too noisy (and the best of many is
   biased upwards) to pick the ladder from directly;
4. picks the ladder from the candidates' oracle values (`select_ladder`: distinct, evenly spread, worst to best)
   and the behavior policy among the other candidates (`select_behavior`: nearest to one third of the range);
5. generates the behavior dataset to record its normaliser statistics, and writes `out_root/<task>/`:

    policies/          orbax checkpoint of the target params, stacked [n_targets, ...], ordered by oracle value
    behavior/          orbax checkpoint of the behavior params
    oracle.json        per-target and behavior mean discounted return, standard error, n, horizon, gamma
    normalizer.json    mean/std over concat(obs, act) of the behavior dataset (D = S + A) and dataset summary
    recipe.json        recipe, policy spec, snapshot indices, training log, timings, device
    README.md          the ladder's table of true values, spread and behavior position, build times
    ladder.png         oracle value per target with SE bars, the behavior's value marked
    training_curve.png training return against env steps, ladder and behavior snapshots marked

Resumable: every stage keeps its state under `work_dir` (default `runs/suite-build/<task>`): the trainer's whole
state as an orbax checkpoint in `<work_dir>/<ppo|sac>/` at least every `checkpoint_every_s` seconds (layout in
`training.snapshot_training`; once training is over its `state/` may be deleted), then `screen.json` and
`oracle.json` as each stage ends, and within the oracle stage `oracle_partial.json` after every chunk of
`oracle_chunk` candidates. `resume=True` continues from there and gives the same suite as an uninterrupted
build (same keys, same chunks); a `deadline` (a `time.perf_counter()` value) saves and raises `BuildInterrupted`
at the next stage boundary or training chunk past it, and `stop_before` (one of `STAGES`) raises it before that
stage or any later one that still has to run (e.g. train on one machine, finish on another). Without `resume`,
the work directory is cleared first.

Datasets are not stored: `Suite.dataset()` regenerates them from the recipe's seed (`make_dataset`).
"About 1/3 of the best return" is defined on the min–max scale of the candidates' true values,
v_min + (v_max − v_min)/3 (v_min, v_max = worst and best target), because returns can be negative (pendulum),
where "a third of the best" means nothing.
"""

from __future__ import annotations

import json
import math
import pathlib
import shutil
import time

import jax
import numpy as np

from stitch_jax import devices
from stitch_jax.suites.recipe import DEFAULT_ROOT, STREAMS, SuiteRecipe, stream_key
from stitch_jax.suites.selection import gap_ratio, screen_candidates, select_behavior, select_ladder

DEFAULT_WORK_ROOT = "runs/suite-build"
CHECKPOINT_EVERY_S = 60.0
ORACLE_CHUNK = 1
"""Candidates per oracle call: one halfcheetah candidate's 200 x 768 steps take about 2 min on 2 CPU cores, so a
build cut off in the oracle stage loses at most that (on an H100 a call is a few seconds either way)."""
STAGES = ("screen", "oracle", "dataset")
"""The stages after training, in order (`stop_before` names one)."""


class BuildInterrupted(Exception):
    """The build stopped at its deadline with its state saved; run it again with `resume=True` (`--resume`)."""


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


def _fmt(x) -> str:
    return "–" if x is None or not math.isfinite(x) else f"{x:.1f}"


def behavior_offset(oracle: dict, fraction: float) -> float:
    """Distance of the behavior's value from v_min + fraction (v_max − v_min), as a fraction of the ladder range."""
    lo, hi = min(oracle["mean"]), max(oracle["mean"])
    return abs(oracle["behavior_mean"] - (lo + fraction * (hi - lo))) / (hi - lo)


def _readme(task: str, recipe: SuiteRecipe, oracle: dict, ladder: dict, timings: dict, devices: dict) -> str:
    best = max((r for r in ladder["train_return"] if r is not None), default=float("nan"))
    trainer = recipe.trainer.upper()
    rows = [f"# Suite `{task}`", "",
            f"Recipe version {recipe.version}, seed {recipe.seed}. {trainer}: {ladder['train_env_steps']:,} env "
            f"steps ({ladder['train_updates']} updates, {ladder['n_snapshots']} snapshots screened with "
            f"{recipe.screen_rollouts} rollouts each, {len(ladder['candidates'])} candidates evaluated by the "
            f"oracle). Oracle: {oracle['n']} rollouts per policy, horizon {oracle['horizon']}, γ = {oracle['gamma']}; "
            "true value = mean discounted return ± standard error, with stochastic tanh-Gaussian actions. Training "
            "return: mean undiscounted return (episodes of at most "
            f"{recipe.training.episode_length or 'the task’s'} steps) of the {trainer} training episodes that ended "
            "in the chunk of updates before the snapshot (– if none ended); best training return "
            f"{_fmt(best)}.", "",
            f"| target | snapshot | {trainer} env steps | training return | screened value | true value ± SE |",
            "|---:|---:|---:|---:|---:|---:|"]
    names = [str(i) for i in range(len(ladder["targets"]))] + ["behavior"]
    snaps = ladder["targets"] + [ladder["behavior"]]
    values = list(zip(oracle["mean"], oracle["se"])) + [(oracle["behavior_mean"], oracle["behavior_se"])]
    for name, s, (v, e) in zip(names, snaps, values):
        rows.append(f"| {name} | {s} | {ladder['env_steps'][s]:,} | {_fmt(ladder['train_return'][s])} | "
                    f"{ladder['screen'][s]:.2f} | {v:.2f} ± {e:.2f} |")
    level = min(oracle["mean"]) + recipe.behavior_fraction * (max(oracle["mean"]) - min(oracle["mean"]))
    rows += ["", f"Spread: largest gap between neighbouring targets / median gap = {gap_ratio(oracle['mean']):.2f} "
             "(rule: ≤ 2.5).", "",
             f"Behavior: the non-target candidate whose true value is closest to v_min + (v_max − v_min)·"
             f"{recipe.behavior_fraction:.3g} = {level:.2f} (v_min, v_max: worst and best target); it sits "
             f"{100 * behavior_offset(oracle, recipe.behavior_fraction):.1f} % of the range from that level. The "
             f"dataset (not stored) is regenerated with `load_suite(task).dataset()` "
             f"({recipe.dataset_transitions:,} transitions).", "",
             "![ladder](ladder.png) ![training curve](training_curve.png)", "",
             f"{built_on(timings, devices)}. Build wall times (s, summed over resumed runs): "
             + ", ".join(f"{k} {v:.1f}" for k, v in timings.items()), ""]
    return "\n".join(rows)


def _figures(out: pathlib.Path, task: str, trainer: str, oracle: dict, ladder: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=120)
    n = len(oracle["mean"])
    ax.errorbar(np.arange(n), oracle["mean"], yerr=oracle["se"], fmt="o", capsize=3, label="target (oracle ± SE)")
    ax.axhline(oracle["behavior_mean"], color="tab:red", ls="--",
               label=f"behavior {oracle['behavior_mean']:.1f} ± {oracle['behavior_se']:.1f}")
    ax.set_xticks(np.arange(n))
    _finish(fig, ax, out / "ladder.png", "target (sorted by oracle value)",
            f"discounted return (γ={oracle['gamma']}, H={oracle['horizon']})", f"{task}: policy ladder")

    steps = np.asarray(ladder["env_steps"], np.float64)
    ret = np.array([np.nan if r is None else r for r in ladder["train_return"]])
    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=120)
    ended = np.isfinite(ret)  # snapshots after chunks in which no episode ended have no return: join the rest
    ax.plot(steps[ended] / 1e6, ret[ended], "-", color="0.4", label="training return")
    t, b = ladder["targets"], ladder["behavior"]
    on_curve = np.interp(steps, steps[ended], ret[ended]) if ended.any() else ret  # marks sit on the line
    ax.plot(steps[t] / 1e6, on_curve[t], "o", label="ladder snapshots")
    ax.plot(steps[b] / 1e6, on_curve[b], "s", color="tab:red", label="behavior snapshot")
    _finish(fig, ax, out / "training_curve.png", f"{trainer} env steps (M)", "undiscounted training return",
            f"{task}: {trainer} training")


def _finish(fig, ax, path: pathlib.Path, xlabel: str, ylabel: str, title: str) -> None:
    """Label, legend, grid and save one figure, then close it."""
    import matplotlib.pyplot as plt

    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.legend(loc="upper left")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def policy_spec(policy) -> dict:
    """The GaussianPolicy constructor arguments recorded in recipe.json."""
    return {"obs_dim": policy.obs_dim, "act_dim": policy.act_dim, "hidden": list(policy.hidden),
            "squash": policy.squash, "activation": policy.activation, "log_std_min": policy.log_std_min,
            "log_std_max": policy.log_std_max}


class _Work:
    """The build's work directory: the recipe it belongs to, stage results as JSON, accumulated timings."""

    def __init__(self, path: pathlib.Path, recipe: SuiteRecipe, resume: bool):
        self.path = path
        if not resume and path.exists():
            shutil.rmtree(path)
        path.mkdir(parents=True, exist_ok=True)
        stored = self.read("recipe")
        if stored is None:
            self.write("recipe", recipe.to_dict())
        elif SuiteRecipe.from_dict(stored) != recipe:
            stored = SuiteRecipe.from_dict(stored).to_dict()
            diff = sorted(k for k, v in recipe.to_dict().items() if stored.get(k) != v)
            raise ValueError(f"cannot resume: the build state in {path} belongs to another recipe (differs in "
                             f"{diff}); build without --resume to start over")
        self.timings = self.read("timings") or {}
        self.devices = self.read("devices") or {}

    def read(self, name: str):
        f = self.path / f"{name}.json"
        return json.loads(f.read_text()) if f.exists() else None

    def write(self, name: str, obj) -> None:
        tmp = self.path / f".{name}.json.tmp"
        tmp.write_text(json.dumps(obj, indent=2))
        tmp.replace(self.path / f"{name}.json")

    def timed(self, name: str, fn, *args, **kwargs):
        """Run one stage, adding its wall time to `timings` and this machine's device to the stage's `devices`."""
        t0 = time.perf_counter()
        try:
            return jax.block_until_ready(fn(*args, **kwargs))
        finally:
            self.timings[name] = self.timings.get(name, 0.0) + time.perf_counter() - t0
            self.write("timings", self.timings)
            stage_devices, device = self.devices.setdefault(name, []), devices.describe()["label"]
            if device not in stage_devices:
                stage_devices.append(device)
            self.write("devices", self.devices)


def _oracle(work: _Work, task, policy, params, candidates, recipe, horizon, gamma, chunk, rollout_returns,
            check_stop) -> dict:
    """The oracle stage: `oracle_rollouts` rollouts of each candidate, `chunk` candidates per jitted call (the last
    chunk ends at the last candidate, overlapping the one before, so every call has one shape), each call's mean
    and SE saved to `oracle_partial.json` as it ends and skipped on resume; every rollout gets the key it gets in
    one call over all candidates (`rollout_returns(first=, total=)`). Returns and writes the stage record."""
    total = len(candidates)
    chunk = min(int(chunk), total)
    partial = work.read("oracle_partial") or {}
    if partial and partial.get("candidates") != candidates.tolist():
        raise ValueError(f"cannot resume: {work.path / 'oracle_partial.json'} belongs to other candidates")
    if partial and partial.get("chunk") != chunk:
        raise ValueError(f"cannot resume: {work.path / 'oracle_partial.json'} was computed in chunks of "
                         f"{partial.get('chunk')} candidates, not {chunk}; resume with --oracle-chunk "
                         f"{partial.get('chunk')}")
    done = {int(k): v for k, v in partial.get("chunks", {}).items()}
    key, computed = stream_key(recipe.seed, "oracle"), 0
    for first in sorted({min(a, total - chunk) for a in range(0, total, chunk)}):
        if first in done:
            continue
        if computed:
            check_stop("oracle")
        computed += 1
        returns = work.timed("oracle", rollout_returns, task, policy, _take(params, np.arange(first, first + chunk)),
                             key, recipe.oracle_rollouts, horizon=horizon, gamma=gamma, first=first, total=total)
        mean, se = _mean_se(returns)
        done[first] = {"mean": mean.tolist(), "se": se.tolist()}
        work.write("oracle_partial", {"candidates": candidates.tolist(), "chunk": chunk,
                                      "chunks": {str(k): v for k, v in sorted(done.items())}})
    mean, se = np.full(total, np.nan), np.full(total, np.nan)
    for first, values in sorted(done.items(), reverse=True):
        mean[first:first + len(values["mean"])], se[first:first + len(values["se"])] = values["mean"], values["se"]
    stage = {"candidates": candidates.tolist(), "mean": mean.tolist(), "se": se.tolist()}
    work.write("oracle", stage)
    return stage


def built_on(timings: dict, devices: dict) -> str:
    """README phrase naming where each stage ran: one device for all, else per stage ("unrecorded" for a stage
    timed before devices were recorded)."""
    per_stage = {name: " + ".join(devices.get(name, [])) or "unrecorded" for name in timings}
    if len(set(per_stage.values())) == 1:
        return f"Built on {next(iter(per_stage.values()))}"
    return "Built on: " + "; ".join(f"{name} on {where}" for name, where in per_stage.items())


def build_suite(recipe: SuiteRecipe, out_root=DEFAULT_ROOT, progress: bool = True, *, work_dir=None,
                resume: bool = False, deadline: float | None = None,
                checkpoint_every_s: float = CHECKPOINT_EVERY_S, stop_before: str | None = None,
                oracle_chunk: int = ORACLE_CHUNK):
    """Train, select, evaluate and write `out_root/<recipe.task>/`; returns the loaded `Suite` (see module doc).
    `oracle_chunk`: candidates per oracle call (`_oracle`); keep it across a resumed build."""
    from stitch_jax import checkpoint
    from stitch_jax.data.normalize import Normalizer
    from stitch_jax.envs.collect import make_dataset
    from stitch_jax.envs.registry import make_task
    from stitch_jax.envs.rollout import rollout_returns
    from stitch_jax.training.ppo import train_ppo
    from stitch_jax.training.sac import train_sac
    from stitch_jax.training.snapshot_training import TrainingInterrupted
    from stitch_jax.suites.load import load_suite

    if stop_before is not None and stop_before not in STAGES:
        raise ValueError(f"stop_before must be one of {STAGES} or None, got {stop_before!r}")
    task = make_task(recipe.task)
    horizon = int(recipe.eval_horizon or task.horizon)
    gamma = float(task.gamma)
    policy = recipe.training.policy(task)
    work = _Work(pathlib.Path(work_dir or pathlib.Path(DEFAULT_WORK_ROOT) / recipe.task), recipe, resume)

    def check_stop(stage: str):
        if stop_before is not None and STAGES.index(stage) >= STAGES.index(stop_before):
            raise BuildInterrupted(f"suite {recipe.task}: stopped before the {stage} stage (stop_before="
                                   f"{stop_before!r}); state in {work.path}, continue with --resume")
        if deadline is not None and time.perf_counter() > deadline:
            raise BuildInterrupted(f"suite {recipe.task}: stopped at the {stage} stage (deadline); state in "
                                   f"{work.path}, continue with --resume")

    train = {"ppo": train_ppo, "sac": train_sac}[recipe.trainer]
    try:
        _, snapshots, log = work.timed(recipe.trainer, train, task, recipe.training, stream_key(recipe.seed, "ppo"),
                                       snapshot_every=recipe.snapshot_every, progress=progress,
                                       max_seconds=recipe.max_ppo_seconds, max_updates=recipe.max_ppo_updates,
                                       checkpoint_dir=work.path / recipe.trainer,
                                       checkpoint_every_s=checkpoint_every_s, deadline=deadline)
    except TrainingInterrupted as err:
        raise BuildInterrupted(f"suite {recipe.task}: {err}; continue with --resume") from None
    n_snap = int(log.update.size)
    if n_snap <= recipe.n_targets:
        raise ValueError(f"{recipe.trainer.upper()} stopped after {n_snap} snapshots (max_ppo_seconds="
                         f"{recipe.max_ppo_seconds}), fewer than n_targets + 1 = {recipe.n_targets + 1}")

    screen = work.read("screen")
    if screen is None:
        check_stop("screen")
        screen = np.asarray(work.timed("screen", rollout_returns, task, policy, snapshots,
                                       stream_key(recipe.seed, "screen"), recipe.screen_rollouts, horizon=horizon,
                                       gamma=gamma), np.float64).mean(1).tolist()
        work.write("screen", screen)
    screen = np.asarray(screen, np.float64)
    candidates = screen_candidates(screen, recipe.n_targets, recipe.candidates_per_target,
                                   recipe.behavior_fraction, recipe.behavior_candidates)

    stage = work.read("oracle")
    if stage is None:
        check_stop("oracle")
        stage = _oracle(work, task, policy, _take(snapshots, candidates), candidates, recipe, horizon, gamma,
                        oracle_chunk, rollout_returns, check_stop)
    mean, se = np.asarray(stage["mean"]), np.asarray(stage["se"])
    pos = select_ladder(mean, recipe.n_targets)
    b_pos = select_behavior(mean, recipe.behavior_fraction, exclude=pos)
    ladder_idx, behavior_idx = candidates[pos], int(candidates[b_pos])
    target_params = _take(snapshots, ladder_idx)
    behavior_params = _take(snapshots, behavior_idx)
    oracle = {"mean": mean[pos].tolist(), "se": se[pos].tolist(), "n": int(recipe.oracle_rollouts),
              "horizon": horizon, "gamma": gamma, "behavior_mean": float(mean[b_pos]),
              "behavior_se": float(se[b_pos]), "snapshots": ladder_idx.tolist(), "behavior_snapshot": behavior_idx}

    check_stop("dataset")
    data = work.timed("dataset", make_dataset, task, policy, behavior_params, recipe.dataset_transitions,
                      stream_key(recipe.seed, "dataset"))
    norm = Normalizer.for_transitions(data)
    episodes = data.episodes()
    normalizer = {"mean": np.asarray(norm.mean).tolist(), "std": np.asarray(norm.std).tolist(),
                  "obs_dim": task.obs_dim, "act_dim": task.act_dim, "n_transitions": len(data),
                  "n_episodes": int(episodes.lengths.size), "n_terminals": int(np.asarray(data.terminals).sum()),
                  "mean_reward": float(np.asarray(data.rewards, np.float64).mean())}

    ladder = {"targets": ladder_idx.tolist(), "behavior": behavior_idx, "n_snapshots": n_snap,
              "candidates": candidates.tolist(), "candidate_mean": mean.tolist(), "candidate_se": se.tolist(),
              "train_updates": int(log.update[-1]), "train_env_steps": int(log.env_steps[-1]),
              "screen": screen.tolist(), "update": log.update.tolist(), "env_steps": log.env_steps.tolist(),
              "train_return": [_json_float(x) for x in log.mean_return], "train_episodes": log.episodes.tolist(),
              "train_wall_s": log.wall_s.tolist()}
    spec = policy_spec(policy)
    record = {**recipe.to_dict(), "policy": spec, "ladder": ladder, "timings_s": dict(work.timings),
              "streams": dict(STREAMS), "jax_version": jax.__version__, "backend": jax.default_backend(),
              "device": devices.describe()["label"], "stage_devices": dict(work.devices)}
    out = pathlib.Path(out_root) / recipe.task
    out.mkdir(parents=True, exist_ok=True)
    checkpoint.save(out / "policies", target_params, {"policy": spec, "snapshots": ladder_idx.tolist()})
    checkpoint.save(out / "behavior", behavior_params, {"policy": spec, "snapshot": behavior_idx})
    (out / "oracle.json").write_text(json.dumps(oracle, indent=2))
    (out / "normalizer.json").write_text(json.dumps(normalizer, indent=2))
    (out / "recipe.json").write_text(json.dumps(record, indent=2))
    (out / "README.md").write_text(_readme(recipe.task, recipe, oracle, ladder, work.timings, work.devices))
    _figures(out, recipe.task, recipe.trainer.upper(), oracle, ladder)
    return load_suite(recipe.task, out_root)

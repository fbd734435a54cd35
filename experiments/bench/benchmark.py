"""The GPU benchmark of one MJX suite (`make benchmark TASK=<task>`): the full protocol, plus on hopper the
denoiser-steps curve, the ablations and the consistency table.

    python experiments/bench/benchmark.py --task hopper [--phases curve,eval,ablations,consistency] [--deadline-s S]

Phases, each resumable (a finished item is kept in WORK/<phase>.json and skipped on the next call; the denoiser
and the runner resume from their own checkpoints):

curve        The eval config's STITCH denoiser (its JSON + diffusion_overrides, the runner's key) is trained on its
             own learning-rate schedule and stopped at each of --curve-steps; at every stop STITCH-OPE with the
             benchmark settings (the same fitted reward model throughout) estimates all targets for
             --curve-trials trials. Its last stop is the run's full length, and the checkpoint it leaves in
             WORK/eval/stitch/denoiser is the one the eval phase loads (so the curve costs no extra training).
eval         `stitch_jax.runner.run_evaluation` of the shipped eval/<task>.json in WORK/eval (DWM reuses
             STITCH's trained window model) -> results.json, results.md, figures/.
ablations    T_gen / horizon ∈ --horizons with the oracle recomputed at the same horizon (--horizon-estimators,
             each refitted at that horizon), and STITCH-OPE alone with: a velocity reward instead of the learned
             one, without negative guidance, reference instead of autodiff scores.
consistency  The behavior policy evaluated as a target by STITCH-OPE (guided, unguided), PGD, DWM and MBR against
             its oracle value, with the fraction of generated rollouts that terminate before the horizon vs the
             real fraction; and that fraction per target for STITCH-OPE vs real rollouts.

ablations and consistency use the eval phase's STITCH denoiser in WORK/eval/stitch/denoiser, and train it there
first when the eval phase has not run in WORK (a fresh machine).

--data-cache DIR keeps the generated dataset in DIR (`stitch_jax.runner.cached_dataset`) for the calls that resume
this one.

Everything lands in --out (default experiments/results/<task>): results.json / .md, figures/, curve.json / .md /
.png, ablations.json / .md, consistency.json / .md.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import pathlib
import shutil
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[2]))

from stitch_jax import devices, runner  # noqa: E402

ORACLE_ROLLOUTS = 200
TERMINATION_ROLLOUTS = 100
HOPPER_LIKE_VELOCITY = {"hopper": 5, "walker2d": 8, "halfcheetah": 8}
"""Index of the forward (x) velocity qvel[0] in the brax observation [qpos[1:], qvel]."""


class Deadline:
    def __init__(self, seconds):
        self.end = None if seconds is None else time.monotonic() + seconds

    def left(self) -> float:
        return float("inf") if self.end is None else self.end - time.monotonic()

    def check(self, need: float, what: str) -> None:
        if self.left() < need:
            raise TimeoutError(f"deadline: {self.left():.0f} s left, {what} needs ~{need:.0f} s")


def _store(path: pathlib.Path):
    return json.loads(path.read_text()) if path.exists() else {}


def _save(path: pathlib.Path, data) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(data, indent=1, default=float))
    os.replace(tmp, path)


def _row(m) -> str:
    return " | ".join(runner.format_stat(m[k]) for k in ("log_rmse", "spearman", "regret_at_1"))


def fit_as_in_eval(name, config, suite, data, work):
    """Estimator `name` fitted exactly as the eval phase fits it, its denoiser (trained, reused by name, or still to
    train) resolved in the eval run directory WORK/eval."""
    return runner.build_estimator(name, config, suite, data, work / "eval" / name)[0]


def stitch_denoiser(config, data, work: pathlib.Path):
    """(DiffusionConfig, key, run dir) of the eval config's STITCH denoiser, exactly as the runner trains it."""
    settings = config.fit["stitch"]
    return (runner.diffusion_config(settings["diffusion"], settings.get("diffusion_overrides")),
            runner.estimator_key(config.seed, "stitch", "denoiser"), work / "eval" / "stitch" / "denoiser")


def eval_denoiser(config, data, work: pathlib.Path):
    """The eval phase's STITCH denoiser, resolved in WORK/eval/stitch as the runner resolves it: loaded when it was
    trained (or exported) there, else trained there now (on a fresh machine, where the eval phase did not run)."""
    kwargs, _ = runner.fit_keywords("stitch", config.fit["stitch"], data, config.seed, work / "eval" / "stitch", False)
    return kwargs["diffusion"]


def fitted_stitch(config, suite, data, diffusion, reward=None, **changes):
    """StitchOPE with the eval config's settings on the denoiser `diffusion` (reward fitted with the runner's key
    unless given) and `changes`."""
    if reward is not None:
        changes["reward"] = reward
    return runner.build_estimator("stitch", config, suite, data, pathlib.Path("/nonexistent"), diffusion=diffusion,
                                  **changes)[0]


def phase_curve(args, config, suite, data, work, out, deadline):
    from stitch_jax.diffusion.train import LOG_FILE, train_diffusion
    from stitch_jax.estimators.base import evaluate

    store_path = work / "curve.json"
    store = _store(store_path)
    dconfig, key, run_dir = stitch_denoiser(config, data, work)
    steps = sorted(s for s in args.curve_steps if s < dconfig.steps) + [dconfig.steps]
    store.setdefault("points", {})
    store.update(device=devices.describe()["device"], config_steps=dconfig.steps, batch_size=dconfig.batch_size,
                 trials=args.curve_trials, lr_schedule=dconfig.lr_schedule, learning_rate=dconfig.learning_rate)
    reward = None
    for stop in steps:
        if str(stop) in store["points"]:
            continue
        deadline.check(30, f"curve point {stop}")
        started = time.perf_counter()
        model = train_diffusion(dconfig, data, key, run_dir=run_dir, resume=True, progress=False, stop_at=stop)
        train_s = time.perf_counter() - started
        if reward is None:
            reward = fitted_stitch(config, suite, data, model).reward
        est = fitted_stitch(config, suite, data, model, reward=reward)
        result = evaluate(est, suite, runner.estimator_key(config.seed, "stitch", "estimate"), args.curve_trials)
        log = [json.loads(line) for line in (run_dir / LOG_FILE).read_text().splitlines()] \
            if (run_dir / LOG_FILE).exists() else []
        losses = [r["loss"] for r in log if r["step"] <= stop][-5:]
        store["points"][str(stop)] = {"step": stop, "train_s": train_s, "loss": float(np.mean(losses)) if losses
                                      else None, "metrics": {k: result["metrics"][k] for k in
                                                             ("log_rmse", "spearman", "regret_at_1")},
                                      "estimates": result["estimates"], "estimate_s": result["estimate_s"],
                                      "compile_s": result["compile_s"]}
        _save(store_path, store)
        m = result["metrics"]
        print(f"[curve] {stop} steps (+{train_s:.0f} s): loss {store['points'][str(stop)]['loss']}, {_row(m)}",
              flush=True)
    write_curve(store, out)


def write_curve(store, out):
    points = sorted(store["points"].values(), key=lambda p: p["step"])
    lines = [f"# Denoiser training steps vs estimate quality ({store.get('device', '')})", "",
             f"One run of {store['config_steps']} steps ({store['lr_schedule']} schedule from lr "
             f"{store['learning_rate']}, batch {store['batch_size']}) stopped at each row; STITCH-OPE with the "
             f"benchmark settings, {store['trials']} trials, mean ± SE.", "",
             "| steps | train loss (last blocks) | cumulative train s | Log-RMSE | Spearman | Regret@1 | estimate s |",
             "|---|---|---|---|---|---|---|"]
    total = 0.0
    for p in points:
        total += p["train_s"]
        loss = "–" if p["loss"] is None else f"{p['loss']:.4f}"
        lines.append(f"| {p['step']} | {loss} | {total:.0f} | {_row(p['metrics'])} | {p['estimate_s']:.1f} |")
    (out / "curve.md").write_text("\n".join(lines) + "\n")
    (out / "curve.json").write_text(json.dumps(store, indent=1))
    from stitch_jax.figures import _pyplot

    plt = _pyplot()
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8), dpi=110)
    x = [p["step"] for p in points]
    for ax, (k, label) in zip(axes, (("log_rmse", "Log-RMSE (lower is better)"), ("spearman", "Spearman"),
                                     ("regret_at_1", "Regret@1 (lower is better)"))):
        ax.errorbar(x, [p["metrics"][k]["mean"] for p in points], yerr=[p["metrics"][k]["se"] for p in points],
                    fmt="o-", capsize=3)
        ax.set_xscale("log")
        ax.set_xlabel("denoiser training steps")
        ax.set_title(label, fontsize=10)
        ax.grid(alpha=0.3)
    fig.suptitle("STITCH-OPE on the hopper suite vs denoiser training steps (mean ± SE over trials)", fontsize=11)
    fig.tight_layout()
    fig.savefig(out / "curve.png")
    plt.close(fig)


def phase_eval(args, config, suite, data, work, out, deadline):
    deadline.check(60, "eval")
    state = runner.run_evaluation(config, work / "eval", resume=True, progress=False, suite=suite)
    for name in (runner.RESULTS_JSON, runner.RESULTS_MD):
        shutil.copy(work / "eval" / name, out / name)
    if (work / "eval" / runner.FIGURES).exists():
        shutil.copytree(work / "eval" / runner.FIGURES, out / runner.FIGURES, dirs_exist_ok=True)
    runner.print_summary(state, out)


def oracle_at(suite, horizon, key):
    from stitch_jax.envs.rollout import rollout_returns

    returns = np.asarray(rollout_returns(suite.task, suite.policy, suite.target_params, key, ORACLE_ROLLOUTS,
                                         horizon=horizon, gamma=suite.oracle["gamma"]), np.float64)
    return returns.mean(1), returns.std(1, ddof=1) / np.sqrt(returns.shape[1])


def velocity_reward(task_name):
    """r(s, a) = 1 + v_x(s) − 0.001 |a|²: brax's hopper / walker2d reward (healthy bonus 1, forward weight 1, control
    cost 1e-3) with the displacement over the step replaced by the state's x-velocity (the observation has no
    position, so the exact reward is not a function of (s, a)); halfcheetah: v_x − 0.1 |a|²."""
    i = HOPPER_LIKE_VELOCITY[task_name]
    if task_name == "halfcheetah":
        return lambda obs, act: obs[..., i] - 0.1 * jnp.sum(act ** 2, -1)
    return lambda obs, act: 1.0 + obs[..., i] - 1e-3 * jnp.sum(act ** 2, -1)


def reward_rmse(reward, data) -> float:
    pred = np.asarray(reward.predict(jnp.asarray(data.observations), jnp.asarray(data.actions)))
    return float(np.sqrt(np.mean((pred - np.asarray(data.rewards)) ** 2)))


def phase_ablations(args, config, suite, data, work, out, deadline):
    from stitch_jax.estimators.base import evaluate
    from stitch_jax.reward import TrueReward

    store_path = work / "ablations.json"
    store = _store(store_path)
    model = eval_denoiser(config, data, work)
    key = runner.estimator_key(config.seed, "stitch", "estimate")
    base = fitted_stitch(config, suite, data, model)
    if suite.task.true_reward is not None:
        other_name, other = "true reward", TrueReward(suite.task.true_reward)
    else:
        other_name, other = "velocity reward", TrueReward(velocity_reward(suite.task.name))
    store.setdefault("reward_rmse", {"benchmark": reward_rmse(base.reward, data), other_name: reward_rmse(other, data)})
    guidance = base.guidance
    variants = {
        "benchmark settings": {},
        other_name: {"reward": other},
        "no negative guidance": {"guidance": dataclasses.replace(guidance, use_neg_grad=False)},
        "reference scores": {"score_mode": "reference"},
    }
    store.setdefault("stitch", {})
    for name, change in variants.items():
        if name in store["stitch"]:
            continue
        deadline.check(40, f"ablation {name}")
        result = evaluate(base.replace(**change), suite, key, config.trials)
        store["stitch"][name] = {k: result[k] for k in ("estimates", "estimate_s", "compile_s")}
        store["stitch"][name]["metrics"] = {k: result["metrics"][k] for k in ("log_rmse", "spearman", "regret_at_1")}
        _save(store_path, store)
        print(f"[ablation] {name}: {_row(result['metrics'])}", flush=True)

    store.setdefault("horizons", {})
    for horizon in args.horizons:
        entry = store["horizons"].setdefault(str(horizon), {})
        if "oracle" not in entry:
            deadline.check(20, f"oracle at H={horizon}")
            mean, se = oracle_at(suite, horizon, jax.random.PRNGKey(1000 + horizon))
            entry["oracle"], entry["oracle_se"] = mean.tolist(), se.tolist()
            _save(store_path, store)
        h_suite = dataclasses.replace(suite, oracle={**suite.oracle, "horizon": horizon},
                                      oracle_values=np.asarray(entry["oracle"]),
                                      oracle_se=np.asarray(entry["oracle_se"]))
        for name in args.horizon_estimators:
            if name in entry:
                continue
            deadline.check(60, f"{name} at H={horizon}")
            record, _ = runner.run_estimator(name, config, h_suite, data, work / "eval", log=print,
                                             tag=f"[H={horizon}] {name}")
            entry[name] = {k: record[k] for k in ("estimates", "fit_s", "compile_s", "estimate_s")}
            entry[name]["metrics"] = {k: record["metrics"][k] for k in ("log_rmse", "spearman", "regret_at_1")}
            _save(store_path, store)
    write_ablations(store, suite, out)


def write_ablations(store, suite, out):
    lines = [f"# Ablations on the {suite.task.name} suite", ""]
    if store.get("stitch"):
        rmse = store["reward_rmse"]
        lines += ["## STITCH-OPE settings (same denoiser, same keys; metrics mean ± SE over trials)", "",
                  "Reward RMSE against the logged rewards: " + ", ".join(f"{k} {v:.3f}" for k, v in rmse.items())
                  + ".", "",
                  "| variant | Log-RMSE | Spearman | Regret@1 | estimate s |", "|---|---|---|---|---|"]
        for name, r in store["stitch"].items():
            lines.append(f"| {name} | {_row(r['metrics'])} | {r['estimate_s']:.1f} |")
        lines.append("")
    if store.get("horizons"):
        lines += ["## Horizon (T_gen = evaluation horizon; oracle recomputed at each horizon, "
                  f"{ORACLE_ROLLOUTS} rollouts per target)", "",
                  "| horizon | estimator | Log-RMSE | Spearman | Regret@1 | fit + estimate s |", "|---|---|---|---|---|---|"]
        for horizon, entry in sorted(store["horizons"].items(), key=lambda kv: int(kv[0])):
            for name, r in entry.items():
                if name in ("oracle", "oracle_se"):
                    continue
                lines.append(f"| {horizon} | {name} | {_row(r['metrics'])} | "
                             f"{r['fit_s'] + r['compile_s'] + r['estimate_s']:.1f} |")
        lines.append("")
    (out / "ablations.md").write_text("\n".join(lines))
    (out / "ablations.json").write_text(json.dumps(store, indent=1))


def termination_fraction(estimator, params, key, trials, horizon):
    """Fraction of the estimator's generated rollouts that terminate before `horizon`: the same program with a
    reward of 1 per row and γ = 1, so each per-sample value is the number of rows counted."""
    from stitch_jax.reward import TrueReward

    probe = estimator.replace(reward=TrueReward(lambda obs, act: jnp.ones(obs.shape[:-1], jnp.float32)), gamma=1.0)
    lengths = np.asarray(probe.estimate_samples(params, key, trials))  # [K, P, N]
    return (lengths < horizon - 0.5).mean(axis=(0, 2))


def phase_consistency(args, config, suite, data, work, out, deadline):
    from stitch_jax.diffusion.guidance import GuidanceConfig
    from stitch_jax.envs.rollout import rollout_trajectories

    store_path = work / "consistency.json"
    store = _store(store_path)
    horizon = suite.oracle["horizon"]
    behavior = jax.tree_util.tree_map(lambda x: jnp.asarray(x)[None], suite.behavior_params)
    if "real" not in store:
        traj = rollout_trajectories(suite.task, suite.policy, behavior, jax.random.PRNGKey(7), TERMINATION_ROLLOUTS,
                                    horizon=horizon)
        targets = rollout_trajectories(suite.task, suite.policy, suite.target_params, jax.random.PRNGKey(8),
                                       TERMINATION_ROLLOUTS, horizon=horizon)
        store["real"] = {"behavior_value": suite.behavior_value, "behavior_se": suite.behavior_se,
                         "behavior_terminated": float(1 - np.asarray(traj.alive)[..., -1].mean()),
                         "targets_terminated": (1 - np.asarray(targets.alive)[..., -1].mean(1)).tolist()}
        _save(store_path, store)
    model = eval_denoiser(config, data, work)
    key = runner.estimator_key(config.seed, "consistency", "estimate")
    trials = config.trials
    store.setdefault("estimators", {})
    builders = {"stitch (guided)": lambda: fitted_stitch(config, suite, data, model),
                "stitch (unguided)": lambda: fitted_stitch(config, suite, data, model,
                                                           guidance=GuidanceConfig.unguided())}
    for name in ("pgd", "dwm", "mbr"):
        builders[name] = lambda name=name: fit_as_in_eval(name, config, suite, data, work)
    for name, build in builders.items():
        if name in store["estimators"]:
            continue
        deadline.check(60, f"consistency {name}")
        est = build()
        values = np.asarray(est.estimate(behavior, key, trials))[:, 0]
        entry = {"estimates": values.tolist(), "mean": float(values.mean()),
                 "se": float(values.std(ddof=1) / np.sqrt(len(values))),
                 "terminated": float(termination_fraction(est, behavior, key, trials, horizon)[0])}
        if name == "stitch (guided)":
            entry["targets_terminated"] = termination_fraction(est, suite.target_params, key, trials,
                                                               horizon).tolist()
        store["estimators"][name] = entry
        _save(store_path, store)
        print(f"[consistency] {name}: {entry['mean']:.1f} ± {entry['se']:.1f} (oracle {suite.behavior_value:.1f}), "
              f"terminated {entry['terminated']:.2f} (real {store['real']['behavior_terminated']:.2f})", flush=True)
    write_consistency(store, suite, out)


def write_consistency(store, suite, out):
    real = store["real"]
    lines = [f"# Consistency on the {suite.task.name} suite: the behavior policy as a target", "",
             f"Oracle value of the behavior {real['behavior_value']:.2f} ± {real['behavior_se']:.2f}; real rollouts "
             f"that terminate before the horizon: {100 * real['behavior_terminated']:.1f} % "
             f"({TERMINATION_ROLLOUTS} rollouts).", "",
             "| estimator | estimate (mean ± SE over trials) | relative error | generated rollouts terminated |",
             "|---|---|---|---|"]
    for name, e in store.get("estimators", {}).items():
        rel = (e["mean"] - real["behavior_value"]) / abs(real["behavior_value"])
        lines.append(f"| {name} | {e['mean']:.2f} ± {e['se']:.2f} | {100 * rel:+.1f} % | {100 * e['terminated']:.1f} % |")
    guided = store.get("estimators", {}).get("stitch (guided)")
    if guided and "targets_terminated" in guided:
        lines += ["", "## Per target: terminated before the horizon, STITCH-OPE (guided) vs real", "",
                  "| target | oracle value | real terminated | generated terminated | difference (points) |",
                  "|---|---|---|---|---|"]
        for i, (r, g) in enumerate(zip(real["targets_terminated"], guided["targets_terminated"])):
            lines.append(f"| {i} | {suite.oracle_values[i]:.1f} | {100 * r:.1f} % | {100 * g:.1f} % | "
                         f"{100 * (g - r):+.1f} |")
    (out / "consistency.md").write_text("\n".join(lines) + "\n")
    (out / "consistency.json").write_text(json.dumps(store, indent=1))


PHASES = {"curve": phase_curve, "eval": phase_eval, "ablations": phase_ablations, "consistency": phase_consistency}


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--task", required=True)
    parser.add_argument("--config", help="eval config: a file, or a shipped one by name (default eval/<task>.json)")
    parser.add_argument("--phases", default=None, help="comma list of " + ",".join(PHASES) +
                        " (default: all on hopper, eval elsewhere)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--work", help="work directory (default runs/benchmark/<task>)")
    parser.add_argument("--out", help="results directory (default experiments/results/<task>)")
    parser.add_argument("--data-cache", type=pathlib.Path,
                        help="a folder of generated datasets: the dataset is loaded from "
                             "<task>_d<dataset_seed>_n<dataset_transitions>.npz there when it exists, else saved there")
    parser.add_argument("--curve-steps", type=lambda s: [int(x) for x in s.split(",")],
                        default=[5000, 10000, 20000, 40000])
    parser.add_argument("--curve-trials", type=int, default=2)
    parser.add_argument("--horizons", type=lambda s: [int(x) for x in s.split(",")],
                        default=[128, 256, 512, 768, 1000])
    parser.add_argument("--horizon-estimators", type=lambda s: s.split(","),
                        default=["stitch", "naive", "pdis", "wpdis", "mbr", "fqe", "dr", "dre", "dwm", "pgd"])
    parser.add_argument("--deadline-s", type=float, default=None, help="stop cleanly before this many seconds")
    args = parser.parse_args(argv)
    args.phases = (args.phases.split(",") if args.phases else
                   (list(PHASES) if args.task == "hopper" else ["curve", "eval"]))
    unknown = [phase for phase in args.phases if phase not in PHASES]
    if unknown:
        parser.error(f"--phases: unknown phase(s) {', '.join(unknown)}; known: {', '.join(PHASES)}")
    return args


def benchmark_config(args) -> runner.EvalConfig:
    """The eval config of parsed arguments: --config (a file or a shipped name; default the task's) with the --set
    overrides applied."""
    config = runner.EvalConfig.load(args.config) if args.config else runner.EvalConfig.for_task(args.task)
    return config.with_overrides(args.overrides)


def check(argv=None) -> list:
    """`argv` parsed and validated as `main` does, without running anything: [the eval config]."""
    return [benchmark_config(parse_args(argv))]


def main(argv=None):
    args = parse_args(argv)
    from stitch_jax.suites.load import load_suite

    deadline = Deadline(args.deadline_s)
    config = benchmark_config(args)
    phases = args.phases
    work = pathlib.Path(args.work or f"runs/benchmark/{args.task}")
    out = pathlib.Path(args.out or f"experiments/results/{args.task}")
    work.mkdir(parents=True, exist_ok=True)
    out.mkdir(parents=True, exist_ok=True)
    suite = load_suite(config.task, config.suite_root)
    started = time.perf_counter()
    data = runner.cached_dataset(suite, config, args.data_cache)
    print(f"[benchmark] {args.task} on {devices.describe()['device']}: {len(data)} transitions "
          f"({time.perf_counter() - started:.1f} s), phases {phases}", flush=True)
    for phase in phases:
        started = time.perf_counter()
        try:
            PHASES[phase](args, config, suite, data, work, out, deadline)
        except TimeoutError as err:
            print(f"[benchmark] {phase}: stopped ({err}); rerun to resume", flush=True)
            return 75
        print(f"[benchmark] {phase} done in {time.perf_counter() - started:.0f} s", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

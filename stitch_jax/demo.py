"""End-to-end STITCH-OPE on the CPU demo task (`make demo`).

Loads the committed pendulum suite (10 target policies with oracle values and a "medium" behavior policy),
regenerates the behavior dataset from the suite's seed, trains a small trajectory diffusion model on CPU,
estimates every target's value with one jitted call of `StitchOPE.estimate`, and prints each estimate beside its
oracle value with the rank correlation. Results go to `<out>/demo.json` and `<out>/demo.md`.
"""

import argparse
import json
import pathlib
import time

import jax
import numpy as np

DEMO_CONFIG = "experiments/configs/demo.json"


def add_demo_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--task", default="pendulum", help="suite to evaluate (default pendulum)")
    parser.add_argument("--suite-root", default="experiments/suite")
    parser.add_argument("--config", default=DEMO_CONFIG, help="DiffusionConfig JSON for the denoiser")
    parser.add_argument("--steps", type=int, help="override the config's training steps")
    parser.add_argument("--transitions", type=int, help="behavior dataset size (default: the suite's recipe)")
    parser.add_argument("--samples", type=int, default=32, help="synthetic rollouts per policy and trial")
    parser.add_argument("--trials", type=int, default=3)
    parser.add_argument("--action-scale", type=float, default=0.3)
    parser.add_argument("--ratio", type=float, default=0.5)
    parser.add_argument("--no-neg-grad", action="store_true", help="target guidance only")
    parser.add_argument("--reward", choices=("true", "learned"), default="true",
                        help="the task's exact reward from (s, a), or a learned RewardModel")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="runs/demo")


def _table(names, rows) -> str:
    head = "| " + " | ".join(names) + " |\n|" + "---|" * len(names) + "\n"
    return head + "".join("| " + " | ".join(r) + " |\n" for r in rows)


def main(args) -> dict:
    from stitch_jax import metrics
    from stitch_jax.diffusion.config import DiffusionConfig
    from stitch_jax.diffusion.guidance import GuidanceConfig
    from stitch_jax.diffusion.train import train_diffusion
    from stitch_jax.suites.load import load_suite
    from stitch_jax.estimators.stitch import StitchOPE

    t_start = time.perf_counter()
    suite = load_suite(args.task, args.suite_root)
    config = DiffusionConfig.from_json(args.config)
    if args.steps is not None:
        config = config.replace(steps=args.steps)
    k_train, k_fit, k_est = jax.random.split(jax.random.PRNGKey(args.seed), 3)

    t0 = time.perf_counter()
    data = suite.dataset(args.transitions)
    t_data = time.perf_counter() - t0
    print(f"[demo] {suite.task.name}: {len(data)} behavior transitions in {t_data:.1f} s; "
          f"{suite.n_targets} target policies; training the denoiser ({config.steps} steps)")

    t0 = time.perf_counter()
    diffusion = train_diffusion(config, data, k_train)
    t_train = time.perf_counter() - t0

    guidance = GuidanceConfig(action_scale=args.action_scale, ratio=args.ratio, use_neg_grad=not args.no_neg_grad,
                              normalize_grad=True, clamp=False, l_inf=1.0, k_guide=1, adaptive=False)
    estimator = StitchOPE.fit(
        data, suite.policy, k_fit, diffusion=diffusion, reward="true" if args.reward == "true" else None,
        behavior=(suite.policy, suite.behavior_params), task=suite.task, guidance=guidance,
        n_samples=args.samples, progress=True)
    compile_s = estimator.compile(suite.target_params, trials=args.trials)
    t0 = time.perf_counter()
    estimates = estimator.estimate(suite.target_params, k_est, trials=args.trials)
    t_estimate = time.perf_counter() - t0

    summary = metrics.summarize(suite.oracle_values, estimates)
    mean = estimates.mean(0)
    rows = [[str(i), f"{suite.oracle_values[i]:.2f} ± {suite.oracle_se[i]:.2f}", f"{mean[i]:.2f}",
             f"{mean[i] - suite.oracle_values[i]:+.2f}"] for i in range(suite.n_targets)]
    table = _table(["policy", "oracle (± SE)", "STITCH-OPE", "error"], rows)
    scores = (f"Spearman {summary['spearman']['mean']:.3f} ± {summary['spearman']['se']:.3f}, "
              f"log-RMSE {summary['log_rmse']['mean']:.3f} ± {summary['log_rmse']['se']:.3f} "
              f"(pooled {summary['log_rmse_pooled']:.3f}), Regret@1 {summary['regret_at_1']['mean']:.3f} "
              f"over {args.trials} trials")
    timings = {"dataset_s": t_data, "train_s": t_train, "estimate_compile_s": compile_s,
               "estimate_s": t_estimate, "total_s": time.perf_counter() - t_start}
    print(table)
    print(scores)
    print("timings: " + ", ".join(f"{k} {v:.1f}" for k, v in timings.items()))

    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    record = {"task": suite.task.name, "config": config.to_dict(), "guidance": vars(args), "summary": summary,
              "estimates": np.asarray(estimates).tolist(), "timings": timings}
    (out / "demo.json").write_text(json.dumps(record, indent=2, default=str))
    (out / "demo.md").write_text(f"# STITCH-OPE demo: {suite.task.name}\n\n{table}\n{scores}\n")
    return record

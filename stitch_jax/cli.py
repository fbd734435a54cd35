"""`python -m stitch_jax <command>`: the entry points behind the Makefile targets.

This is the only module that reads files named on a command line; each subcommand hands off to library code.
"""

import argparse
import dataclasses
import json
import sys
import time

from stitch_jax import paths

EXIT_RESUMABLE = 75
"""Exit status of `suite` when it stopped at `--stop-after` with its state saved (EX_TEMPFAIL: run again)."""


def _train(args) -> None:
    from stitch_jax.diffusion.train import train_from_config_file
    from stitch_jax.suites.load import load_suite

    train_from_config_file(paths.resolve(args.config), args.run_dir,
                           task_data=lambda task: load_suite(task).dataset())


def _export_denoiser(args) -> None:
    from stitch_jax import checkpoint
    from stitch_jax.diffusion.train import export_trained_diffusion, latest_checkpoint, load_trained_diffusion

    latest = latest_checkpoint(args.run_dir)
    if latest is None:
        raise SystemExit(f"export-denoiser: no training checkpoint under {args.run_dir}")
    step = int(checkpoint.restore(latest)[1]["step"])
    model = load_trained_diffusion(args.run_dir)
    if args.complete and step < model.config.steps:
        raise SystemExit(f"export-denoiser --complete: {latest} is at step {step} of {model.config.steps}")
    path = export_trained_diffusion(model, args.out, step=step)
    print(f"exported the EMA model of {latest} (step {step}) to {path}")


def add_suite_arguments(parser: argparse.ArgumentParser) -> None:
    """`--task` (required), `--out`, `--seed`, resume controls and size overrides of the default recipe."""
    from stitch_jax.envs.registry import TASKS
    from stitch_jax.suites.build import DEFAULT_WORK_ROOT, ORACLE_CHUNK, STAGES
    from stitch_jax.suites.recipe import DEFAULT_ROOT

    parser.add_argument("--task", required=True, choices=TASKS)
    parser.add_argument("--out", default=DEFAULT_ROOT, help=f"suite root; writes OUT/<task>/ (default: the suites "
                                                           f"shipped in the package, {DEFAULT_ROOT})")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--resume", action="store_true",
                        help="continue the build whose state is in the work directory (same recipe)")
    parser.add_argument("--work-dir", help=f"build state directory (default {DEFAULT_WORK_ROOT}/<task>)")
    parser.add_argument("--stop-after", type=float,
                        help=f"save and exit with status {EXIT_RESUMABLE} once this many seconds have passed "
                             "(at the next training chunk or stage boundary); continue with --resume")
    parser.add_argument("--stop-before", choices=STAGES,
                        help=f"save and exit with status {EXIT_RESUMABLE} before this stage (or a later one) runs, "
                             "e.g. --stop-before screen after training; continue with --resume")
    parser.add_argument("--total-steps", type=int, help="trainer env steps (default: the task's recipe)")
    parser.add_argument("--num-envs", type=int, help="trainer parallel envs")
    parser.add_argument("--snapshot-every", type=int, help="trainer updates between snapshots")
    parser.add_argument("--screen-rollouts", type=int)
    parser.add_argument("--candidates-per-target", type=int)
    parser.add_argument("--behavior-candidates", type=int)
    parser.add_argument("--oracle-rollouts", type=int)
    parser.add_argument("--dataset-transitions", type=int)
    parser.add_argument("--eval-horizon", type=int, help="oracle horizon (default: the task's)")
    parser.add_argument("--max-ppo-seconds", type=float, help="cap on the trainer's wall time (<= 0: no cap)")
    parser.add_argument("--max-ppo-updates", type=int, help="stop the trainer (PPO or SAC) after this many updates")
    parser.add_argument("--oracle-chunk", type=int, default=ORACLE_CHUNK,
                        help=f"candidates per oracle call, saved after each (default {ORACLE_CHUNK}; keep it when "
                             "resuming)")
    parser.add_argument("--no-progress", action="store_true")


def recipe_from_args(args):
    """The default recipe of `args.task` with the command line's overrides applied."""
    from stitch_jax.suites.recipe import default_recipe

    recipe = default_recipe(args.task, args.seed)
    training = {k: v for k, v in (("total_steps", getattr(args, "total_steps", None)),
                                  ("num_envs", getattr(args, "num_envs", None))) if v is not None}
    over = {k: getattr(args, k, None) for k in ("snapshot_every", "screen_rollouts", "candidates_per_target",
                                                "behavior_candidates", "oracle_rollouts", "dataset_transitions",
                                                "eval_horizon", "max_ppo_seconds", "max_ppo_updates")}
    over = {k: v for k, v in over.items() if v is not None}
    if over.get("max_ppo_seconds", 1.0) <= 0:
        over["max_ppo_seconds"] = None
    if training:
        over[recipe.trainer] = dataclasses.replace(recipe.training, **training)
    return dataclasses.replace(recipe, **over)


def _suite(args) -> None:
    from stitch_jax.suites.build import BuildInterrupted, build_suite

    t0 = time.perf_counter()
    deadline = None if args.stop_after is None else t0 + args.stop_after
    try:
        suite = build_suite(recipe_from_args(args), args.out, progress=not args.no_progress, work_dir=args.work_dir,
                            resume=args.resume, deadline=deadline, stop_before=args.stop_before,
                            oracle_chunk=args.oracle_chunk)
    except BuildInterrupted as err:
        print(f"{err} ({time.perf_counter() - t0:.1f} s)", file=sys.stderr)
        raise SystemExit(EXIT_RESUMABLE) from None
    print((suite.path / "README.md").read_text())
    print(f"suite written to {suite.path} in {time.perf_counter() - t0:.1f} s")


def parse_assignment(text: str) -> tuple[str, str]:
    """`--set KEY=VALUE` -> (dotted key, value text); the runner converts the value to the key's type."""
    from stitch_jax.runner.config import split_assignment

    try:
        return split_assignment(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


def add_evaluate_arguments(parser: argparse.ArgumentParser) -> None:
    """`--task` (required), `--config`, `--estimators`, `--trials`, `--jobs`, `--set`, `--out`, `--resume`,
    `--no-progress`."""
    parser.add_argument("--task", required=True, help="suite to evaluate (pendulum, hopper, walker2d, halfcheetah)")
    parser.add_argument("--config", help="eval config JSON: a file, or a shipped one by name (eval/<name>.json); "
                                         "default eval/<task>.json")
    parser.add_argument("--estimators", help="comma-separated estimator names (default: the config's list); "
                                             "a named estimator that is not implemented is an error")
    parser.add_argument("--trials", type=int, help="trials per estimator (default: the config's)")
    add_jobs_argument(parser)
    parser.add_argument("--set", dest="overrides", action="append", default=[], type=parse_assignment,
                        metavar="KEY=VALUE", help="override a config key, e.g. --set fit.stitch.n_samples=16 "
                                                  "(repeatable; values are JSON or plain strings)")
    parser.add_argument("--out", help="run directory (default runs/eval/<task>)")
    parser.add_argument("--resume", action="store_true", help="keep estimators already finished in --out with the "
                                                              "same settings; resume the denoiser's training")
    parser.add_argument("--no-progress", action="store_true")


def add_jobs_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--jobs", type=int, help="estimators run at once, each in a worker process (default: the "
                                                 "config's jobs)")


def eval_config_from_args(args):
    """The EvalConfig of `args.task` (or `--config`) with `--estimators`, `--trials`, `--jobs` and `--set`
    applied."""
    from stitch_jax.runner import EvalConfig

    path = args.config or paths.EVAL_CONFIGS / f"{args.task}.json"
    config = EvalConfig.load(path)
    if config.task != args.task:
        raise SystemExit(f"{path} is the eval config of task {config.task!r}, not --task {args.task!r}")
    if args.estimators is not None:
        names = [n.strip() for n in args.estimators.split(",") if n.strip()]
        config = config.override("estimators", json.dumps(names))
    if args.trials is not None:
        config = config.override("trials", str(args.trials))
    if args.jobs is not None:
        config = config.override("jobs", str(args.jobs))
    for key, text in args.overrides:
        config = config.override(key, text)
    return config


def _evaluate(args) -> None:
    from stitch_jax import runner

    config = eval_config_from_args(args)
    out = args.out or f"runs/eval/{args.task}"
    state = runner.run_evaluation(config, out, resume=args.resume, strict=args.estimators is not None,
                                  progress=not args.no_progress)
    runner.print_summary(state, out)


def add_rank_arguments(parser: argparse.ArgumentParser) -> None:
    """`--data`, `--policies` (both required), `--task`, `--estimators`, `--trials`, `--gamma`, `--horizon`,
    `--oracle`, `--oracle-rollouts`, `--seed`, `--set`, `--out`, `--no-progress`."""
    from stitch_jax import rank

    parser.add_argument("--data", required=True, help="a D4RL HDF5 file, a Minari dataset directory or an npz")
    parser.add_argument("--policies", required=True, metavar="SPEC",
                        help=f"a Python file (its function {rank.DEFAULT_SPEC_FUNCTION}()), file.py:function or "
                             "module:function, returning (policy, stacked params, names)")
    parser.add_argument("--task", help="a task of stitch_jax.envs (its reset, termination, horizon and γ); without "
                                       "it, initial states are the data's episode starts")
    parser.add_argument("--estimators", default=",".join(rank.DEFAULT_ESTIMATORS),
                        help=f"comma-separated estimator names (default {','.join(rank.DEFAULT_ESTIMATORS)})")
    parser.add_argument("--trials", type=int, default=rank.DEFAULT_TRIALS,
                        help=f"trials per estimator (default {rank.DEFAULT_TRIALS})")
    parser.add_argument("--gamma", type=float, help=f"discount (default: the task's, else {rank.DEFAULT_GAMMA})")
    parser.add_argument("--horizon", type=int, help="evaluation horizon (default: the task's, else the longest "
                                                    "logged episode)")
    parser.add_argument("--oracle", action="store_true", help="with --task: true values from the task's own "
                                                              "rollouts of every policy, and each estimator's metrics")
    parser.add_argument("--oracle-rollouts", type=int, default=256, help="rollouts per policy for --oracle")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--set", dest="overrides", action="append", default=[], type=parse_assignment,
                        metavar="KEY=VALUE", help="a fit keyword, e.g. --set fit.fqe.steps=500, or one of behavior "
                                                  "cloning's, e.g. --set bc.steps=2000 (repeatable; values are "
                                                  "JSON or plain strings)")
    parser.add_argument("--out", default="runs/rank", help="output directory (default runs/rank)")
    parser.add_argument("--no-progress", action="store_true")


def rank_keywords_from_args(args) -> tuple[dict, dict]:
    """({estimator: fit keywords}, behavior-cloning keywords) from `--set fit.NAME.KEY=VALUE` / `bc.KEY=VALUE`."""
    from stitch_jax import runner

    fit, bc = {}, {}
    for key, text in args.overrides:
        parts = key.split(".")
        if len(parts) == 3 and parts[0] == "fit" and all(parts):
            fit.setdefault(parts[1], {})[parts[2]] = runner.parse_value(text)
        elif len(parts) == 2 and parts[0] == "bc" and parts[1]:
            bc[parts[1]] = runner.parse_value(text)
        else:
            raise SystemExit(f"rank --set {key}: expected fit.<estimator>.<keyword>=VALUE or bc.<keyword>=VALUE")
    return fit, bc


def _rank(args) -> None:
    from stitch_jax import rank
    from stitch_jax.data.io import load_transitions

    names = [n.strip() for n in args.estimators.split(",") if n.strip()]
    fit, bc = rank_keywords_from_args(args)
    try:
        data = load_transitions(args.data)
        policy, params, policy_names = rank.load_policy_spec(args.policies)
        state = rank.rank_policies(data, policy, params, policy_names, task=args.task, estimators=names,
                                   trials=args.trials, horizon=args.horizon, gamma=args.gamma, seed=args.seed,
                                   fit=fit, bc_kwargs=bc, oracle=args.oracle,
                                   oracle_rollouts=args.oracle_rollouts, out=args.out, data_source=args.data,
                                   progress=not args.no_progress)
    except (ValueError, TypeError, FileNotFoundError) as err:
        raise SystemExit(f"rank: {err}") from None
    print(rank.results_markdown(state))
    print(f"results: {args.out}/{rank.RESULTS_JSON}, {args.out}/{rank.RESULTS_MD}"
          + (f", figure {state['figure']}" if "figure" in state else ""))
    if not state["estimators"]:
        raise SystemExit("rank: every estimator failed (see above)")


def _demo(args) -> None:
    from stitch_jax.demo import run_demo

    overrides = list(args.overrides) + ([("jobs", str(args.jobs))] if args.jobs is not None else [])
    run_demo(args.out, overrides=overrides, resume=args.resume, progress=not args.no_progress)


def _toy_figures(args) -> None:
    from stitch_jax.toy_figures import write_toy_figures

    write_toy_figures(args.out_dir, seed=args.seed, tiny=args.tiny, progress=not args.no_progress)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="stitch_jax", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)

    train = sub.add_parser("train", help="train a trajectory diffusion model from a JSON config")
    train.add_argument("--config", required=True,
                       help="DiffusionConfig JSON: a file, or a shipped one by name (denoisers/<name>.json)")
    train.add_argument("--run-dir", required=True, help="directory for checkpoints and logs")
    train.set_defaults(func=_train)

    export = sub.add_parser("export-denoiser", help="write a trained denoiser's EMA model alone (for sampling; "
                                                    "loads like its run directory, cannot resume training)")
    export.add_argument("run_dir", help="training run directory (its latest checkpoint is exported)")
    export.add_argument("out", help="directory to create; the model goes to OUT/model/")
    export.add_argument("--complete", action="store_true", help="refuse a run whose training has not finished")
    export.set_defaults(func=_export_denoiser)

    suite = sub.add_parser("suite", help="build a benchmark suite (policy ladder, behavior policy, oracle)")
    add_suite_arguments(suite)
    suite.set_defaults(func=_suite)

    evaluate = sub.add_parser("evaluate", help="run estimators on a suite; results.json/.md and figures")
    add_evaluate_arguments(evaluate)
    evaluate.set_defaults(func=_evaluate)

    rank = sub.add_parser("rank", help="estimate and rank your own policies on your own logged data (D4RL, Minari, "
                                       "npz); results.json/.md and a bar chart")
    add_rank_arguments(rank)
    rank.set_defaults(func=_rank)

    demo = sub.add_parser("demo", help="STITCH-OPE and every baseline on the CPU pendulum suite (runs/demo)")
    demo.add_argument("--out", default="runs/demo", help="run directory (started afresh unless --resume)")
    demo.add_argument("--set", dest="overrides", action="append", default=[], type=parse_assignment,
                      metavar="KEY=VALUE", help="override a key of the shipped eval/pendulum.json")
    demo.add_argument("--resume", action="store_true", help="keep estimators finished in --out")
    add_jobs_argument(demo)
    demo.add_argument("--no-progress", action="store_true")
    demo.set_defaults(func=_demo)

    toy = sub.add_parser("toy-figures", help="train the 2-D toy models and write their two PNGs")
    toy.add_argument("--out-dir", default="experiments/results", help="directory of the PNGs (default "
                                                                      "experiments/results)")
    toy.add_argument("--seed", type=int, default=0)
    toy.add_argument("--tiny", action="store_true", help="tiny sizes, a smoke run")
    toy.add_argument("--no-progress", action="store_true")
    toy.set_defaults(func=_toy_figures)
    return parser


def main(argv=None) -> None:
    args = build_parser().parse_args(argv)
    args.func(args)

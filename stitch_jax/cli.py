"""`python -m stitch_jax <command>`: the entry points behind the Makefile targets.

This is the only module that reads files named on a command line; each subcommand hands off to library code.
"""

import argparse
import pathlib
import runpy
import sys


def _train(args) -> None:
    from stitch_jax.diffusion.train import train_from_config_file

    train_from_config_file(args.config, args.run_dir)


def _suite(args) -> None:
    from stitch_jax.envs.suite import build_suite_cli

    build_suite_cli(args)


def _demo(args) -> None:
    from stitch_jax.demo import main as demo_main

    demo_main(args)


def _toy_figures(args) -> None:
    script = pathlib.Path(__file__).resolve().parent.parent / "experiments" / "toy_figures.py"
    if not script.exists():
        raise SystemExit(f"toy figure script not found at {script} (run from a source checkout)")
    sys.argv = [str(script)]
    runpy.run_path(str(script), run_name="__main__")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="stitch_jax", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)

    train = sub.add_parser("train", help="train a trajectory diffusion model from a JSON config")
    train.add_argument("--config", required=True, help="path to experiments/configs/<name>.json")
    train.add_argument("--run-dir", required=True, help="directory for checkpoints and logs")
    train.set_defaults(func=_train)

    suite = sub.add_parser("suite", help="build a benchmark suite (policy ladder, behavior policy, oracle)")
    from stitch_jax.envs.suite import add_suite_arguments

    add_suite_arguments(suite)
    suite.set_defaults(func=_suite)

    demo = sub.add_parser("demo", help="end-to-end STITCH-OPE on the CPU demo task")
    from stitch_jax.demo import add_demo_arguments

    add_demo_arguments(demo)
    demo.set_defaults(func=_demo)

    toy = sub.add_parser("toy-figures", help="write the two toy PNGs under experiments/results/")
    toy.set_defaults(func=_toy_figures)
    return parser


def main(argv=None) -> None:
    args = build_parser().parse_args(argv)
    args.func(args)

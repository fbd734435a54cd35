"""The evaluation runner under several settings of one suite, in one process: the behavior dataset is regenerated
once for all of them (on the 2-core CPU a hopper dataset takes ~7 min, a STITCH-OPE run with 8 samples ~5).

Each setting is a name and `--set`-style overrides applied on top of the common ones; it runs
`runner.run_evaluation` into OUT/<name>/ with `resume` (a finished setting is kept), and its first row of
results.md is printed and appended to OUT/sweep.md:

    PYTHONPATH=. .venv/bin/python experiments/sweeps/switch_sweep.py --task hopper --estimators stitch --trials 1 \\
        --set seed=1 --set fit.stitch.n_samples=8 --set fit.stitch.diffusion=.gpu-state/denoiser_hopper_s1 \\
        --set 'fit.stitch.diffusion_overrides={}' --out runs/switches_cpu/hopper \\
        --setting default --setting 'refscore|fit.stitch.score_mode="reference"'

`--setting 'NAME|KEY=VALUE|KEY=VALUE ...'` (repeatable, run in order; NAME alone = the common settings; a setting
that raises gets a FAILED row and the sweep goes on). The common arguments are those of `python -m stitch_jax
evaluate`. With `--share-denoiser`, each distinct STITCH-OPE denoiser (seed, `fit.stitch.diffusion`,
`fit.stitch.diffusion_overrides`) is trained once, by the first setting that needs it, into
OUT/<that setting>/stitch/denoiser, and every later setting with the same three loads it from there; so settings
over several seeds (`--setting 'a_s2|seed=2'`) train one denoiser per seed.
"""

import argparse
import json
import pathlib

from stitch_jax import cli, paths, runner
from stitch_jax.suites.load import load_suite


def parse_setting(text: str) -> tuple:
    """'NAME|KEY=VALUE|...' -> (NAME, [(KEY, VALUE), ...])."""
    name, *assignments = [part.strip() for part in text.split("|")]
    if not name or "/" in name:
        raise argparse.ArgumentTypeError(f"--setting needs a name without '/' first, got {text!r}")
    return name, [cli.parse_assignment(a) for a in assignments if a]


def first_table_rows(markdown: str) -> list:
    """The body rows (header and rule dropped) of the first markdown table in `markdown`; none without a table."""
    lines = markdown.splitlines()
    start = next((i for i, line in enumerate(lines) if line.startswith("|")), None)
    if start is None:
        return []
    end = next((i for i in range(start, len(lines)) if not lines[i].startswith("|")), len(lines))
    return lines[start + 2:end]


def shared_denoiser(config: runner.EvalConfig, trainer: runner.EvalConfig,
                    trainer_dir: pathlib.Path) -> runner.EvalConfig:
    """`config` loading the STITCH-OPE denoiser trained by the `trainer` setting's run in `trainer_dir`, when both
    train the same one (`denoiser_identity`) and the trainer trains it (its diffusion is a config file, not an
    already trained run directory); else `config` unchanged."""
    mine = config.fit.get("stitch", {})
    if denoiser_identity(config) != denoiser_identity(trainer) or "diffusion" not in mine \
            or not paths.resolve(mine["diffusion"]).is_file():
        return config
    stitch = {**mine, "diffusion": str(trainer_dir / "stitch" / "denoiser"), "diffusion_overrides": {}}
    return config.replace(fit={**config.fit, "stitch": stitch})


def denoiser_identity(config: runner.EvalConfig) -> str:
    """What decides a setting's trained STITCH-OPE denoiser: its seed, diffusion and diffusion_overrides (JSON)."""
    stitch = config.fit.get("stitch", {})
    return json.dumps([config.seed, stitch.get("diffusion"), stitch.get("diffusion_overrides")], sort_keys=True)


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    cli.add_evaluate_arguments(p)
    p.add_argument("--setting", dest="settings", action="append", required=True, type=parse_setting,
                   help="'NAME|KEY=VALUE|...' (repeatable)")
    p.add_argument("--share-denoiser", action="store_true",
                   help="later settings load the STITCH-OPE denoiser that the first setting trained")
    p.add_argument("--data-cache", type=pathlib.Path,
                   help="a folder of generated datasets: the sweep's dataset is loaded from "
                        "<task>_d<dataset_seed>_n<dataset_transitions>.npz there when it exists, else saved there")
    return p.parse_args(argv)


def setting_configs(args) -> tuple:
    """(the common eval config, {setting name: its eval config}) of parsed arguments; SystemExit for settings that
    share a name or change the shared dataset."""
    names = [name for name, _ in args.settings]
    if len(set(names)) != len(names):
        raise SystemExit(f"--setting names must differ, got {names}")
    common = cli.eval_config_from_args(args)
    configs = {}
    for name, assignments in args.settings:
        config = common
        for key, text in assignments:
            config = config.override(key, text)
        for key in ("task", "dataset_transitions", "dataset_seed"):
            if getattr(config, key) != getattr(common, key):
                raise SystemExit(f"--setting {name!r} changes {key!r}: the settings share one dataset; set it with "
                                 f"--set for all of them")
        configs[name] = config
    return common, configs


def check(argv=None) -> list:
    """`argv` parsed and validated as `main` does, without running anything: the eval config of every setting."""
    return list(setting_configs(parse_args(argv))[1].values())


def main(argv=None):
    args = parse_args(argv)
    common, configs = setting_configs(args)
    out = pathlib.Path(args.out or f"runs/switch_sweep/{args.task}")
    out.mkdir(parents=True, exist_ok=True)
    suite = load_suite(common.task, common.suite_root)
    data = runner.cached_dataset(suite, common, args.data_cache)
    trainers = {}  # denoiser_identity -> the name of the first setting that trains that denoiser
    for name, config in configs.items():
        trainer = trainers.setdefault(denoiser_identity(config), name)
        if args.share_denoiser and trainer != name:
            config = shared_denoiser(config, configs[trainer], out / trainer)
        print(f"== {name}", flush=True)
        try:
            runner.run_evaluation(config, out / name, suite=suite, data=data, resume=True,
                                  strict=args.estimators is not None, progress=not args.no_progress)
        except Exception as err:  # one setting's failure (e.g. a refused combination) does not stop the others
            rows = [f"| FAILED: {type(err).__name__}: {str(err).splitlines()[0]} |"]
        else:  # a run that records failures (keep_going) instead of raising has a FAILED row per estimator
            results = out / name / runner.RESULTS_JSON
            failed = json.loads(results.read_text()).get("failed", {}) if results.is_file() else {}
            rows = first_table_rows((out / name / "results.md").read_text()) + [
                f"| {estimator} FAILED: {message.splitlines()[0]} |" for estimator, message in failed.items()]
        with open(out / "sweep.md", "a") as f:
            for row in rows:
                print(f"| {name} {row[2:]}", file=f)
                print(f"| {name} {row[2:]}", flush=True)


if __name__ == "__main__":
    main()

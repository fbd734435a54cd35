"""Check the commands that the GPU scripts would run, without running them (the CPU dry run of
experiments/gpu/run_queue.sh, DRY=1): their arguments with the scripts' own parsers, the eval configs they build,
and those configs' fit keywords.

    python3 experiments/gpu/check_calls.py CALLS

Each line of CALLS is what `step` (experiments/gpu/lib.sh) recorded: ENTRY, tab, STEP, tab, then the command's
words, each ended by \\x1f. A command is `[env VAR=VALUE ...] python3 SCRIPT ARGS...` or `python3 -m stitch_jax
SUBCOMMAND ARGS...`. For a script, `SCRIPT.check(ARGS)` parses and validates ARGS as the script's `main` would and
returns the eval configs it would run; for `stitch_jax evaluate` the config is built as the CLI builds it. Each
config's `fit.<estimator>` settings are then checked: keyword names the estimator's `fit` accepts (and its
constructor, for the estimators whose `fit` passes `**kwargs` on to it), GuidanceConfig and SamplerConfig fields
and values, the diffusion config file with its `diffusion_overrides`, and a sampler's steps against that
denoiser's D. Prints one line per command and exits 1 if any failed.
"""

import importlib.util
import inspect
import pathlib
import sys
import traceback

ROOT = pathlib.Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

RUNNER_PASSES = {"task", "behavior", "progress"}
"""Keywords the runner passes to every estimator's `fit` itself (a setting may not repeat them)."""


def load_script(path: str, cache: dict):
    """The module of the script at `path` (relative to the repository root), imported once."""
    if path not in cache:
        spec = importlib.util.spec_from_file_location(pathlib.Path(path).stem, ROOT / path)
        if spec is None:
            raise FileNotFoundError(f"no Python script at {path}")
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        if not callable(getattr(module, "check", None)):
            raise AttributeError(f"{path} has no check(argv) for the dry run")
        cache[path] = module
    return cache[path]


def accepted_keywords(cls) -> set | None:
    """Keyword names a `fit.<name>` setting may give `cls.fit`, or None when any name is accepted."""
    fit = inspect.signature(cls.fit).parameters
    named = [n for n, p in fit.items() if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)]
    positional = {n for n, p in fit.items() if p.kind == p.POSITIONAL_OR_KEYWORD}
    names = set(named) - positional - RUNNER_PASSES
    extra = [n for n, p in fit.items() if p.kind == p.VAR_KEYWORD]
    if not extra:
        return names
    if extra != ["kwargs"]:  # FQE's **critic_kwargs, DRE's **hyperparameters: checked by their own configs
        return None
    init = inspect.signature(cls.__init__).parameters
    if any(p.kind == p.VAR_KEYWORD for p in init.values()):
        return None
    return (names | {n for n, p in init.items() if p.kind == p.KEYWORD_ONLY}) - RUNNER_PASSES


def check_fit(name: str, cls, settings: dict) -> None:
    from stitch_jax import runner
    from stitch_jax.diffusion.guidance import GuidanceConfig
    from stitch_jax.estimators.stitch_preset import get_preset
    from stitch_jax.diffusion.sampler import SamplerConfig

    accepted = accepted_keywords(cls)
    unknown = sorted(set(settings) - {"diffusion_overrides"} - accepted) if accepted is not None else []
    if unknown:
        raise ValueError(f"fit.{name}: {cls.__name__}.fit takes no keyword {', '.join(unknown)}; it takes "
                         f"{', '.join(sorted(accepted))}")
    if isinstance(settings.get("guidance"), dict):
        GuidanceConfig(**settings["guidance"])
    sampler = SamplerConfig.from_dict(settings["sampler"]) if isinstance(settings.get("sampler"), dict) else None
    spec, overrides = settings.get("diffusion"), settings.get("diffusion_overrides")
    if isinstance(spec, str) and spec not in runner.ESTIMATOR_NAMES and spec.endswith(".json"):
        preset = get_preset(settings["preset"]) if settings.get("preset") else None
        diffusion = runner.diffusion_config(spec, overrides, preset)
        if sampler is not None:
            sampler.n_steps(diffusion.n_diffusion_steps)
    elif overrides and not isinstance(spec, str):
        raise ValueError(f"fit.{name}.diffusion_overrides needs fit.{name}.diffusion to be a config path")


def check_config(config) -> None:
    """Every estimator's fit settings of `config` (an EvalConfig or its dict) checked against its class."""
    from stitch_jax import runner

    config = runner.as_eval_config(config)
    classes = runner.estimator_classes()
    for name in config.estimators:
        check_fit(name, classes[name], config.fit.get(name, {}))


def configs_of(words: list, cache: dict) -> list:
    """The eval configs that the command `words` would run, from its own argument checks."""
    while words and (words[0] == "env" or "=" in words[0]):
        words = words[1:]
    if not words or pathlib.Path(words[0]).name not in ("python3", "python"):
        raise ValueError(f"not a python3 command: {' '.join(words)}")
    if words[1:3] == ["-m", "stitch_jax"]:
        from stitch_jax import cli

        args = cli.build_parser().parse_args(words[3:])
        return [cli.eval_config_from_args(args)] if args.command == "evaluate" else []
    return load_script(words[1], cache).check(words[2:])


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 1:
        raise SystemExit(__doc__)
    cache, failed, lines = {}, 0, pathlib.Path(argv[0]).read_text().splitlines()
    for line in lines:
        entry, step, command = line.split("\t", 2)
        words = command.split("\x1f")[:-1]
        try:
            configs = configs_of(words, cache)
            for config in configs:
                check_config(config)
        except (Exception, SystemExit) as err:
            failed += 1
            detail = "".join(traceback.format_exception_only(type(err), err)).strip()
            print(f"FAILED {entry} / {step}: {detail}\n    {' '.join(words)}", flush=True)
        else:
            print(f"ok {entry} / {step}: {len(configs)} eval config(s)", flush=True)
    print(f"{len(lines) - failed} of {len(lines)} commands check out")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())

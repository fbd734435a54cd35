"""The evaluation runner: one suite, one shared oracle, the same data, horizon and γ for every estimator.

`run_evaluation(config, run_dir)` loads the suite of `config["task"]`, regenerates its behavior dataset once, and
for each selected estimator: fits it (`Cls.fit(data, suite.policy, key, task=, behavior=, horizon=, gamma=,
progress=, **config["fit"][name])`), compiles and runs `estimate` on every target policy for `trials` trials, and
scores the estimates against the suite's oracle (`stitch_jax.metrics.summarize`). After each estimator it rewrites

    run_dir/results.json   per-policy per-trial estimates, metrics, fit / compile / estimate seconds and the device
                           that measured them, settings, versions, device, skipped estimators
    run_dir/results.md     one row per estimator: Log-RMSE, Spearman, Regret@1 (mean ± SE over trials; the best
                           of each column in bold, whichever estimator it is), then the per-policy means
    run_dir/figures/       scatter_<name>.png (estimate vs oracle, y = x) and, for estimators with a
                           `rollouts(target_params, key)` method, rollouts_<name>.png (generated beside real
                           rollouts of the same target policy)

so a run cut short keeps what finished; `resume=True` skips estimators already finished with the same settings,
and a denoiser trained here resumes from its checkpoint under `run_dir/<name>/denoiser`.

Parallel runs: with `jobs` N > 1, up to N estimators run at once, each in a worker process (spawned, one
ProcessPoolExecutor; started longest first, `LONGEST_FIRST`; single-threaded XLA when the workers fill the CPU
cores, `SINGLE_THREADED_XLA`); the worker fits, evaluates and draws one estimator and sends its log lines to the
parent, which writes the results as each estimator finishes. Every estimator has its own keys (below), so the
estimates are those of the sequential run (jobs 1, the default); the files list the estimators in config order
either way. When one fails, no other starts, the running ones finish (and are saved), and then the error is
raised; with `keep_going` (sequential or parallel) the failure is recorded and the run goes on with the other
estimators, ending normally (a long GPU benchmark keeps what the others measure; results.md lists the failure).
(The workers import the main module: a script that runs jobs > 1 needs `if __name__ == "__main__":`.)

Config (JSON; `DEFAULTS` lists every key): task, suite_root, seed, trials, top_k, dataset_transitions (None: the
suite's recipe), dataset_seed (None: the suite's own dataset stream, the data every committed result used; an
int k: another behavior dataset of the same policy, drawn from `fold_in(stream_key(recipe seed, "dataset"), k + 1)`,
for tuning on data other than the reported dataset), estimators (names, in order), fit ({name: fit keywords}),
figures ({rollout_samples, rollout_dims}), jobs (estimators run at once, default 1), keep_going (bool, default
false: see above), description. Fit keywords are JSON, converted for every estimator where they name a model:
`diffusion` as a path to a DiffusionConfig JSON (trained here, resumable; `diffusion_overrides` replaces fields)
or to a trained run directory (loaded), or the name of an estimator earlier in the run whose denoiser is reused
(e.g. DWM on STITCH's window model: `"diffusion": "stitch"`, jobs 1 only); `guidance` as a dict of GuidanceConfig
fields and `sampler` as a dict of SamplerConfig fields (e.g. `{"method": "ddim", "steps": 8}`). `preset` (e.g.
`"original"`, `stitch_jax.estimators.stitch_preset`) is passed on to the estimator's fit, and its DiffusionConfig
fields are set in a denoiser trained here from a config path; a field that the config file, `diffusion_overrides`,
`guidance` or `sampler` names with another value than the preset's is a ValueError.

Keys: one run seed (it does not change the dataset: `dataset_seed` does); estimator `name` uses
`fold_in(PRNGKey(seed), crc32(name))`, split by purpose (fit, estimate, denoiser, figures) with `fold_in`, so its
numbers do not depend on which other estimators are selected.
"""

from __future__ import annotations

import concurrent.futures
import copy
import importlib
import inspect
import json
import math
import multiprocessing
import os
import pathlib
import pkgutil
import platform
import queue
import subprocess
import sys
import time
import zlib

import jax
import numpy as np

from stitch_jax import paths

ESTIMATOR_NAMES = ("stitch", "naive", "pdis", "wpdis", "fqe", "dr", "dre", "mbr", "pgd", "dwm")
"""Every estimator the runner knows, in table order; each resolves to the class in `stitch_jax.estimators` whose
`name` attribute it is."""

DEFAULTS = {
    "description": "",
    "task": None,
    "suite_root": "experiments/suite",
    "seed": 0,
    "trials": 5,
    "top_k": 2,
    "dataset_transitions": None,
    "dataset_seed": None,
    "estimators": list(ESTIMATOR_NAMES),
    "fit": {},
    "figures": {"rollout_samples": 4, "rollout_dims": [0, 1, 2]},
    "jobs": 1,
    "keep_going": False,
}
RUN_KEYS = ("task", "seed", "trials", "top_k", "dataset_transitions", "dataset_seed")
"""Settings shared by every estimator of a run: a resumed run must match them."""
METRICS = (("log_rmse", "Log-RMSE", min), ("spearman", "Spearman", max), ("regret_at_1", "Regret@1", min))
"""results.md columns: summary key, header, and which end is best."""
RESULTS_JSON, RESULTS_MD, FIGURES = "results.json", "results.md", "figures"
PURPOSE = {"fit": 0, "estimate": 1, "denoiser": 2, "figures": 3}
LONGEST_FIRST = ("stitch", "dwm", "pgd", "dr", "dre", "fqe", "mbr")
"""With jobs > 1, estimators start in this order (longest first, as measured on the CPU pendulum demo), then the
others in config order."""
SINGLE_THREADED_XLA = "--xla_cpu_multi_thread_eigen=false"
"""XLA_FLAGS of the workers when there are at least as many as CPU cores: one thread each shares the cores better
than several each (nine pendulum baselines, 2 workers on a shared 2-core machine: 92 s instead of 134-167 s)."""


class EstimatorUnavailable(LookupError):
    """A known estimator name whose class is not in this checkout's `stitch_jax.estimators` (not written yet)."""


# ---------------------------------------------------------------------------------------------- configuration
def load_config(path) -> dict:
    """The JSON config at `path` merged onto `DEFAULTS` and validated (`validate_config`)."""
    with open(path) as f:
        raw = json.load(f)
    if not isinstance(raw, dict):
        raise ValueError(f"{path}: an eval config must be a JSON object, got {type(raw).__name__}")
    return validate_config(merge_config(raw))


def merge_config(raw: dict) -> dict:
    """`DEFAULTS` with `raw`'s keys on top (nested dicts merged one level: `figures`); unknown keys -> ValueError."""
    unknown = sorted(set(raw) - set(DEFAULTS))
    if unknown:
        raise ValueError(f"unknown eval config key(s) {', '.join(map(repr, unknown))}; known: {', '.join(DEFAULTS)}")
    config = copy.deepcopy(DEFAULTS)
    for key, value in raw.items():
        if key == "figures" and isinstance(value, dict):
            bad = sorted(set(value) - set(DEFAULTS["figures"]))
            if bad:
                raise ValueError(f"unknown figures key(s) {', '.join(map(repr, bad))}; known: "
                                 f"{', '.join(DEFAULTS['figures'])}")
            config["figures"].update(copy.deepcopy(value))
        else:
            config[key] = copy.deepcopy(value)
    return config


def _positive_int(config, key):
    value = config[key]
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"eval config {key!r} must be a positive int, got {value!r}")


def validate_config(config: dict) -> dict:
    """Check types and names of a merged config; returns it. ValueError names the offending key."""
    if not isinstance(config.get("task"), str) or not config["task"]:
        raise ValueError(f"eval config 'task' must name a suite (e.g. 'pendulum'), got {config.get('task')!r}")
    for key in ("trials", "top_k", "jobs"):
        _positive_int(config, key)
    if not isinstance(config["keep_going"], bool):
        raise ValueError(f"eval config 'keep_going' must be true or false, got {config['keep_going']!r}")
    if isinstance(config["seed"], bool) or not isinstance(config["seed"], int):
        raise ValueError(f"eval config 'seed' must be an int, got {config['seed']!r}")
    if config["dataset_transitions"] is not None:
        _positive_int(config, "dataset_transitions")
    seed = config["dataset_seed"]
    if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int) or seed < 0):
        raise ValueError(f"eval config 'dataset_seed' must be null or an int >= 0, got {seed!r}")
    names = config["estimators"]
    if isinstance(names, str) or not isinstance(names, list) or not names:
        raise ValueError(f"eval config 'estimators' must be a non-empty list of names, got {names!r}")
    if len(set(names)) != len(names):
        raise ValueError(f"eval config 'estimators' lists a name twice: {names}")
    if not isinstance(config["fit"], dict) or not all(isinstance(v, dict) for v in config["fit"].values()):
        raise ValueError("eval config 'fit' must map estimator names to dicts of fit keywords")
    for name in names:
        spec = config["fit"].get(name, {}).get("diffusion")
        if isinstance(spec, str) and spec in ESTIMATOR_NAMES:
            if spec not in names or names.index(spec) > names.index(name):
                raise ValueError(f"fit.{name}.diffusion = {spec!r} reuses the denoiser of estimator {spec!r}: list "
                                 f"{spec!r} before {name!r} in 'estimators'")
            if config["jobs"] > 1:
                raise ValueError(f"fit.{name}.diffusion = {spec!r} reuses another estimator's denoiser, which needs "
                                 f"jobs 1 (got jobs {config['jobs']})")
    figures = config["figures"]
    if isinstance(figures["rollout_samples"], bool) or not isinstance(figures["rollout_samples"], int) \
            or figures["rollout_samples"] < 0:
        raise ValueError(f"figures.rollout_samples must be an int >= 0, got {figures['rollout_samples']!r}")
    if not isinstance(figures["rollout_dims"], list) or not all(
            isinstance(d, int) and not isinstance(d, bool) and d >= 0 for d in figures["rollout_dims"]):
        raise ValueError(f"figures.rollout_dims must be a list of state indices, got {figures['rollout_dims']!r}")
    return config


def parse_value(text: str, current=None):
    """`--set` value text as JSON (numbers, true/false, null, lists, dicts), else the plain string; converted to
    the type of `current` when there is one (int -> float allowed, a str stays a str), else TypeError/ValueError."""
    try:
        value = json.loads(text)
    except json.JSONDecodeError:
        value = text
    if current is None or value is None:
        return value
    if isinstance(current, str):
        return text
    if isinstance(current, bool):
        if not isinstance(value, bool):
            raise ValueError(f"expected true or false, got {text!r}")
        return value
    if isinstance(current, float) and isinstance(value, (int, float)) and not isinstance(value, bool):
        return float(value)
    if isinstance(current, int) and isinstance(value, int) and not isinstance(value, bool):
        return value
    if isinstance(current, (list, dict)) and isinstance(value, type(current)):
        return value
    raise ValueError(f"expected a {type(current).__name__} like {json.dumps(current)}, got {text!r}")


def _guidance_fields() -> set:
    import dataclasses

    from stitch_jax.diffusion.guidance import GuidanceConfig

    return {f.name for f in dataclasses.fields(GuidanceConfig)}


def apply_override(config: dict, dotted: str, text: str) -> dict:
    """A copy of `config` with the nested key `dotted` ("fit.stitch.n_samples") set to `parse_value(text)`.

    Every key along the path must exist (ValueError naming the unknown one and the known ones), except the last
    key under `fit.<estimator>`, which may add a new fit keyword, and a GuidanceConfig field under
    `fit.<estimator>.guidance`; `fit.<estimator>` itself may be new for a known estimator. The result is validated
    again.
    """
    parts = dotted.split(".")
    if not dotted or any(not p for p in parts):
        raise ValueError(f"--set key {dotted!r} must be dotted names like fit.stitch.n_samples")
    config = copy.deepcopy(config)
    node, where = config, []
    for i, part in enumerate(parts):
        last = i == len(parts) - 1
        if not isinstance(node, dict):
            raise ValueError(f"--set {dotted}: {'.'.join(where)} is a {type(node).__name__}, not a section")
        if part not in node:
            if where == ["fit"] and part in (ESTIMATOR_NAMES + tuple(config["estimators"])):
                node[part] = {}
            elif not (len(where) == 2 and where[0] == "fit" and last) and not (
                    last and len(where) == 3 and where[0] == "fit" and where[2] == "guidance"
                    and part in _guidance_fields()):
                section = ".".join(where) or "the top level"
                raise ValueError(f"--set {dotted}: unknown key {part!r} in {section}; known: "
                                 f"{', '.join(map(str, node)) or '(none)'}")
        if last:
            try:
                node[part] = parse_value(text, node.get(part))
            except ValueError as err:
                raise ValueError(f"--set {dotted}={text}: {err}") from None
        else:
            node = node[part]
        where.append(part)
    return validate_config(config)


# ---------------------------------------------------------------------------------------------- estimators
def estimator_classes() -> dict:
    """{name: class} of every estimator class in `stitch_jax.estimators` (imports its modules; a class counts when
    it has a `fit` classmethod and a `name` attribute of its own)."""
    import stitch_jax.estimators as package

    found = {}
    for info in pkgutil.iter_modules(package.__path__):
        module = importlib.import_module(f"{package.__name__}.{info.name}")
        for _, cls in inspect.getmembers(module, inspect.isclass):
            if cls.__module__ == module.__name__ and "name" in vars(cls) and callable(getattr(cls, "fit", None)):
                found.setdefault(vars(cls)["name"], cls)
    return found


def resolve_estimator(name: str, registry: dict | None = None):
    """The class for estimator `name`: from `registry` when given there, else from `stitch_jax.estimators`.

    ValueError for a name the runner does not know, EstimatorUnavailable for a known one not implemented here.
    """
    if registry and name in registry:
        return registry[name]
    if name not in ESTIMATOR_NAMES:
        raise ValueError(f"unknown estimator {name!r}; known: {', '.join(ESTIMATOR_NAMES)}")
    classes = estimator_classes()
    if name not in classes:
        raise EstimatorUnavailable(f"estimator {name!r} is not implemented in this checkout's stitch_jax.estimators "
                                   f"(found: {', '.join(sorted(classes)) or 'none'})")
    return classes[name]


def dataset_key(suite, dataset_seed):
    """The key of the behavior dataset: None for the suite's own stream (`Suite.dataset`'s default), else
    `fold_in(stream_key(recipe seed, "dataset"), dataset_seed + 1)`."""
    from stitch_jax.suites.recipe import stream_key

    if dataset_seed is None:
        return None
    return jax.random.fold_in(stream_key(suite.recipe["seed"], "dataset"), int(dataset_seed) + 1)


def config_dataset(suite, config: dict):
    """The behavior dataset of a merged eval config: `config["dataset_transitions"]` rows of the stream that
    `config["dataset_seed"]` selects (`dataset_key`)."""
    return suite.dataset(config["dataset_transitions"], key=dataset_key(suite, config["dataset_seed"]))


def estimator_key(seed: int, name: str, purpose: str):
    """The key of `purpose` ("fit", "estimate", "denoiser", "figures") for estimator `name` under run `seed`."""
    base = jax.random.fold_in(jax.random.PRNGKey(seed), zlib.crc32(name.encode()) & 0x7FFFFFFF)
    return jax.random.fold_in(base, PURPOSE[purpose])


def _denoiser(spec, overrides, data, key, work_dir: pathlib.Path, progress: bool, preset=None) -> tuple:
    """A TrainedDiffusion from a DiffusionConfig JSON path (trained in `work_dir`, resuming its checkpoint, or the
    model exported there by `stitch_jax export-denoiser` once fully trained) or a trained run directory; returns
    (model, {"train_s", "resumed_from_step"}). `preset` (a StitchPreset or None): its diffusion fields are set in
    the config read from the path (one the file or `overrides` sets otherwise is a ValueError)."""
    from stitch_jax import checkpoint
    from stitch_jax.diffusion.config import DiffusionConfig
    from stitch_jax.diffusion.train import (MODEL_DIR, latest_checkpoint, load_exported_diffusion,
                                            load_trained_diffusion, train_diffusion)

    path = paths.resolve(spec)
    if path.is_dir():
        if overrides:
            raise ValueError(f"diffusion_overrides given for the trained run directory {path}")
        return load_trained_diffusion(path), {"train_s": 0.0, "resumed_from_step": None, "loaded_from": str(path)}
    if not path.is_file():
        raise FileNotFoundError(f"diffusion config {spec!r} not found (looked at {path})")
    raw = json.loads(path.read_text())
    raw.pop("task", None)
    raw.pop("data", None)
    raw.update(overrides or {})
    if preset is not None:
        preset.check("diffusion", raw, f"{spec} (with diffusion_overrides): ")
        raw.update(preset.diffusion)
    config = DiffusionConfig.from_dict(raw)
    latest = latest_checkpoint(work_dir)
    if latest is None:
        exported = load_exported_diffusion(work_dir, config, data)
        if exported is not None:
            return exported, {"train_s": 0.0, "resumed_from_step": None, "loaded_from": str(work_dir / MODEL_DIR)}
    resumed = None if latest is None else int(checkpoint.restore(latest)[1]["step"])
    started = time.perf_counter()
    model = train_diffusion(config, data, key, run_dir=work_dir, resume=True, progress=progress)
    return model, {"train_s": time.perf_counter() - started, "resumed_from_step": resumed}


def fit_keywords(name: str, settings: dict, data, seed: int, work_dir: pathlib.Path, progress: bool) -> tuple:
    """`settings` (JSON fit keywords) with `diffusion` / `guidance` / `sampler` turned into objects; returns
    (kwargs, info). A `preset` stays a name for the fit, after its conflicts with the JSON are checked."""
    from stitch_jax.diffusion.guidance import GuidanceConfig
    from stitch_jax.diffusion.sampler import SamplerConfig
    from stitch_jax.estimators.stitch_preset import get_preset

    kwargs, info = dict(settings), {}
    preset = None if kwargs.get("preset") is None else get_preset(kwargs["preset"])
    if preset is not None:
        for section in ("guidance", "sampler"):
            if isinstance(kwargs.get(section), dict):
                preset.check(section, kwargs[section], f"fit.{name}.{section}.")
    overrides = kwargs.pop("diffusion_overrides", None)
    spec = kwargs.get("diffusion")
    if isinstance(spec, str) and spec in ESTIMATOR_NAMES:
        from stitch_jax.diffusion.train import has_trained_diffusion

        trained = work_dir.parent / spec / "denoiser"
        found = has_trained_diffusion(trained)
        if overrides or not found:
            raise ValueError(f"fit.{name}.diffusion = {spec!r} reuses the denoiser that estimator {spec!r} trained "
                             f"in this run ({trained}, {'found' if found else 'not found'}): "
                             f"run {spec!r} before {name!r}, without diffusion_overrides")
        kwargs["diffusion"] = str(trained)
    if isinstance(kwargs.get("diffusion"), str):
        kwargs["diffusion"], info["denoiser"] = _denoiser(kwargs["diffusion"], overrides, data,
                                                          estimator_key(seed, name, "denoiser"),
                                                          work_dir / "denoiser", progress, preset)
    elif overrides:
        raise ValueError(f"fit.{name}.diffusion_overrides needs fit.{name}.diffusion to be a config path")
    if isinstance(kwargs.get("guidance"), dict):
        kwargs["guidance"] = GuidanceConfig(**kwargs["guidance"])
    if isinstance(kwargs.get("sampler"), dict):
        kwargs["sampler"] = SamplerConfig.from_dict(kwargs["sampler"])
    return kwargs, info


def _horizon_keywords(cls, oracle: dict, settings: dict) -> dict:
    """The oracle's horizon and γ in the estimator's own keywords (StitchOPE: T_gen), unless the config sets them."""
    names = ({"horizon": "T_gen", "gamma": "gamma"} if "T_gen" in inspect.signature(cls.__init__).parameters
             else {"horizon": "horizon", "gamma": "gamma"})
    return {kw: oracle[what] for what, kw in names.items() if kw not in settings and what in oracle}


# ---------------------------------------------------------------------------------------------- results
def versions() -> dict:
    """Versions of Python, jax, jaxlib, flax, optax, numpy, stitch_jax, and the git commit when in a checkout."""
    import stitch_jax

    out = {"python": platform.python_version(), "stitch_jax": stitch_jax.__version__}
    for module in ("jax", "jaxlib", "flax", "optax", "numpy"):
        try:
            out[module] = importlib.import_module(module).__version__
        except ImportError:
            out[module] = None
    try:
        out["git_commit"] = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=10,
                                           cwd=pathlib.Path(__file__).resolve().parent).stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        out["git_commit"] = None
    return out


def device() -> dict:
    """The default jax backend and its first device, plus the host's CPU count."""
    first = jax.devices()[0]
    return {"backend": jax.default_backend(), "device": getattr(first, "device_kind", str(first)),
            "n_devices": jax.device_count(), "host": platform.node(), "cpu_count": os.cpu_count()}


def _write_atomic(path: pathlib.Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def _fmt(stat: dict) -> str:
    mean, se = stat["mean"], stat["se"]
    if not math.isfinite(mean):
        return "n/a"
    return f"{mean:.3f} ± {se:.3f}" if math.isfinite(se) else f"{mean:.3f}"


def best_rows(records: list) -> dict:
    """{metric key: set of row indices whose mean is the best of the column} (ties all best; NaN never best)."""
    best = {}
    for key, _, pick in METRICS:
        means = [r["metrics"][key]["mean"] for r in records]
        finite = [m for m in means if math.isfinite(m)]
        target = pick(finite) if finite else None
        best[key] = {i for i, m in enumerate(means) if target is not None and m == target}
    return best


def results_table(records: list) -> str:
    """Markdown table, one row per estimator record (`evaluate`-style dicts with `metrics` and timings): Log-RMSE,
    Spearman and Regret@1 as mean ± SE over trials with the best of each column in bold, then seconds."""
    best = best_rows(records)
    head = ["estimator"] + [f"{title} {'↓' if pick is min else '↑'}" for _, title, pick in METRICS] + [
        "fit s", "compile s", "estimate s"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for i, r in enumerate(records):
        cells = [r["name"]]
        for key, _, _ in METRICS:
            text = _fmt(r["metrics"][key])
            cells.append(f"**{text}**" if i in best[key] else text)
        cells += [f"{r['fit_s']:.1f}", f"{r['compile_s']:.1f}", f"{r['estimate_s']:.1f}"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def per_policy_table(records: list, oracle, oracle_se) -> str:
    """Markdown table: each target's oracle value ± SE and every estimator's mean estimate over trials."""
    head = ["policy", "oracle ± SE"] + [r["name"] for r in records]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for p in range(len(oracle)):
        cells = [str(p), f"{oracle[p]:.2f} ± {oracle_se[p]:.2f}"]
        cells += [f"{np.mean(np.asarray(r['estimates'])[:, p]):.2f}" for r in records]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _jobs_note(config: dict) -> str:
    jobs = config["jobs"]
    return f" Estimators ran up to {jobs} at a time (jobs), so their seconds overlap." if jobs > 1 else ""


def write_results(run_dir: pathlib.Path, state: dict) -> None:
    """Rewrite results.json and results.md from the run `state` (atomic replace of each file)."""
    _write_atomic(run_dir / RESULTS_JSON, json.dumps(state, indent=1, allow_nan=True))
    records = list(state["estimators"].values())
    lines = [f"# Off-policy evaluation: {state['config']['task']} suite", "",
             f"{state['n_targets']} target policies, {state['config']['trials']} trials, horizon "
             f"{state['horizon']}, γ = {state['gamma']}, {state['n_transitions']} behavior transitions; metrics "
             f"are mean ± standard error over trials (Log-RMSE on values normalised by the oracle's range), best "
             f"of each column in bold.{_jobs_note(state['config'])}", ""]
    lines.append(results_table(records) if records else "(no estimator has finished yet)\n")
    if records:
        lines += ["", "Mean estimate per target policy:", "",
                  per_policy_table(records, state["oracle"], state["oracle_se"])]
    cards = {r["name"]: r.get("device", state["device"]["device"]) for r in records}
    if len(set(cards.values())) > 1:
        lines.append("- Seconds were measured on different devices (runs resumed elsewhere): " +
                     "; ".join(f"{name} on {card}" for name, card in cards.items()))
    for name, reason in state["skipped"].items():
        lines.append(f"- {name}: skipped ({reason})")
    for name, reason in state["failed"].items():
        lines.append(f"- {name}: FAILED ({reason})")
    for r in records:
        for what, reason in r.get("figure_errors", {}).items():
            lines.append(f"- {r['name']}: {what} figure failed ({reason})")
    _write_atomic(run_dir / RESULTS_MD, "\n".join(lines).rstrip() + "\n")


def _new_state(config, suite, n_transitions) -> dict:
    return {"config": config, "n_targets": suite.n_targets, "horizon": suite.oracle.get("horizon"),
            "gamma": suite.oracle.get("gamma"), "n_transitions": n_transitions,
            "oracle": suite.oracle_values.tolist(), "oracle_se": suite.oracle_se.tolist(),
            "versions": versions(), "device": device(), "estimators": {}, "skipped": {}, "failed": {}}


def _resumable(run_dir: pathlib.Path, config: dict, resume: bool) -> dict | None:
    """The earlier results of `run_dir` when resuming (its run settings must match `config`), else None."""
    path = run_dir / RESULTS_JSON
    if not path.exists():
        return None
    if not resume:
        raise FileExistsError(f"{run_dir} already holds {RESULTS_JSON}; resume it (--resume) or choose another "
                              f"run directory")
    old = json.loads(path.read_text())
    before = old["config"]
    differ = [k for k in RUN_KEYS if before.get(k) != config[k]]
    if differ:
        was = ", ".join(f"{k}={before.get(k)!r}" for k in differ)
        raise ValueError(f"cannot resume {run_dir}: its run settings differ in {', '.join(differ)} (it has {was}); "
                         f"use another run directory")
    return old


# ---------------------------------------------------------------------------------------------- the run
def clear_run(run_dir: pathlib.Path, names) -> None:
    """Remove what the runner wrote into `run_dir` (results, figures, the work dirs of estimators `names`)."""
    import shutil

    for item in [RESULTS_JSON, RESULTS_MD, FIGURES] + list(names):
        path = run_dir / item
        if path.is_dir():
            shutil.rmtree(path)
        elif path.exists():
            path.unlink()


def run_evaluation(config: dict, run_dir, *, suite=None, data=None, registry: dict | None = None,
                   resume: bool = False, overwrite: bool = False, strict: bool = False, progress: bool = True,
                   figures: bool = True, log=print) -> dict:
    """Evaluate the config's estimators on its suite and write results into `run_dir` (see the module doc).

    suite: an already loaded Suite (default `load_suite(config["task"], config["suite_root"])`). data: its
    behavior dataset already regenerated, `config_dataset(suite, config)` (default: regenerated here; a dataset of
    another size is a ValueError). registry:
    {name: class} overriding or adding estimator classes. resume: keep estimators finished in `run_dir` with the
    same settings (else an existing results.json is a FileExistsError, unless `overwrite` clears the run first).
    Estimators not implemented in this checkout are skipped with a note, or raise EstimatorUnavailable when
    `strict`; unknown names raise ValueError before any work. An estimator that raises stops the run after its
    failure is written into results.json (with `config["keep_going"]`, the run goes on with the next ones and
    returns normally); finished estimators stay. With `config["jobs"]` > 1 the estimators run
    in worker processes, which get the suite, the dataset and the estimator classes by pickling (a registry's
    classes must be module-level). Returns the results dict.
    """
    from stitch_jax.suites.load import load_suite

    config = validate_config(merge_config(config))
    run_dir = pathlib.Path(run_dir)
    classes, unavailable = {}, {}
    for name in config["estimators"]:
        try:
            classes[name] = resolve_estimator(name, registry)
        except EstimatorUnavailable as err:
            if strict:
                raise
            unavailable[name] = str(err)
    if overwrite and not resume:
        clear_run(run_dir, config["estimators"])
    run_dir.mkdir(parents=True, exist_ok=True)
    old = _resumable(run_dir, config, resume)
    if suite is None:
        suite = load_suite(config["task"], config["suite_root"])
    if suite.task.name != config["task"]:
        raise ValueError(f"suite is for task {suite.task.name!r}, the config for {config['task']!r}")

    started = time.perf_counter()
    expected = config["dataset_transitions"] or suite.recipe["dataset_transitions"]
    if data is None:
        data = config_dataset(suite, config)
    elif len(data) != expected:
        raise ValueError(f"run_evaluation: data has {len(data)} transitions, the config's dataset {expected}")
    log(f"[eval] {config['task']}: {len(data)} behavior transitions ({time.perf_counter() - started:.1f} s), "
        f"{suite.n_targets} target policies, {config['trials']} trials, horizon {suite.oracle.get('horizon')}")
    state = _new_state(config, suite, len(data))
    finished = {} if old is None else {name: {"device": old["device"]["device"], **record}  # records from before
                                       for name, record in old["estimators"].items()}  # "device" was per run
    write_results(run_dir, state)

    names = config["estimators"]
    todo = []
    for i, name in enumerate(names):
        settings = config["fit"].get(name, {})
        tag = f"[eval] ({i + 1}/{len(names)}) {name}"
        if name in finished and finished[name]["settings"] == settings:
            _store(state, names, name, finished[name])
            write_results(run_dir, state)
            log(f"{tag}: finished in an earlier run, kept")
        elif name in unavailable:
            state["skipped"][name] = unavailable[name]
            write_results(run_dir, state)
            log(f"{tag}: skipped, {unavailable[name]}")
        else:
            todo.append((name, classes[name], settings, tag))
    if config["jobs"] > 1 and len(todo) > 1:
        _run_parallel(todo, config, suite, data, run_dir, state, progress, figures, log)
    else:
        for name, cls, settings, tag in todo:
            try:
                record, estimator = _run_one(name, cls, settings, config, suite, data, run_dir, progress, log, tag)
            except Exception as err:
                _fail(run_dir, state, name, err, log, tag)
                if config["keep_going"]:
                    continue
                raise
            _store(state, names, name, record)
            write_results(run_dir, state)
            if figures:
                _figures(name, record, estimator, config, suite, run_dir, log, tag)
                write_results(run_dir, state)
    state["total_s"] = time.perf_counter() - started
    write_results(run_dir, state)
    return state


def _store(state: dict, names, name: str, record: dict) -> None:
    """Put estimator `name`'s record into `state`, keeping `state["estimators"]` in config order (`names`)."""
    state["estimators"][name] = record
    state["estimators"] = {n: state["estimators"][n] for n in names if n in state["estimators"]}


def _fail(run_dir, state: dict, name: str, err: BaseException, log, tag: str) -> None:
    state["failed"][name] = f"{type(err).__name__}: {err}"
    write_results(run_dir, state)
    log(f"{tag}: failed; results so far kept in {run_dir / RESULTS_JSON}")


def start_order(names) -> list:
    """`names` in the order a parallel run starts them: `LONGEST_FIRST`, then the rest in the given order."""
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    return sorted(names, key=lambda name: rank.get(name, len(rank)))


def _run_parallel(todo, config, suite, data, run_dir, state, progress, figures, log) -> None:
    """Run the estimators of `todo` ((name, class, settings, tag) each) in `config["jobs"]` spawned worker
    processes, writing the results as each finishes (see the module doc); re-raises the first failure unless
    `keep_going`.

    An estimator is handed to the pool only when a worker is free, so after a failure (or an interrupt) only the
    running ones are left to finish."""
    context = multiprocessing.get_context("spawn")
    messages = context.Queue()
    by_name = {item[0]: item for item in todo}
    waiting, running, first_error = start_order(by_name), {}, None
    workers = min(config["jobs"], len(todo))
    single_threaded = workers >= (os.cpu_count() or 1)
    with concurrent.futures.ProcessPoolExecutor(workers, mp_context=context, initializer=_init_worker,
                                                initargs=(messages, single_threaded)) as pool:
        def stop() -> bool:
            return first_error is not None and not config["keep_going"]

        while running or (waiting and not stop()):
            while waiting and not stop() and len(running) < workers:
                name = waiting.pop(0)
                running[pool.submit(_run_in_worker, *by_name[name], config, suite, data, run_dir, progress,
                                    figures)] = name
            done, _ = concurrent.futures.wait(running, timeout=0.5, return_when=concurrent.futures.FIRST_COMPLETED)
            _relay(messages, log)
            for future in done:
                name = running.pop(future)
                try:
                    record = future.result()
                except Exception as err:
                    _fail(run_dir, state, name, err, log, by_name[name][3])
                    first_error = first_error or err
                    continue
                _store(state, config["estimators"], name, record)
                write_results(run_dir, state)
    _relay(messages, log)
    for name in waiting:
        log(f"{by_name[name][3]}: not started (an earlier estimator failed)")
    if first_error is not None and not config["keep_going"]:
        raise first_error


_WORKER_LOG = []


def _init_worker(messages, single_threaded: bool) -> None:
    """Worker process set-up, before jax starts its backend: log lines go to the parent through `messages`; on a
    GPU, memory is allocated as needed instead of most of the device up front (the workers share it); with
    `single_threaded`, XLA's CPU backend runs its matmuls and convolutions on one thread."""
    os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
    if single_threaded:
        os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {SINGLE_THREADED_XLA}".strip()
    _WORKER_LOG[:] = [messages.put]


def _run_in_worker(name, cls, settings, tag, config, suite, data, run_dir, progress, figures) -> dict:
    """In a worker process: fit, evaluate and (when `figures`) draw one estimator; returns its record."""
    log = _WORKER_LOG[0]
    record, estimator = _run_one(name, cls, settings, config, suite, data, run_dir, progress, log, tag)
    if figures:
        _figures(name, record, estimator, config, suite, run_dir, log, tag)
    return record


def _relay(messages, log) -> None:
    """Pass the workers' queued log lines to `log`."""
    while True:
        try:
            log(messages.get_nowait())
        except queue.Empty:
            return


def _run_one(name, cls, settings, config, suite, data, run_dir, progress, log, tag) -> tuple:
    """Fit, compile, estimate and score one estimator; returns (its results record, the fitted estimator)."""
    from stitch_jax.estimators.base import evaluate

    log(f"{tag}: fitting {cls.__name__}")
    started = time.perf_counter()
    kwargs, info = fit_keywords(name, settings, data, config["seed"], run_dir / name, progress)
    kwargs = {**_horizon_keywords(cls, suite.oracle, kwargs), **kwargs}
    estimator = cls.fit(data, suite.policy, estimator_key(config["seed"], name, "fit"), task=suite.task,
                        behavior=(suite.policy, suite.behavior_params), progress=progress, **kwargs)
    fit_s = time.perf_counter() - started
    result = evaluate(estimator, suite, estimator_key(config["seed"], name, "estimate"), config["trials"],
                      top_k=config["top_k"])
    record = {**result, "name": name, "class": f"{cls.__module__}.{cls.__qualname__}", "settings": settings,
              "fit_s": fit_s, "device": device()["device"], **info}
    m = result["metrics"]
    log(f"{tag}: Log-RMSE {_fmt(m['log_rmse'])}, Spearman {_fmt(m['spearman'])}, Regret@1 "
        f"{_fmt(m['regret_at_1'])} (fit {fit_s:.1f} s, compile {result['compile_s']:.1f} s, estimate "
        f"{result['estimate_s']:.1f} s)")
    return record, estimator


def has_rollouts(estimator) -> bool:
    """Whether `estimator.rollouts(target_params, key)` is its public rollout method (StitchOPE's signature)."""
    method = getattr(estimator, "rollouts", None)
    if not callable(method):
        return False
    try:
        inspect.signature(method).bind(None, None)
    except TypeError:
        return False
    return True


def _figures(name, record, estimator, config, suite, run_dir, log, tag) -> None:
    """Write the estimator's figures into `run_dir/figures`; their paths go to `record["figures"]`. A figure that
    fails is reported in `record["figure_errors"]` (the estimates are already saved)."""
    from stitch_jax import figures as plots

    out = run_dir / FIGURES
    out.mkdir(exist_ok=True)
    settings = config["figures"]
    jobs = [("scatter", lambda: plots.scatter(record, suite, out / f"scatter_{name}.png"))]
    if settings["rollout_samples"] > 0 and has_rollouts(estimator):
        jobs.append(("rollouts", lambda: plots.rollouts_beside_real(
            estimator, suite, estimator_key(config["seed"], name, "figures"), out / f"rollouts_{name}.png",
            n_samples=settings["rollout_samples"], dims=settings["rollout_dims"])))
    record["figures"], errors = [], {}
    for what, job in jobs:
        try:
            record["figures"].append(str(job()))
        except Exception as err:  # a broken figure must not discard finished estimates
            errors[what] = f"{type(err).__name__}: {err}"
            log(f"{tag}: {what} figure failed: {errors[what]}")
    if errors:
        record["figure_errors"] = errors


def print_summary(state: dict, run_dir, out=sys.stdout) -> None:
    """Print the results table, per-policy means, skipped / failed estimators and where the files are."""
    run_dir = pathlib.Path(run_dir)
    print((run_dir / RESULTS_MD).read_text(), file=out)
    figs = [f for r in state["estimators"].values() for f in r.get("figures", [])]
    spent = {name: r["fit_s"] + r["compile_s"] + r["estimate_s"] for name, r in state["estimators"].items()}
    if "total_s" in state:
        print(f"run time {state['total_s']:.1f} s; per estimator (fit + compile + estimate): "
              + ", ".join(f"{name} {s:.1f} s" for name, s in spent.items()), file=out)
    print(f"results: {run_dir / RESULTS_JSON}, {run_dir / RESULTS_MD}", file=out)
    if figs:
        print(f"figures ({len(figs)}) in {run_dir / FIGURES}: " + ", ".join(pathlib.Path(f).name for f in figs),
              file=out)

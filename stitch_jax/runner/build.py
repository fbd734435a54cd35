"""Fitting one estimator as the runner does: its class from the estimator table, its keys, its denoiser (trained,
resumed, loaded or reused from another estimator of the run), the oracle's horizon and γ.

Keys: one run seed (it does not change the dataset: `dataset_seed` does); estimator `name` uses
`fold_in(PRNGKey(seed), crc32(name))`, split by purpose (fit, estimate, denoiser, figures) with `fold_in`, so its
numbers do not depend on which other estimators are selected.
"""

from __future__ import annotations

import importlib
import inspect
import json
import pathlib
import time
import zlib

import jax

from stitch_jax import paths
from stitch_jax.estimators import ESTIMATORS
from stitch_jax.runner.config import ESTIMATOR_NAMES, EvalConfig, as_eval_config

PURPOSE = {"fit": 0, "estimate": 1, "denoiser": 2, "figures": 3}


class EstimatorUnavailable(LookupError):
    """A known estimator name whose class is not in this checkout's `stitch_jax.estimators` (not written yet)."""


# ---------------------------------------------------------------------------------------------- classes
def _table_class(name: str):
    """The class of table entry `name`, or EstimatorUnavailable when its module or class is missing."""
    module_name, class_name = ESTIMATORS[name]
    full = f"stitch_jax.estimators.{module_name}"
    try:
        module = importlib.import_module(full)
    except ModuleNotFoundError as err:
        if err.name != full:
            raise
        raise EstimatorUnavailable(f"module {full} is missing") from None
    if not hasattr(module, class_name):
        raise EstimatorUnavailable(f"{full} has no class {class_name}")
    return getattr(module, class_name)


def estimator_classes() -> dict:
    """{name: class} of every entry of the estimator table (`stitch_jax.estimators.ESTIMATORS`) implemented in this
    checkout."""
    found = {}
    for name in ESTIMATOR_NAMES:
        try:
            found[name] = _table_class(name)
        except EstimatorUnavailable:
            continue
    return found


def resolve_estimator(name: str, registry: dict | None = None):
    """The class for estimator `name`: from `registry` when given there, else from the estimator table.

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


# ---------------------------------------------------------------------------------------------- keys, data
def estimator_key(seed: int, name: str, purpose: str):
    """The key of `purpose` ("fit", "estimate", "denoiser", "figures") for estimator `name` under run `seed`."""
    base = jax.random.fold_in(jax.random.PRNGKey(seed), zlib.crc32(name.encode()) & 0x7FFFFFFF)
    return jax.random.fold_in(base, PURPOSE[purpose])


def dataset_key(suite, dataset_seed):
    """The key of the behavior dataset: None for the suite's own stream (`Suite.dataset`'s default), else
    `fold_in(stream_key(recipe seed, "dataset"), dataset_seed + 1)`."""
    from stitch_jax.suites.recipe import stream_key

    if dataset_seed is None:
        return None
    return jax.random.fold_in(stream_key(suite.recipe["seed"], "dataset"), int(dataset_seed) + 1)


def config_dataset(suite, config: EvalConfig | dict):
    """The behavior dataset of an eval config: `dataset_transitions` rows of the stream that `dataset_seed`
    selects (`dataset_key`)."""
    config = as_eval_config(config)
    return suite.dataset(config.dataset_transitions, key=dataset_key(suite, config.dataset_seed))


def cached_dataset(suite, config: EvalConfig | dict, cache_dir=None):
    """`config_dataset`, or with a `cache_dir`, the file `<task>_d<dataset_seed>_n<dataset_transitions>.npz` there
    when it exists, else generated and saved there (atomically). Runs that resume from each other then see the same
    arrays even where regenerating them is not bit-for-bit reproducible (MJX rollouts on a GPU)."""
    if cache_dir is None:
        return config_dataset(suite, config)
    from stitch_jax.data.io import load_npz, save_npz

    config = as_eval_config(config)
    path = pathlib.Path(cache_dir) / f"{config.task}_d{config.dataset_seed}_n{config.dataset_transitions}.npz"
    if path.is_file():
        print(f"== dataset from {path}", flush=True)
        return load_npz(path)
    data = config_dataset(suite, config)
    save_npz(path, data)
    return data


# ---------------------------------------------------------------------------------------------- denoisers
def diffusion_config(spec, overrides=None, preset=None):
    """The DiffusionConfig of the denoiser config JSON `spec` (`paths.resolve`d; its `task` and `data` keys
    dropped) with the fields of `overrides` replaced and then, with a `preset` (StitchPreset), its diffusion fields
    set (a field the file or `overrides` sets to another value is a ValueError)."""
    from stitch_jax.diffusion.config import DiffusionConfig

    path = paths.resolve(spec)
    if not path.is_file():
        raise FileNotFoundError(f"diffusion config {spec!r} not found (looked at {path})")
    raw = json.loads(path.read_text())
    raw.pop("task", None)
    raw.pop("data", None)
    raw.update(overrides or {})
    if preset is not None:
        preset.check("diffusion", raw, f"{spec} (with diffusion_overrides): ")
        raw.update(preset.diffusion)
    return DiffusionConfig.from_dict(raw)


def trained_denoiser(spec, overrides, data, key, work_dir: pathlib.Path, progress: bool, preset=None) -> tuple:
    """A TrainedDiffusion from a DiffusionConfig JSON path (trained in `work_dir`, resuming its checkpoint, or the
    model exported there by `stitch_jax export-denoiser` once fully trained) or a trained run directory; returns
    (model, {"train_s", "resumed_from_step"} and, when loaded, "loaded_from"). `preset`: see `diffusion_config`."""
    from stitch_jax import checkpoint
    from stitch_jax.diffusion.train import (MODEL_DIR, latest_checkpoint, load_exported_diffusion,
                                            load_trained_diffusion, train_diffusion)

    path = paths.resolve(spec)
    if path.is_dir():
        if overrides:
            raise ValueError(f"diffusion_overrides given for the trained run directory {path}")
        return load_trained_diffusion(path), {"train_s": 0.0, "resumed_from_step": None, "loaded_from": str(path)}
    config = diffusion_config(spec, overrides, preset)
    latest = latest_checkpoint(work_dir)
    if latest is None:
        exported = load_exported_diffusion(work_dir, config, data)
        if exported is not None:
            return exported, {"train_s": 0.0, "resumed_from_step": None, "loaded_from": str(work_dir / MODEL_DIR)}
    resumed = None if latest is None else int(checkpoint.restore(latest)[1]["step"])
    started = time.perf_counter()
    model = train_diffusion(config, data, key, run_dir=work_dir, resume=True, progress=progress)
    return model, {"train_s": time.perf_counter() - started, "resumed_from_step": resumed}


# ---------------------------------------------------------------------------------------------- fit keywords
def fit_keywords(name: str, settings: dict, data, seed: int, work_dir: pathlib.Path, progress: bool) -> tuple:
    """`settings` (JSON fit keywords) with `diffusion` / `guidance` / `sampler` turned into objects; returns
    (kwargs, info). `diffusion` names a config JSON (trained in `work_dir/denoiser`), a trained run directory, or
    an estimator earlier in the run whose denoiser (`work_dir.parent/<it>/denoiser`) is reused. A `preset` stays a
    name for the fit, after its conflicts with the JSON are checked; its diffusion fields are set in a denoiser
    trained here."""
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
        kwargs["diffusion"], info["denoiser"] = trained_denoiser(kwargs["diffusion"], overrides, data,
                                                                 estimator_key(seed, name, "denoiser"),
                                                                 work_dir / "denoiser", progress, preset)
    elif overrides:
        raise ValueError(f"fit.{name}.diffusion_overrides needs fit.{name}.diffusion to be a config path")
    if isinstance(kwargs.get("guidance"), dict):
        kwargs["guidance"] = GuidanceConfig(**kwargs["guidance"])
    if isinstance(kwargs.get("sampler"), dict):
        kwargs["sampler"] = SamplerConfig.from_dict(kwargs["sampler"])
    return kwargs, info


def horizon_keywords(cls, oracle: dict, settings: dict) -> dict:
    """The oracle's horizon and γ in the estimator's own keywords (StitchOPE: T_gen), unless `settings` set them."""
    names = ({"horizon": "T_gen", "gamma": "gamma"} if "T_gen" in inspect.signature(cls.__init__).parameters
             else {"horizon": "horizon", "gamma": "gamma"})
    return {kw: oracle[what] for what, kw in names.items() if kw not in settings and what in oracle}


def build_estimator(name: str, config: EvalConfig | dict, suite, data, work_dir, *, cls=None,
                    progress: bool = False, **changes) -> tuple:
    """Estimator `name` fitted on `data` exactly as the runner fits it; returns (estimator, info).

    The fit keywords are `config.fit[name]` (`fit_keywords`: its denoiser trained or loaded in `work_dir`, this
    estimator's work directory, `<run dir>/<name>` in a run) with the oracle's horizon and γ unless set there, the
    key `estimator_key(config.seed, name, "fit")`, the suite's task and behavior policy. `changes` are fit keywords
    as objects that replace the config's (e.g. `diffusion=<TrainedDiffusion>`, `reward=...`,
    `guidance=GuidanceConfig(...)`); a given `diffusion` also drops the config's `diffusion_overrides`. cls: the
    class (default `resolve_estimator(name)`). info: {"denoiser": {...}} when a denoiser was trained or loaded.
    """
    config = as_eval_config(config)
    cls = resolve_estimator(name) if cls is None else cls
    settings = {k: v for k, v in config.fit.get(name, {}).items() if k not in changes}
    if "diffusion" in changes:
        settings.pop("diffusion_overrides", None)
    kwargs, info = fit_keywords(name, settings, data, config.seed, pathlib.Path(work_dir), progress)
    kwargs.update(changes)
    kwargs = {**horizon_keywords(cls, suite.oracle, kwargs), **kwargs}
    estimator = cls.fit(data, suite.policy, estimator_key(config.seed, name, "fit"), task=suite.task,
                        behavior=(suite.policy, suite.behavior_params), progress=progress, **kwargs)
    return estimator, info

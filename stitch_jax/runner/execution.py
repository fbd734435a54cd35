"""Running an evaluation: every estimator of a config on one suite and one dataset, sequentially or in worker
processes, resumable, with its figures.

Parallel runs: with `jobs` N > 1, up to N estimators run at once, each in a worker process (spawned, one
ProcessPoolExecutor; started longest first, `LONGEST_FIRST`; single-threaded XLA when the workers fill the CPU
cores, `SINGLE_THREADED_XLA`); the worker fits, evaluates and draws one estimator and sends its log lines to the
parent, which writes the results as each estimator finishes. Every estimator has its own keys, so the estimates
are those of the sequential run (jobs 1, the default); the files list the estimators in config order either
way. When one fails, no other starts, the running ones finish (and are saved), and then the error is raised; with
`keep_going` (sequential or parallel) the failure is recorded and the run goes on with the other estimators,
ending normally. (The workers import the main module: a script that runs jobs > 1 needs
`if __name__ == "__main__":`.)
"""

from __future__ import annotations

import concurrent.futures
import copy
import inspect
import json
import multiprocessing
import os
import pathlib
import queue
import time

from stitch_jax.runner.build import EstimatorUnavailable, build_estimator, config_dataset, estimator_key, \
    resolve_estimator
from stitch_jax.runner.config import RUN_KEYS, EvalConfig, as_eval_config
from stitch_jax.runner.results import FIGURES, RESULTS_JSON, RESULTS_MD, device, format_stat, new_results, \
    write_results

LONGEST_FIRST = ("stitch", "dwm", "pgd", "dr", "dre", "fqe", "mbr")
"""With jobs > 1, estimators start in this order (longest first, as measured on the CPU pendulum demo), then the
others in config order."""
SINGLE_THREADED_XLA = "--xla_cpu_multi_thread_eigen=false"
"""XLA_FLAGS of the workers when there are at least as many as CPU cores: one thread each shares the cores better
than several each (nine pendulum baselines, 2 workers on a shared 2-core machine: 92 s instead of 134-167 s)."""


# ---------------------------------------------------------------------------------------------- resume
def _resumable(run_dir: pathlib.Path, config: EvalConfig, resume: bool) -> dict | None:
    """The earlier results of `run_dir` when resuming (its run settings must match `config`), else None."""
    path = run_dir / RESULTS_JSON
    if not path.exists():
        return None
    if not resume:
        raise FileExistsError(f"{run_dir} already holds {RESULTS_JSON}; resume it (--resume) or choose another "
                              f"run directory")
    old = json.loads(path.read_text())
    before = old["config"]
    differ = [k for k in RUN_KEYS if before.get(k) != getattr(config, k)]
    if differ:
        was = ", ".join(f"{k}={before.get(k)!r}" for k in differ)
        raise ValueError(f"cannot resume {run_dir}: its run settings differ in {', '.join(differ)} (it has {was}); "
                         f"use another run directory")
    return old


def clear_run(run_dir: pathlib.Path, names) -> None:
    """Remove what the runner wrote into `run_dir` (results, figures, the work dirs of estimators `names`)."""
    import shutil

    for item in [RESULTS_JSON, RESULTS_MD, FIGURES] + list(names):
        path = pathlib.Path(run_dir) / item
        if path.is_dir():
            shutil.rmtree(path)
        elif path.exists():
            path.unlink()


# ---------------------------------------------------------------------------------------------- the run
def run_evaluation(config: EvalConfig | dict, run_dir, *, suite=None, data=None, registry: dict | None = None,
                   resume: bool = False, overwrite: bool = False, strict: bool = False, progress: bool = True,
                   figures: bool = True, log=print) -> dict:
    """Evaluate the config's estimators on its suite and write results into `run_dir` (see the package doc).

    config: an EvalConfig (or a dict of its fields). suite: an already loaded Suite (default
    `load_suite(config.task, config.suite_root)`). data: its behavior dataset already regenerated,
    `config_dataset(suite, config)` (default: regenerated here; a dataset of another size is a ValueError).
    registry: {name: class} overriding or adding estimator classes. resume: keep estimators finished in `run_dir`
    with the same settings (else an existing results.json is a FileExistsError, unless `overwrite` clears the run
    first). Estimators not implemented in this checkout are skipped with a note, or raise EstimatorUnavailable
    when `strict`; unknown names raise ValueError before any work. An estimator that raises stops the run after
    its failure is written into results.json (with `config.keep_going`, the run goes on with the next ones and
    returns normally); finished estimators stay. With `config.jobs` > 1 the estimators run in worker processes,
    which get the suite, the dataset and the estimator classes by pickling (a registry's classes must be
    module-level). Returns the results dict.
    """
    from stitch_jax.suites.load import load_suite

    config = as_eval_config(config)
    run_dir = pathlib.Path(run_dir)
    classes, unavailable = {}, {}
    for name in config.estimators:
        try:
            classes[name] = resolve_estimator(name, registry)
        except EstimatorUnavailable as err:
            if strict:
                raise
            unavailable[name] = str(err)
    if overwrite and not resume:
        clear_run(run_dir, config.estimators)
    run_dir.mkdir(parents=True, exist_ok=True)
    old = _resumable(run_dir, config, resume)
    if suite is None:
        suite = load_suite(config.task, config.suite_root)
    if suite.task.name != config.task:
        raise ValueError(f"suite is for task {suite.task.name!r}, the config for {config.task!r}")

    started = time.perf_counter()
    expected = config.dataset_transitions or suite.recipe["dataset_transitions"]
    if data is None:
        data = config_dataset(suite, config)
    elif len(data) != expected:
        raise ValueError(f"run_evaluation: data has {len(data)} transitions, the config's dataset {expected}")
    log(f"[eval] {config.task}: {len(data)} behavior transitions ({time.perf_counter() - started:.1f} s), "
        f"{suite.n_targets} target policies, {config.trials} trials, horizon {suite.oracle.get('horizon')}")
    state = new_results(config.to_dict(), suite, len(data))
    finished = {} if old is None else {name: {"device": old["device"]["device"], **record}  # records from before
                                       for name, record in old["estimators"].items()}  # "device" was per run
    write_results(run_dir, state)

    names = config.estimators
    todo = []
    for i, name in enumerate(names):
        tag = f"[eval] ({i + 1}/{len(names)}) {name}"
        if name in finished and finished[name]["settings"] == config.fit.get(name, {}):
            _store(state, names, name, finished[name])
            write_results(run_dir, state)
            log(f"{tag}: finished in an earlier run, kept")
        elif name in unavailable:
            state["skipped"][name] = unavailable[name]
            write_results(run_dir, state)
            log(f"{tag}: skipped, {unavailable[name]}")
        else:
            todo.append((name, classes[name], tag))
    if config.jobs > 1 and len(todo) > 1:
        _run_parallel(todo, config, suite, data, run_dir, state, progress, figures, log)
    else:
        for name, cls, tag in todo:
            try:
                record, estimator = run_estimator(name, config, suite, data, run_dir, cls=cls, progress=progress,
                                                  log=log, tag=tag)
            except Exception as err:
                _fail(run_dir, state, name, err, log, tag)
                if config.keep_going:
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


def run_estimator(name: str, config: EvalConfig | dict, suite, data, run_dir, *, cls=None, progress: bool = False,
                  log=print, tag: str | None = None) -> tuple:
    """Fit (`build_estimator`, work directory `run_dir/name`), compile, estimate and score one estimator on
    `suite`; returns (its results record, the fitted estimator)."""
    from stitch_jax.estimators.base import evaluate

    config = as_eval_config(config)
    cls = resolve_estimator(name) if cls is None else cls
    tag = f"[eval] {name}" if tag is None else tag
    log(f"{tag}: fitting {cls.__name__}")
    started = time.perf_counter()
    estimator, info = build_estimator(name, config, suite, data, pathlib.Path(run_dir) / name, cls=cls,
                                      progress=progress)
    fit_s = time.perf_counter() - started
    result = evaluate(estimator, suite, estimator_key(config.seed, name, "estimate"), config.trials,
                      top_k=config.top_k)
    settings = copy.deepcopy(config.fit.get(name, {}))
    record = {**result, "name": name, "class": f"{cls.__module__}.{cls.__qualname__}", "settings": settings,
              "fit_s": fit_s, "device": device()["device"], **info}
    m = result["metrics"]
    log(f"{tag}: Log-RMSE {format_stat(m['log_rmse'])}, Spearman {format_stat(m['spearman'])}, Regret@1 "
        f"{format_stat(m['regret_at_1'])} (fit {fit_s:.1f} s, compile {result['compile_s']:.1f} s, estimate "
        f"{result['estimate_s']:.1f} s)")
    return record, estimator


def _store(state: dict, names, name: str, record: dict) -> None:
    """Put estimator `name`'s record into `state`, keeping `state["estimators"]` in config order (`names`)."""
    state["estimators"][name] = record
    state["estimators"] = {n: state["estimators"][n] for n in names if n in state["estimators"]}


def _fail(run_dir, state: dict, name: str, err: BaseException, log, tag: str) -> None:
    state["failed"][name] = f"{type(err).__name__}: {err}"
    write_results(run_dir, state)
    log(f"{tag}: failed; results so far kept in {run_dir / RESULTS_JSON}")


# ---------------------------------------------------------------------------------------------- workers
def start_order(names) -> list:
    """`names` in the order a parallel run starts them: `LONGEST_FIRST`, then the rest in the given order."""
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    return sorted(names, key=lambda name: rank.get(name, len(rank)))


def _run_parallel(todo, config: EvalConfig, suite, data, run_dir, state, progress, figures, log) -> None:
    """Run the estimators of `todo` ((name, class, tag) each) in `config.jobs` spawned worker processes, writing
    the results as each finishes (see the module doc); re-raises the first failure unless `keep_going`.

    An estimator is handed to the pool only when a worker is free, so after a failure (or an interrupt) only the
    running ones are left to finish."""
    context = multiprocessing.get_context("spawn")
    messages = context.Queue()
    by_name = {item[0]: item for item in todo}
    waiting, running, first_error = start_order(by_name), {}, None
    workers = min(config.jobs, len(todo))
    single_threaded = workers >= (os.cpu_count() or 1)
    with concurrent.futures.ProcessPoolExecutor(workers, mp_context=context, initializer=_init_worker,
                                                initargs=(messages, single_threaded)) as pool:
        def stop() -> bool:
            return first_error is not None and not config.keep_going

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
                    _fail(run_dir, state, name, err, log, by_name[name][2])
                    first_error = first_error or err
                    continue
                _store(state, config.estimators, name, record)
                write_results(run_dir, state)
    _relay(messages, log)
    for name in waiting:
        log(f"{by_name[name][2]}: not started (an earlier estimator failed)")
    if first_error is not None and not config.keep_going:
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


def _run_in_worker(name, cls, tag, config, suite, data, run_dir, progress, figures) -> dict:
    """In a worker process: fit, evaluate and (when `figures`) draw one estimator; returns its record."""
    log = _WORKER_LOG[0]
    record, estimator = run_estimator(name, config, suite, data, run_dir, cls=cls, progress=progress, log=log,
                                      tag=tag)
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


# ---------------------------------------------------------------------------------------------- figures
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


def _figures(name, record, estimator, config: EvalConfig, suite, run_dir, log, tag) -> None:
    """Write the estimator's figures into `run_dir/figures`: scatter_<name>.png (estimate vs oracle, y = x) and,
    for estimators with a `rollouts(target_params, key)` method, rollouts_<name>.png (generated beside real
    rollouts of the same target policy). Their paths go to `record["figures"]`; a figure that fails is reported in
    `record["figure_errors"]` (the estimates are already saved)."""
    from stitch_jax import figures as plots

    out = run_dir / FIGURES
    out.mkdir(exist_ok=True)
    settings = config.figures
    jobs = [("scatter", lambda: plots.scatter(record, suite, out / f"scatter_{name}.png"))]
    if settings.rollout_samples > 0 and has_rollouts(estimator):
        jobs.append(("rollouts", lambda: plots.rollouts_beside_real(
            estimator, suite, estimator_key(config.seed, name, "figures"), out / f"rollouts_{name}.png",
            n_samples=settings.rollout_samples, dims=list(settings.rollout_dims))))
    record["figures"], errors = [], {}
    for what, job in jobs:
        try:
            record["figures"].append(str(job()))
        except Exception as err:  # a broken figure must not discard finished estimates
            errors[what] = f"{type(err).__name__}: {err}"
            log(f"{tag}: {what} figure failed: {errors[what]}")
    if errors:
        record["figure_errors"] = errors

"""Rank your own policies on your own logged data: every selected estimator, its uncertainty, their agreement.

`rank_policies(data, policy, params, names, ...)` fits each estimator once to the transitions and evaluates all P
stacked policies × K trials in one compiled call per estimator (split over the visible devices), then writes

    out/results.json   per-trial estimates `[K, P]`, mean ± SE per policy, the ranking each estimator implies,
                       pairwise rank agreement, importance-weight diagnostics, true values and metrics (oracle),
                       settings, timings, versions and device
    out/results.md     the same as tables
    out/values.png     mean ± SE per policy and estimator as bars with error bars (true values as markers)

Without a task, initial states are the data's episode starts and the behavior policy is behavior-cloned; the
horizon defaults to the longest logged episode and γ to 0.99. With a task (`stitch_jax.envs.make_task`), its reset
distribution, termination predicate, horizon and γ are used, and `oracle=True` adds true values from the task's
own rollouts of every policy and the metrics of each estimator against them.

`python -m stitch_jax rank --data PATH --policies SPEC` is the command line (`stitch_jax.cli`); SPEC names a
function returning `(policy, stacked params, names)`: `load_policy_spec`.

Keys: estimator `name` fits with `runner.estimator_key(seed, name, "fit")` and estimates with its "estimate" key,
so its numbers do not depend on which other estimators run; the behavior clone uses `fold_in(PRNGKey(seed),
BEHAVIOR_KEY)` and the oracle `fold_in(PRNGKey(seed), ORACLE_KEY)`.
"""

from __future__ import annotations

import importlib
import importlib.util
import json
import math
import pathlib
import sys
import tempfile
import time

import jax
import numpy as np

from stitch_jax import runner

DEFAULT_ESTIMATORS = ("stitch", "fqe", "mbr")
DEFAULT_TRIALS = 3
DEFAULT_GAMMA = 0.99
DEFAULT_SPEC_FUNCTION = "policies"
"""The function a SPEC that names only a Python file must define."""
FIT_DEFAULTS = {"stitch": {"diffusion": "denoisers/demo.json"}}
"""Fit keywords used unless `fit` sets them: STITCH-OPE trains the small CPU demo denoiser."""
USES_BEHAVIOR = ("stitch", "pdis", "wpdis", "dr")
"""Estimators that use the behavior policy (importance weights, negative guidance): when one of them runs, the
behavior is cloned once (`fit_behavior_cloning`) and shared by all of them."""
BEHAVIOR_KEY = 0x6263
ORACLE_KEY = 0x6F7261
RESULTS_JSON, RESULTS_MD, VALUES_PNG = "results.json", "results.md", "values.png"
DISTINCT_SE = 2.0
"""Two policies are told apart in a ranking when their means differ by more than this many combined SEs."""


# ---------------------------------------------------------------------------------------------- inputs
def load_policy_spec(spec: str):
    """(policy, stacked params, names) from SPEC: `path/to/file.py` (its function `policies()`),
    `path/to/file.py:function` or `package.module:function`; the function is called without arguments.
    ValueError when SPEC cannot be found or its function does not return the three things."""
    target, _, function = spec.partition(":")
    if target.endswith(".py"):
        path = pathlib.Path(target)
        if not path.is_file():
            raise ValueError(f"--policies {spec}: no Python file at {path}")
        module_spec = importlib.util.spec_from_file_location(f"_stitch_jax_policies_{path.stem}", path)
        module = importlib.util.module_from_spec(module_spec)
        sys.path.insert(0, str(path.resolve().parent))
        try:
            module_spec.loader.exec_module(module)
        finally:
            sys.path.pop(0)
        function = function or DEFAULT_SPEC_FUNCTION
    else:
        if not function:
            raise ValueError(f"--policies {spec}: expected a Python file (policies.py, policies.py:function) or "
                             f"module:function")
        try:
            module = importlib.import_module(target)
        except ImportError as err:
            raise ValueError(f"--policies {spec}: cannot import module {target!r} ({err})") from err
    make = getattr(module, function, None)
    if not callable(make):
        raise ValueError(f"--policies {spec}: {target} has no function {function}() returning (policy, stacked "
                         f"params, names)")
    out = make()
    if not (isinstance(out, (tuple, list)) and len(out) == 3):
        what = f"a {type(out).__name__} of {len(out)}" if isinstance(out, (tuple, list)) else type(out).__name__
        raise ValueError(f"--policies {spec}: {function}() returned {what}; it must return the three things "
                         f"(policy, stacked params, names)")
    return tuple(out)


def check_policies(data, policy, params, names, who: str = "policies") -> list[str]:
    """Validate the policies against the data: a policy object with matching obs / act dims, params stacked on one
    leading axis P, and P distinct names (None: "policy_0", ...). Returns the names; ValueError naming the problem."""
    from stitch_jax.estimators.base import num_policies

    missing = [m for m in ("obs_dim", "act_dim", "sample", "log_prob") if not hasattr(policy, m)]
    if missing:
        raise ValueError(f"{who}: the first item must be a policy (e.g. stitch_jax.policies.from_apply(...)); "
                         f"{type(policy).__name__} has no {', '.join(missing)}")
    dims, data_dims = (policy.obs_dim, policy.act_dim), (data.obs_dim, data.act_dim)
    if dims != data_dims:
        raise ValueError(f"{who}: the policies have obs_dim/act_dim {dims}, the data {data_dims}")
    try:
        P = num_policies(policy, params)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{who}: {err}") from None
    if names is None:
        return [f"policy_{p}" for p in range(P)]
    if isinstance(names, str) or len(names) != P or not all(isinstance(n, str) and n for n in names):
        raise ValueError(f"{who}: names must be {P} non-empty strings, one per stacked policy, got {names!r}")
    if len(set(names)) != P:
        raise ValueError(f"{who}: names must be distinct, got {list(names)}")
    return list(names)


def resolve_horizon(data, task, horizon) -> int:
    """H from `horizon`, else the task's, else the longest logged episode. ValueError when H exceeds what the
    task allows (its episodes end after `max_episode_steps`), or, without a task, when no logged episode is
    complete at H (reaches H steps or ends in a true terminal)."""
    episodes = data.episodes()
    longest = int(episodes.lengths.max())
    if horizon is None:
        return task.horizon if task is not None else longest
    if isinstance(horizon, bool) or not isinstance(horizon, (int, np.integer)) or horizon < 1:
        raise ValueError(f"horizon must be a positive int, got {horizon!r}")
    if task is not None and horizon > task.max_episode_steps:
        raise ValueError(f"horizon {horizon} is longer than task {task.name!r} allows: its episodes end after "
                         f"{task.max_episode_steps} steps")
    last = np.clip(episodes.lengths - 1, 0, None)
    ended_terminal = episodes.terminals[np.arange(len(last)), last]
    if task is None and not ((episodes.lengths >= horizon) | ended_terminal).any():
        raise ValueError(f"horizon {horizon} is longer than any logged episode ({longest} steps at most, none "
                         f"ending in a terminal): no episode covers it")
    return int(horizon)


# ---------------------------------------------------------------------------------------------- summaries
def mean_se(estimates) -> tuple[np.ndarray, np.ndarray]:
    """Mean and standard error over trials of `estimates [K, P]` (SE NaN for one trial), float64."""
    estimates = np.asarray(estimates, np.float64)
    K = estimates.shape[0]
    se = estimates.std(axis=0, ddof=1) / np.sqrt(K) if K > 1 else np.full(estimates.shape[1], np.nan)
    return estimates.mean(axis=0), se


def ranking(names, mean, se) -> list[dict]:
    """Policies from best to worst by mean: [{"name", "mean", "se", "distinct"}], where `distinct` says the mean is
    more than `DISTINCT_SE` combined SEs above the next one (False for the last, and when SEs are unknown)."""
    order = np.argsort(-np.asarray(mean), kind="stable")
    out = []
    for i, p in enumerate(order):
        distinct = False
        if i + 1 < len(order):
            q = order[i + 1]
            gap, spread = mean[p] - mean[q], math.hypot(se[p], se[q])
            distinct = bool(np.isfinite(spread) and gap > DISTINCT_SE * spread)
        out.append({"name": names[p], "mean": float(mean[p]), "se": float(se[p]), "distinct": distinct})
    return out


def ranking_text(order: list[dict]) -> str:
    """"a > b ≈ c": ">" where the two neighbours are told apart (`DISTINCT_SE`), "≈" where they are not."""
    text = order[0]["name"]
    for prev, item in zip(order, order[1:]):
        text += (" > " if prev["distinct"] else " ≈ ") + item["name"]
    return text


def rank_correlation(a, b) -> float:
    """Spearman correlation of two value vectors `[P]`; NaN when either is constant or P < 2."""
    import scipy.stats

    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if a.size < 2 or np.ptp(a) == 0 or np.ptp(b) == 0:
        return float("nan")
    return float(scipy.stats.spearmanr(a, b).statistic)


def agreement(means: dict) -> dict:
    """Pairwise Spearman correlation of the mean estimates {name: [P]} (`true` included when given) and each
    one's top policy index: {"spearman": {a: {b: ρ}}, "top": {a: p}}."""
    return {"spearman": {a: {b: rank_correlation(means[a], means[b]) for b in means} for a in means},
            "top": {a: int(np.argmax(m)) for a, m in means.items()}}


# ---------------------------------------------------------------------------------------------- the run
def rank_policies(data, policy, params, names=None, *, task=None, estimators=DEFAULT_ESTIMATORS,
                  trials: int = DEFAULT_TRIALS, horizon: int | None = None, gamma: float | None = None, seed: int = 0,
                  fit: dict | None = None, bc_kwargs: dict | None = None, oracle: bool = False,
                  oracle_rollouts: int = 256, out=None, data_source: str | None = None, progress: bool = True,
                  log=print) -> dict:
    """Estimate and rank P stacked policies (`params [P, ...]` for `policy`) with each estimator (see the module
    doc). data: a Transitions (`stitch_jax.data.load_transitions`); task: None, a task name or a TaskSpec;
    estimators: names of `runner.ESTIMATOR_NAMES`; fit: {estimator: fit keywords} over `FIT_DEFAULTS` (JSON forms
    as in eval configs: `diffusion` a config path, `guidance` / `sampler` dicts); bc_kwargs: keywords of
    `fit_behavior_cloning` for the shared behavior clone (`USES_BEHAVIOR`); out: directory for results.json,
    results.md and values.png (None: nothing written). An estimator that fails is recorded under `failed` and the
    others still run. Returns the results dict."""
    from stitch_jax import metrics
    from stitch_jax.data.transitions import Transitions
    from stitch_jax.estimators.base import check_trials
    from stitch_jax.progress import Progress

    if not isinstance(data, Transitions):
        raise TypeError(f"data must be a stitch_jax.data.Transitions (load_transitions), got {type(data).__name__}")
    if isinstance(task, str):
        from stitch_jax.envs.registry import make_task

        task = make_task(task)
    if task is not None and (task.obs_dim, task.act_dim) != (data.obs_dim, data.act_dim):
        raise ValueError(f"task {task.name!r} has obs_dim/act_dim {(task.obs_dim, task.act_dim)}, the data "
                         f"{(data.obs_dim, data.act_dim)}")
    if oracle and task is None:
        raise ValueError("oracle=True needs a task to simulate (--task)")
    names = check_policies(data, policy, params, names)
    trials = check_trials(trials)
    estimators = list(estimators)
    if not estimators or len(set(estimators)) != len(estimators):
        raise ValueError(f"estimators must be distinct names, got {estimators}")
    classes = {name: runner.resolve_estimator(name) for name in estimators}
    fit = dict(fit or {})
    unknown = sorted(set(fit) - set(estimators))
    if unknown:
        raise ValueError(f"fit keywords for estimators that do not run: {unknown} (running: {estimators})")
    horizon = resolve_horizon(data, task, horizon)
    gamma = float(task.gamma if gamma is None and task is not None else DEFAULT_GAMMA if gamma is None else gamma)
    if not 0.0 < gamma <= 1.0:
        raise ValueError(f"gamma must lie in (0, 1], got {gamma!r}")
    params = jax.tree_util.tree_map(np.asarray, params)
    out = None if out is None else pathlib.Path(out)
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)

    state = {"data": {"source": data_source, "n_transitions": len(data), "n_episodes": int(len(data.episode_ends())),
                      "obs_dim": data.obs_dim, "act_dim": data.act_dim},
             "policies": names, "task": None if task is None else task.name, "horizon": horizon, "gamma": gamma,
             "trials": trials, "seed": seed, "estimator_names": estimators,
             "initial_states": "data episode starts" if task is None else f"task {task.name!r} reset",
             "behavior": None, "estimators": {}, "failed": {}, "oracle": None,
             "versions": runner.versions(), "device": runner.device()}
    log(f"[rank] {len(data)} transitions, {len(names)} policies, estimators {', '.join(estimators)}, {trials} trials, "
        f"horizon {horizon}, γ = {gamma}, initial states from the {state['initial_states']}")
    started = time.perf_counter()
    behavior = None
    if any(name in USES_BEHAVIOR for name in estimators):
        from stitch_jax.policies.bc import fit_behavior_cloning

        bc_started = time.perf_counter()
        behavior = fit_behavior_cloning(data, jax.random.fold_in(jax.random.PRNGKey(seed), BEHAVIOR_KEY),
                                        progress=progress, **(bc_kwargs or {}))
        state["behavior_fit_s"] = time.perf_counter() - bc_started
        state["behavior"] = "behavior cloning"
        log(f"[rank] behavior policy cloned from the data ({state['behavior_fit_s']:.1f} s)")
    true = None
    if oracle:
        true = _oracle(task, policy, params, seed, oracle_rollouts, horizon, gamma, log)
        state["oracle"] = true
    with tempfile.TemporaryDirectory(prefix="stitch_jax_rank_") as scratch:
        work = out if out is not None else pathlib.Path(scratch)
        with Progress(progress, total=len(estimators), desc="rank", unit="estimator") as bar:
            for i, name in enumerate(estimators):
                tag = f"[rank] ({i + 1}/{len(estimators)}) {name}"
                settings = {**FIT_DEFAULTS.get(name, {}), **fit.get(name, {})}
                try:
                    record = _run_one(name, classes[name], settings, data, policy, params, names, task, behavior,
                                      horizon, gamma, trials, seed, work, progress, log, tag)
                except Exception as err:  # one estimator's failure must not discard the others
                    state["failed"][name] = f"{type(err).__name__}: {err}"
                    log(f"{tag}: failed: {state['failed'][name]}")
                else:
                    if true is not None and len(names) >= 2 and np.ptp(true["mean"]) > 0:
                        record["metrics"] = metrics.summarize(true["mean"], np.asarray(record["estimates"]),
                                                              top_k=2)
                    state["estimators"][name] = record
                bar.update(1)
                if out is not None:
                    write_results(out, state)
    means = {n: r["mean"] for n, r in state["estimators"].items()}
    if true is not None:
        means["true value"] = true["mean"]
    state["agreement"] = agreement(means)
    state["total_s"] = time.perf_counter() - started
    if out is not None:
        write_results(out, state)
        try:
            state["figure"] = str(_figure(out, state))
        except Exception as err:  # a broken figure must not discard the estimates
            state["figure_error"] = f"{type(err).__name__}: {err}"
        write_results(out, state)
    return state


def _oracle(task, policy, params, seed, n_rollouts, horizon, gamma, log) -> dict:
    """True values of every policy: the mean ± SE of `n_rollouts` task rollouts each (`rollout_returns`)."""
    from stitch_jax.envs.rollout import rollout_returns

    started = time.perf_counter()
    key = jax.random.fold_in(jax.random.PRNGKey(seed), ORACLE_KEY)
    returns = np.asarray(rollout_returns(task, policy, params, key, n_rollouts, horizon=horizon, gamma=gamma),
                         np.float64)
    mean, se = returns.mean(axis=1), returns.std(axis=1, ddof=1) / np.sqrt(returns.shape[1])
    log(f"[rank] true values from {n_rollouts} rollouts of task {task.name!r} per policy "
        f"({time.perf_counter() - started:.1f} s)")
    return {"mean": mean.tolist(), "se": se.tolist(), "n_rollouts": int(n_rollouts)}


def _run_one(name, cls, settings, data, policy, params, names, task, behavior, horizon, gamma, trials, seed, work,
             progress, log, tag) -> dict:
    """Fit one estimator, compile and run its estimate for every policy × trial; returns its record."""
    log(f"{tag}: fitting {cls.__name__}")
    started = time.perf_counter()
    kwargs, info = runner.fit_keywords(name, settings, data, seed, work / name, progress)
    kwargs = {**runner.horizon_keywords(cls, {"horizon": horizon, "gamma": gamma}, kwargs), **kwargs}
    estimator = cls.fit(data, policy, runner.estimator_key(seed, name, "fit"), task=task,
                        behavior=behavior if name in USES_BEHAVIOR else None, progress=progress, **kwargs)
    fit_s = time.perf_counter() - started
    compile_s = float(estimator.compile(params, trials)) if callable(getattr(estimator, "compile", None)) else 0.0
    started = time.perf_counter()
    estimates = np.asarray(estimator.estimate(params, runner.estimator_key(seed, name, "estimate"), trials=trials),
                           np.float64)
    estimate_s = time.perf_counter() - started
    mean, se = mean_se(estimates)
    record = {"name": name, "class": f"{cls.__module__}.{cls.__qualname__}", "settings": settings,
              "estimates": estimates.tolist(), "mean": mean.tolist(), "se": se.tolist(),
              "ranking": ranking(names, mean, se), "fit_s": fit_s, "compile_s": compile_s, "estimate_s": estimate_s,
              **info}
    if callable(getattr(estimator, "weight_diagnostics", None)):
        record["weights"] = {k: v.tolist() for k, v in estimator.weight_diagnostics(params).items()}
    log(f"{tag}: {ranking_text(record['ranking'])} (fit {fit_s:.1f} s, compile {compile_s:.1f} s, estimate "
        f"{estimate_s:.1f} s)")
    return record


# ---------------------------------------------------------------------------------------------- results
def _value(mean, se) -> str:
    return f"{mean:.2f} ± {se:.2f}" if math.isfinite(se) else f"{mean:.2f}"


def estimates_table(state: dict) -> str:
    """Markdown: one row per policy, each estimator's mean ± SE (its best policy in bold), then the true value."""
    records = list(state["estimators"].values())
    true = state.get("oracle")
    head = ["policy"] + [r["name"] for r in records] + (["true value ± SE"] if true else [])
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for p, name in enumerate(state["policies"]):
        cells = [name]
        for r in records:
            text = _value(r["mean"][p], r["se"][p])
            cells.append(f"**{text}**" if p == int(np.argmax(r["mean"])) else text)
        if true:
            cells.append(_value(true["mean"][p], true["se"][p]))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def agreement_table(state: dict) -> str:
    """Markdown: the pairwise Spearman correlations of `state["agreement"]`."""
    rho = state["agreement"]["spearman"]
    keys = list(rho)
    lines = ["| | " + " | ".join(keys) + " |", "|" + "---|" * (len(keys) + 1)]
    for a in keys:
        lines.append(f"| {a} | " + " | ".join("n/a" if math.isnan(rho[a][b]) else f"{rho[a][b]:.2f}" for b in keys)
                     + " |")
    return "\n".join(lines) + "\n"


def results_markdown(state: dict) -> str:
    """results.md: estimates, rankings, agreement, weight diagnostics, metrics against the true values."""
    records = list(state["estimators"].values())
    source = state["data"]["source"] or "transitions"
    lines = [f"# Policy ranking: {source}", "",
             f"{len(state['policies'])} policies, {state['data']['n_transitions']} transitions in "
             f"{state['data']['n_episodes']} episodes, horizon {state['horizon']}, γ = {state['gamma']}, initial "
             f"states from the {state['initial_states']}, behavior policy: {state['behavior'] or 'not used'}. "
             f"Values are the mean ± standard error over {state['trials']} trials, which differ only by key (model "
             f"initialisation and minibatches, bootstrap resamples of the episodes, sampled rollouts); each "
             f"estimator's best policy is in bold.", ""]
    if not records:
        lines.append("(no estimator has finished yet)")
    else:
        lines += [estimates_table(state), "## Ranking by each estimator", "",
                  f"Best first; `>` where two neighbours' means differ by more than {DISTINCT_SE:g} combined standard "
                  f"errors, `≈` where they do not.", ""]
        lines += [f"- {r['name']}: {ranking_text(r['ranking'])}" for r in records]
        true = state.get("oracle")
        if true:
            order = ranking(state["policies"], np.asarray(true["mean"]), np.asarray(true["se"]))
            lines.append(f"- true value ({true['n_rollouts']} rollouts per policy): {ranking_text(order)}")
        if "agreement" in state:
            lines += ["", "## Agreement", "", "Spearman rank correlation between the mean estimates (1: the same "
                      "order, −1: reversed):", "", agreement_table(state)]
            names = state["policies"]
            tops = {a: names[p] for a, p in state["agreement"]["top"].items()}
            lines.append("Top policy: " + "; ".join(f"{a} {p}" for a, p in tops.items()) + ".")
        weighted = [r for r in records if "weights" in r]
        if weighted:
            lines += ["", "## Importance weights", "",
                      "Effective sample size of the episodes' cumulative weights (of "
                      f"{state['data']['n_episodes']} episodes at most) and the fraction of rows whose weight was "
                      "truncated; an ESS near 1 means one episode carries the estimate, which is then unreliable.",
                      ""]
            head = ["policy"] + [f"{r['name']} ESS (capped)" for r in weighted]
            lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
            for p, name in enumerate(state["policies"]):
                cells = [f"{r['weights']['ess'][p]:.1f} ({100 * r['weights']['capped_fraction'][p]:.0f}%)"
                         for r in weighted]
                lines.append("| " + " | ".join([name] + cells) + " |")
        if true and all("metrics" in r for r in records):
            lines += ["", "## Against the true values", "", runner.results_table(records)]
    for name, reason in state["failed"].items():
        lines.append(f"- {name}: FAILED ({reason})")
    if "figure" in state:
        lines += ["", f"![values]({pathlib.Path(state['figure']).name})"]
    return "\n".join(lines).rstrip() + "\n"


def write_results(out: pathlib.Path, state: dict) -> None:
    """Rewrite out/results.json and out/results.md from `state` (each replaced atomically)."""
    runner.write_atomic(out / RESULTS_JSON, json.dumps(state, indent=1, allow_nan=True))
    runner.write_atomic(out / RESULTS_MD, results_markdown(state))


def _figure(out: pathlib.Path, state: dict) -> pathlib.Path:
    from stitch_jax import figures

    values = {n: (np.asarray(r["mean"]), np.asarray(r["se"])) for n, r in state["estimators"].items()}
    true = state.get("oracle")
    return figures.value_bars(state["policies"], values, out / VALUES_PNG,
                              true_values=None if not true else (np.asarray(true["mean"]), np.asarray(true["se"])),
                              ylabel=f"value (discounted return, H = {state['horizon']}, γ = {state['gamma']})")

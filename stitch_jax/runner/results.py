"""A run's results: the results dict with its provenance (versions, device), results.json and results.md (each
rewritten atomically), the markdown tables and the printed summary.

    run_dir/results.json   per-policy per-trial estimates, metrics, fit / compile / estimate seconds and the device
                           that measured them, settings, versions, device, skipped and failed estimators
    run_dir/results.md     one row per estimator: Log-RMSE, Spearman, Regret@1 (mean ± SE over trials; the best
                           of each column in bold, whichever estimator it is), then the per-policy means
"""

from __future__ import annotations

import importlib
import json
import math
import os
import pathlib
import platform
import subprocess
import sys

import numpy as np

from stitch_jax import devices

METRICS = (("log_rmse", "Log-RMSE", min), ("spearman", "Spearman", max), ("regret_at_1", "Regret@1", min))
"""results.md columns: summary key, header, and which end is best."""
RESULTS_JSON, RESULTS_MD, FIGURES = "results.json", "results.md", "figures"


# ---------------------------------------------------------------------------------------------- provenance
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
    """results.json's "device": `devices.describe()`'s backend, device kind, device count, host and CPU count."""
    described = devices.describe()
    return {key: described[key] for key in ("backend", "device", "n_devices", "host", "cpu_count")}


def new_results(config: dict, suite, n_transitions: int) -> dict:
    """The results dict of a run starting on `suite` with the JSON-form `config`: no estimator yet."""
    return {"config": config, "n_targets": suite.n_targets, "horizon": suite.oracle.get("horizon"),
            "gamma": suite.oracle.get("gamma"), "n_transitions": n_transitions,
            "oracle": suite.oracle_values.tolist(), "oracle_se": suite.oracle_se.tolist(),
            "versions": versions(), "device": device(), "estimators": {}, "skipped": {}, "failed": {}}


# ---------------------------------------------------------------------------------------------- tables
def format_stat(stat: dict) -> str:
    """`{"mean", "se"}` as "mean ± se" (3 decimals), the mean alone when se is not finite, "n/a" for no mean."""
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
            text = format_stat(r["metrics"][key])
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


# ---------------------------------------------------------------------------------------------- files
def write_atomic(path: pathlib.Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def _jobs_note(config: dict) -> str:
    jobs = config["jobs"]
    return f" Estimators ran up to {jobs} at a time (jobs), so their seconds overlap." if jobs > 1 else ""


def write_results(run_dir: pathlib.Path, state: dict) -> None:
    """Rewrite results.json and results.md from the run `state` (atomic replace of each file)."""
    run_dir = pathlib.Path(run_dir)
    write_atomic(run_dir / RESULTS_JSON, json.dumps(state, indent=1, allow_nan=True))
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
    write_atomic(run_dir / RESULTS_MD, "\n".join(lines).rstrip() + "\n")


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

"""The scripts in experiments/ use only public names of `stitch_jax.runner` (an AST scan of imports and attribute
reads), and every name the runner has published stays importable from the package."""

import ast
import pathlib

import pytest

from stitch_jax import runner

EXPERIMENTS = pathlib.Path(__file__).resolve().parents[1] / "experiments"
RUNNER = "stitch_jax.runner"
PUBLISHED = ("ESTIMATOR_NAMES", "DEFAULTS", "RUN_KEYS", "METRICS", "RESULTS_JSON", "RESULTS_MD", "FIGURES", "PURPOSE",
             "LONGEST_FIRST", "SINGLE_THREADED_XLA", "EstimatorUnavailable", "load_config", "merge_config",
             "validate_config", "parse_value", "apply_override", "estimator_classes", "resolve_estimator",
             "dataset_key", "config_dataset", "estimator_key", "fit_keywords", "versions", "device", "best_rows",
             "results_table", "per_policy_table", "write_results", "clear_run", "run_evaluation", "start_order",
             "has_rollouts", "print_summary", "EvalConfig", "build_estimator", "run_estimator", "format_stat")


def _private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def _dotted(node) -> str | None:
    """`a.b.c` of a Name / Attribute chain, else None."""
    parts = []
    while isinstance(node, ast.Attribute):
        parts.append(node.attr)
        node = node.value
    if not isinstance(node, ast.Name):
        return None
    return ".".join([node.id] + parts[::-1])


def private_runner_uses(source: str) -> list[str]:
    """Each use of a private name of stitch_jax.runner or one of its submodules in `source`: `from ... import _x`,
    and `_x` read from a name bound to the runner (`from stitch_jax import runner`, `import stitch_jax.runner as r`,
    `from stitch_jax.runner import build`) or from the dotted `stitch_jax.runner[.module]`."""
    tree = ast.parse(source)
    bound, found = {}, []  # local name -> runner module it is bound to
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            for alias in node.names:
                full = f"{node.module}.{alias.name}"
                if node.module == RUNNER or node.module.startswith(RUNNER + "."):
                    if _private(alias.name):
                        found.append(f"line {node.lineno}: from {node.module} import {alias.name}")
                    else:
                        bound[alias.asname or alias.name] = full
                elif full == RUNNER:
                    bound[alias.asname or alias.name] = full
        elif isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name == RUNNER or alias.name.startswith(RUNNER + "."):
                    if any(_private(part) for part in alias.name.split(".")):
                        found.append(f"line {node.lineno}: import {alias.name}")
                    if alias.asname:
                        bound[alias.asname] = alias.name
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute) and _private(node.attr):
            owner = _dotted(node.value)
            if owner is None:
                continue
            head, _, rest = owner.partition(".")
            module = bound.get(head, head) + (f".{rest}" if rest else "")
            if module == RUNNER or module.startswith(RUNNER + "."):
                found.append(f"line {node.lineno}: {owner}.{node.attr}")
    return found


def test_the_scan_finds_private_uses_in_every_form():
    source = """
from stitch_jax import runner
from stitch_jax import runner as r
import stitch_jax.runner
import stitch_jax.runner.results as results
from stitch_jax.runner import build, _fmt
from stitch_jax.runner.execution import _run_one
from stitch_jax import paths
runner._fmt(x); r._denoiser(); stitch_jax.runner._x; results.write_atomic; build._table_class
runner.format_stat(x); runner.__doc__; paths._private; other._fmt
"""
    assert sorted(private_runner_uses(source)) == sorted([
        "line 6: from stitch_jax.runner import _fmt", "line 7: from stitch_jax.runner.execution import _run_one",
        "line 9: runner._fmt", "line 9: r._denoiser", "line 9: stitch_jax.runner._x",
        "line 9: build._table_class"])


@pytest.mark.parametrize("script", sorted(p.relative_to(EXPERIMENTS).as_posix() for p in EXPERIMENTS.rglob("*.py")))
def test_experiments_use_only_public_runner_names(script):
    uses = private_runner_uses((EXPERIMENTS / script).read_text())
    assert not uses, f"experiments/{script} uses private names of stitch_jax.runner: {uses}"


def test_published_runner_names_stay_importable():
    missing = [name for name in PUBLISHED if not hasattr(runner, name)]
    assert not missing and set(PUBLISHED) <= set(runner.__all__)

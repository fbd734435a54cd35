"""Shared test setup: CPU jax, and helpers several test files use (`from conftest import ...`)."""

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
# ≈ 3/4 of the suite's time is XLA compiling small programs. XLA's CPU backend at optimization level 2 instead of
# its default compiles them 20-30 % faster and runs them about as fast (BENCHMARKS.md, "Eighth and ninth
# sessions"). Set for the tests and their subprocesses only; an XLA_FLAGS that already names a level wins.
if "--xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} --xla_backend_optimization_level=2".strip()

import jax.numpy as jnp  # noqa: E402  (after the platform choice)
import pytest  # noqa: E402


@pytest.hookimpl(tryfirst=True)  # before xdist reads the groups
def pytest_collection_modifyitems(config, items):
    """Tests that use a module-scoped fixture join their module's `xdist_group` and run first, so that under
    `make test`'s `--dist loadgroup` such a fixture (a trained model, an MJX rollout) is built on one worker, not on
    both, and the long groups do not start last."""
    grouped, single = [], []
    for item in items:
        info = getattr(item, "_fixtureinfo", None)
        defs = {} if info is None else info.name2fixturedefs
        if any(d[-1].scope == "module" for d in defs.values()):
            item.add_marker(pytest.mark.xdist_group(item.module.__name__))
            grouped.append(item)
        else:
            single.append(item)
    # the groups are the long units of work: sent first, the single tests then fill both workers up to the end
    items[:] = grouped + single


def unit_gaussian_score(mean):
    """The reference's "score" ∇ₐ log N(a; mean(s), I) = mean(s) − a, here with a state-independent mean."""
    return lambda obs, act: jnp.broadcast_to(jnp.asarray(mean, jnp.float32), act.shape) - act

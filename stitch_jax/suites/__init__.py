"""Benchmark suites: recipe, ladder and behavior selection, resumable build, loading."""

from stitch_jax._lazy import lazy_namespace

__getattr__, __dir__ = lazy_namespace(__name__, {
    "SuiteRecipe": "recipe", "default_recipe": "recipe", "stream_key": "recipe",
    "select_ladder": "selection", "select_behavior": "selection", "screen_candidates": "selection",
    "gap_ratio": "selection",
    "build_suite": "build", "BuildInterrupted": "build",
    "Suite": "load", "load_suite": "load",
})

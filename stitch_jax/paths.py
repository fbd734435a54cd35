"""Files shipped beside the package in a source checkout (configs, committed suites, scripts), found from the
package's location rather than from the current directory."""

import pathlib

SOURCE_ROOT = pathlib.Path(__file__).resolve().parent.parent
"""The checkout holding `stitch_jax/`, `experiments/` and `tests/`."""

EXPERIMENTS = SOURCE_ROOT / "experiments"
EVAL_CONFIGS = EXPERIMENTS / "configs" / "eval"
TOY_FIGURES_SCRIPT = EXPERIMENTS / "toy_figures.py"


def resolve(path) -> pathlib.Path:
    """`path` as given, or, for a relative path missing from the working directory, the same path under
    `SOURCE_ROOT` when it exists there (so `experiments/configs/demo.json` works from any directory)."""
    path = pathlib.Path(path)
    in_checkout = SOURCE_ROOT / path
    return in_checkout if not path.is_absolute() and not path.exists() and in_checkout.exists() else path

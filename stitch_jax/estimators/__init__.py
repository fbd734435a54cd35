"""Off-policy estimators behind one interface."""

from stitch_jax._lazy import lazy_namespace

ESTIMATORS = {
    "stitch": ("stitch", "StitchOPE"),
    "naive": ("naive", "Naive"),
    "pdis": ("importance", "PDIS"),
    "wpdis": ("importance", "WPDIS"),
    "fqe": ("fqe", "FQE"),
    "dr": ("dr", "DR"),
    "dre": ("dre", "DRE"),
    "mbr": ("model_based", "MBR"),
    "pgd": ("pgd", "PGD"),
    "dwm": ("dwm", "DWM"),
}
"""The estimator table: short name (eval configs, the runner, results tables; the class's `name`) -> (submodule,
class), in table order."""

__getattr__, __dir__ = lazy_namespace(__name__, {
    **{cls: module for module, cls in ESTIMATORS.values()},
    "StitchPreset": "stitch_preset", "PRESETS": "stitch_preset",
    "Estimator": "base", "BatchedEstimator": "base", "evaluate": "base",
})

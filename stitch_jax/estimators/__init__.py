"""Off-policy estimators behind one interface."""

from stitch_jax._lazy import lazy_namespace

__getattr__, __dir__ = lazy_namespace(__name__, {
    "StitchOPE": "stitch", "StitchPreset": "stitch_preset", "PRESETS": "stitch_preset",
    "Naive": "naive",
    "PDIS": "importance", "WPDIS": "importance",
    "FQE": "fqe",
    "DR": "dr",
    "DRE": "dre",
    "MBR": "model_based",
    "PGD": "pgd",
    "DWM": "dwm",
    "Estimator": "base", "BatchedEstimator": "base", "evaluate": "base",
})

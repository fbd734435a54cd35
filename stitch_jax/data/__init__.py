"""Offline data: transitions, episodes, training windows, normalisation, file I/O."""

from stitch_jax._lazy import lazy_namespace

__getattr__, __dir__ = lazy_namespace(__name__, {
    "Transitions": "transitions", "Episodes": "transitions",
    "window_starts": "windows", "gather_windows": "windows", "training_window_starts": "windows",
    "reference_window_starts": "windows",
    "Normalizer": "normalize",
    "save_npz": "io", "load_npz": "io", "load_d4rl_hdf5": "io", "load_minari": "io",
    "load_transitions": "io",
})

"""`load_script("sweeps/seed_table.py")`: a script under experiments/ imported as a module, for its tests."""

import importlib.util
import pathlib

EXPERIMENTS = pathlib.Path(__file__).resolve().parents[1] / "experiments"


def load_script(relative_path: str):
    """The module of `experiments/<relative_path>`, executed once per call (named after its file)."""
    path = EXPERIMENTS / relative_path
    spec = importlib.util.spec_from_file_location(path.stem, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module

"""Files shipped inside the package (package data, found with `importlib.resources`, so an installed copy has them):

    stitch_jax/configs/eval/<task>.json       eval configs (`<task>_cpu.json`: the CPU protocols of the MJX tasks)
    stitch_jax/configs/denoisers/<name>.json  DiffusionConfig JSON files the eval configs and `make train` name
    stitch_jax/suites/data/<task>/            committed benchmark suites (`load_suite(task)`)

A config is named by the user's own path, or by its path relative to `configs/` ("denoisers/demo.json",
"eval/hopper_cpu.json"): `resolve` tries the first, then the second.
"""

import importlib.resources
import pathlib


def _package_dir(*parts: str) -> pathlib.Path:
    root = importlib.resources.files("stitch_jax")
    if not isinstance(root, pathlib.Path):
        raise RuntimeError(f"stitch_jax is installed as {root!r}, not as a directory; its suites and configs need a "
                           f"directory install")
    return root.joinpath(*parts)


CONFIGS = _package_dir("configs")
EVAL_CONFIGS = CONFIGS / "eval"
DENOISER_CONFIGS = CONFIGS / "denoisers"
SUITES = _package_dir("suites", "data")


def resolve(path) -> pathlib.Path:
    """`path` as given when it is absolute or exists from the working directory; else the shipped config of that
    name under `CONFIGS` when there is one; else `path` as given."""
    path = pathlib.Path(path)
    shipped = CONFIGS / path
    return shipped if not path.is_absolute() and not path.exists() and shipped.exists() else path

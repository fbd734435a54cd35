"""Shipped files resolve from the package's location, not from the current directory; the user's own path wins."""

import json

from stitch_jax import paths
from stitch_jax.demo import DEMO_CONFIG
from stitch_jax.diffusion.config import DiffusionConfig


def test_shipped_configs_load_from_any_directory(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    tiny = paths.resolve("denoisers/tiny.json")
    assert tiny == paths.DENOISER_CONFIGS / "tiny.json" and tiny.is_absolute()
    raw = json.loads(tiny.read_text())
    assert DiffusionConfig.from_dict({k: v for k, v in raw.items() if k != "task"}).horizon == raw["horizon"]
    assert DEMO_CONFIG == paths.resolve("eval/pendulum.json") and json.loads(DEMO_CONFIG.read_text())["task"] == \
        "pendulum"
    assert (paths.SUITES / "pendulum" / "recipe.json").is_file()
    assert paths.CONFIGS.parent == paths.SUITES.parent.parent  # both inside the imported package


def test_existing_and_absolute_paths_are_kept(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "denoisers").mkdir(parents=True)
    local = tmp_path / "denoisers" / "tiny.json"
    local.write_text("{}")
    assert paths.resolve("denoisers/tiny.json").resolve() == local
    assert paths.resolve(str(tmp_path / "missing.json")) == tmp_path / "missing.json"
    assert paths.resolve("not/shipped.json").as_posix() == "not/shipped.json"

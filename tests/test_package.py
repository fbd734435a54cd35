import importlib
import types

import pytest

PUBLIC = {
    "stitch_jax.data": ["Transitions", "window_starts", "gather_windows", "Normalizer", "save_npz", "load_npz",
                        "load_d4rl_hdf5", "load_minari"],
    "stitch_jax.diffusion": ["TemporalUNet", "cosine_schedule", "DiffusionConfig", "q_sample", "loss",
                             "denoise_mean", "train_diffusion", "GuidanceConfig", "sample_chunk", "SamplerStep",
                             "ddpm_step", "ddim_step", "stitch"],
    "stitch_jax.policies": ["GaussianPolicy", "score", "DiffusionPolicy", "fit_behavior_cloning"],
    "stitch_jax.training": ["PPOConfig", "train_ppo", "SACConfig", "train_sac", "ReplayBuffer",
                            "TrainingInterrupted"],
    "stitch_jax.envs": ["make_task", "TaskSpec", "rollout_returns", "make_dataset"],
    "stitch_jax.suites": ["load_suite", "build_suite", "default_recipe", "select_ladder"],
    "stitch_jax.estimators": ["StitchOPE"],
}


@pytest.mark.parametrize("package", sorted(PUBLIC))
def test_public_names_resolve_to_callables(package):
    module = importlib.import_module(package)
    for name in PUBLIC[package]:
        assert callable(getattr(module, name)), f"{package}.{name}"


def test_function_named_like_its_module_stays_the_function():
    import stitch_jax.diffusion.stitching  # noqa: F401  (the module has its own name: no shadowing)
    from stitch_jax.diffusion import stitch

    assert callable(stitch) and not isinstance(stitch, types.ModuleType)


def test_module_entries_and_unknown_names():
    from stitch_jax.envs import toy

    assert isinstance(toy, types.ModuleType) and hasattr(toy, "overlap_dataset")
    with pytest.raises(AttributeError, match="has no attribute 'nope'"):
        importlib.import_module("stitch_jax.envs").nope
    from stitch_jax import checkpoint, metrics  # noqa: F401


def test_an_installed_wheel_finds_its_suites_and_configs(tmp_path):
    """The wheel of this checkout carries every committed suite file and shipped config, and a copy installed
    from it, imported from another directory, loads the pendulum suite, its eval config and the denoiser config
    that config names, all from the installed copy."""
    import os
    import pathlib
    import shutil
    import subprocess
    import sys
    import zipfile

    root = pathlib.Path(__file__).resolve().parents[1]
    source = tmp_path / "source"
    source.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(root / name, source / name)
    shutil.copytree(root / "stitch_jax", source / "stitch_jax", ignore=shutil.ignore_patterns("__pycache__"))
    pip = [sys.executable, "-m", "pip", "--disable-pip-version-check", "-q"]
    subprocess.run(pip + ["wheel", "--no-deps", "--no-build-isolation", "--no-index", "-w", str(tmp_path / "dist"),
                          str(source)], check=True, capture_output=True, timeout=120)
    (wheel,) = (tmp_path / "dist").glob("stitch_jax-*.whl")
    shipped = {p.relative_to(root).as_posix() for folder in ("stitch_jax/configs", "stitch_jax/suites/data")
               for p in (root / folder).rglob("*") if p.is_file() and "__pycache__" not in p.parts}
    assert len([p for p in shipped if "/suites/data/pendulum/" in p]) > 10 and "stitch_jax/configs/eval/pendulum.json" \
        in shipped and "stitch_jax/configs/denoisers/demo.json" in shipped
    assert shipped <= set(zipfile.ZipFile(wheel).namelist())

    site = tmp_path / "site"
    subprocess.run(pip + ["install", "--no-deps", "--no-index", "--target", str(site), str(wheel)], check=True,
                   capture_output=True, timeout=120)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    check = """if True:
        import pathlib, stitch_jax
        from stitch_jax.runner import EvalConfig, diffusion_config
        from stitch_jax.suites import load_suite
        site = pathlib.Path(stitch_jax.__file__).resolve().parents[1]
        suite = load_suite("pendulum")
        config = EvalConfig.for_task("pendulum")
        denoiser = diffusion_config(config.fit["stitch"]["diffusion"])
        print(site, suite.path.resolve().is_relative_to(site), suite.n_targets, config.task, denoiser.horizon)
    """
    env = {**os.environ, "PYTHONPATH": str(site), "JAX_PLATFORMS": "cpu"}
    done = subprocess.run([sys.executable, "-c", check], cwd=elsewhere, env=env, capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == [str(site.resolve()), "True", "10", "pendulum", "8"]

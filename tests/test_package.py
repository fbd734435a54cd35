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

"""Suite: ladder / behavior selection, recipe checks (PPO and SAC), loading errors, the committed suites, resumable
builds."""

import dataclasses
import itertools
import json
import shutil
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from stitch_jax import checkpoint, paths
from stitch_jax.envs import rollout_returns
from stitch_jax.training.ppo import PPOConfig
from stitch_jax.training.sac import SACConfig
from stitch_jax.suites import load_suite, select_ladder
from stitch_jax.suites.build import BuildInterrupted, behavior_offset, build_suite
from stitch_jax.suites.recipe import RECIPE_VERSION, SuiteRecipe, default_recipe
from stitch_jax.suites.selection import gap_ratio, screen_candidates, select_behavior

ROOT = paths.SUITES
COMMITTED = sorted(p.name for p in ROOT.iterdir() if (p / "recipe.json").exists())


def _objective(values, idx, n):
    return float(((values[idx] - np.linspace(values.min(), values.max(), n)) ** 2).sum())


@pytest.mark.parametrize("seed", range(6))
def test_ladder_monotone_distinct_with_min_max_endpoints(seed):
    rng = np.random.default_rng(seed)
    values = np.sort(rng.normal(size=40)).cumsum()[rng.permutation(40)]  # uneven spacing, shuffled
    idx = select_ladder(values, n=10)
    assert idx.shape == (10,) and len(set(idx.tolist())) == 10
    assert np.all(np.diff(values[idx]) >= 0)
    assert values[idx[0]] == values.min() and values[idx[-1]] == values.max()


def test_ladder_recovers_an_even_grid():
    grid = np.linspace(-1000.0, -150.0, 19)
    perm = np.random.default_rng(0).permutation(19)
    idx = select_ladder(grid[perm], n=10)
    np.testing.assert_allclose(grid[perm][idx], grid[::2])


@pytest.mark.parametrize("seed", range(4))
def test_ladder_is_the_optimal_increasing_choice(seed):
    """Brute force over all subsets (endpoints fixed) of a small set: the DP attains the minimum objective."""
    values = np.random.default_rng(10 + seed).exponential(size=9)
    n = 5
    lo, hi = int(np.argmin(values)), int(np.argmax(values))
    middle = [i for i in range(9) if i not in (lo, hi)]
    best = min(_objective(values, np.array(sorted([lo, *c, hi], key=lambda i: values[i])), n)
               for c in itertools.combinations(middle, n - 2))
    assert _objective(values, select_ladder(values, n), n) == pytest.approx(best, rel=1e-12)


def test_ladder_and_behavior_reject_bad_input():
    with pytest.raises(ValueError, match="finite"):
        select_ladder([0.0, np.nan, 1.0], 2)
    with pytest.raises(ValueError, match="n <= len"):
        select_ladder(np.arange(5.0), 10)
    with pytest.raises(ValueError, match="equal"):
        select_ladder(np.ones(12), 10)
    with pytest.raises(ValueError, match="fraction"):
        select_behavior(np.arange(5.0), 1.5)


def test_behavior_is_a_third_of_the_min_max_range():
    values = np.array([-150.0, -1000.0, -800.0, -600.0, -200.0])  # target -1000 + 850/3 = -716.7
    assert select_behavior(values) == 2
    assert select_behavior(np.array([0.0, 1.0, 2.0, 3.0, 30.0])) == 3  # target 10: 3 is nearer than 30


def test_screen_candidates_cover_every_level():
    values = np.random.default_rng(3).normal(size=50).cumsum()
    cands = screen_candidates(values, n=10, per_target=2)
    assert np.all(np.diff(cands) > 0) and {np.argmin(values), np.argmax(values)} <= set(cands.tolist())
    for level in np.linspace(values.min(), values.max(), 10):
        nearest2 = np.argsort(np.abs(values - level), kind="stable")[:2]
        assert set(nearest2.tolist()) <= set(cands.tolist())


def test_screen_candidates_grow_until_ladder_and_behavior_fit():
    values = np.concatenate([[0.0], 10.0 + 0.01 * np.arange(20)])  # one low value, a tight cluster high
    cands = screen_candidates(values, n=10, per_target=1)
    assert cands.size >= 11
    assert screen_candidates(values[:11], n=10, per_target=1).size == 11


def test_recipe_round_trip_and_validation():
    recipe = default_recipe("pendulum")
    assert SuiteRecipe.from_dict(json.loads(json.dumps(recipe.to_dict()))) == recipe
    sac = default_recipe("halfcheetah")
    assert (sac.trainer, sac.ppo, sac.training) == ("sac", None, sac.sac)
    assert SuiteRecipe.from_dict(json.loads(json.dumps(sac.to_dict()))) == sac
    assert SuiteRecipe("pendulum").training == PPOConfig()
    with pytest.raises(ValueError, match="either ppo or sac"):
        SuiteRecipe("halfcheetah", ppo=recipe.ppo, sac=sac.sac)
    with pytest.raises(ValueError, match="18750 SAC updates with snapshot_every=2000"):
        dataclasses.replace(sac, snapshot_every=2000)
    with pytest.raises(ValueError, match="recipe version"):
        SuiteRecipe.from_dict({**recipe.to_dict(), "version": RECIPE_VERSION + 1})
    with pytest.raises(ValueError, match="fewer than n_targets"):
        SuiteRecipe("pendulum", ppo=recipe.ppo, snapshot_every=100)
    with pytest.raises(ValueError, match="unknown task"):
        default_recipe("cartpole")


@pytest.mark.parametrize("task", COMMITTED)
def test_committed_recipe_json_loads_as_a_recipe(task):
    """The recipe fields of every committed recipe.json load as a recipe of its trainer: those written before
    recipes could name SAC (no "sac" key) as PPO recipes, their missing fields at the defaults."""
    record = json.loads((ROOT / task / "recipe.json").read_text())
    names = {f.name for f in dataclasses.fields(SuiteRecipe)}
    recipe = SuiteRecipe.from_dict({k: v for k, v in record.items() if k in names})
    trainer = "sac" if record.get("sac") is not None else "ppo"
    assert (recipe.task, recipe.trainer) == (task, trainer)
    assert getattr(recipe, trainer).to_dict() == record[trainer]
    assert getattr(recipe, {"sac": "ppo", "ppo": "sac"}[trainer]) is None


@pytest.fixture(scope="module")
def suite():
    return load_suite("pendulum", ROOT)


def test_load_suite_names_missing_artifact(tmp_path):
    shutil.copytree(ROOT / "pendulum", tmp_path / "pendulum")
    (tmp_path / "pendulum" / "oracle.json").unlink()
    with pytest.raises(FileNotFoundError, match="missing artifact.*oracle.json"):
        load_suite("pendulum", tmp_path)
    with pytest.raises(FileNotFoundError, match="no suite for task 'hopper'"):
        load_suite("hopper", tmp_path)


def test_load_suite_rejects_other_recipe_version(tmp_path):
    shutil.copytree(ROOT / "pendulum", tmp_path / "pendulum")
    path = tmp_path / "pendulum" / "recipe.json"
    path.write_text(json.dumps({**json.loads(path.read_text()), "version": RECIPE_VERSION + 1}))
    with pytest.raises(ValueError, match=f"recipe version {RECIPE_VERSION + 1}"):
        load_suite("pendulum", tmp_path)


def test_committed_pendulum_suite(suite):
    assert suite.n_targets == 10
    assert suite.policy.validate_params(suite.target_params, leading=(10,)) == (10,)
    suite.policy.validate_params(suite.behavior_params)
    assert suite.oracle["n"] >= 200 and suite.oracle["horizon"] == 200 and suite.oracle["gamma"] == 0.99
    assert np.all(np.diff(suite.oracle_values) > 0), suite.oracle_values
    assert suite.oracle_values[0] < suite.behavior_value < suite.oracle_values[-1]
    assert len(set(suite.oracle["snapshots"])) == 10
    assert (ROOT / "pendulum" / "README.md").exists()
    size = sum(f.stat().st_size for f in (ROOT / "pendulum").rglob("*") if f.is_file())
    assert size < 10 * 2**20


def test_committed_oracle_agrees_with_fresh_rollouts(suite):
    """Worst and best targets, 64 fresh rollouts with another key: within 5 combined standard errors."""
    ends = jax.tree.map(lambda x: x[jnp.array([0, 9])], suite.target_params)
    fresh = np.asarray(rollout_returns(suite.task, suite.policy, ends, jax.random.PRNGKey(123), 64))
    stored = suite.oracle_values[[0, 9]]
    se = np.hypot(suite.oracle_se[[0, 9]], fresh.std(1) / np.sqrt(64))
    assert np.all(np.abs(fresh.mean(1) - stored) < 5 * se), (fresh.mean(1), stored, se)


def test_suite_dataset_is_deterministic(suite):
    a = suite.dataset(n_transitions=400)
    b = suite.dataset(n_transitions=400)
    assert len(a) == 400 and a.obs_dim == 3 and a.act_dim == 1
    np.testing.assert_array_equal(a.observations, b.observations)
    np.testing.assert_array_equal(a.actions, b.actions)
    assert np.asarray(a.timeouts).sum() == 2  # episodes of 200 steps


def test_screen_candidates_include_those_nearest_the_behavior_level():
    values = np.linspace(0.0, 90.0, 91)
    cands = screen_candidates(values, n=10, per_target=1, behavior_fraction=1 / 3, per_behavior=4)
    assert {29, 30, 31} <= set(cands.tolist())  # level 30: 30 is a ladder level too, 29 and 31 its neighbours
    with pytest.raises(ValueError, match="per_behavior"):
        screen_candidates(values, n=10, per_behavior=2)


def test_gap_ratio():
    assert gap_ratio([0.0, 1.0, 2.0, 3.0]) == pytest.approx(1.0)
    assert gap_ratio([3.0, 0.0, 1.0, 2.0, 10.0]) == pytest.approx(7.0)
    with pytest.raises(ValueError, match="distinct"):
        gap_ratio([1.0, 1.0, 1.0])


@pytest.mark.parametrize("task", COMMITTED)
def test_committed_suite_meets_the_ladder_rules(task):
    """Every committed suite loads; its ladder spreads (largest gap <= 2.5 x median gap) and its behavior's value
    lies within 10 % of the range from the one-third level."""
    suite = load_suite(task, ROOT)
    assert suite.n_targets == 10 and np.all(np.diff(suite.oracle_values) > 0)
    assert gap_ratio(suite.oracle_values) <= 2.5, suite.oracle_values
    assert behavior_offset(suite.oracle, 1 / 3) <= 0.10, (suite.behavior_value, suite.oracle_values)
    assert suite.behavior_value not in set(suite.oracle_values.tolist())


def _tiny_recipe():
    recipe = default_recipe("pendulum")
    ppo = dataclasses.replace(recipe.ppo, total_steps=8 * 16 * 6, num_envs=8, unroll_length=16, num_epochs=2,
                              num_minibatches=2, hidden=(8, 8), value_hidden=(8, 8))
    return dataclasses.replace(recipe, ppo=ppo, snapshot_every=1, n_targets=3, screen_rollouts=4, oracle_rollouts=6,
                               candidates_per_target=1, behavior_candidates=2, dataset_transitions=300,
                               eval_horizon=12)


def _artifacts(path):
    params, _ = checkpoint.restore(path / "policies")
    behavior, _ = checkpoint.restore(path / "behavior")
    record = json.loads((path / "recipe.json").read_text())
    ladder = {k: v for k, v in record["ladder"].items() if k != "train_wall_s"}
    return params, behavior, json.loads((path / "oracle.json").read_text()), \
        json.loads((path / "normalizer.json").read_text()), ladder


def test_resumed_build_equals_uninterrupted(tmp_path, monkeypatch):
    """Stopped once inside PPO (deadline) and once by a crash in the oracle stage's second chunk, then resumed: the
    same suite (oracle chunks of 3 of the 4 candidates: the last overlaps the one before)."""
    from stitch_jax.envs import rollout

    recipe = _tiny_recipe()
    build_suite(recipe, tmp_path / "a", progress=False, work_dir=tmp_path / "wa", oracle_chunk=3)
    with pytest.raises(BuildInterrupted, match="--resume"):
        build_suite(recipe, tmp_path / "b", progress=False, work_dir=tmp_path / "wb", deadline=time.perf_counter(),
                    oracle_chunk=3)
    state = json.loads((tmp_path / "wb" / "ppo" / "state" / "config.json").read_text())
    assert 0 < state["updates_done"] < recipe.ppo.num_updates

    real, calls = rollout.rollout_returns, []

    def crash_on_oracle(*args, **kwargs):
        calls.append(kwargs.get("first"))
        if len(calls) == 3:
            raise RuntimeError("machine taken back")
        return real(*args, **kwargs)

    monkeypatch.setattr(rollout, "rollout_returns", crash_on_oracle)
    with pytest.raises(RuntimeError, match="taken back"):
        build_suite(recipe, tmp_path / "b", progress=False, work_dir=tmp_path / "wb", resume=True, oracle_chunk=3)
    assert calls == [None, 0, 1]  # screen, first oracle chunk, crash in the second
    partial = json.loads((tmp_path / "wb" / "oracle_partial.json").read_text())
    n_candidates = len(partial["candidates"])
    assert list(partial["chunks"]) == ["0"] and n_candidates == 4
    assert (tmp_path / "wb" / "screen.json").exists() and not (tmp_path / "wb" / "oracle.json").exists()
    with pytest.raises(ValueError, match="chunks of 3 candidates, not 2; resume with --oracle-chunk 3"):
        build_suite(recipe, tmp_path / "b", progress=False, work_dir=tmp_path / "wb", resume=True, oracle_chunk=2)
    calls.clear()
    monkeypatch.setattr(rollout, "rollout_returns", lambda *a, **k: calls.append(k.get("first")) or real(*a, **k))
    build_suite(recipe, tmp_path / "b", progress=False, work_dir=tmp_path / "wb", resume=True, oracle_chunk=3)
    assert calls == [1]  # chunk 0 kept

    a, b = _artifacts(tmp_path / "a" / "pendulum"), _artifacts(tmp_path / "b" / "pendulum")
    jax.tree.map(np.testing.assert_array_equal, a[:2], b[:2])
    assert a[2:] == b[2:]
    assert (tmp_path / "b" / "pendulum" / "ladder.png").stat().st_size > 10_000


def test_resume_refuses_another_recipe(tmp_path):
    recipe = _tiny_recipe()
    with pytest.raises(BuildInterrupted):
        build_suite(recipe, tmp_path, progress=False, work_dir=tmp_path / "w", deadline=time.perf_counter())
    other = dataclasses.replace(recipe, oracle_rollouts=7)
    with pytest.raises(ValueError, match="another recipe.*oracle_rollouts"):
        build_suite(other, tmp_path, progress=False, work_dir=tmp_path / "w", resume=True)


def test_sac_build_stops_before_a_stage_and_resumes(tmp_path):
    """A SAC recipe builds through the same stages; stop_before="screen" keeps the trained snapshots (the final
    checkpoint alone suffices to resume: the trainer state is deleted) and a resume finishes the suite."""
    sac = SACConfig(total_steps=4 * 12, num_envs=4, gradient_steps=2, hidden=(8, 8), critic_hidden=(8, 8),
                    activation="tanh", batch_size=8, replay_size=48, warmup_steps=8)
    recipe = dataclasses.replace(_tiny_recipe(), ppo=None, sac=sac, snapshot_every=2)  # the PPO build's 7 policies
    work = tmp_path / "w"
    with pytest.raises(BuildInterrupted, match="before the screen stage"):
        build_suite(recipe, tmp_path, progress=False, work_dir=work, stop_before="screen")
    assert (work / "sac" / "final" / "config.json").exists() and not (work / "screen.json").exists()
    shutil.rmtree(work / "sac" / "state")
    with pytest.raises(BuildInterrupted, match="before the dataset stage"):
        build_suite(recipe, tmp_path, progress=False, work_dir=work, resume=True, stop_before="dataset")
    assert (work / "oracle.json").exists()
    suite = build_suite(recipe, tmp_path, progress=False, work_dir=work, resume=True)
    assert suite.recipe["sac"] == sac.to_dict() and suite.recipe["ppo"] is None
    assert suite.recipe["ladder"]["train_env_steps"] == 48 and len(suite.recipe["ladder"]["env_steps"]) == 7
    assert "SAC: 48 env steps" in (tmp_path / "pendulum" / "README.md").read_text()
    with pytest.raises(ValueError, match="stop_before"):
        build_suite(recipe, tmp_path, progress=False, work_dir=work, resume=True, stop_before="ppo")


def test_suite_command_line_overrides_the_recipes_trainer():
    from stitch_jax import cli

    args = cli.build_parser().parse_args(["suite", "--task", "halfcheetah", "--total-steps", "80000", "--num-envs",
                                          "4", "--stop-before", "screen"])
    recipe = cli.recipe_from_args(args)
    assert recipe.trainer == "sac" and (recipe.sac.total_steps, recipe.sac.num_envs) == (80_000, 4)
    assert recipe.sac.gradient_steps == default_recipe("halfcheetah").sac.gradient_steps
    assert args.stop_before == "screen"


def test_readme_names_the_device_of_every_stage():
    """One device for every stage reads "Built on X"; a build resumed elsewhere names each stage's device, and a
    stage timed before devices were recorded says so."""
    from stitch_jax.suites.build import built_on

    timings = {"sac": 830.0, "screen": 20.0, "oracle": 25.0}
    assert built_on(timings, {k: ["cpu (2 cores)"] for k in timings}) == "Built on cpu (2 cores)"
    mixed = built_on(timings, {"sac": ["cpu (2 cores)"], "screen": ["cpu (2 cores)", "NVIDIA H100 80GB HBM3"]})
    assert mixed == ("Built on: sac on cpu (2 cores); screen on cpu (2 cores) + NVIDIA H100 80GB HBM3; "
                     "oracle on unrecorded")

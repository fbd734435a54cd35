"""The evaluation runner on the committed pendulum suite: tables, resume, keys, figures, worker processes (jobs), the
CLI's --set.

A tiny estimator defined here looks each target policy up among the suite's targets and returns a configured value
for it (plus optional noise), so its metrics are known: the oracle values give Spearman 1 and Regret@1 0, the
reversed oracle Spearman −1. STITCH-OPE runs with a 30-step denoiser, 4 rollouts of 8 rows.
"""

import copy
import dataclasses
import json
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from stitch_jax import cli, paths, runner
from stitch_jax.data.transitions import Transitions
from stitch_jax.estimators.base import BatchedEstimator, first_nonfinite
from stitch_jax.suites.load import load_suite

FIT_LOG = []
QUIET = {"progress": False, "log": lambda *args: None}


class Lookup(BatchedEstimator):
    """Value of target p = values[p] + noise · N(0, 1) averaged over 4 draws; p found by nearest params."""

    name = "lookup"

    def __init__(self, target_policy, targets, values, noise):
        self.target_policy, self.targets = target_policy, targets
        self.values, self.noise = jnp.asarray(values, jnp.float32), float(noise)

    @classmethod
    def fit(cls, transitions, target_policy, key, *, task=None, behavior=None, horizon=None, gamma=None,
            progress=True, values, noise=0.01, fail=False, targets=None):
        FIT_LOG.append({"values": values[:2], "horizon": horizon, "gamma": gamma, "task": task.name,
                        "behavior": behavior is not None, "n": len(transitions)})
        if fail:
            raise RuntimeError("lookup asked to fail")
        return cls(target_policy, SUITE.target_params, values, noise)

    def model_tree(self):
        return (self.targets, self.values)

    def dynamic_args(self):
        return (self.noise,)

    def sample_values(self, models, dynamic, params, key):
        targets, values = models
        (noise,) = dynamic
        dist = sum(((t - p[None]) ** 2).reshape(t.shape[0], -1).sum(1)
                   for t, p in zip(jax.tree_util.tree_leaves(targets), jax.tree_util.tree_leaves(params)))
        v = values[jnp.argmin(dist)] + noise * jax.random.normal(key, (4,))
        return v, first_nonfinite(v)


class LookupWithRollouts(Lookup):
    """Lookup plus `rollouts`: real pendulum rollouts of 6 rows, shifted by +0.5, cut after step 3 of sample 0."""

    def rollouts(self, target_params, key):
        from stitch_jax.diffusion.stitching import Rollouts
        from stitch_jax.envs.rollout import rollout_trajectories

        real = rollout_trajectories(SUITE.task, SUITE.policy, target_params, key, 3, horizon=6)
        return Rollouts(states=real.states + 0.5, actions=real.actions, alive=real.alive.at[:, 0, 3:].set(False))


SUITE = load_suite("pendulum")
REGISTRY = {"good": Lookup, "reversed": LookupWithRollouts, "failing": Lookup}
ORACLE = SUITE.oracle_values.tolist()


def base_config(estimators, **fit):
    return {"task": "pendulum", "seed": 3, "trials": 2, "dataset_transitions": 1000, "estimators": estimators,
            "fit": {"good": {"values": ORACLE}, "reversed": {"values": ORACLE[::-1]},
                    "failing": {"values": ORACLE, "fail": True}, **fit}}


@pytest.fixture(scope="module")
def denoiser_config(tmp_path_factory):
    path = tmp_path_factory.mktemp("configs") / "tiny_denoiser.json"
    path.write_text(json.dumps({"task": "pendulum", "horizon": 4, "n_diffusion_steps": 4, "predict_epsilon": False,
                                "dim": 8, "dim_mults": [1], "batch_size": 16, "steps": 30, "block_steps": 10,
                                "checkpoint_every": 10, "warmup_steps": 0}))
    return str(path)


def stitch_settings(denoiser_config, n_samples):
    return {"diffusion": denoiser_config, "reward": "true", "n_samples": n_samples, "T_gen": 8,
            "guidance": {"action_scale": 0.3, "ratio": 0.5, "use_neg_grad": True, "normalize_grad": True,
                         "clamp": False}}


def train_log(run_dir):
    from stitch_jax.diffusion.train import LOG_FILE

    return run_dir / "stitch" / "denoiser" / LOG_FILE


@pytest.fixture(scope="module")
def interrupted_then_resumed(tmp_path_factory, denoiser_config):
    """Run 1: good, then STITCH fails after its denoiser is trained (n_samples 0). Run 2 resumes with n_samples 4
    and adds `reversed`."""
    run_dir = tmp_path_factory.mktemp("run")
    FIT_LOG.clear()
    config = base_config(["good", "stitch"], stitch=stitch_settings(denoiser_config, 0))
    with pytest.raises(ValueError, match="n_samples"):
        runner.run_evaluation(config, run_dir, registry=REGISTRY, suite=SUITE, **QUIET)
    first = json.loads((run_dir / "results.json").read_text())
    log_lines = len(train_log(run_dir).read_text().splitlines())
    fits_before = len(FIT_LOG)
    config = {**base_config(["good", "stitch", "reversed"], stitch=stitch_settings(denoiser_config, 4)),
              "figures": {"rollout_samples": 2, "rollout_dims": [2, 0, 7]}}
    second = runner.run_evaluation(config, run_dir, registry=REGISTRY, suite=SUITE, resume=True, **QUIET)
    return run_dir, first, second, log_lines, fits_before


def test_results_table_bolds_the_best_of_each_column_whoever_wins():
    def record(name, log_rmse, spearman, regret):
        return {"name": name, "fit_s": 1.0, "compile_s": 0.5, "estimate_s": 0.25,
                "metrics": {"log_rmse": {"mean": log_rmse, "se": 0.01}, "spearman": {"mean": spearman, "se": 0.02},
                            "regret_at_1": {"mean": regret, "se": 0.0}}}

    records = [record("stitch", -1.5, 0.9, 0.1), record("fqe", -2.0, float("nan"), 0.1),
               record("naive", -0.5, 0.95, 0.3)]
    rows = {line.split(" | ")[0].strip("| "): line.split(" | ")[1:4]
            for line in runner.results_table(records).splitlines()[2:]}
    assert rows["fqe"][0] == "**-2.000 ± 0.010**" and rows["stitch"][0] == "-1.500 ± 0.010"  # a baseline wins
    assert rows["naive"][1] == "**0.950 ± 0.020**" and rows["fqe"][1] == "n/a"  # NaN is never best
    assert rows["stitch"][2].startswith("**") and rows["fqe"][2].startswith("**")  # ties: both bold
    assert not rows["naive"][2].startswith("**") and not rows["stitch"][1].startswith("**")
    assert runner.best_rows(records) == {"log_rmse": {1}, "spearman": {2}, "regret_at_1": {0, 1}}


def test_cut_short_keeps_finished_results_and_resume_skips_them(interrupted_then_resumed):
    run_dir, first, second, _, fits_before = interrupted_then_resumed
    assert list(first["estimators"]) == ["good"] and "n_samples" in first["failed"]["stitch"]
    assert fits_before == 1  # stitch does not use FIT_LOG; good was fitted once
    assert [entry["values"] for entry in FIT_LOG] == [ORACLE[:2], ORACLE[::-1][:2]]  # good not refitted
    assert second["estimators"]["good"] == first["estimators"]["good"]
    assert list(second["estimators"]) == ["good", "stitch", "reversed"] and not second["failed"]
    saved = json.loads((run_dir / "results.json").read_text())
    assert list(saved["estimators"]) == ["good", "stitch", "reversed"]
    with pytest.raises(FileExistsError, match="--resume"):
        runner.run_evaluation(base_config(["good"]), run_dir, registry=REGISTRY, suite=SUITE, **QUIET)
    with pytest.raises(ValueError, match="trials"):
        runner.run_evaluation({**base_config(["good"]), "trials": 3}, run_dir, registry=REGISTRY, suite=SUITE,
                              resume=True, **QUIET)


def test_denoiser_training_resumes_from_its_checkpoint(interrupted_then_resumed):
    run_dir, _, second, log_lines, _ = interrupted_then_resumed
    denoiser = second["estimators"]["stitch"]["denoiser"]
    assert denoiser["resumed_from_step"] == 30  # trained to the end in run 1, not trained again
    assert len(train_log(run_dir).read_text().splitlines()) == log_lines == 3  # one line per 10-step block


def test_results_json_md_and_figures(interrupted_then_resumed):
    run_dir, _, second, _, _ = interrupted_then_resumed
    P, K = SUITE.n_targets, 2
    for name in ("good", "stitch", "reversed"):
        record = second["estimators"][name]
        assert np.asarray(record["estimates"]).shape == (K, P)
        assert all(record[k] >= 0 for k in ("fit_s", "compile_s", "estimate_s"))
        assert len(record["metrics"]["per_trial"]["spearman"]) == K
    good, rev = second["estimators"]["good"]["metrics"], second["estimators"]["reversed"]["metrics"]
    assert good["spearman"]["mean"] == pytest.approx(1.0) and good["regret_at_1"]["mean"] == 0.0
    assert rev["spearman"]["mean"] == pytest.approx(-1.0) and rev["regret_at_1"]["mean"] == pytest.approx(1.0)
    np.testing.assert_allclose(np.mean(second["estimators"]["good"]["estimates"], 0), ORACLE, atol=0.05)
    assert FIT_LOG[-1] == {"values": ORACLE[::-1][:2], "horizon": 200, "gamma": 0.99, "task": "pendulum",
                           "behavior": True, "n": 1000}  # the oracle's horizon and gamma, the suite's behavior
    assert second["oracle"] == ORACLE and second["versions"]["jax"] == jax.__version__
    assert second["device"]["backend"] == "cpu"
    md = (run_dir / "results.md").read_text()
    good_row = next(line for line in md.splitlines() if line.startswith("| good |"))
    assert good_row.count("**") == 6  # the perfect baseline is bold in all three columns
    assert next(line for line in md.splitlines() if line.startswith("| stitch |")).count("**") == 0
    for name in ("scatter_good.png", "scatter_stitch.png", "rollouts_stitch.png", "rollouts_reversed.png"):
        data = (run_dir / "figures" / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000
    assert not (run_dir / "figures" / "rollouts_good.png").exists()  # Lookup has no rollouts


def test_rollout_figure_draws_generated_beside_real_states():
    """Generated = real + 0.5 (same key scheme): the right column's lines are the left's shifted by 0.5, rows are
    the state dims asked for (dim 7 does not exist and is dropped), and rows after termination are not drawn."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from stitch_jax import figures
    from stitch_jax.envs.rollout import rollout_trajectories

    estimator = LookupWithRollouts(SUITE.policy, SUITE.target_params, ORACLE, 0.0)
    captured = {}
    save = plt.Figure.savefig
    plt.Figure.savefig = lambda fig, path, **kw: captured.setdefault("fig", fig)
    try:
        figures.rollouts_beside_real(estimator, SUITE, jax.random.PRNGKey(0), "unused.png", n_samples=2,
                                     dims=[2, 0, 7], policy_index=4)
    finally:
        plt.Figure.savefig = save
    axes = np.asarray(captured["fig"].axes).reshape(2, 2)
    assert [ax.get_ylabel() for ax in axes[:, 0]] == ["θ̇ (rad/s)", "cos θ"]
    assert axes[0, 0].get_title() == "real environment" and axes[0, 1].get_title() == "generated (lookup)"
    k_gen, k_real = jax.random.split(jax.random.PRNGKey(0))
    params = jax.tree_util.tree_map(lambda x: x[4:5], SUITE.target_params)
    want_real = np.asarray(rollout_trajectories(SUITE.task, SUITE.policy, params, k_real, 2, horizon=6).states)
    want_gen = np.asarray(estimator.rollouts(params, k_gen).states)
    real = [line.get_ydata() for line in axes[1, 0].get_lines()]
    generated = [line.get_ydata() for line in axes[1, 1].get_lines()]
    assert len(real) == len(generated) == 3  # 2 rollouts and their mean
    np.testing.assert_allclose(real[0], want_real[0, 0, :, 0], rtol=1e-6)
    np.testing.assert_allclose(real[2], want_real[0, :, :, 0].mean(0), rtol=1e-5)
    np.testing.assert_allclose(generated[1], want_gen[0, 1, :, 0], rtol=1e-6)  # sample 1: alive throughout
    np.testing.assert_allclose(generated[0][:4], want_gen[0, 0, :4, 0], rtol=1e-6)  # sample 0: rows 0..3 drawn
    assert np.isnan(generated[0][4:]).all() and not np.isnan(real[0]).any()
    np.testing.assert_allclose(generated[2][4:], want_gen[0, 1, 4:, 0], rtol=1e-6)  # mean of the alive one
    assert "oracle value" in captured["fig"].texts[0].get_text() and "policy 4" in captured["fig"].texts[0].get_text()
    plt.close(captured["fig"])


def test_keys_do_not_depend_on_which_estimators_run(tmp_path, interrupted_then_resumed):
    noisy = {"good": {"values": ORACLE, "noise": 5.0}}
    alone = runner.run_evaluation({**base_config(["good"]), "fit": noisy}, tmp_path / "a", registry=REGISTRY,
                                  suite=SUITE, figures=False, **QUIET)
    both = runner.run_evaluation({**base_config(["reversed", "good"]), "fit": {**base_config([])["fit"], **noisy}},
                                 tmp_path / "b", registry=REGISTRY, suite=SUITE, figures=False, **QUIET)
    assert alone["estimators"]["good"]["estimates"] == both["estimators"]["good"]["estimates"]
    est = np.asarray(alone["estimators"]["good"]["estimates"])
    assert not np.allclose(est[0], est[1])  # trials differ


def test_unavailable_estimators_are_skipped_or_strict(tmp_path, monkeypatch):
    from stitch_jax import estimators

    monkeypatch.setitem(estimators.ESTIMATORS, "naive", ("not_written_yet", "Naive"))
    state = runner.run_evaluation(base_config(["good", "naive"]), tmp_path / "r", registry=REGISTRY, suite=SUITE,
                                  figures=False, **QUIET)
    assert list(state["estimators"]) == ["good"] and "not implemented" in state["skipped"]["naive"]
    assert "naive: skipped" in (tmp_path / "r" / "results.md").read_text()
    with pytest.raises(runner.EstimatorUnavailable, match="naive"):
        runner.run_evaluation(base_config(["naive"]), tmp_path / "s", suite=SUITE, strict=True, **QUIET)
    with pytest.raises(ValueError, match="unknown estimator 'nope'"):
        runner.run_evaluation(base_config(["nope"]), tmp_path / "t", suite=SUITE, **QUIET)
    assert not (tmp_path / "t").exists()


def test_eval_config_overrides_match_the_dict_form_and_name_bad_keys():
    """EvalConfig and the dict functions share one schema and grammar: the same overrides give the same JSON form
    (results.json's, in DEFAULTS' key order), `with_overrides` parses KEY=VALUE, and a bad key or value is the same
    ValueError either way."""
    config = runner.EvalConfig.for_task("pendulum")
    as_dict = runner.load_config(paths.EVAL_CONFIGS / "pendulum.json")
    assert config.to_dict() == as_dict and list(as_dict) == list(runner.DEFAULTS)
    changed = config.with_overrides(["fit.stitch.n_samples=16", "figures.rollout_dims=[1]", "jobs=1"])
    by_dict = as_dict
    for key, text in (("fit.stitch.n_samples", "16"), ("figures.rollout_dims", "[1]"), ("jobs", "1")):
        by_dict = runner.apply_override(by_dict, key, text)
    assert changed.to_dict() == by_dict and changed.fit["stitch"]["n_samples"] == 16 and changed.jobs == 1
    assert changed.figures.rollout_dims == (1,) and config.fit["stitch"]["n_samples"] == 32  # the original is kept
    assert runner.EvalConfig.from_dict(json.loads(json.dumps(changed.to_dict()))) == changed
    for bad, message in (("tirals=3", "unknown key 'tirals' in the top level"), ("trials", "expects KEY=VALUE"),
                         ("trials=0", "'trials' must be a positive int")):
        with pytest.raises(ValueError, match=message):
            config.with_overrides([bad])
    with pytest.raises(ValueError, match="unknown key 'tirals' in the top level"):
        runner.apply_override(as_dict, "tirals", "3")
    with pytest.raises(ValueError, match=r"unknown eval config key\(s\) 'tirals'"):
        runner.EvalConfig.from_dict({"task": "pendulum", "tirals": 3})
    with pytest.raises(ValueError, match=r"unknown figures key\(s\) 'dims'; known: rollout_samples, rollout_dims"):
        runner.EvalConfig.from_dict({"task": "pendulum", "figures": {"dims": [0]}})
    with pytest.raises(ValueError, match=r"unknown figures key\(s\) 'dims'"):
        runner.merge_config({"figures": {"dims": [0]}})
    with pytest.raises(ValueError, match="'task' must name a suite"):
        runner.validate_config(runner.merge_config({}))
    with pytest.raises(ValueError, match="figures.rollout_dims must be a list of state indices"):
        config.override("figures.rollout_dims", "[-1]")
    with pytest.raises(dataclasses.FrozenInstanceError):
        config.trials = 3


def test_a_string_override_takes_quoted_and_bare_text_alike():
    """Over a str value, `KEY="text"` and `KEY=text` set the same string (no quotes kept), a number's text stays
    text, and over an unset key a bare word is a string."""
    config = runner.merge_config({"task": "pendulum", "fit": {"stitch": {"score_mode": "autodiff"}}})
    quoted = runner.apply_override(config, "fit.stitch.score_mode", '"reference"')
    bare = runner.apply_override(config, "fit.stitch.score_mode", "reference")
    assert quoted["fit"]["stitch"]["score_mode"] == bare["fit"]["stitch"]["score_mode"] == "reference"
    assert runner.parse_value("12", "a") == "12" and runner.parse_value("[1]", "a") == "[1]"
    assert runner.parse_value("reference") == "reference" and runner.parse_value('"x"') == "x"


def test_the_estimator_table_is_the_registry():
    """`stitch_jax.estimators.ESTIMATORS` names every estimator class by its own `name`, in table order."""
    from stitch_jax import estimators

    classes = runner.estimator_classes()
    assert tuple(classes) == runner.ESTIMATOR_NAMES == ("stitch", "naive", "pdis", "wpdis", "fqe", "dr", "dre",
                                                        "mbr", "pgd", "dwm")
    assert {name: cls.name for name, cls in classes.items()} == {name: name for name in runner.ESTIMATOR_NAMES}
    assert classes["stitch"] is estimators.StitchOPE and runner.resolve_estimator("dwm") is estimators.DWM
    assert runner.resolve_estimator("dwm", {"dwm": Lookup}) is Lookup


def test_build_estimator_fits_as_the_runner_does(tmp_path):
    """`build_estimator` + the estimate key give the estimates of `run_estimator` (what `run_evaluation` stores for
    an estimator); a fit keyword passed as an object replaces the config's, and the oracle's horizon yields to a
    given one."""
    from stitch_jax.estimators.base import evaluate

    config = runner.EvalConfig.from_dict({**base_config(["good"]), "fit": {"good": {"values": ORACLE, "noise": 5.0}}})
    data = SUITE.dataset(1000)
    record, _ = runner.run_estimator("good", config, SUITE, data, tmp_path / "run", cls=Lookup, log=lambda _: None)
    assert record["settings"] == {"values": ORACLE, "noise": 5.0} and record["name"] == "good"
    estimator, info = runner.build_estimator("good", config, SUITE, data, tmp_path / "good", cls=Lookup)
    assert info == {} and FIT_LOG[-1]["horizon"] == 200 and FIT_LOG[-1]["gamma"] == 0.99
    result = evaluate(estimator, SUITE, runner.estimator_key(config.seed, "good", "estimate"), config.trials)
    assert result["estimates"] == record["estimates"]
    reversed_, _ = runner.build_estimator("good", config, SUITE, data, tmp_path / "good", cls=Lookup,
                                          values=ORACLE[::-1], noise=0.01, horizon=50)
    assert FIT_LOG[-1]["values"] == ORACLE[::-1][:2] and FIT_LOG[-1]["horizon"] == 50
    spearman = evaluate(reversed_, SUITE, jax.random.PRNGKey(0), 2)["metrics"]["spearman"]["mean"]
    assert spearman == pytest.approx(-1.0)


def test_cli_set_parses_nested_typed_keys():
    args = cli.build_parser().parse_args([
        "evaluate", "--task", "pendulum", "--trials", "4", "--jobs", "3", "--estimators", "stitch,fqe",
        "--set", "fit.stitch.n_samples=16", "--set", "fit.stitch.guidance.action_scale=1",
        "--set", "fit.stitch.guidance.use_neg_grad=false", "--set", "fit.fqe.iterations=250",
        "--set", "figures.rollout_dims=[0, 2]", "--set", "dataset_transitions=5000",
        "--set", "fit.stitch.guidance.reconstruction_scale=0.3", "--set", "fit.stitch.guidance.condition_first=false"])
    config = cli.eval_config_from_args(args)
    assert config.trials == 4 and config.jobs == 3 and config.estimators == ("stitch", "fqe")
    stitch = config.fit["stitch"]
    assert stitch["n_samples"] == 16 and type(stitch["n_samples"]) is int
    assert stitch["guidance"]["action_scale"] == 1.0 and type(stitch["guidance"]["action_scale"]) is float
    assert stitch["guidance"]["use_neg_grad"] is False and stitch["reward"] == "true"
    # a GuidanceConfig field the config does not list yet may be added
    assert stitch["guidance"]["reconstruction_scale"] == 0.3 and stitch["guidance"]["condition_first"] is False
    assert config.fit["fqe"] == {"iterations": 250} and config.figures.rollout_dims == (0, 2)
    assert config.dataset_transitions == 5000  # a null default takes any JSON value


def test_sampler_fit_keyword_from_set_through_json_to_a_sampler_config(tmp_path):
    from stitch_jax.diffusion.guidance import GuidanceConfig
    from stitch_jax.diffusion.sampler import SamplerConfig

    args = cli.build_parser().parse_args([
        "evaluate", "--task", "pendulum", "--set", 'fit.stitch.sampler={"method": "ddim", "steps": 8}'])
    settings = cli.eval_config_from_args(args).fit["stitch"]
    assert settings["sampler"] == {"method": "ddim", "steps": 8}
    settings = json.loads(json.dumps(settings))  # as results.json records them
    models = {"diffusion", "diffusion_overrides"}  # (no denoiser training here)
    kwargs, _ = runner.fit_keywords("stitch", {k: v for k, v in settings.items() if k not in models}, None, 0,
                                    tmp_path, False)
    assert kwargs["sampler"] == SamplerConfig(method="ddim", steps=8, eta=0.0)
    assert isinstance(kwargs["guidance"], GuidanceConfig)
    assert SamplerConfig.from_dict(json.loads(json.dumps(kwargs["sampler"].to_dict()))) == kwargs["sampler"]
    with pytest.raises(ValueError, match="unknown SamplerConfig fields"):
        runner.fit_keywords("stitch", {"sampler": {"sampler_steps": 8}}, None, 0, tmp_path, False)


@pytest.mark.parametrize("assignment, message", [
    ("tirals=3", "unknown key 'tirals' in the top level; known: description, task"),
    ("fit.stitch.guidance.scale=0.1", "unknown key 'scale' in fit.stitch.guidance"),
    ("fit.nosuch.x=1", "unknown key 'nosuch' in fit"),
    ("trials=many", r"expected a int like \d+, got 'many'"),
    ("fit.stitch.guidance.clamp=1", "expected true or false"),
    ("trials=0", "'trials' must be a positive int"),
    ("jobs=0", "'jobs' must be a positive int"),
    ("seed.x=1", "seed is a int, not a section"),
])
def test_cli_set_rejects_unknown_keys_and_bad_values(assignment, message):
    args = cli.build_parser().parse_args(["evaluate", "--task", "pendulum", "--set", assignment])
    with pytest.raises(ValueError, match=message.replace("(", r"\(")):
        cli.eval_config_from_args(args)


def test_cli_rejects_malformed_set_and_a_config_of_another_task(capsys):
    with pytest.raises(SystemExit):
        cli.build_parser().parse_args(["evaluate", "--task", "pendulum", "--set", "no_equals_sign"])
    assert "KEY=VALUE" in capsys.readouterr().err
    args = cli.build_parser().parse_args(["evaluate", "--task", "hopper", "--config", "eval/pendulum.json"])
    with pytest.raises(SystemExit, match="not --task 'hopper'"):
        cli.eval_config_from_args(args)


@pytest.mark.parametrize("task, samples, scale, window", [
    ("pendulum", 32, 0.3, 8), ("hopper", 50, 0.5, 8), ("walker2d", 50, 0.5, 8), ("halfcheetah", 50, 0.5, 4)])
def test_eval_configs_are_complete(task, samples, scale, window):
    """Every committed eval config validates, names all ten estimators, and its denoiser and guidance build."""
    from stitch_jax.diffusion.config import DiffusionConfig
    from stitch_jax.diffusion.guidance import GuidanceConfig

    config = runner.EvalConfig.load(f"eval/{task}.json")
    assert config.task == task and config.estimators == runner.ESTIMATOR_NAMES
    assert set(config.fit) == set(runner.ESTIMATOR_NAMES)
    stitch = config.fit["stitch"]
    assert paths.resolve(stitch["diffusion"]).parent == paths.DENOISER_CONFIGS  # a shipped denoiser, by name
    raw = json.loads(paths.resolve(stitch["diffusion"]).read_text())
    assert raw.pop("task", task) == task
    assert DiffusionConfig.from_dict(raw).horizon == window
    assert GuidanceConfig(**stitch["guidance"]).action_scale == scale and stitch["n_samples"] == samples
    assert "T_gen" not in stitch  # the oracle's horizon


@pytest.mark.parametrize("task, window", [("hopper", 8), ("walker2d", 8), ("halfcheetah", 4)])
def test_cpu_protocol_configs_are_complete(task, window):
    """The MJX CPU decision protocols validate: STITCH-OPE and the FQE / DR / MBR baselines on 300k transitions,
    2 trials, 8-16 generated rollouts from the task's small x0-prediction denoiser, the task's eval guidance."""
    from stitch_jax.diffusion.config import DiffusionConfig

    config = runner.EvalConfig.load(f"eval/{task}_cpu.json")
    full = runner.EvalConfig.for_task(task)
    assert config.task == task and config.estimators == ("stitch", "fqe", "dr", "mbr")
    assert config.dataset_transitions == 300_000 and config.trials == 2
    stitch = config.fit["stitch"]
    assert 8 <= stitch["n_samples"] <= 16 and stitch["guidance"] == full.fit["stitch"]["guidance"]
    raw = json.loads(paths.resolve(stitch["diffusion"]).read_text())
    assert raw.pop("task") == task
    denoiser = DiffusionConfig.from_dict(raw)
    assert (denoiser.horizon, denoiser.n_diffusion_steps, denoiser.predict_epsilon) == (window, 32, False)


class BrokenRollouts(Lookup):
    def rollouts(self, target_params, key):
        raise RuntimeError("no rollouts today")


class OtherRollouts(Lookup):
    def rollouts(self, diffusion, params, init_states, key):  # an internal helper, not the public signature
        raise AssertionError("must not be called")


def test_a_failing_figure_keeps_the_estimates_and_other_signatures_are_not_drawn(tmp_path):
    assert runner.has_rollouts(LookupWithRollouts(SUITE.policy, None, ORACLE, 0.0))
    assert not runner.has_rollouts(OtherRollouts(SUITE.policy, None, ORACLE, 0.0))
    assert not runner.has_rollouts(Lookup(SUITE.policy, None, ORACLE, 0.0))
    registry = {"good": BrokenRollouts, "reversed": OtherRollouts}
    state = runner.run_evaluation(base_config(["good", "reversed"]), tmp_path, registry=registry, suite=SUITE,
                                  **QUIET)
    good = state["estimators"]["good"]
    assert good["figure_errors"] == {"rollouts": "RuntimeError: no rollouts today"}
    assert [pathlib.Path(f).name for f in good["figures"]] == ["scatter_good.png"]
    assert [pathlib.Path(f).name for f in state["estimators"]["reversed"]["figures"]] == ["scatter_reversed.png"]
    assert json.loads((tmp_path / "results.json").read_text())["estimators"]["good"]["figure_errors"]
    assert "good: rollouts figure failed (RuntimeError: no rollouts today)" in (tmp_path / "results.md").read_text()


def test_print_summary_names_the_table_times_and_files(interrupted_then_resumed):
    import io

    run_dir, _, second, _, _ = interrupted_then_resumed
    out = io.StringIO()
    runner.print_summary(second, run_dir, out=out)
    text = out.getvalue()
    assert text.startswith((run_dir / "results.md").read_text())
    assert f"run time {second['total_s']:.1f} s" in text and "stitch " in text.split("per estimator")[1]
    assert str(run_dir / "figures") in text and "rollouts_stitch.png" in text


def test_a_denoiser_is_reused_by_naming_the_estimator_that_trained_it(interrupted_then_resumed, tmp_path):
    """`"diffusion": "stitch"` loads the denoiser STITCH trained in this run; before that it is a clear error."""
    from stitch_jax.diffusion.train import load_trained_diffusion

    run_dir = interrupted_then_resumed[0]
    kwargs, info = runner.fit_keywords("dwm", {"diffusion": "stitch", "n_samples": 2}, None, 0, run_dir / "dwm", False)
    trained = load_trained_diffusion(run_dir / "stitch" / "denoiser")
    assert info["denoiser"]["loaded_from"] == str(run_dir / "stitch" / "denoiser") and kwargs["n_samples"] == 2
    for a, b in zip(jax.tree_util.tree_leaves(kwargs["diffusion"].params), jax.tree_util.tree_leaves(trained.params)):
        np.testing.assert_array_equal(a, b)
    with pytest.raises(ValueError, match="run 'stitch' before 'dwm'"):
        runner.fit_keywords("dwm", {"diffusion": "stitch"}, None, 0, tmp_path / "dwm", False)
    config = {**runner.DEFAULTS, "task": "pendulum", "estimators": ["stitch", "dwm"],
              "fit": {"dwm": {"diffusion": "stitch"}}}
    runner.EvalConfig.from_dict(copy.deepcopy(config))
    with pytest.raises(ValueError, match="list 'stitch' before 'dwm'"):
        runner.EvalConfig.from_dict({**copy.deepcopy(config), "estimators": ["dwm", "stitch"]})
    with pytest.raises(ValueError, match="needs jobs 1"):
        runner.EvalConfig.from_dict({**copy.deepcopy(config), "jobs": 2})

def test_two_jobs_give_the_sequential_estimates_in_config_order_and_keep_a_failure(tmp_path):
    fit = {**base_config([])["fit"], "good": {"values": ORACLE, "noise": 5.0}}  # noisy: the estimates show the keys
    sequential = runner.run_evaluation({**base_config(["reversed", "good"]), "fit": fit}, tmp_path / "one",
                                       registry=REGISTRY, suite=SUITE, figures=False, **QUIET)
    lines = []
    with pytest.raises(RuntimeError, match="lookup asked to fail"):  # raised once the running estimators finish
        runner.run_evaluation({**base_config(["reversed", "good", "failing"]), "fit": fit, "jobs": 2},
                              tmp_path / "two", registry=REGISTRY, suite=SUITE, figures=False, progress=False,
                              log=lines.append)
    saved = json.loads((tmp_path / "two" / "results.json").read_text())
    assert saved["failed"] == {"failing": "RuntimeError: lookup asked to fail"}
    assert list(saved["estimators"]) == ["reversed", "good"]
    assert "ran up to 2 at a time" in (tmp_path / "two" / "results.md").read_text()
    assert "at a time" not in (tmp_path / "one" / "results.md").read_text()
    for name in ("reversed", "good"):
        assert saved["estimators"][name]["estimates"] == sequential["estimators"][name]["estimates"]
        assert saved["estimators"][name]["metrics"] == sequential["estimators"][name]["metrics"]
    assert any(line.startswith("[eval] (2/3) good: Log-RMSE") for line in lines)  # the workers' lines reach log
    assert runner.start_order(["naive", "fqe", "wpdis", "stitch"]) == ["stitch", "fqe", "naive", "wpdis"]


def test_an_exported_denoiser_in_the_work_dir_is_loaded_not_trained(interrupted_then_resumed, denoiser_config,
                                                                      tmp_path):
    """A fully trained denoiser exported into an estimator's work dir is what the runner uses there (the runner
    of a later GPU call gets it without the checkpoint); one of another length or data is refused."""
    from stitch_jax.diffusion.train import export_trained_diffusion, load_trained_diffusion

    trained = load_trained_diffusion(interrupted_then_resumed[0] / "stitch" / "denoiser")
    data = SUITE.dataset(1000)
    work = tmp_path / "stitch" / "denoiser"
    export_trained_diffusion(trained, work, step=30)
    model, info = runner.trained_denoiser(denoiser_config, None, data, jax.random.PRNGKey(0), work, False)
    assert info == {"train_s": 0.0, "resumed_from_step": None, "loaded_from": str(work / "model")}
    assert not (work / "checkpoints").exists()
    for a, b in zip(jax.tree_util.tree_leaves(model.params), jax.tree_util.tree_leaves(trained.params)):
        np.testing.assert_array_equal(a, b)
    kwargs, _ = runner.fit_keywords("dwm", {"diffusion": "stitch"}, data, 0, tmp_path / "dwm", False)
    assert kwargs["diffusion"].config == trained.config
    export_trained_diffusion(trained, tmp_path / "short", step=20)
    with pytest.raises(ValueError, match="trained 20 steps, the config asks for 30"):
        runner.trained_denoiser(denoiser_config, None, data, jax.random.PRNGKey(0), tmp_path / "short", False)
    export_trained_diffusion(trained, tmp_path / "other", step=30)
    with pytest.raises(ValueError, match="different data"):
        runner.trained_denoiser(denoiser_config, None, SUITE.dataset(500), jax.random.PRNGKey(0), tmp_path / "other",
                                False)


def test_a_record_kept_from_a_run_on_another_device_is_named_in_the_table(interrupted_then_resumed, tmp_path):
    import shutil

    run_dir = tmp_path / "run"
    shutil.copytree(interrupted_then_resumed[0], run_dir)
    saved = json.loads((run_dir / "results.json").read_text())
    here = runner.device()["device"]
    assert {r["device"] for r in saved["estimators"].values()} == {here}
    saved["device"]["device"] = "NVIDIA H100 80GB HBM3"
    for record in saved["estimators"].values():
        del record["device"]  # as written before records named their device
    (run_dir / "results.json").write_text(json.dumps(saved))
    config = base_config(["good", "stitch", "reversed"], stitch=saved["estimators"]["stitch"]["settings"])
    config["fit"]["reversed"] = {"values": ORACLE[::-1], "noise": 1.0}  # new settings: estimated again, here
    again = runner.run_evaluation(config, run_dir, registry=REGISTRY, suite=SUITE, resume=True, figures=False,
                                  **QUIET)
    assert {name: r["device"] for name, r in again["estimators"].items()} == {
        "good": "NVIDIA H100 80GB HBM3", "stitch": "NVIDIA H100 80GB HBM3", "reversed": here}
    assert (f"measured on different devices (runs resumed elsewhere): good on NVIDIA H100 80GB HBM3; stitch on "
            f"NVIDIA H100 80GB HBM3; reversed on {here}") in (run_dir / "results.md").read_text()


@pytest.mark.parametrize("jobs", [1, 2])
def test_keep_going_records_a_failure_and_runs_the_estimators_after_it(tmp_path, jobs):
    """Without keep_going the failure stops the run (the parallel case: test_two_jobs_...); with it, the run goes
    on and returns."""
    config = {**base_config(["failing", "good", "reversed"]), "jobs": jobs}
    if jobs == 1:
        with pytest.raises(RuntimeError, match="lookup asked to fail"):
            runner.run_evaluation(config, tmp_path / "stop", registry=REGISTRY, suite=SUITE, figures=False, **QUIET)
        assert json.loads((tmp_path / "stop" / "results.json").read_text())["estimators"] == {}
    state = runner.run_evaluation({**config, "keep_going": True}, tmp_path / "go", registry=REGISTRY, suite=SUITE,
                                  figures=False, **QUIET)
    assert state["failed"] == {"failing": "RuntimeError: lookup asked to fail"}
    assert list(state["estimators"]) == ["good", "reversed"]
    assert "- failing: FAILED (RuntimeError: lookup asked to fail)" in (tmp_path / "go" / "results.md").read_text()
    with pytest.raises(ValueError, match="'keep_going' must be true or false"):
        runner.EvalConfig.from_dict({**config, "keep_going": "yes"})


def test_a_given_dataset_is_used_as_it_is_and_one_of_another_size_refused(tmp_path):
    """`data=` skips the regeneration: the estimator is fitted on exactly that dataset (FIT_LOG records its size)
    and gives the estimates of a run that regenerates it; a dataset of another size than the config's is refused."""
    config = {**base_config(["good"]), "fit": {"good": {"values": ORACLE, "noise": 5.0}}}
    data = SUITE.dataset(1000)
    regenerated = runner.run_evaluation(config, tmp_path / "a", registry=REGISTRY, suite=SUITE, figures=False,
                                        **QUIET)
    FIT_LOG.clear()
    given = runner.run_evaluation(config, tmp_path / "b", registry=REGISTRY, suite=SUITE, data=data, figures=False,
                                  **QUIET)
    assert FIT_LOG[-1]["n"] == 1000
    assert given["estimators"]["good"]["estimates"] == regenerated["estimators"]["good"]["estimates"]
    with pytest.raises(ValueError, match="data has 500 transitions"):
        runner.run_evaluation(config, tmp_path / "c", registry=REGISTRY, suite=SUITE, data=SUITE.dataset(500),
                              figures=False, **QUIET)


def _load_switch_sweep():
    """experiments/sweeps/switch_sweep.py as a module."""
    from experiment_scripts import load_script

    return load_script("sweeps/switch_sweep.py")


def test_switch_sweep_runs_each_setting_on_one_dataset(tmp_path, monkeypatch):
    """experiments/sweeps/switch_sweep.py: each setting's overrides reach its own run (its results.json config), the
    dataset is regenerated once for all settings, and sweep.md has one named row per setting."""
    sweep = _load_switch_sweep()
    calls = []
    original = type(SUITE).dataset
    monkeypatch.setattr(type(SUITE), "dataset", lambda self, n=None, key=None: calls.append(n) or original(self, n, key))
    sweep.main(["--task", "pendulum", "--estimators", "naive", "--trials", "2", "--set", "dataset_transitions=1000",
                "--no-progress", "--out", str(tmp_path), "--setting", "base", "--setting", "other_seed|seed=5"])
    assert calls == [1000]
    seeds = [json.loads((tmp_path / name / "results.json").read_text())["config"]["seed"]
             for name in ("base", "other_seed")]
    assert seeds == [0, 5]
    rows = (tmp_path / "sweep.md").read_text().splitlines()
    assert [row.split()[1] for row in rows] == ["base", "other_seed"]
    with pytest.raises(SystemExit, match="must differ"):
        sweep.main(["--task", "pendulum", "--out", str(tmp_path), "--setting", "a", "--setting", "a|seed=1"])


def _write_one_row(run_dir):
    """A results.md with the single table row `| stitch | 1 |` in `run_dir` (what a recording runner leaves)."""
    pathlib.Path(run_dir).mkdir(parents=True, exist_ok=True)
    (pathlib.Path(run_dir) / "results.md").write_text("| a | b |\n|---|---|\n| stitch | 1 |\n")


def test_switch_sweep_share_denoiser_points_later_settings_at_the_first_ones(tmp_path, monkeypatch):
    """--share-denoiser: a later setting with an earlier one's seed and denoiser settings loads the trained
    denoiser dir of the first such setting (no overrides); the first with another seed or other
    diffusion_overrides keeps its own training, and later settings of that seed load it; without the flag every
    setting keeps its own."""
    sweep = _load_switch_sweep()
    seen = {}

    def fake_run(config, run_dir, **kwargs):
        seen[pathlib.Path(run_dir).name] = config.fit["stitch"]
        _write_one_row(run_dir)

    monkeypatch.setattr(sweep.runner, "run_evaluation", fake_run)
    monkeypatch.setattr(type(SUITE), "dataset", lambda self, n=None, key=None: None)
    common = ["--task", "pendulum", "--estimators", "stitch", "--no-progress", "--out", str(tmp_path),
              "--setting", "first", "--setting", "scale|fit.stitch.guidance.action_scale=0.5",
              "--setting", "seed|seed=3", "--setting", "longer|fit.stitch.diffusion_overrides={\"steps\": 9}",
              "--setting", "seed_scale|seed=3|fit.stitch.guidance.action_scale=0.5"]
    sweep.main(common + ["--share-denoiser"])
    config_file = seen["first"]["diffusion"]
    assert config_file.endswith(".json")
    assert seen["scale"]["diffusion"] == str(tmp_path / "first" / "stitch" / "denoiser")
    assert seen["scale"]["diffusion_overrides"] == {} and seen["scale"]["guidance"]["action_scale"] == 0.5
    assert seen["seed"]["diffusion"] == config_file and seen["longer"]["diffusion"] == config_file
    assert seen["seed_scale"]["diffusion"] == str(tmp_path / "seed" / "stitch" / "denoiser")
    sweep.main(common)
    assert seen["scale"]["diffusion"] == config_file


def test_switch_sweep_records_a_failing_setting_and_goes_on(tmp_path, monkeypatch):
    """A setting whose run raises gets a FAILED row naming the error in sweep.md; the next setting still runs."""
    sweep = _load_switch_sweep()
    ran = []

    def fake_run(config, run_dir, **kwargs):
        ran.append(pathlib.Path(run_dir).name)
        if config.seed == 2:
            raise ValueError("refused combination\nsecond line")
        _write_one_row(run_dir)

    monkeypatch.setattr(sweep.runner, "run_evaluation", fake_run)
    monkeypatch.setattr(type(SUITE), "dataset", lambda self, n=None, key=None: None)
    sweep.main(["--task", "pendulum", "--estimators", "stitch", "--no-progress", "--out", str(tmp_path),
                "--setting", "bad|seed=2", "--setting", "good|seed=3"])
    assert ran == ["bad", "good"]
    rows = (tmp_path / "sweep.md").read_text().splitlines()
    assert rows == ["| bad FAILED: ValueError: refused combination |", "| good stitch | 1 |"]


def test_dataset_seed_draws_another_dataset_of_the_same_behavior(tmp_path):
    """dataset_seed None is the suite's own dataset; 0 and 1 give two other datasets (different observations);
    a bad value is refused and a run cannot be resumed with another dataset_seed."""
    own = SUITE.dataset(1000)
    same = SUITE.dataset(1000, key=runner.dataset_key(SUITE, None))
    np.testing.assert_array_equal(np.asarray(own.observations), np.asarray(same.observations))
    first, second = (SUITE.dataset(1000, key=runner.dataset_key(SUITE, k)) for k in (0, 1))
    for a, b in ((own, first), (own, second), (first, second)):
        assert not np.allclose(np.asarray(a.observations), np.asarray(b.observations))
    for bad in (-1, "1", True, 1.5):
        with pytest.raises(ValueError, match="dataset_seed"):
            runner.EvalConfig.from_dict({**base_config(["good"]), "dataset_seed": bad})
    config = {**base_config(["good"]), "dataset_seed": 1}
    runner.run_evaluation(config, tmp_path, registry=REGISTRY, suite=SUITE, figures=False, **QUIET)
    with pytest.raises(ValueError, match="dataset_seed"):
        runner.run_evaluation({**config, "dataset_seed": 2}, tmp_path, registry=REGISTRY, suite=SUITE,
                              resume=True, figures=False, **QUIET)


def test_switch_sweep_data_cache_saves_the_dataset_once_and_loads_it_after(tmp_path, monkeypatch):
    """--data-cache DIR: the first sweep generates the dataset and saves it under a name holding the task, dataset
    seed and size; a second sweep loads it (equal arrays) without generating."""
    sweep = _load_switch_sweep()
    made, seen = [], []
    data = Transitions(np.ones((4, 3)), np.zeros((4, 1)), np.arange(4.0), np.ones((4, 3)),
                       np.array([0, 0, 0, 1], bool), np.zeros(4, bool))
    monkeypatch.setattr(sweep.runner.build, "config_dataset", lambda suite, config: made.append(1) or data)
    monkeypatch.setattr(sweep.runner, "run_evaluation",
                        lambda config, run_dir, data=None, **kw: seen.append(data) or _write_one_row(run_dir))
    argv = ["--task", "pendulum", "--estimators", "stitch", "--no-progress", "--out", str(tmp_path / "out"),
            "--set", "dataset_seed=3", "--set", "dataset_transitions=4", "--data-cache", str(tmp_path / "cache"),
            "--setting", "a"]
    sweep.main(argv)
    assert made == [1] and (tmp_path / "cache" / "pendulum_d3_n4.npz").is_file()
    sweep.main(argv[:-1] + ["b"])
    assert made == [1]
    np.testing.assert_array_equal(seen[1].rewards, data.rewards)
    np.testing.assert_array_equal(seen[1].terminals, data.terminals)


def test_switch_sweep_gives_a_kept_going_failure_its_row(tmp_path, monkeypatch):
    """A setting whose run records a failure (keep_going) instead of raising leaves a results.md without a table:
    its sweep row says FAILED with the recorded message, and the next setting runs."""
    sweep = _load_switch_sweep()

    def fake_run(config, run_dir, **kwargs):
        run_dir = pathlib.Path(run_dir)
        run_dir.mkdir(parents=True, exist_ok=True)
        if config.seed == 2:
            (run_dir / "results.md").write_text("# results\n\n(no estimator has finished yet)\n")
            (run_dir / "results.json").write_text(json.dumps({"failed": {"stitch": "FileNotFoundError: no such\nx"}}))
        else:
            _write_one_row(run_dir)

    monkeypatch.setattr(sweep.runner, "run_evaluation", fake_run)
    monkeypatch.setattr(type(SUITE), "dataset", lambda self, n=None, key=None: None)
    sweep.main(["--task", "pendulum", "--estimators", "stitch", "--no-progress", "--out", str(tmp_path),
                "--setting", "bad|seed=2", "--setting", "good|seed=3"])
    rows = (tmp_path / "sweep.md").read_text().splitlines()
    assert rows == ["| bad stitch FAILED: FileNotFoundError: no such |", "| good stitch | 1 |"]

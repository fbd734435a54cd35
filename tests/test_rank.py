"""`rank` on real files: a Minari dataset written by minari itself and a D4RL-schema HDF5 file, two small policies of
clearly different quality trained here; and one clear message for each kind of bad input."""

import json
import textwrap

import flax.linen as nn
import h5py
import jax
import jax.numpy as jnp
import numpy as np
import optax
import orbax.checkpoint as ocp
import pytest

from stitch_jax import cli
from stitch_jax.data import Transitions, load_transitions
from stitch_jax.envs import make_dataset, make_task, rollout_returns
from stitch_jax.policies import from_apply, stack_params
from stitch_jax.rank import check_policies, load_policy_spec, rank_policies, resolve_horizon
from stitch_jax.suites import load_suite

TASK = make_task("pendulum")
QUICK_BC = {"hidden": [32], "steps": 500}


class TinyActor(nn.Module):
    """The policies' network: a (16,)-wide tanh MLP with mean and log-std heads (flax, wrapped by from_apply)."""

    @nn.compact
    def __call__(self, obs):
        h = nn.tanh(nn.Dense(16)(obs))
        return nn.Dense(1)(h), nn.Dense(1)(h) - 1.0


ACTOR = TinyActor()
POLICY = from_apply(ACTOR.apply, 3, 1)


@jax.jit
def _imitate(params, obs, act):
    optimizer = optax.adam(1e-2)

    def step(carry, _):
        params, state = carry
        grads = jax.grad(lambda p: -jnp.mean(POLICY.log_prob(p, obs, act)))(params)
        updates, state = optimizer.update(grads, state, params)
        return (optax.apply_updates(params, updates), state), None

    return jax.lax.scan(step, (params, optimizer.init(params)), None, length=400)[0][0]


def imitate(teacher_data: Transitions, key) -> dict:
    """A TinyActor trained by maximum likelihood (Adam, 400 full-batch steps) on a teacher's logged (obs, act)."""
    return _imitate(ACTOR.init(key, jnp.zeros(3)), jnp.asarray(teacher_data.observations),
                    jnp.asarray(teacher_data.actions))


@pytest.fixture(scope="module")
def setting():
    """Two trained policies ("poor" imitates the suite's weakest target, "good" its best), their true values from
    the pendulum task, and a behavior dataset mixing episodes of the suite's behavior and of both teachers."""
    suite = load_suite("pendulum")
    teachers = {name: jax.tree.map(lambda x: x[i], suite.target_params) for name, i in (("poor", 0), ("good", 9))}
    logged = {name: make_dataset(TASK, suite.policy, p, 2_000, jax.random.PRNGKey(i))
              for i, (name, p) in enumerate(teachers.items())}
    params = stack_params([imitate(logged[name], jax.random.PRNGKey(10 + i)) for i, name in enumerate(teachers)])
    true = np.asarray(rollout_returns(TASK, POLICY, params, jax.random.PRNGKey(3), 64)).mean(axis=1)
    assert true[1] > true[0] + 100  # clearly different quality
    behavior = make_dataset(TASK, suite.policy, suite.behavior_params, 2_000, jax.random.PRNGKey(4))
    return {"params": params, "names": list(teachers), "true": true, "teachers": teachers, "suite": suite,
            "data": Transitions.concatenate([behavior, *logged.values()])}


def write_d4rl(path, data: Transitions, **replace) -> None:
    """`data` in the D4RL schema (flat arrays; next observations stored), fields replaced or dropped (None)."""
    fields = {"observations": data.observations, "actions": data.actions, "rewards": data.rewards,
              "next_observations": data.next_observations, "terminals": data.terminals, "timeouts": data.timeouts}
    fields.update(replace)
    with h5py.File(path, "w") as f:
        for name, value in fields.items():
            if value is not None:
                f[name] = value


def write_spec(path, body: str) -> str:
    path.write_text(textwrap.dedent(body))
    return str(path)


def test_rank_orders_trained_policies_like_their_true_values_on_a_d4rl_file(setting, tmp_path):
    """The command on a D4RL file with the pendulum task and --oracle, the policies loaded from one orbax checkpoint
    per policy by a SPEC file: results.json / .md and the bar chart, and every estimator (MBR with the task's exact
    reward, WPDIS on the behavior clone) ranks good above poor, as the task's rollouts do."""
    write_d4rl(tmp_path / "pendulum.hdf5", setting["data"])
    for p, name in enumerate(setting["names"]):
        ocp.PyTreeCheckpointer().save(tmp_path / "checkpoints" / name,
                                      jax.tree.map(lambda x: np.asarray(x[p]), setting["params"]))
    spec = write_spec(tmp_path / "my_policies.py", f"""
        import flax.linen as nn
        from stitch_jax.policies import from_apply, load_stacked_params

        class Actor(nn.Module):
            @nn.compact
            def __call__(self, obs):
                h = nn.tanh(nn.Dense(16)(obs))
                return nn.Dense(1)(h), nn.Dense(1)(h) - 1.0

        def policies():
            params, names = load_stacked_params([{str(tmp_path / "checkpoints" / "poor")!r},
                                                 {str(tmp_path / "checkpoints" / "good")!r}])
            return from_apply(Actor().apply, 3, 1), params, names
    """)
    out = tmp_path / "out"
    cli.main(["rank", "--data", str(tmp_path / "pendulum.hdf5"), "--policies", spec, "--task", "pendulum",
              "--estimators", "mbr,wpdis", "--trials", "2", "--oracle", "--oracle-rollouts", "64", "--out", str(out),
              "--no-progress", "--set", "fit.mbr.reward=\"true\"", "--set", 'fit.mbr.dynamics_kwargs={"steps": 300, "n_members": 2}',
              "--set", "fit.mbr.n_samples=16", "--set", "bc.steps=500", "--set", "bc.hidden=[32]"])
    results = json.loads((out / "results.json").read_text())
    assert results["policies"] == ["poor", "good"] and results["task"] == "pendulum" and results["horizon"] == 200
    assert not results["failed"] and results["initial_states"] == "task 'pendulum' reset"
    oracle = np.asarray(results["oracle"]["mean"])
    assert oracle[1] > oracle[0] + 50
    for name in ("mbr", "wpdis"):
        record = results["estimators"][name]
        assert np.asarray(record["estimates"]).shape == (2, 2) and np.all(np.isfinite(record["estimates"]))
        assert [r["name"] for r in record["ranking"]] == ["good", "poor"], (name, record["mean"], oracle)
        assert record["metrics"]["spearman"]["mean"] == pytest.approx(1.0)
    assert len(results["estimators"]["wpdis"]["weights"]["ess"]) == 2 and "weights" not in results["estimators"]["mbr"]
    assert results["agreement"]["spearman"]["mbr"]["true value"] == pytest.approx(1.0)
    text = (out / "results.md").read_text()
    assert "| good |" in text and "- mbr: good" in text and "## Against the true values" in text
    assert (out / "values.png").stat().st_size > 10_000


def test_rank_on_a_minari_dataset_written_by_minari(setting, tmp_path, monkeypatch):
    """A dataset collected through minari.DataCollector on gymnasium's Pendulum-v1 (actions rescaled to [-1, 1], the
    pendulum task's units), the same three logging policies; rank without a task (episode starts, behavior
    cloning) puts the good policy first (WPDIS), and the file loads like any dataset."""
    minari = pytest.importorskip("minari", reason="minari (dev extra) is not installed")
    gym = pytest.importorskip("gymnasium", reason="gymnasium (minari's dependency) is not installed")
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    suite = setting["suite"]
    env = minari.DataCollector(gym.wrappers.RescaleAction(gym.make("Pendulum-v1"), -1.0, 1.0))
    act = jax.jit(suite.policy.sample)
    loggers = [suite.behavior_params, *setting["teachers"].values()]
    for episode in range(30):
        obs, _ = env.reset(seed=episode)
        key = jax.random.PRNGKey(100 + episode)
        done = False
        while not done:
            key, k = jax.random.split(key)
            action = np.asarray(act(loggers[episode % 3], jnp.asarray(obs), k), np.float32)
            obs, _, terminated, truncated, _ = env.step(action)
            done = terminated or truncated
    env.create_dataset(dataset_id="pendulum/mixed-v0", algorithm_name="suite policies", description="test data")
    env.close()
    data = load_transitions(tmp_path / "minari" / "pendulum" / "mixed-v0")
    assert len(data) == 30 * 200 and data.episodes().lengths.tolist() == [200] * 30
    assert data.timeouts.sum() == 30 and not data.terminals.any()
    results = rank_policies(data, POLICY, setting["params"], setting["names"], estimators=["wpdis"], trials=2,
                            bc_kwargs=QUICK_BC, out=tmp_path / "out", progress=False, log=lambda line: None)
    assert results["initial_states"] == "data episode starts" and results["horizon"] == 200
    assert results["data"] == {"source": None, "n_transitions": 6000, "n_episodes": 30, "obs_dim": 3, "act_dim": 1}
    record = results["estimators"]["wpdis"]
    assert [r["name"] for r in record["ranking"]] == ["good", "poor"], (record["mean"], setting["true"])
    assert (tmp_path / "out" / "results.md").exists() and (tmp_path / "out" / "values.png").exists()


def test_bad_input_gets_one_clear_message_each(setting, tmp_path):
    data, params = setting["data"], setting["params"]
    write_d4rl(tmp_path / "no_actions.hdf5", data, actions=None)
    with pytest.raises(ValueError, match=r"no_actions.hdf5: not a D4RL dataset, missing keys \['actions'\]"):
        load_transitions(tmp_path / "no_actions.hdf5")
    with h5py.File(tmp_path / "minari_no_actions.hdf5", "w") as f:
        for key, value in (("observations", np.zeros((3, 3))), ("rewards", np.zeros(2)),
                           ("terminations", np.zeros(2, bool)), ("truncations", np.ones(2, bool))):
            f[f"episode_0/{key}"] = value
    with pytest.raises(ValueError, match=r"episode_0: missing \['actions'\]"):
        load_transitions(tmp_path / "minari_no_actions.hdf5")
    observations = data.observations.copy()
    observations[5, 1] = np.nan
    write_d4rl(tmp_path / "nan.hdf5", data, observations=observations)
    with pytest.raises(ValueError, match=r"nan.hdf5: Transitions.observations has a non-finite value \(NaN/inf\) "
                                         r"at index 5"):
        load_transitions(tmp_path / "nan.hdf5")

    wide = from_apply(lambda p, o: (o[..., :1] @ p["w"], o[..., :1]), 4, 1)
    with pytest.raises(ValueError, match=r"the policies have obs_dim/act_dim \(4, 1\), the data \(3, 1\)"):
        check_policies(data, wide, {"w": np.zeros((2, 1, 1))}, ["a", "b"])
    with pytest.raises(ValueError, match="names must be 2 non-empty strings"):
        check_policies(data, POLICY, params, ["only one"])
    two = write_spec(tmp_path / "two.py", """
        def policies():
            return "policy", "params"
    """)
    with pytest.raises(ValueError, match=r"policies\(\) returned a tuple of 2; it must return the three things "
                                         r"\(policy, stacked params, names\)"):
        load_policy_spec(two)
    with pytest.raises(ValueError, match=r"has no function make\(\)"):
        load_policy_spec(f"{two}:make")
    with pytest.raises(ValueError, match="params differ from policy 0's"):
        stack_params([ACTOR.init(jax.random.PRNGKey(0), jnp.zeros(3)), nn.Dense(1).init(jax.random.PRNGKey(0),
                                                                                         jnp.zeros(3))])
    with pytest.raises(ValueError, match="leading axes"):
        check_policies(data, POLICY, {"params": {**params["params"], "Dense_0": jax.tree.map(
            lambda x: x[0], params["params"]["Dense_0"])}}, ["poor", "good"])
    with pytest.raises(ValueError, match="horizon 500 is longer than task 'pendulum' allows: its episodes end after "
                                         "200 steps"):
        resolve_horizon(data, TASK, 500)
    with pytest.raises(ValueError, match="horizon 201 is longer than any logged episode"):
        resolve_horizon(data, None, 201)
    with pytest.raises(ValueError, match="oracle=True needs a task"):
        rank_policies(data, POLICY, params, oracle=True)


def test_the_command_reports_bad_input_in_one_line(tmp_path):
    """`python -m stitch_jax rank` stops with one `rank: ...` line (SystemExit: exit status 1, no traceback)."""
    write_d4rl(tmp_path / "d.hdf5", Transitions(np.zeros((4, 3)), np.zeros((4, 1)), np.zeros(4), np.zeros((4, 3)),
                                                np.zeros(4, bool), np.ones(4, bool)), actions=None)
    spec = write_spec(tmp_path / "p.py", "def policies():\n    return None\n")
    with pytest.raises(SystemExit) as stop:
        cli.main(["rank", "--data", str(tmp_path / "d.hdf5"), "--policies", spec])
    assert str(stop.value) == (f"rank: {tmp_path / 'd.hdf5'}: not a D4RL dataset, missing keys ['actions'] (D4RL "
                               f"files hold observations, actions, rewards, terminals and optionally timeouts, "
                               f"next_observations)")
    write_d4rl(tmp_path / "d.hdf5", Transitions(np.zeros((4, 3)), np.zeros((4, 1)), np.zeros(4), np.zeros((4, 3)),
                                                np.zeros(4, bool), np.ones(4, bool)))
    with pytest.raises(SystemExit) as stop:
        cli.main(["rank", "--data", str(tmp_path / "d.hdf5"), "--policies", spec])
    assert str(stop.value) == (f"rank: --policies {spec}: policies() returned NoneType; it must return the three "
                               f"things (policy, stacked params, names)")

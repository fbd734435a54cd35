"""from_apply: a user's forward pass as a Policy (densities, sampling, scores, estimators), stacking and loading
params of several policies, and the messages for bad input."""

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
import pytest
from scipy import stats

from stitch_jax import checkpoint
from stitch_jax.envs import probe
from stitch_jax.estimators import PDIS
from stitch_jax.policies import GaussianPolicy, from_apply, load_stacked_params, score, stack_params


class Actor(nn.Module):
    """A flax actor with mean and log-std heads, as a user would write it."""

    @nn.compact
    def __call__(self, obs):
        h = nn.tanh(nn.Dense(8)(obs))
        return nn.Dense(2)(h), nn.Dense(2)(h)


def test_wrapping_a_gaussian_policy_reproduces_its_densities_samples_and_scores():
    """from_apply(GaussianPolicy.apply) is the same distribution as the GaussianPolicy itself, squashed or not."""
    obs = jax.random.normal(jax.random.PRNGKey(1), (5, 3))
    act = jnp.tanh(jax.random.normal(jax.random.PRNGKey(2), (5, 2)))
    key = jax.random.PRNGKey(3)

    @jax.jit
    def everything(policy, params):
        return (policy.log_prob(params, obs, act), policy.sample(params, obs, key), policy.mean_action(params, obs),
                score(policy, params, obs, act))

    for squash in ("tanh", None):
        native = GaussianPolicy(3, 2, hidden=(8,), squash=squash)
        params = native.init(jax.random.PRNGKey(0))
        wrapped = from_apply(native.apply, 3, 2, squash=squash)
        for got, want in zip(everything(wrapped, params), everything(native, params)):
            np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-7)


def test_a_flax_module_becomes_a_policy_with_a_normalised_density():
    """Module.apply with params as module.init gives them: a 1-D tanh-Gaussian integrates to 1 over (-1, 1), the
    fixed-log-std form (apply returning the mean alone) is N(mean, σ²) unsquashed, and samples lie in [-1, 1]."""
    actor = Actor()
    params = actor.init(jax.random.PRNGKey(0), jnp.zeros(3))
    policy = from_apply(actor.apply, 3, 2)
    one_dim = from_apply(lambda p, o: tuple(x[..., :1] for x in actor.apply(p, o)), 3, 1)
    mean_only = from_apply(lambda p, o: actor.apply(p, o)[0], 3, 2, squash=None, log_std=np.log(0.5))
    obs = jnp.array([0.3, -0.2, 0.5])
    grid = jnp.linspace(-1 + 1e-5, 1 - 1e-5, 20001)
    a = jnp.array([0.1, -0.4])

    @jax.jit
    def everything(params):
        density = jnp.exp(one_dim.log_prob(params, jnp.broadcast_to(obs, (grid.size, 3)), grid[:, None]))
        samples = policy.sample(params, jnp.broadcast_to(obs, (64, 3)), jax.random.PRNGKey(1))
        return jnp.trapezoid(density, grid), samples, mean_only.log_prob(params, obs, a), actor.apply(params, obs)[0]

    mass, samples, log_prob, mean = everything(params)
    assert float(mass) == pytest.approx(1.0, abs=2e-3)
    assert samples.shape == (64, 2) and bool(jnp.all(jnp.abs(samples) <= 1.0))
    want = stats.norm.logpdf(np.asarray(a), np.asarray(mean), 0.5).sum()
    assert float(log_prob) == pytest.approx(want, rel=1e-5)


def test_stacked_flax_policies_go_through_an_estimator_like_native_ones():
    """PDIS on the probe task gives the same values for the probe's linear-Gaussian targets whether they come as
    the native GaussianPolicy or wrapped by from_apply."""
    task, native = probe.make_probe(), probe.PROBE_POLICY
    targets = probe.linear_gaussian_params([[-0.3, -0.4], [-0.5, -0.6]], [0.0, 0.1], np.log([0.6, 0.5]))
    data, behavior = probe.probe_dataset(2_000, jax.random.PRNGKey(0))
    wrapped = from_apply(native.apply, native.obs_dim, native.act_dim, squash=native.squash)
    values = [PDIS.fit(data, policy, jax.random.PRNGKey(1), task=task, behavior=(native, behavior), horizon=5,
                       resample=False).estimate(targets, jax.random.PRNGKey(2)) for policy in (native, wrapped)]
    np.testing.assert_allclose(values[1], values[0], rtol=1e-6)


def test_stack_params_stacks_and_refuses_unequal_trees():
    actor = Actor()
    params = [actor.init(jax.random.PRNGKey(i), jnp.zeros(3)) for i in range(3)]
    stacked = stack_params(params)
    assert stacked["params"]["Dense_0"]["kernel"].shape == (3, 3, 8)
    np.testing.assert_array_equal(stacked["params"]["Dense_1"]["bias"][2], params[2]["params"]["Dense_1"]["bias"])
    policy = from_apply(actor.apply, 3, 2)
    assert policy.validate_params(stacked, leading=(None,)) == (3,)
    wider = nn.Dense(16).init(jax.random.PRNGKey(0), jnp.zeros(3))
    with pytest.raises(ValueError, match=r"policy 1's params differ from policy 0's \(missing leaves"):
        stack_params([params[0], wider])
    bigger = jax.tree.map(lambda x: jnp.zeros((x.shape[0] + 1,) + x.shape[1:]), params[0])
    with pytest.raises(ValueError, match=r"policy 2's params differ.*\['bias'\] has shape \(9,\), not \(8,\)"):
        stack_params([params[0], params[1], bigger])
    with pytest.raises(ValueError, match="leading axes"):
        policy.validate_params({"params": {**stacked["params"], "Dense_2": params[0]["params"]["Dense_2"]}},
                               leading=(None,))
    with pytest.raises(ValueError, match=r"mean has shape \(2,\) for obs \(3,\), expected \(1,\)"):
        from_apply(actor.apply, 3, 1).validate_params(params[0])
    with pytest.raises(ValueError, match="must return \\(mean, log_std\\)"):
        from_apply(lambda p, o: actor.apply(p, o)[0], 3, 2).validate_params(params[0])


def test_load_stacked_params_reads_orbax_and_stitch_jax_checkpoints(tmp_path):
    """One call stacks one checkpoint directory per policy: a plain orbax PyTree checkpoint, a StandardCheckpointer
    one and a stitch_jax.checkpoint directory hold the same params; a checkpoint of another architecture is named."""
    actor = Actor()
    params = [jax.tree.map(np.asarray, actor.init(jax.random.PRNGKey(i), jnp.zeros(3))) for i in range(3)]
    ocp.PyTreeCheckpointer().save(tmp_path / "pytree", params[0])
    with ocp.StandardCheckpointer() as standard:
        standard.save(tmp_path / "standard", params[1])
    checkpoint.save(tmp_path / "ours", params[2], {})
    stacked, names = load_stacked_params([tmp_path / "pytree", tmp_path / "standard", tmp_path / "ours"])
    assert names == ["pytree", "standard", "ours"]
    for got, want in zip(jax.tree.leaves(stacked), jax.tree.leaves(stack_params(params))):
        np.testing.assert_array_equal(got, want)
    ocp.PyTreeCheckpointer().save(tmp_path / "other", nn.Dense(4).init(jax.random.PRNGKey(0), jnp.zeros(3)))
    with pytest.raises(ValueError, match=r"policy 1's params differ.*checkpoints: .*pytree, .*other"):
        load_stacked_params([tmp_path / "pytree", tmp_path / "other"])
    with pytest.raises(FileNotFoundError, match="no checkpoint directory"):
        load_stacked_params([tmp_path / "missing"])

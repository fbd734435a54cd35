"""MBR: model-based rollouts of each target policy in a learned dynamics ensemble (spec §6, "MBR, as coded").

Model. `DeltaEnsemble`: E MLPs, each a Gaussian over the state change, Δ = s' − s ~ N(μ_e(s, a), σ_e(s, a)²)
(inputs and Δ z-scored with dataset statistics; log σ soft-bounded to [−8, 1] in z units), trained by Gaussian
negative log-likelihood on every transition (terminal and time-out rows included: their next observation is
real), each member with its own init and minibatches. The reward is a fitted `RewardModel` (default) or the
task's exact reward (`reward="true"`). Termination is the task's predicate on generated states (`is_terminal`
overrides it; none without either) — no learned termination model.

Rollouts. For each target policy and trial: N initial states from `task.reset` (else dataset episode starts);
then for t < H, a_t ~ π(·|s_t) (stochastic, as the oracle), r_t = r̂(s_t, a_t), and s_{t+1} = s_t + Δ with Δ
drawn from one member chosen uniformly at random per row and step (the PETS "TS-1" scheme, so the spread of
the members and their noise both enter), clipped to the dataset's per-dimension observation range (as the
reference does). The value is the mean over samples of Σ_{t<H} γᵗ r_t over alive steps (alive[t] iff s_1 .. s_t
are healthy: the transition into termination counts, nothing after it), the same quantity as `rollout_returns`.

Differences from the reference MBR: state deltas and a probabilistic ensemble instead of one deterministic next-
state MLP; rollouts start from the task's reset distribution; the horizon and γ are the oracle's; the reward is
not clipped; no learned done classifier (its labels counted time-outs as dones).
"""

from typing import Any, Callable

import flax.linen as nn
import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import optax
from tqdm.auto import tqdm

from stitch_jax.data.normalize import Normalizer
from stitch_jax.diffusion.stitching import discounted_returns
from stitch_jax.estimators.base import BatchedEstimator, check_inputs, resolve_horizon_gamma
from stitch_jax.estimators.synthetic import (draw_initial_states, first_bad_step, fit_reward, initial_state_pool)
from stitch_jax.keys import as_prng_key

LOG_STD_MIN, LOG_STD_MAX = -8.0, 1.0


class _GaussianMLP(nn.Module):
    """ReLU MLP `[..., D] -> (mean [..., S], log_std [..., S])`, log_std soft-bounded to [LOG_STD_MIN, LOG_STD_MAX]."""

    hidden: tuple[int, ...]
    out_dim: int

    @nn.compact
    def __call__(self, x):
        for width in self.hidden:
            x = nn.relu(nn.Dense(width)(x))
        out = nn.Dense(2 * self.out_dim)(x)
        mean, raw = out[..., :self.out_dim], out[..., self.out_dim:]
        log_std = LOG_STD_MAX - nn.softplus(LOG_STD_MAX - raw)
        return mean, LOG_STD_MIN + nn.softplus(log_std - LOG_STD_MIN)


@flax.struct.dataclass
class DeltaEnsemble:
    """Fitted dynamics ensemble: member params stacked `[E, ...]`, input normaliser over S+A, Δ statistics `[S]`,
    observation range `[S]` of the dataset (generated states are clipped to it)."""

    params: Any
    normalizer: Normalizer
    delta_mean: jnp.ndarray
    delta_std: jnp.ndarray
    obs_low: jnp.ndarray
    obs_high: jnp.ndarray
    hidden: tuple[int, ...] = flax.struct.field(pytree_node=False)

    @property
    def n_members(self) -> int:
        return jax.tree_util.tree_leaves(self.params)[0].shape[0]

    def members(self, obs, act):
        """Per-member (mean, std) of Δ in raw units: obs `[..., S]`, act `[..., A]` -> two `[E, ..., S]`."""
        x = self.normalizer.normalize(jnp.concatenate([obs, act], axis=-1))
        mean, log_std = jax.vmap(lambda p: _GaussianMLP(self.hidden, obs.shape[-1]).apply(p, x))(self.params)
        return mean * self.delta_std + self.delta_mean, jnp.exp(log_std) * self.delta_std

    def mean_next(self, obs, act):
        """s + the members' mean Δ, clipped to the observation range: obs `[..., S]`, act `[..., A]` -> `[..., S]`
        (deterministic; the model of `StitchOPE`'s dynamics guidance)."""
        mean, _ = self.members(obs, act)
        return jnp.clip(obs + mean.mean(0), self.obs_low, self.obs_high)

    def sample_next(self, obs, act, key):
        """s' for rows obs `[N, S]`, act `[N, A]`: one random member per row, Δ drawn from it, clipped to range."""
        k_member, k_noise = jax.random.split(key)
        mean, std = self.members(obs, act)
        pick = jax.random.randint(k_member, (obs.shape[0],), 0, self.n_members)
        rows = jnp.arange(obs.shape[0])
        delta = mean[pick, rows] + std[pick, rows] * jax.random.normal(k_noise, obs.shape, obs.dtype)
        return jnp.clip(obs + delta, self.obs_low, self.obs_high)

    @classmethod
    def fit(cls, transitions, key, *, n_members: int = 3, hidden: tuple[int, ...] = (64, 64),
            steps: int = 1500, batch_size: int = 256, learning_rate: float = 1e-3, blocks: int = 10,
            progress: bool = False) -> "DeltaEnsemble":
        """Gaussian-NLL training: `steps` Adam steps (in `blocks` jitted `lax.scan`s), members stepping in parallel
        on their own minibatches drawn with replacement from all transitions."""
        for name, value in (("n_members", n_members), ("steps", steps), ("batch_size", batch_size),
                            ("blocks", blocks)):
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                raise ValueError(f"DeltaEnsemble.fit: {name} must be a positive int, got {value!r}")
        hidden = tuple(int(h) for h in hidden)
        obs, act, nxt = transitions.observations, transitions.actions, transitions.next_observations
        normalizer = Normalizer.fit(np.concatenate([obs, act], axis=1))
        delta = (nxt - obs).astype(np.float64)
        delta_mean = jnp.asarray(delta.mean(0), jnp.float32)
        delta_std = jnp.asarray(np.maximum(delta.std(0), 1e-6), jnp.float32)
        x = normalizer.normalize(jnp.asarray(np.concatenate([obs, act], axis=1)))
        z = (jnp.asarray(nxt - obs) - delta_mean) / delta_std
        n, S = x.shape[0], obs.shape[1]
        mlp = _GaussianMLP(hidden, S)
        k_init, k_train = jax.random.split(as_prng_key(key))
        params = jax.vmap(lambda k: mlp.init(k, x[:1]))(jax.random.split(k_init, n_members))
        optimizer = optax.adam(learning_rate)
        opt_state = jax.vmap(optimizer.init)(params)

        def nll(p, xb, zb):
            mean, log_std = mlp.apply(p, xb)
            return jnp.mean(0.5 * ((zb - mean) * jnp.exp(-log_std)) ** 2 + log_std)

        def member_step(p, o, k):
            rows = jax.random.randint(k, (batch_size,), 0, n)
            value, grad = jax.value_and_grad(nll)(p, x[rows], z[rows])
            updates, o = optimizer.update(grad, o, p)
            return optax.apply_updates(p, updates), o, value

        @jax.jit
        def run_block(params, opt_state, keys):
            def body(carry, k):
                p, o, value = jax.vmap(member_step)(*carry, jax.random.split(k, n_members))
                return (p, o), value.mean()

            (params, opt_state), values = jax.lax.scan(body, (params, opt_state), keys)
            return params, opt_state, values.mean()

        keys = jax.random.split(k_train, steps)
        bounds = np.linspace(0, steps, min(blocks, steps) + 1).astype(int)
        for i in tqdm(range(len(bounds) - 1), desc="dynamics ensemble", disable=not progress):
            params, opt_state, value = run_block(params, opt_state, keys[bounds[i]:bounds[i + 1]])
            if not np.isfinite(float(value)):
                raise FloatingPointError(f"dynamics ensemble training diverged (loss {float(value)}) before step "
                                         f"{bounds[i + 1]}; try a smaller learning_rate")
        return cls(params=params, normalizer=normalizer, delta_mean=delta_mean, delta_std=delta_std,
                   obs_low=jnp.asarray(np.minimum(obs.min(0), nxt.min(0))),
                   obs_high=jnp.asarray(np.maximum(obs.max(0), nxt.max(0))), hidden=hidden)


class MBR(BatchedEstimator):
    """Model-based rollouts (see the module doc). Build with `MBR.fit`, or directly from fitted parts:

    dynamics: DeltaEnsemble; reward: object with `predict(obs, act)`; target_policy: the static policy object;
    horizon H and gamma; n_samples rollouts per policy and trial; task (reset distribution, termination) or
    init_states `[M, S]` (a pool of initial states); is_terminal overrides the task's predicate.
    """

    name = "mbr"
    bad_what = "step"

    def __init__(self, dynamics: DeltaEnsemble, reward, target_policy, *, horizon: int, gamma: float,
                 n_samples: int = 64, task=None, init_states=None, is_terminal: Callable | None = None):
        if task is None and init_states is None:
            raise ValueError("MBR needs a task (reset distribution) or init_states [M, S]")
        if isinstance(n_samples, bool) or not isinstance(n_samples, (int, np.integer)) or n_samples < 1:
            raise ValueError(f"n_samples must be a positive int, got {n_samples!r}")
        self.dynamics, self.reward, self.target_policy = dynamics, reward, target_policy
        self.horizon, self.gamma = resolve_horizon_gamma(task, horizon, gamma, "MBR")
        self.n_samples, self.task = int(n_samples), task
        self.init_states = None if init_states is None else jnp.asarray(init_states, jnp.float32)
        self.is_terminal = is_terminal if is_terminal is not None else (task.is_terminal if task else None)

    @classmethod
    def fit(cls, transitions, target_policy, key, *, task=None, behavior=None, horizon=None, gamma=None,
            progress: bool = True, reward=None, n_samples: int = 64, dynamics_kwargs: dict | None = None,
            reward_kwargs: dict | None = None, is_terminal: Callable | None = None) -> "MBR":
        """Fit the dynamics ensemble (`DeltaEnsemble.fit(**dynamics_kwargs)`) and the reward (None: RewardModel,
        "true": the task's exact reward, or a reward object / function). `behavior` is not used."""
        check_inputs(transitions, target_policy, task, "MBR")
        horizon, gamma = resolve_horizon_gamma(task, horizon, gamma, "MBR")
        k_dyn, k_reward = jax.random.split(as_prng_key(key))
        reward = fit_reward(reward, transitions, task, k_reward, progress=progress, reward_kwargs=reward_kwargs)
        dynamics = DeltaEnsemble.fit(transitions, k_dyn, progress=progress, **(dynamics_kwargs or {}))
        return cls(dynamics, reward, target_policy, horizon=horizon, gamma=gamma, n_samples=n_samples, task=task,
                   init_states=initial_state_pool(transitions, task), is_terminal=is_terminal)

    def model_tree(self):
        return (self.dynamics, self.reward, self.init_states)

    def dynamic_args(self):
        return self.gamma

    def sample_values(self, models, gamma, params, key):
        """Returns `[N]` of one policy's rollouts and the first step with a non-finite state or reward (or −1)."""
        dynamics, reward, pool = models
        k_init, k_roll = jax.random.split(key)
        init = draw_initial_states(self.task, pool, k_init, self.n_samples)

        def step(carry, k):
            obs, alive = carry
            k_act, k_dyn = jax.random.split(k)
            act = self.target_policy.sample(params, obs, k_act)
            r = reward.predict(obs, act)
            nxt = dynamics.sample_next(obs, act, k_dyn)
            healthy = jnp.ones_like(alive) if self.is_terminal is None else ~self.is_terminal(nxt)
            return (nxt, alive & healthy), (r, jnp.concatenate([obs, r[:, None]], axis=-1), alive)

        carry = (init, jnp.ones((self.n_samples,), bool))
        _, (rewards, checked, alive) = jax.lax.scan(step, carry, jax.random.split(k_roll, self.horizon))
        rewards, checked, alive = rewards.T, jnp.swapaxes(checked, 0, 1), alive.T
        return discounted_returns(rewards, alive, gamma), first_bad_step(checked, alive)

"""Fitted Q evaluation with twin, horizon-indexed critics and Polyak targets (spec §6, "FQE").

Finite horizon. The critic is indexed by the steps to go τ ∈ {0, …, H}: Q_τ(s, a) is the expected discounted
return of τ more steps under π, Q_0 ≡ 0, and the value is V̂ = mean over n_init initial states s₀ of
Q_H(s₀, a₀ ~ π). It is trained on every logged transition (s, a, r, s', d) with τ drawn uniformly from 1..H:

    y = r + γ (1 − d) Q'_{τ−1}(s', a' ~ π(s')),   d = true terminal (timeouts are not terminals)

so it estimates exactly the oracle's H-step return (no γ^H truncation error and no average-reward surrogate).
Since the task is time-homogeneous, Q_τ does not depend on when a transition was logged.

Network and scales. Each critic is an MLP on (normalised s, normalised a, τ/H) whose output f is scaled as
Q_τ = c · G_τ · f, with G_τ = Σ_{k<τ} γ^k and c the RMS logged reward, so f stays O(1) for every τ; the regression
target for f is y / (c G_τ), clipped to the exact bounds [min(r_min, 0), max(r_max, 0)] / c of a τ-step average
reward; the output bias starts at the mean logged reward (so Q_τ starts near r̄ G_τ, not 0). Twin critics are
trained on the same targets from their Polyak-averaged target copies: `twin="mean"` (default) averages the two
target critics, `"min"` takes their minimum as in the reference FQE_JAX (a control-time pessimism that biases
evaluation downward); the value averages the two online critics either way.

Training runs inside `sample_values`: one `lax.scan` of `steps` Adam steps, one critic pair per (trial, policy),
so all target policies train together in one vmapped, jitted program; trials differ by critic init, minibatches,
τ draws, sampled actions and initial states.

Hyperparameters (fit keywords): hidden (64, 64), activation "relu", steps 2000, batch_size 128,
learning_rate 3e-3 (Adam, cosine-decayed to 0 over the steps, global-norm clip 10), polyak 0.05 (target ←
(1 − polyak) target + polyak online, every step), twin "mean", n_init 256 initial states (the task's reset
distribution when a task is given, else the dataset's episode starts). Per-sample values: Q_H(s₀, a₀) for each
initial state `[n_init]`.
Assumptions: target actions are sampled from π (no density needed); the reward and termination are those logged.
"""

from __future__ import annotations

import dataclasses

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import optax

from stitch_jax.data.normalize import Normalizer
from stitch_jax.estimators.base import BatchedEstimator, check_inputs, first_nonfinite, resolve_horizon_gamma
from stitch_jax.estimators.logged import initial_state_sampler
from stitch_jax.estimators.mlp import check_activation, mlp_apply, mlp_init

TWINS = ("mean", "min")


@dataclasses.dataclass(frozen=True)
class CriticConfig:
    """Static FQE settings (see the module doc for their meaning and defaults)."""

    horizon: int
    hidden: tuple = (64, 64)
    activation: str = "relu"
    steps: int = 2000
    batch_size: int = 128
    learning_rate: float = 3e-3
    polyak: float = 0.05
    twin: str = "mean"

    def __post_init__(self):
        object.__setattr__(self, "hidden", tuple(int(h) for h in self.hidden))
        check_activation(self.activation)
        for name in ("steps", "batch_size"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                raise ValueError(f"{name} must be a positive int, got {value!r}")
        if not 0.0 < self.polyak <= 1.0:
            raise ValueError(f"polyak must lie in (0, 1], got {self.polyak!r}")
        if not self.learning_rate > 0:
            raise ValueError(f"learning_rate must be > 0, got {self.learning_rate!r}")
        if self.twin not in TWINS:
            raise ValueError(f"twin must be one of {TWINS}, got {self.twin!r}")


@flax.struct.dataclass
class CriticData:
    """Logged transitions for critic training (float32): obs [N,S], act [N,A], rewards [N], next_obs [N,S],
    not_terminal [N]; the (s, a) `normalizer`; reward `scale` c, f-target bounds `low`, `high` and the mean
    reward in f units `mean_f` (scalars; the critics' output bias starts there)."""

    obs: jax.Array
    act: jax.Array
    rewards: jax.Array
    next_obs: jax.Array
    not_terminal: jax.Array
    normalizer: Normalizer
    scale: jax.Array
    low: jax.Array
    high: jax.Array
    mean_f: jax.Array

    @classmethod
    def from_transitions(cls, transitions) -> "CriticData":
        rewards = np.asarray(transitions.rewards, np.float64)
        scale = max(float(np.sqrt(np.mean(rewards**2))), 1e-6)
        f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
        return cls(f32(transitions.observations), f32(transitions.actions), f32(rewards),
                   f32(transitions.next_observations), f32(~transitions.terminals),
                   Normalizer.for_transitions(transitions), f32(scale), f32(min(rewards.min(), 0.0) / scale),
                   f32(max(rewards.max(), 0.0) / scale), f32(rewards.mean() / scale))


def horizon_sum(tau, gamma):
    """G_τ = Σ_{k<τ} γ^k (= τ when γ = 1), elementwise on `tau` (int or float array)."""
    tau = jnp.asarray(tau, jnp.float32)
    gamma = jnp.asarray(gamma, jnp.float32)
    geometric = (1.0 - gamma**tau) / jnp.maximum(1.0 - gamma, 1e-12)
    return jnp.where(gamma < 1.0, geometric, tau)


def critic_f(config: CriticConfig, params, data: CriticData, obs, act, tau):
    """Raw twin outputs f `[2, ...]` for obs `[..., S]`, act `[..., A]`, steps-to-go `tau [...]`."""
    x = jnp.concatenate([data.normalizer.normalize(jnp.concatenate([obs, act], -1)),
                         (jnp.asarray(tau, jnp.float32) / config.horizon)[..., None]], -1)
    return jax.vmap(lambda p: mlp_apply(p, x, config.activation)[..., 0])(params)


def critic_q(config: CriticConfig, params, data: CriticData, gamma, obs, act, tau):
    """Q_τ(s, a) `[...]`: the mean of the twin critics, c · G_τ · f (0 at τ = 0)."""
    return data.scale * horizon_sum(tau, gamma) * critic_f(config, params, data, obs, act, tau).mean(0)


def train_critics(config: CriticConfig, data: CriticData, gamma, policy, target_params, key):
    """Twin critic params (MLP params with a leading axis 2) for `policy` with `target_params`, trained by
    `config.steps` Adam steps in one `lax.scan` (see the module doc)."""
    S, A = data.obs.shape[1], data.act.shape[1]
    n = data.obs.shape[0]
    k_init, k_train = jax.random.split(key)
    sizes = (S + A + 1,) + config.hidden + (1,)
    params = jax.vmap(lambda k: mlp_init(k, sizes, last_scale=0.1))(jax.random.split(k_init, 2))
    params[-1]["bias"] = jnp.broadcast_to(jnp.clip(data.mean_f, data.low, data.high), params[-1]["bias"].shape)
    optimizer = optax.chain(optax.clip_by_global_norm(10.0),
                            optax.adam(optax.cosine_decay_schedule(config.learning_rate, config.steps)))
    H = config.horizon

    def loss_fn(params, target_critic, batch):
        obs, act, rew, next_obs, alive, tau, next_act = batch
        target_f = critic_f(config, target_critic, data, next_obs, next_act, tau - 1)
        target_f = target_f.mean(0) if config.twin == "mean" else target_f.min(0)
        g_tau, g_next = horizon_sum(tau, gamma), horizon_sum(tau - 1, gamma)
        y = (rew / data.scale + gamma * alive * g_next * target_f) / g_tau
        y = jax.lax.stop_gradient(jnp.clip(y, data.low, data.high))
        return jnp.mean((critic_f(config, params, data, obs, act, tau) - y[None]) ** 2)

    def step(carry, k):
        params, target_critic, opt_state = carry
        k_rows, k_tau, k_act = jax.random.split(k, 3)
        rows = jax.random.randint(k_rows, (config.batch_size,), 0, n)
        tau = jax.random.randint(k_tau, (config.batch_size,), 1, H + 1)
        next_obs = data.next_obs[rows]
        next_act = policy.sample(target_params, next_obs, k_act)
        batch = (data.obs[rows], data.act[rows], data.rewards[rows], next_obs, data.not_terminal[rows], tau,
                 next_act)
        loss, grads = jax.value_and_grad(loss_fn)(params, target_critic, batch)
        updates, opt_state = optimizer.update(grads, opt_state, params)
        params = optax.apply_updates(params, updates)
        target_critic = jax.tree_util.tree_map(lambda t, p: (1.0 - config.polyak) * t + config.polyak * p,
                                               target_critic, params)
        return (params, target_critic, opt_state), loss

    init = (params, params, optimizer.init(params))
    (params, _, _), _ = jax.lax.scan(step, init, jax.random.split(k_train, config.steps))
    return params


def critic_hyperparameters(hidden=(64, 64), activation="relu", steps=2000, batch_size=128, learning_rate=3e-3,
                           polyak=0.05, twin="mean") -> dict:
    """The critic keywords of `FQE.fit` / `DR.fit` with their defaults (one place for both)."""
    return dict(hidden=hidden, activation=activation, steps=steps, batch_size=batch_size,
                learning_rate=learning_rate, polyak=polyak, twin=twin)


class FQE(BatchedEstimator):
    """Fitted Q evaluation (see the module doc)."""

    name = "fqe"
    bad_what = "initial state"

    def __init__(self, data: CriticData, target_policy, config: CriticConfig, *, gamma: float, init_pool,
                 init_sampler, n_init: int = 256):
        self.data, self.target_policy, self.config = data, target_policy, config
        self.gamma, self.n_init = float(gamma), int(n_init)
        self.init_pool, self.init_sampler = init_pool, init_sampler

    @classmethod
    def fit(cls, transitions, target_policy, key, *, task=None, behavior=None, horizon=None, gamma=None,
            progress: bool = True, n_init: int = 256, **critic_kwargs) -> "FQE":
        """Prepare the critic data (normaliser, reward scale); the critics train in `estimate`. `behavior`, `key`
        and `progress` are unused (FQE needs no behavior policy). Critic keywords: `critic_hyperparameters`."""
        check_inputs(transitions, target_policy, task)
        horizon, gamma = resolve_horizon_gamma(task, horizon, gamma)
        config = CriticConfig(horizon, **critic_hyperparameters(**critic_kwargs))
        if isinstance(n_init, bool) or not isinstance(n_init, (int, np.integer)) or n_init < 1:
            raise ValueError(f"n_init must be a positive int, got {n_init!r}")
        pool, sampler = initial_state_sampler(task, transitions)
        return cls(CriticData.from_transitions(transitions), target_policy, config, gamma=gamma, init_pool=pool,
                   init_sampler=sampler, n_init=n_init)

    def model_tree(self):
        return self.data, self.init_pool

    def dynamic_args(self):
        return self.gamma

    def sample_values(self, models, gamma, params, key):
        data, pool = models
        k_train, k_init, k_act = jax.random.split(key, 3)
        critic = train_critics(self.config, data, gamma, self.target_policy, params, k_train)
        s0 = self.init_sampler(pool, k_init, self.n_init)
        a0 = self.target_policy.sample(params, s0, k_act)
        values = critic_q(self.config, critic, data, gamma, s0, a0, jnp.full((self.n_init,), self.config.horizon))
        return values, first_nonfinite(values)

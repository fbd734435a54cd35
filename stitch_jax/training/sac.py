"""Soft actor-critic (SAC) in pure JAX, saving policy snapshots along training (for policy ladders).

One update is one batched env step of `num_envs` envs (stored in a ring `ReplayBuffer`) followed by
`gradient_steps` gradient steps on minibatches drawn from the buffer (UTD ratio = gradient_steps / num_envs);
`snapshot_every` updates run as one jitted `lax.scan` chunk, and Python only loops over chunks
(`training.snapshot_training`, shared with PPO: snapshots, log, orbax checkpoints with the replay buffer, resume).
For the first `warmup_steps` env steps actions are uniform in [-1, 1]^A and no gradient step is taken.

The actor is a `GaussianPolicy` with `squash="tanh"` on raw observations, so snapshots are plain GaussianPolicy
params: a = tanh(u), u ~ N(μ(s), σ(s)²), log π(a|s) = log N(u) − Σ log(1 − tanh(u)²) (evaluated from u, stably).
Twin Q critics on concat(s, a) with Polyak-averaged targets; the soft target is
y = reward_scale · r + γ (1 − terminal) (min_i Q'_i(s', a') − α log π(a'|s')), a' ~ π(·|s'), so episodes cut by the
`episode_length` time limit are bootstrapped (only terminations are terminal). The temperature α is learnt
towards the target entropy −A (the action dimension).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import optax

from stitch_jax.checks import check_float, positive_int
from stitch_jax.envs.acting import unroll
from stitch_jax.policies.gaussian import ACTIVATIONS, gaussian_log_density
from stitch_jax.training.replay import ReplayBuffer
from stitch_jax.training.snapshot_training import ScalarMLP, Trainer, TrainerConfig, train_in_chunks
from stitch_jax.progress import ProgressArg


@dataclasses.dataclass(frozen=True)
class SACConfig(TrainerConfig):
    """SAC hyper-parameters. One update consumes `num_envs` env steps and takes `gradient_steps` gradient steps.

    `episode_length=None` uses the task's `max_episode_steps`. `reward_scale` multiplies rewards in the critic's
    target only (logged returns are raw).
    """

    total_steps: int = 1_000_000
    """Env steps of the whole run (`num_updates` = total_steps // num_envs)."""
    num_envs: int = 8
    """Parallel training envs (one batched step per update)."""
    gradient_steps: int = 8
    """Gradient steps per update: the update-to-data ratio is gradient_steps / num_envs."""
    hidden: tuple[int, ...] = (256, 256)
    """Actor MLP widths."""
    critic_hidden: tuple[int, ...] = (256, 256)
    """Widths of each of the twin Q MLPs."""
    activation: str = "relu"
    """Hidden activation of actor and critics (a name of `policies.gaussian.ACTIVATIONS`)."""
    actor_learning_rate: float = 3e-4
    critic_learning_rate: float = 3e-4
    alpha_learning_rate: float = 3e-4
    """Adam step sizes of the actor, the critics and log α."""
    batch_size: int = 256
    """Transitions per gradient step."""
    replay_size: int = 1_000_000
    """Capacity of the replay buffer (rows; the oldest are overwritten first)."""
    tau: float = 0.005
    """Polyak rate of the target critics (after every gradient step)."""
    gamma: float = 0.99
    init_alpha: float = 1.0
    """Initial entropy temperature α."""
    warmup_steps: int = 10_000
    """Env steps of uniform random actions before the first gradient step."""
    reward_scale: float = 1.0
    episode_length: int | None = None

    def __post_init__(self):
        object.__setattr__(self, "hidden", tuple(int(h) for h in self.hidden))
        object.__setattr__(self, "critic_hidden", tuple(int(h) for h in self.critic_hidden))
        for name in ("total_steps", "num_envs", "gradient_steps", "batch_size", "replay_size"):
            positive_int(getattr(self, name), f"SACConfig.{name}")
        if self.episode_length is not None:
            positive_int(self.episode_length, "SACConfig.episode_length (or None)")
        if self.total_steps < self.num_envs:
            raise ValueError(f"total_steps = {self.total_steps} is less than one update (num_envs = {self.num_envs})")
        if self.replay_size < self.num_envs:
            raise ValueError(f"replay_size = {self.replay_size} is smaller than one update's rows (num_envs = "
                             f"{self.num_envs})")
        if not 0 <= self.warmup_steps < self.total_steps:
            raise ValueError(f"warmup_steps must be in [0, total_steps = {self.total_steps}), got {self.warmup_steps}")
        if self.activation not in ACTIVATIONS:
            raise ValueError(f"activation must be one of {sorted(ACTIVATIONS)}, got {self.activation!r}")
        if not 0.0 < self.gamma <= 1.0 or not 0.0 < self.tau <= 1.0:
            raise ValueError(f"need 0 < gamma <= 1 and 0 < tau <= 1, got {self.gamma}, {self.tau}")
        for name in ("actor_learning_rate", "critic_learning_rate", "alpha_learning_rate", "init_alpha",
                     "reward_scale"):
            check_float(getattr(self, name), f"SACConfig.{name}", positive=True)

    @property
    def steps_per_update(self) -> int:
        return self.num_envs



@flax.struct.dataclass
class _Learner:
    actor: Any  # GaussianPolicy params
    critic: Any  # twin Q params, leaves [2, ...]
    target: Any  # Polyak average of `critic`
    log_alpha: jax.Array
    actor_opt: Any
    critic_opt: Any
    alpha_opt: Any


@flax.struct.dataclass
class _State:
    learner: _Learner
    replay: ReplayBuffer
    env_state: Any  # [N] envs being stepped
    fresh: Any  # [N] unused reset states that ended envs restart from
    t: jax.Array  # [N] steps into the current episode
    ep_return: jax.Array  # [N] undiscounted return so far
    updates: jax.Array  # updates done
    key: jax.Array


def _log1m_tanh_sq(u):
    """log(1 − tanh(u)²) = 2 (log 2 − u − softplus(−2u)), exact without cancellation for large |u|."""
    return 2.0 * (math.log(2.0) - u - jax.nn.softplus(-2.0 * u))


class _SAC(Trainer):
    """The pure pieces of one SAC run (static: task, config)."""

    name = "sac"

    def __init__(self, task, config: SACConfig):
        super().__init__(task, config)
        self.n_updates, self.steps_per_update = config.num_updates, config.steps_per_update
        self.policy = config.policy(task)
        self.critic = ScalarMLP(config.critic_hidden, config.activation)
        self.episode_length = int(config.episode_length or task.max_episode_steps)
        self.target_entropy = -float(task.act_dim)
        self.actor_opt = optax.adam(config.actor_learning_rate)
        self.critic_opt = optax.adam(config.critic_learning_rate)
        self.alpha_opt = optax.adam(config.alpha_learning_rate)

    def sample_with_log_prob(self, actor, obs, key):
        """Actions `[..., A]` in (-1, 1) and their log π `[...]` (differentiable in `actor`)."""
        mean, log_std = self.policy.apply(actor, obs)
        u = mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape, jnp.float32)
        return jnp.tanh(u), gaussian_log_density(u, mean, log_std, _log1m_tanh_sq(u))

    def q_values(self, critic, obs, act):
        """Twin Q values `[2, ...]` of obs `[..., S]`, act `[..., A]`."""
        x = jnp.concatenate([obs, act], axis=-1)
        return jax.vmap(self.critic.apply, in_axes=(0, None))(critic, x)

    def init(self, key) -> _State:
        k_actor, k_critic, k_env, k_fresh, k_run = jax.random.split(key, 5)
        task, n = self.task, self.config.num_envs
        actor = self.policy.init(k_actor)
        zeros = jnp.zeros((task.obs_dim + task.act_dim,), jnp.float32)
        critic = jax.vmap(lambda k: self.critic.init(k, zeros))(jax.random.split(k_critic, 2))
        log_alpha = jnp.log(jnp.float32(self.config.init_alpha))
        learner = _Learner(actor, critic, critic, log_alpha, self.actor_opt.init(actor), self.critic_opt.init(critic),
                           self.alpha_opt.init(log_alpha))
        return _State(learner, ReplayBuffer.create(self.config.replay_size, task.obs_dim, task.act_dim),
                      jax.vmap(task.reset)(jax.random.split(k_env, n)),
                      jax.vmap(task.reset)(jax.random.split(k_fresh, n)), jnp.zeros((n,), jnp.int32),
                      jnp.zeros((n,), jnp.float32), jnp.zeros((), jnp.int32), k_run)

    def export_policy(self, state: _State) -> dict:
        return state.learner.actor

    def gradient_step(self, learner: _Learner, replay: ReplayBuffer, key) -> _Learner:
        """Critics, then actor (against the updated critics), then α, then the Polyak targets, on one minibatch."""
        cfg = self.config
        k_batch, k_next, k_pi = jax.random.split(key, 3)
        b = replay.sample(k_batch, cfg.batch_size)
        alpha = jnp.exp(learner.log_alpha)
        a_next, logp_next = self.sample_with_log_prob(learner.actor, b["next_obs"], k_next)
        soft_next = self.q_values(learner.target, b["next_obs"], a_next).min(0) - alpha * logp_next
        y = cfg.reward_scale * b["reward"] + cfg.gamma * (1.0 - b["terminal"]) * soft_next

        def critic_loss(critic):
            return 0.5 * jnp.sum(jnp.mean((self.q_values(critic, b["obs"], b["action"]) - y) ** 2, axis=-1))

        updates, critic_opt = self.critic_opt.update(jax.grad(critic_loss)(learner.critic), learner.critic_opt)
        critic = optax.apply_updates(learner.critic, updates)

        def actor_loss(actor):
            act, logp = self.sample_with_log_prob(actor, b["obs"], k_pi)
            return jnp.mean(alpha * logp - self.q_values(critic, b["obs"], act).min(0)), logp

        grads, logp = jax.grad(actor_loss, has_aux=True)(learner.actor)
        updates, actor_opt = self.actor_opt.update(grads, learner.actor_opt)
        actor = optax.apply_updates(learner.actor, updates)
        alpha_grad = -(jnp.mean(logp) + self.target_entropy)  # d/d log α of −log α · (log π + target entropy)
        updates, alpha_opt = self.alpha_opt.update(alpha_grad, learner.alpha_opt)
        log_alpha = optax.apply_updates(learner.log_alpha, updates)
        target = jax.tree.map(lambda t, c: (1.0 - cfg.tau) * t + cfg.tau * c, learner.target, critic)
        return _Learner(actor, critic, target, log_alpha, actor_opt, critic_opt, alpha_opt)

    def update(self, state: _State, _):
        """One batched env step into the buffer, then `gradient_steps` gradient steps once past the warm-up
        -> (state', (sum of finished episode returns, number finished))."""
        cfg, task = self.config, self.task
        key, k_act, k_rand, k_reset, k_learn = jax.random.split(state.key, 5)
        warm = state.updates * cfg.num_envs < cfg.warmup_steps
        actor = state.learner.actor

        def act(obs, k):
            uniform = jax.random.uniform(k_rand, (cfg.num_envs, task.act_dim), jnp.float32, -1.0, 1.0)
            return jnp.where(warm, uniform, self.policy.sample(actor, obs, k)), None

        (env_state, t), steps = unroll(task, act, state.env_state, state.t, k_act[None],
                                       episode_length=self.episode_length, reset=state.fresh)
        step = jax.tree.map(lambda x: x[0], steps)
        end = step.terminal | step.truncated
        ep_return = state.ep_return + step.reward
        finished = (jnp.where(end, ep_return, 0.0).sum(), end.sum())
        fresh = jax.lax.cond(end.any(), lambda k: jax.vmap(task.reset)(jax.random.split(k, cfg.num_envs)),
                             lambda k: state.fresh, k_reset)
        replay = state.replay.add(step.obs, step.action, step.reward, step.next_obs, step.terminal)

        def learn(learner, k):
            return jax.lax.scan(lambda lr, kk: (self.gradient_step(lr, replay, kk), None), learner,
                                jax.random.split(k, cfg.gradient_steps))[0]

        ready = (state.updates + 1) * cfg.num_envs >= cfg.warmup_steps
        learner = jax.lax.cond(ready, learn, lambda learner, k: learner, state.learner, k_learn)
        state = _State(learner, replay, env_state, fresh, t, jnp.where(end, 0.0, ep_return), state.updates + 1, key)
        return state, finished

    def run_updates(self, state: _State, n: int):
        """`n` updates in one scan -> (state', exported policy params, return sum, episode count)."""
        state, (ret_sum, n_done) = jax.lax.scan(self.update, state, None, length=n)
        return state, self.export_policy(state), ret_sum.sum(), n_done.sum()


def train_sac(task, config: SACConfig, key, snapshot_every: int | None = None, progress: ProgressArg = True,
              max_seconds: float | None = None, max_updates: int | None = None, *, checkpoint_dir=None,
              checkpoint_every_s: float = 60.0, deadline: float | None = None):
    """Train a tanh-Gaussian actor on `task` with SAC; the contract of `train_ppo`.

    Snapshots (every `snapshot_every` updates = batched env steps), time and update caps, checkpoints (the whole
    state, replay buffer included), resume and `deadline` (raising `TrainingInterrupted`) as in
    `training.snapshot_training.train_in_chunks`.

    Returns `(params, snapshots, log)`: final GaussianPolicy params (raw obs), snapshots stacked `[K, ...]`
    (snapshot 0 = the initial policy, `snapshots[-1]` = `params`), and a `TrainingLog` of `[K]` arrays.
    `config.policy(task)` evaluates them.
    """
    return train_in_chunks(_SAC(task, config), key, snapshot_every, progress, max_seconds, max_updates,
                           checkpoint_dir=checkpoint_dir, checkpoint_every_s=checkpoint_every_s, deadline=deadline)

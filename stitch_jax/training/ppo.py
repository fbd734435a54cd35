"""Proximal policy optimisation (PPO) in pure JAX, saving policy snapshots along training (for policy ladders).

purejaxrl style: the whole update (vectorised rollout of `num_envs` envs × `unroll_length` steps, GAE, epochs of
shuffled minibatches) is one pure function; `snapshot_every` updates run as one jitted `lax.scan` chunk, and
Python only loops over chunks (`training.snapshot_training`, shared with SAC; `progress`: a tqdm bar of env
steps/s, mean episode return and ETA, or a `stitch_jax.progress` callback) and records a policy snapshot after each.

The actor is a `GaussianPolicy` with `squash="tanh"`: pre-squash samples u ~ N(μ(s), σ(s)²) are stored and the
PPO ratio is that of the Gaussian densities of u (the tanh Jacobian depends on u only and cancels); the entropy
bonus is the pre-squash Gaussian entropy. The critic is a separate MLP. Episodes end at termination (`done`) or at
`episode_length` steps (truncation); GAE bootstraps through truncations with V(s_T) of the real final observation
and not through terminations.

Optional observation normalisation (running mean/std over all observations seen, without clipping) is folded
exactly into the first layer of every saved policy (`policies.base.fold_input_normalization`), so snapshots and the final params are
plain GaussianPolicy params evaluated on raw observations.
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import flax.struct
import jax
import jax.numpy as jnp
import optax

from stitch_jax.checks import check_float, positive_int
from stitch_jax.envs.acting import unroll
from stitch_jax.policies.base import fold_input_normalization
from stitch_jax.policies.gaussian import ACTIVATIONS, gaussian_entropy, gaussian_log_density
from stitch_jax.training.snapshot_training import ScalarMLP, Trainer, TrainerConfig, train_in_chunks
from stitch_jax.progress import ProgressArg

OBS_STD_MIN = 1e-2
"""Floor of the running observation std (keeps folded first-layer weights bounded for near-constant dims)."""


@dataclasses.dataclass(frozen=True)
class PPOConfig(TrainerConfig):
    """PPO hyper-parameters. One update consumes `num_envs * unroll_length` env steps.

    `episode_length=None` uses the task's `max_episode_steps`. `anneal_lr` decays the learning rate linearly to 0
    over `num_updates`. `reward_scale` multiplies rewards for the critic/advantages only (logged returns are raw).
    """

    total_steps: int = 1_000_000
    """Env steps of the whole run (`num_updates` = total_steps // steps_per_update)."""
    num_envs: int = 64
    """Parallel training envs."""
    unroll_length: int = 128
    """Steps per env and update."""
    num_epochs: int = 10
    """Passes over each update's batch."""
    num_minibatches: int = 8
    """Minibatches per epoch (must divide num_envs * unroll_length)."""
    hidden: tuple[int, ...] = (64, 64)
    """Actor MLP widths."""
    value_hidden: tuple[int, ...] = (64, 64)
    """Critic MLP widths."""
    activation: str = "tanh"
    """Hidden activation of actor and critic (a name of `policies.gaussian.ACTIVATIONS`)."""
    learning_rate: float = 3e-4
    """Adam step size (eps 1e-5), after global-norm clipping at `max_grad_norm`."""
    anneal_lr: bool = True
    gamma: float = 0.99
    """Discount of the advantages (not necessarily the evaluation discount)."""
    gae_lambda: float = 0.95
    clip_eps: float = 0.2
    """PPO ratio clip."""
    ent_coef: float = 0.0
    """Weight of the pre-squash Gaussian entropy bonus."""
    vf_coef: float = 0.5
    """Weight of the critic's squared error."""
    max_grad_norm: float = 0.5
    reward_scale: float = 1.0
    init_log_std: float = 0.0
    """Initial log σ of the actor (its log-std head starts near this constant)."""
    normalize_observations: bool = False
    """Running mean/std input normalisation, folded into saved params."""
    episode_length: int | None = None

    def __post_init__(self):
        object.__setattr__(self, "hidden", tuple(int(h) for h in self.hidden))
        object.__setattr__(self, "value_hidden", tuple(int(h) for h in self.value_hidden))
        for name in ("total_steps", "num_envs", "unroll_length", "num_epochs", "num_minibatches"):
            positive_int(getattr(self, name), f"PPOConfig.{name}")
        if self.episode_length is not None:
            positive_int(self.episode_length, "PPOConfig.episode_length (or None)")
        if (self.num_envs * self.unroll_length) % self.num_minibatches:
            raise ValueError(f"num_envs * unroll_length = {self.num_envs * self.unroll_length} is not divisible by "
                             f"num_minibatches = {self.num_minibatches}")
        if self.total_steps < self.steps_per_update:
            raise ValueError(f"total_steps = {self.total_steps} is less than one update "
                             f"(num_envs * unroll_length = {self.steps_per_update})")
        if self.activation not in ACTIVATIONS:
            raise ValueError(f"activation must be one of {sorted(ACTIVATIONS)}, got {self.activation!r}")
        if not 0.0 < self.gamma <= 1.0 or not 0.0 <= self.gae_lambda <= 1.0:
            raise ValueError(f"need 0 < gamma <= 1 and 0 <= gae_lambda <= 1, got {self.gamma}, {self.gae_lambda}")
        for name in ("learning_rate", "clip_eps", "max_grad_norm", "reward_scale"):
            check_float(getattr(self, name), f"PPOConfig.{name}", positive=True)
        if self.ent_coef < 0.0 or self.vf_coef < 0.0:
            raise ValueError(f"ent_coef and vf_coef must be >= 0, got {self.ent_coef}, {self.vf_coef}")

    @property
    def steps_per_update(self) -> int:
        return self.num_envs * self.unroll_length



@flax.struct.dataclass
class ObsStats:
    """Running observation statistics (parallel Welford): `count`, `mean [S]`, `m2 [S]` (sum of squared dev.)."""

    count: jax.Array
    mean: jax.Array
    m2: jax.Array

    @classmethod
    def create(cls, obs_dim: int) -> "ObsStats":
        return cls(jnp.zeros((), jnp.float32), jnp.zeros((obs_dim,), jnp.float32), jnp.zeros((obs_dim,), jnp.float32))

    def update(self, x) -> "ObsStats":
        """Merge a batch `x [N, S]`."""
        n = jnp.float32(x.shape[0])
        b_mean = x.mean(0)
        b_m2 = ((x - b_mean) ** 2).sum(0)
        total = self.count + n
        delta = b_mean - self.mean
        return ObsStats(total, self.mean + delta * n / total, self.m2 + b_m2 + delta**2 * self.count * n / total)

    @property
    def std(self):
        var = jnp.where(self.count > 0, self.m2 / jnp.maximum(self.count, 1.0), 1.0)
        return jnp.maximum(jnp.sqrt(var), OBS_STD_MIN)


@flax.struct.dataclass
class _Runner:
    params: Any  # {"policy": GaussianPolicy params (on normalised obs), "value": critic params}
    opt_state: Any
    env_state: Any
    t: jax.Array  # [N] steps into the current episode
    ep_return: jax.Array  # [N] undiscounted return so far
    obs_stats: ObsStats
    key: jax.Array


class _Batch(NamedTuple):
    x: jax.Array  # [..., S] normalised observations
    u: jax.Array  # [..., A] pre-squash actions
    logp: jax.Array  # [...]
    adv: jax.Array  # [...]
    target: jax.Array  # [...]


def _gae(rewards, values, next_values, terminal, end, gamma, lam):
    """Advantages `[T, N]`: δ_t = r_t + γ V(s'_t)(1 − term_t) − V(s_t); A_t = δ_t + γλ(1 − end_t) A_{t+1}."""
    deltas = rewards + gamma * next_values * (1.0 - terminal) - values

    def back(carry, xs):
        delta, e = xs
        adv = delta + gamma * lam * (1.0 - e) * carry
        return adv, adv

    _, adv = jax.lax.scan(back, jnp.zeros_like(deltas[0]), (deltas, end), reverse=True)
    return adv


class _PPO(Trainer):
    """The pure pieces of one PPO run (static: task, config)."""

    name = "ppo"

    def __init__(self, task, config: PPOConfig):
        super().__init__(task, config)
        self.n_updates, self.steps_per_update = config.num_updates, config.steps_per_update
        self.policy = config.policy(task)
        self.critic = ScalarMLP(config.value_hidden, config.activation)
        self.episode_length = int(config.episode_length or task.max_episode_steps)
        n_sgd = config.num_updates * config.num_epochs * config.num_minibatches
        lr = optax.linear_schedule(config.learning_rate, 0.0, n_sgd) if config.anneal_lr else config.learning_rate
        self.optimizer = optax.chain(optax.clip_by_global_norm(config.max_grad_norm), optax.adam(lr, eps=1e-5))

    def init_policy(self, key) -> dict:
        """GaussianPolicy init with small mean and log-std heads (mean ≈ 0, log σ ≈ init_log_std everywhere)."""
        params = self.policy.init(key)
        params["mean"] = {"kernel": params["mean"]["kernel"] * 0.01, "bias": params["mean"]["bias"]}
        params["log_std"] = {"kernel": params["log_std"]["kernel"] * 0.01,
                             "bias": jnp.full_like(params["log_std"]["bias"], self.config.init_log_std)}
        return params

    def init(self, key) -> _Runner:
        k_pi, k_v, k_env, k_run = jax.random.split(key, 4)
        obs_dim = self.task.obs_dim
        params = {"policy": self.init_policy(k_pi),
                  "value": self.critic.init(k_v, jnp.zeros((obs_dim,), jnp.float32))}
        env_state = jax.vmap(self.task.reset)(jax.random.split(k_env, self.config.num_envs))
        n = self.config.num_envs
        return _Runner(params, self.optimizer.init(params), env_state, jnp.zeros((n,), jnp.int32),
                       jnp.zeros((n,), jnp.float32), ObsStats.create(obs_dim), k_run)

    def _normalize(self, stats: ObsStats, obs):
        if not self.config.normalize_observations:
            return obs
        return (obs - stats.mean) / stats.std

    def export_policy(self, runner: _Runner) -> dict:
        """The current actor as GaussianPolicy params on raw observations."""
        params = runner.params["policy"]
        if not self.config.normalize_observations:
            return params
        return {**params, "hidden_0": fold_input_normalization(params["hidden_0"], runner.obs_stats.mean,
                                                                 runner.obs_stats.std)}

    def _rollout(self, runner: _Runner, key):
        """`unroll_length` vectorised env steps -> (runner', per-step arrays `[T, N, ...]`)."""
        cfg, task = self.config, self.task
        k_reset, k_steps = jax.random.split(key)
        fresh = jax.vmap(task.reset)(jax.random.split(k_reset, cfg.num_envs))
        pp, vp, stats = runner.params["policy"], runner.params["value"], runner.obs_stats

        def act(obs, k):
            x = self._normalize(stats, obs)
            mean, log_std = self.policy.apply(pp, x)
            u = mean + jnp.exp(log_std) * jax.random.normal(k, mean.shape, jnp.float32)
            return jnp.tanh(u), dict(x=x, u=u, logp=gaussian_log_density(u, mean, log_std),
                                     value=self.critic.apply(vp, x))

        def record(step):
            end = step.terminal | step.truncated
            return dict(**step.extras, reward=step.reward.astype(jnp.float32),
                        terminal=step.terminal.astype(jnp.float32), end=end.astype(jnp.float32),
                        next_obs=step.next_obs)

        (env_state, t), traj = unroll(task, act, runner.env_state, runner.t,
                                      jax.random.split(k_steps, cfg.unroll_length),
                                      episode_length=self.episode_length, reset=fresh, record=record)

        def episode_returns(ep_ret, xs):
            reward, end = xs
            ep_ret = ep_ret + reward
            return jnp.where(end, 0.0, ep_ret), jnp.where(end, ep_ret, 0.0)

        ep_ret, traj["finished"] = jax.lax.scan(episode_returns, runner.ep_return, (traj["reward"], traj["end"] > 0))
        return runner.replace(env_state=env_state, t=t, ep_return=ep_ret), traj

    def _loss(self, params, batch: _Batch):
        cfg = self.config
        mean, log_std = self.policy.apply(params["policy"], batch.x)
        ratio = jnp.exp(gaussian_log_density(batch.u, mean, log_std) - batch.logp)
        adv = (batch.adv - batch.adv.mean()) / (batch.adv.std() + 1e-8)
        pg_loss = -jnp.mean(jnp.minimum(ratio * adv, jnp.clip(ratio, 1.0 - cfg.clip_eps, 1.0 + cfg.clip_eps) * adv))
        v_loss = 0.5 * jnp.mean((self.critic.apply(params["value"], batch.x) - batch.target) ** 2)
        entropy = jnp.mean(gaussian_entropy(log_std))
        return pg_loss + cfg.vf_coef * v_loss - cfg.ent_coef * entropy

    def update(self, runner: _Runner, _):
        """One PPO update -> (runner', (sum of finished episode returns, number finished))."""
        cfg = self.config
        key, k_roll, k_sgd = jax.random.split(runner.key, 3)
        runner, traj = self._rollout(runner, k_roll)
        vp = runner.params["value"]
        next_values = self.critic.apply(vp, self._normalize(runner.obs_stats, traj["next_obs"]))
        adv = _gae(traj["reward"] * cfg.reward_scale, traj["value"], next_values, traj["terminal"], traj["end"],
                   cfg.gamma, cfg.gae_lambda)
        batch = _Batch(traj["x"], traj["u"], traj["logp"], adv, adv + traj["value"])
        flat = jax.tree.map(lambda a: a.reshape((cfg.steps_per_update,) + a.shape[2:]), batch)
        grad_fn = jax.grad(self._loss)

        def epoch(carry, k):
            perm = jax.random.permutation(k, cfg.steps_per_update)
            mbs = jax.tree.map(lambda a: a[perm].reshape((cfg.num_minibatches, -1) + a.shape[1:]), flat)

            def sgd(c, mb):
                params, opt_state = c
                updates, opt_state = self.optimizer.update(grad_fn(params, mb), opt_state, params)
                return (optax.apply_updates(params, updates), opt_state), None

            return jax.lax.scan(sgd, carry, mbs)[0], None

        (params, opt_state), _ = jax.lax.scan(epoch, (runner.params, runner.opt_state),
                                              jax.random.split(k_sgd, cfg.num_epochs))
        stats = runner.obs_stats.update(traj["next_obs"].reshape(-1, self.task.obs_dim)) \
            if cfg.normalize_observations else runner.obs_stats
        runner = runner.replace(params=params, opt_state=opt_state, obs_stats=stats, key=key)
        return runner, (traj["finished"].sum(), traj["end"].sum())

    def run_updates(self, runner: _Runner, n: int):
        """`n` updates in one scan -> (runner', exported policy params, return sum, episode count)."""
        runner, (ret_sum, n_done) = jax.lax.scan(self.update, runner, None, length=n)
        return runner, self.export_policy(runner), ret_sum.sum(), n_done.sum()


def train_ppo(task, config: PPOConfig, key, snapshot_every: int | None = None, progress: ProgressArg = True,
              max_seconds: float | None = None, max_updates: int | None = None, *, checkpoint_dir=None,
              checkpoint_every_s: float = 60.0, deadline: float | None = None):
    """Train a tanh-Gaussian actor on `task` with PPO.

    Snapshots, time and update caps, checkpoints, resume and `deadline` (raising `TrainingInterrupted`) as in
    `training.snapshot_training.train_in_chunks`; `max_updates` replays a time-capped run exactly (the
    learning-rate schedule always spans `config.num_updates`).

    Returns `(params, snapshots, log)`: final GaussianPolicy params (raw obs), snapshots stacked `[K, ...]`
    (`snapshots[-1]` = `params`), and a `TrainingLog` of `[K]` arrays. `config.policy(task)` evaluates them.
    """
    return train_in_chunks(_PPO(task, config), key, snapshot_every, progress, max_seconds, max_updates,
                           checkpoint_dir=checkpoint_dir, checkpoint_every_s=checkpoint_every_s, deadline=deadline)

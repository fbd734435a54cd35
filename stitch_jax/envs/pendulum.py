"""Pendulum-v1 in pure JAX: the CPU demo task.

Chosen as the demo task because (1) it is pure JAX with 3-D observations and a 1-D action, so thousands of
rollouts and a small denoiser run in seconds on a 2-core CPU (no MJX compile, no contact solver); (2) its reward
is an exact function of (s, a), so `true_reward` is available; (3) it has a continuous action, like the
reference's gym Pendulum setting (Pendulum-v1, horizon 200, gamma 0.99, never terminates).

Dynamics (gym Pendulum-v1): g = 10, m = 1, l = 1, dt = 0.05, |θ̇| <= 8, |u| <= 2. The policy's action
a in [-1, 1] is scaled to torque u = clip(2a, -2, 2). obs = (cos θ, sin θ, θ̇).
Reward of a step from θ with torque u: -(θ_norm² + 0.1 θ̇² + 0.001 u²), θ_norm = θ wrapped to [-π, π).
Reset: θ ~ U(-π, π), θ̇ ~ U(-1, 1).
"""

import flax.struct
import jax
import jax.numpy as jnp

from stitch_jax.envs.spec import TaskSpec

GRAVITY = 10.0
MASS = 1.0
LENGTH = 1.0
DT = 0.05
MAX_SPEED = 8.0
MAX_TORQUE = 2.0


@flax.struct.dataclass
class PendulumState:
    """Single-env state: angle `theta` (wrapped to [-π, π)), `theta_dot`, `obs [3]`, `reward`, `done` (0.0)."""

    theta: jax.Array
    theta_dot: jax.Array
    obs: jax.Array
    reward: jax.Array
    done: jax.Array


def _wrap(theta):
    return (theta + jnp.pi) % (2.0 * jnp.pi) - jnp.pi


def _obs(theta, theta_dot):
    return jnp.stack([jnp.cos(theta), jnp.sin(theta), theta_dot]).astype(jnp.float32)


def _torque(action):
    return jnp.clip(MAX_TORQUE * action, -MAX_TORQUE, MAX_TORQUE)


def reset(key) -> PendulumState:
    """Initial state: θ ~ U(-π, π), θ̇ ~ U(-1, 1)."""
    k_theta, k_dot = jax.random.split(key)
    theta = jax.random.uniform(k_theta, (), jnp.float32, -jnp.pi, jnp.pi)
    theta_dot = jax.random.uniform(k_dot, (), jnp.float32, -1.0, 1.0)
    zero = jnp.zeros((), jnp.float32)
    return PendulumState(theta, theta_dot, _obs(theta, theta_dot), zero, zero)


def step(state: PendulumState, action) -> PendulumState:
    """One Pendulum-v1 step with action [1] in [-1, 1]; `reward` is that of this transition."""
    u = _torque(jnp.asarray(action, jnp.float32)[0])
    theta, theta_dot = state.theta, state.theta_dot
    reward = -(_wrap(theta) ** 2 + 0.1 * theta_dot**2 + 0.001 * u**2)
    new_dot = theta_dot + (3.0 * GRAVITY / (2.0 * LENGTH) * jnp.sin(theta) + 3.0 / (MASS * LENGTH**2) * u) * DT
    new_dot = jnp.clip(new_dot, -MAX_SPEED, MAX_SPEED)
    new_theta = _wrap(theta + new_dot * DT)
    return PendulumState(new_theta, new_dot, _obs(new_theta, new_dot), reward, jnp.zeros((), jnp.float32))


def is_terminal(obs):
    """Pendulum never terminates: False for every observation `[..., 3]`."""
    return jnp.zeros(jnp.shape(obs)[:-1], bool)


def true_reward(obs, act):
    """Exact reward of the step from `obs [..., 3]` with action `act [..., 1]` -> `[...]`."""
    theta = jnp.arctan2(obs[..., 1], obs[..., 0])
    u = _torque(act[..., 0])
    return -(theta**2 + 0.1 * obs[..., 2] ** 2 + 0.001 * u**2)


def make_pendulum() -> TaskSpec:
    """Pendulum TaskSpec: obs 3, act 1, horizon 200, gamma 0.99, episodes of 200 steps."""
    return TaskSpec(name="pendulum", obs_dim=3, act_dim=1, horizon=200, gamma=0.99, max_episode_steps=200,
                    reset=reset, step=step, is_terminal=is_terminal, true_reward=true_reward)

"""Continuous Acrobot in pure JAX: the reference's second classic-control task (`ContinuousAcrobotEnv`).

Dynamics: gym Acrobot-v1, "book" variant (Sutton & Barto; gym's default, the one the reference inherits), which is
the exact Lagrangian of the double pendulum — energy is conserved without torque (there is no friction).
Links: m1 = m2 = 1, l1 = 1, centres of mass lc1 = lc2 = 0.5, moments of inertia I1 = I2 = 1, g = 9.8.
θ1 = 0 is link 1 pointing down, θ2 is link 2's angle relative to link 1. Only joint 2 is actuated: the policy's
action a in [-1, 1] is the torque τ = clip(a, -1, 1) (gym's torque range is [-1, 1]). One step integrates the ODE
with one RK4 step of dt = 0.2 (τ held constant), then wraps both angles to [-π, π) and clips the velocities to
|θ̇1| <= 4π, |θ̇2| <= 9π. obs = (cos θ1, sin θ1, cos θ2, sin θ2, θ̇1, θ̇2).

Reward and termination as the reference's continuous acrobot: +10 when the tip of the state *after* the step is
above the line one link length over the pivot (−cos θ1 − cos(θ1 + θ2) > 1), −1 otherwise; it never terminates
(episodes of 256 steps, horizon 256, γ = 0.99). The reward is an exact function of (s, a), so `true_reward` is
available. Reset: (θ1, θ2, θ̇1, θ̇2) ~ U(-0.1, 0.1) each, as gym's.
"""

import flax.struct
import jax
import jax.numpy as jnp

from stitch_jax.envs.spec import TaskSpec

GRAVITY = 9.8
LINK_MASS_1 = 1.0
LINK_MASS_2 = 1.0
LINK_LENGTH_1 = 1.0
LINK_COM_1 = 0.5
LINK_COM_2 = 0.5
LINK_MOI_1 = 1.0
LINK_MOI_2 = 1.0
DT = 0.2
MAX_VEL_1 = 4.0 * jnp.pi
MAX_VEL_2 = 9.0 * jnp.pi
MAX_TORQUE = 1.0
SUCCESS_HEIGHT = 1.0
SUCCESS_REWARD = 10.0
STEP_REWARD = -1.0
RESET_RANGE = 0.1


@flax.struct.dataclass
class AcrobotState:
    """Single-env state: `q [4]` = (θ1, θ2, θ̇1, θ̇2) (angles wrapped to [-π, π)), `obs [6]`, `reward`, `done` (0.0)."""

    q: jax.Array
    obs: jax.Array
    reward: jax.Array
    done: jax.Array


def _wrap(theta):
    return (theta + jnp.pi) % (2.0 * jnp.pi) - jnp.pi


def _obs(q):
    """Observation `[..., 6]` of joint states `q [..., 4]`."""
    t1, t2 = q[..., 0], q[..., 1]
    return jnp.stack([jnp.cos(t1), jnp.sin(t1), jnp.cos(t2), jnp.sin(t2), q[..., 2], q[..., 3]], -1)


def _joints(obs):
    """Joint states `q [..., 4]` of observations `[..., 6]` (angles from atan2, in [-π, π])."""
    t1 = jnp.arctan2(obs[..., 1], obs[..., 0])
    t2 = jnp.arctan2(obs[..., 3], obs[..., 2])
    return jnp.stack([t1, t2, obs[..., 4], obs[..., 5]], -1)


def _torque(action):
    return jnp.clip(action, -MAX_TORQUE, MAX_TORQUE)


def mass_matrix(theta2):
    """Entries (d1, d2, d3) of the symmetric inertia matrix [[d1, d2], [d2, d3]] at relative angle θ2."""
    d1 = (LINK_MASS_1 * LINK_COM_1**2
          + LINK_MASS_2 * (LINK_LENGTH_1**2 + LINK_COM_2**2 + 2.0 * LINK_LENGTH_1 * LINK_COM_2 * jnp.cos(theta2))
          + LINK_MOI_1 + LINK_MOI_2)
    d2 = LINK_MASS_2 * (LINK_COM_2**2 + LINK_LENGTH_1 * LINK_COM_2 * jnp.cos(theta2)) + LINK_MOI_2
    d3 = LINK_MASS_2 * LINK_COM_2**2 + LINK_MOI_2
    return d1, d2, d3


def energy(q):
    """Mechanical energy `[...]` of joint states `q [..., 4]`: ½ q̇ᵀ M(θ2) q̇ + potential (zero at the pivot)."""
    t1, t2, w1, w2 = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    d1, d2, d3 = mass_matrix(t2)
    kinetic = 0.5 * (d1 * w1**2 + 2.0 * d2 * w1 * w2 + d3 * w2**2)
    potential = -GRAVITY * ((LINK_MASS_1 * LINK_COM_1 + LINK_MASS_2 * LINK_LENGTH_1) * jnp.cos(t1)
                            + LINK_MASS_2 * LINK_COM_2 * jnp.cos(t1 + t2))
    return kinetic + potential


def tip_height(q):
    """Height `[...]` of link 2's tip above the pivot (link lengths 1): −cos θ1 − cos(θ1 + θ2)."""
    return -jnp.cos(q[..., 0]) - jnp.cos(q[..., 0] + q[..., 1])


def _derivatives(q, torque):
    """d/dt (θ1, θ2, θ̇1, θ̇2) of the book equations for `q [4]` and a scalar joint-2 torque."""
    t1, t2, w1, w2 = q[0], q[1], q[2], q[3]
    m2, l1, lc2 = LINK_MASS_2, LINK_LENGTH_1, LINK_COM_2
    d1, d2, d3 = mass_matrix(t2)
    phi2 = m2 * lc2 * GRAVITY * jnp.sin(t1 + t2)
    phi1 = (-m2 * l1 * lc2 * w2**2 * jnp.sin(t2) - 2.0 * m2 * l1 * lc2 * w2 * w1 * jnp.sin(t2)
            + (LINK_MASS_1 * LINK_COM_1 + m2 * l1) * GRAVITY * jnp.sin(t1) + phi2)
    acc2 = (torque + d2 / d1 * phi1 - m2 * l1 * lc2 * w1**2 * jnp.sin(t2) - phi2) / (d3 - d2**2 / d1)
    acc1 = -(d2 * acc2 + phi1) / d1
    return jnp.stack([w1, w2, acc1, acc2])


def _integrate(q, torque):
    """One RK4 step of length DT from `q [4]` with constant torque, then wrap angles and clip velocities."""
    k1 = _derivatives(q, torque)
    k2 = _derivatives(q + 0.5 * DT * k1, torque)
    k3 = _derivatives(q + 0.5 * DT * k2, torque)
    k4 = _derivatives(q + DT * k3, torque)
    q = q + DT / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return jnp.stack([_wrap(q[0]), _wrap(q[1]), jnp.clip(q[2], -MAX_VEL_1, MAX_VEL_1),
                      jnp.clip(q[3], -MAX_VEL_2, MAX_VEL_2)])


def _reward(next_q):
    return jnp.where(tip_height(next_q) > SUCCESS_HEIGHT, SUCCESS_REWARD, STEP_REWARD).astype(jnp.float32)


def reset(key) -> AcrobotState:
    """Initial state: θ1, θ2, θ̇1, θ̇2 ~ U(-0.1, 0.1) each (both links hanging down, nearly at rest)."""
    q = jax.random.uniform(key, (4,), jnp.float32, -RESET_RANGE, RESET_RANGE)
    zero = jnp.zeros((), jnp.float32)
    return AcrobotState(q, _obs(q), zero, zero)


def step(state: AcrobotState, action) -> AcrobotState:
    """One step with action [1] in [-1, 1] (torque on joint 2); `reward` is that of this transition."""
    q = _integrate(state.q, _torque(jnp.asarray(action, jnp.float32)[0]))
    return AcrobotState(q, _obs(q), _reward(q), jnp.zeros((), jnp.float32))


def is_terminal(obs):
    """The continuous acrobot never terminates: False for every observation `[..., 6]`."""
    return jnp.zeros(jnp.shape(obs)[:-1], bool)


def true_reward(obs, act):
    """Exact reward `[...]` of the step from `obs [..., 6]` with action `act [..., 1]`: the step's RK4 update is
    recomputed from the joint states read off the observation."""
    obs, act = jnp.asarray(obs, jnp.float32), jnp.asarray(act, jnp.float32)
    if obs.shape[-1] != 6 or act.shape[-1] != 1 or obs.shape[:-1] != act.shape[:-1]:
        raise ValueError(f"true_reward needs obs [..., 6] and act [..., 1] with equal batch shapes, got "
                         f"{obs.shape} and {act.shape}")
    batch = obs.shape[:-1]
    q = _joints(obs).reshape(-1, 4)
    torque = _torque(act.reshape(-1))
    return _reward(jax.vmap(_integrate)(q, torque)).reshape(batch)


def make_acrobot() -> TaskSpec:
    """Acrobot TaskSpec: obs 6, act 1, horizon 256, gamma 0.99, episodes of 256 steps."""
    return TaskSpec(name="acrobot", obs_dim=6, act_dim=1, horizon=256, gamma=0.99, max_episode_steps=256,
                    reset=reset, step=step, is_terminal=is_terminal, true_reward=true_reward)

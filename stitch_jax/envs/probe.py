"""Probe task for estimator tests: a 2-D linear-Gaussian MDP whose V^π is exact for linear-Gaussian policies.

Dynamics, reward and start (all float32 in the env, float64 in `probe_value`):

    s_{t+1} = A s_t + B a_t + w_t,   w_t ~ N(0, NOISE_STD² I)
    r(s, a) = 1 − (sᵀ Q s + R a²)    (exact from (s, a): `true_reward`)
    s_0 ~ N(INIT_MEAN, INIT_STD² I)

with A = [[0.9, 0.2], [−0.1, 0.8]] (spectral radius < 1), B = [0, 0.5]ᵀ, Q = diag(1, 0.5), R = 0.2,
NOISE_STD = 0.1, INIT_MEAN = (0.5, −0.5), INIT_STD = 0.3. It never terminates (`done` is always 0) and its
episodes are `HORIZON` = 20 steps long, discount `GAMMA` = 0.95. Actions are unbounded reals (the probe is the one
task whose actions do not live in [-1, 1]; use `PROBE_POLICY`, an untanh'd linear `GaussianPolicy`).

A linear-Gaussian policy a = K s + k + σ ε (ε ~ N(0, 1), K = params["mean"]["kernel"]ᵀ, k its bias, log σ =
params["log_std"]["bias"], state-independent: params["log_std"]["kernel"] must be 0) keeps s_t Gaussian, so the
mean m_t and covariance C_t propagate exactly,

    m_{t+1} = (A + BK) m_t + B k,   C_{t+1} = (A + BK) C_t (A + BK)ᵀ + σ² B Bᵀ + NOISE_STD² I,
    E[r_t] = 1 − tr(Q C_t) − m_tᵀ Q m_t − R ((K m_t + k)² + K C_t Kᵀ + σ²),

and V^π = Σ_{t<H} γ^t E[r_t] (`probe_value`), the same quantity as `rollout_returns` on this task.

Public API: `make_probe()` (the `TaskSpec`, name "probe"), `PROBE_POLICY`, `linear_gaussian_params(gain, offset,
log_std)`, `probe_value(params, horizon=None, gamma=None)`, `probe_dataset(n_transitions, key, behavior_params=None)`.
"""

from __future__ import annotations

import functools

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from stitch_jax.envs.spec import TaskSpec
from stitch_jax.policies.gaussian import GaussianPolicy

OBS_DIM = 2
ACT_DIM = 1
HORIZON = 20
GAMMA = 0.95
A_MATRIX = np.array([[0.9, 0.2], [-0.1, 0.8]])
B_MATRIX = np.array([[0.0], [0.5]])
Q_MATRIX = np.diag([1.0, 0.5])
R_COST = 0.2
REWARD_OFFSET = 1.0
NOISE_STD = 0.1
INIT_MEAN = np.array([0.5, -0.5])
INIT_STD = 0.3

PROBE_POLICY = GaussianPolicy(OBS_DIM, ACT_DIM, hidden=(), squash=None)
"""The probe's policy class: a = s @ kernel + bias + exp(log_std) ε, no tanh squash."""

BEHAVIOR_GAIN = (-0.3, -0.4)
BEHAVIOR_OFFSET = 0.0
BEHAVIOR_LOG_STD = float(np.log(0.6))
"""Default behavior policy of `probe_dataset`: a wide linear-Gaussian (σ = 0.6) for good coverage."""


@flax.struct.dataclass
class ProbeState:
    """Single-env state: `obs [2]`, `reward` of the transition into it, `done` (always 0.0), noise `key` (uint32[2])."""

    obs: jax.Array
    reward: jax.Array
    done: jax.Array
    key: jax.Array


def reset(key) -> ProbeState:
    """s_0 ~ N(INIT_MEAN, INIT_STD² I); the rest of `key` drives the transition noise."""
    k_init, k_noise = jax.random.split(key)
    obs = jnp.asarray(INIT_MEAN, jnp.float32) + INIT_STD * jax.random.normal(k_init, (OBS_DIM,), jnp.float32)
    zero = jnp.zeros((), jnp.float32)
    return ProbeState(obs, zero, zero, k_noise)


def true_reward(obs, act):
    """r(s, a) = 1 − (sᵀ Q s + R a²) for `obs [..., 2]`, `act [..., 1]` -> `[...]`."""
    obs, act = jnp.asarray(obs, jnp.float32), jnp.asarray(act, jnp.float32)
    q = jnp.asarray(np.diag(Q_MATRIX), jnp.float32)
    return REWARD_OFFSET - (jnp.sum(q * obs**2, axis=-1) + R_COST * act[..., 0] ** 2)


def step(state: ProbeState, action) -> ProbeState:
    """s' = A s + B a + w with action `[1]`; `reward` is r(s, a) of this transition."""
    action = jnp.asarray(action, jnp.float32)
    k_noise, k_next = jax.random.split(state.key)
    noise = NOISE_STD * jax.random.normal(k_noise, (OBS_DIM,), jnp.float32)
    nxt = jnp.asarray(A_MATRIX, jnp.float32) @ state.obs + jnp.asarray(B_MATRIX, jnp.float32) @ action + noise
    return ProbeState(nxt, true_reward(state.obs, action), jnp.zeros((), jnp.float32), k_next)


def is_terminal(obs):
    """The probe never terminates: False for every `obs [..., 2]`."""
    return jnp.zeros(jnp.shape(obs)[:-1], bool)


@functools.lru_cache(maxsize=None)
def make_probe() -> TaskSpec:
    """The probe `TaskSpec` (one cached instance): obs 2, act 1, horizon 20, gamma 0.95, 20-step episodes."""
    return TaskSpec(name="probe", obs_dim=OBS_DIM, act_dim=ACT_DIM, horizon=HORIZON, gamma=GAMMA,
                    max_episode_steps=HORIZON, reset=reset, step=step, is_terminal=is_terminal,
                    true_reward=true_reward)


def linear_gaussian_params(gain, offset, log_std) -> dict:
    """`PROBE_POLICY` params for a = gain · s + offset + exp(log_std) ε.

    gain `[..., 2]`, offset `[...]`, log_std `[...]` (broadcast together; leading axes stack policies `[P, ...]`).
    """
    gain = np.asarray(gain, np.float32)
    if gain.ndim < 1 or gain.shape[-1] != OBS_DIM:
        raise ValueError(f"gain must have shape [..., {OBS_DIM}], got {gain.shape}")
    lead = np.broadcast_shapes(gain.shape[:-1], np.shape(offset), np.shape(log_std))
    gain = np.broadcast_to(gain, lead + (OBS_DIM,))
    return {"mean": {"kernel": jnp.asarray(gain[..., :, None]),
                     "bias": jnp.asarray(np.broadcast_to(np.asarray(offset, np.float32), lead)[..., None])},
            "log_std": {"kernel": jnp.zeros(lead + (OBS_DIM, ACT_DIM), jnp.float32),
                        "bias": jnp.asarray(np.broadcast_to(np.asarray(log_std, np.float32), lead)[..., None])}}


def probe_value(params, horizon: int | None = None, gamma: float | None = None) -> np.ndarray:
    """Exact V^π (float64) of `PROBE_POLICY` params, one policy `[]` or stacked `[P]`, by moment propagation.

    Requires a state-independent std (every `params["log_std"]["kernel"]` entry 0, else ValueError) and log σ
    inside the policy's clip range [log_std_min, log_std_max] (the clip is applied, as in the policy).
    """
    horizon = HORIZON if horizon is None else int(horizon)
    gamma = GAMMA if gamma is None else float(gamma)
    lead = PROBE_POLICY.validate_params(params, leading=(None,) * (np.ndim(params["mean"]["bias"]) - 1))
    if np.any(np.asarray(params["log_std"]["kernel"]) != 0):
        raise ValueError("probe_value needs a state-independent std: params['log_std']['kernel'] must be all 0")
    gain = np.asarray(params["mean"]["kernel"], np.float64)[..., :, 0].reshape(-1, OBS_DIM)      # [P, S]
    offset = np.asarray(params["mean"]["bias"], np.float64).reshape(-1)                          # [P]
    log_std = np.clip(np.asarray(params["log_std"]["bias"], np.float64).reshape(-1),
                      PROBE_POLICY.log_std_min, PROBE_POLICY.log_std_max)
    var = np.exp(2.0 * log_std)
    closed = A_MATRIX[None] + B_MATRIX[None] @ gain[:, None, :]                                  # [P, S, S]
    bb = B_MATRIX @ B_MATRIX.T
    mean = np.broadcast_to(INIT_MEAN, gain.shape).copy()
    cov = np.broadcast_to(INIT_STD**2 * np.eye(OBS_DIM), closed.shape).copy()
    value = np.zeros(gain.shape[0])
    for t in range(horizon):
        act_mean = np.einsum("ps,ps->p", gain, mean) + offset
        act_second = act_mean**2 + np.einsum("ps,pst,pt->p", gain, cov, gain) + var
        state_cost = np.einsum("st,pts->p", Q_MATRIX, cov) + np.einsum("ps,st,pt->p", mean, Q_MATRIX, mean)
        value += gamma**t * (REWARD_OFFSET - state_cost - R_COST * act_second)
        mean = np.einsum("pst,pt->ps", closed, mean) + B_MATRIX[:, 0][None] * offset[:, None]
        cov = (closed @ cov @ np.swapaxes(closed, 1, 2) + var[:, None, None] * bb[None]
               + NOISE_STD**2 * np.eye(OBS_DIM)[None])
    return value.reshape(lead)


def probe_dataset(n_transitions: int, key, behavior_params=None):
    """(Transitions, behavior_params): `n_transitions` rows of 20-step probe episodes logged with `make_dataset`.

    `behavior_params` defaults to `linear_gaussian_params(BEHAVIOR_GAIN, BEHAVIOR_OFFSET, BEHAVIOR_LOG_STD)`.
    """
    from stitch_jax.envs.collect import make_dataset

    if behavior_params is None:
        behavior_params = linear_gaussian_params(BEHAVIOR_GAIN, BEHAVIOR_OFFSET, BEHAVIOR_LOG_STD)
    return make_dataset(make_probe(), PROBE_POLICY, behavior_params, n_transitions, key), behavior_params

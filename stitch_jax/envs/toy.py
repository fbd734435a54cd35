"""The 2-D point toy of spec §8: heading-angle policies, the stitching and overlap datasets, expected paths.

State (x, y), action a = a heading angle in radians (raw units, not [-1, 1]). A step draws β ~ N(0, noise_std²)
and moves s' = s + K·(cos(a+β), sin(a+β)) with K = 0.05. The stored action is the noisy angle a + β, so the
dynamics are deterministic given the stored action (`step`). There are no rewards (stored as 0).

Datasets (Transitions, episodes of `length` rows ending in a timeout):
- stitching: rollouts of N(π/4, 0.2²) from (0, 0) (up-right) plus N(−π/4, 0.2²) from (0, 4.5) (down-right), an
  "X" crossing near (2.25, 2.25). Target: `SwitchingPolicy` (π/4 while x < 2, then −π/4), a "^" path.
- overlap: rollouts of N(π/100, 0.2²) from (0, 0). Target: N(−π/100, 0.2²), heavily overlapping the behavior.

Policies follow the policy protocol (`obs_dim`, `act_dim`, `log_prob`, `mean_action`, `sample`) with their
parameters as dict pytrees. `log_prob` is the exact density of the policy's angle a (before the environment's
noise β). Unlike the reference's `SumPolicy`, `SwitchingPolicy` chooses its branch per row.
"""

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from stitch_jax.checks import positive_int
from stitch_jax.data.transitions import Transitions

K = 0.05
"""Step length."""
NOISE_STD = 0.2
"""Std of the environment's heading noise β."""
EPISODE_LENGTH = 128
OBS_DIM = 2
ACT_DIM = 1
STITCH_STARTS = ((0.0, 0.0), (0.0, 4.5))
"""Start states of the stitching dataset's up-right and down-right rollouts."""
STITCH_THRESHOLD = 2.0
"""x at which the stitching target switches from up-right to down-right."""
OVERLAP_BEHAVIOR_MU = math.pi / 100
OVERLAP_TARGET_MU = -math.pi / 100
POLICY_STD = 0.2

_LOG_2PI = math.log(2.0 * math.pi)


def _check_rows(obs, act=None):
    obs = jnp.asarray(obs, jnp.float32)
    if obs.ndim < 1 or obs.shape[-1] != OBS_DIM:
        raise ValueError(f"toy obs must have shape [..., {OBS_DIM}] (x, y), got {obs.shape}")
    if act is None:
        return obs
    act = jnp.asarray(act, jnp.float32)
    if act.ndim < 1 or act.shape[-1] != ACT_DIM:
        raise ValueError(f"toy act must have shape [..., {ACT_DIM}] (an angle), got {act.shape}")
    return obs, act


def step(obs, angle):
    """Deterministic move given the stored (noisy) angle: obs [..., 2], angle [..., 1] -> [..., 2]."""
    obs, angle = _check_rows(obs, angle)
    return obs + K * jnp.concatenate([jnp.cos(angle), jnp.sin(angle)], axis=-1)


@dataclasses.dataclass(frozen=True)
class AnglePolicy:
    """State-independent heading a ~ N(mu, sigma²); params `{"mu": [], "sigma": []}` (see `make_params`)."""

    obs_dim: int = OBS_DIM
    act_dim: int = ACT_DIM
    has_density = True

    @staticmethod
    def make_params(mu: float, sigma: float = POLICY_STD) -> dict:
        if not (math.isfinite(mu) and math.isfinite(sigma)) or sigma <= 0:
            raise ValueError(f"AnglePolicy needs a finite mu and sigma > 0, got mu={mu!r}, sigma={sigma!r}")
        return {"mu": jnp.float32(mu), "sigma": jnp.float32(sigma)}

    def log_prob(self, params: dict, obs, act):
        """Exact Gaussian log-density of the angle: obs [..., 2], act [..., 1] -> [...] (leading dims broadcast)."""
        obs, act = _check_rows(obs, act)
        z = (act[..., 0] - params["mu"]) / params["sigma"]
        lp = -0.5 * z ** 2 - jnp.log(params["sigma"]) - 0.5 * _LOG_2PI
        return jnp.broadcast_to(lp, jnp.broadcast_shapes(obs.shape[:-1], act.shape[:-1]))

    def mean_action(self, params: dict, obs):
        """[..., 1]: mu in every row."""
        obs = _check_rows(obs)
        return jnp.broadcast_to(params["mu"], obs.shape[:-1] + (ACT_DIM,)).astype(jnp.float32)

    def sample(self, params: dict, obs, key):
        """[..., 1]: one angle per row."""
        mean = self.mean_action(params, obs)
        return mean + params["sigma"] * jax.random.normal(key, mean.shape, jnp.float32)


@dataclasses.dataclass(frozen=True)
class SwitchingPolicy:
    """`first` where x < threshold, else `second`, decided per row.

    params `{"first": ..., "second": ..., "threshold": []}`.
    """

    first: AnglePolicy = AnglePolicy()
    second: AnglePolicy = AnglePolicy()
    obs_dim: int = OBS_DIM
    act_dim: int = ACT_DIM
    has_density = True

    @staticmethod
    def make_params(first: dict, second: dict, threshold: float) -> dict:
        return {"first": first, "second": second, "threshold": jnp.float32(threshold)}

    def _use_first(self, params, obs):
        return _check_rows(obs)[..., 0] < params["threshold"]

    def log_prob(self, params: dict, obs, act):
        """obs [..., 2], act [..., 1] -> [...]: each row's log-density under its own branch."""
        lp1 = self.first.log_prob(params["first"], obs, act)
        lp2 = self.second.log_prob(params["second"], obs, act)
        return jnp.where(jnp.broadcast_to(self._use_first(params, obs), lp1.shape), lp1, lp2)

    def mean_action(self, params: dict, obs):
        """[..., 1]."""
        m1 = self.first.mean_action(params["first"], obs)
        m2 = self.second.mean_action(params["second"], obs)
        return jnp.where(self._use_first(params, obs)[..., None], m1, m2)

    def sample(self, params: dict, obs, key):
        """[..., 1]."""
        k1, k2 = jax.random.split(key)
        a1 = self.first.sample(params["first"], obs, k1)
        a2 = self.second.sample(params["second"], obs, k2)
        return jnp.where(self._use_first(params, obs)[..., None], a1, a2)


for _cls in (AnglePolicy, SwitchingPolicy):
    jax.tree_util.register_pytree_node(_cls, lambda p: ((), p), lambda p, _: p)


def logged_action_params(params: dict, noise_std: float = NOISE_STD) -> dict:
    """Params of the same policy whose density is that of the *logged* angle a + β, β ~ N(0, noise_std²):
    every branch's sigma becomes sqrt(sigma² + noise_std²). Works for AnglePolicy and SwitchingPolicy params.

    The dataset (and so the diffusion model) holds logged angles, so these are the densities whose scores
    describe the behavior data and the target's rollouts in this environment.
    """
    if "mu" in params:
        return {"mu": params["mu"], "sigma": jnp.sqrt(params["sigma"] ** 2 + jnp.float32(noise_std) ** 2)}
    return {**params, "first": logged_action_params(params["first"], noise_std),
            "second": logged_action_params(params["second"], noise_std)}


def stitching_behaviors():
    """[(policy, params, start)] of the two stitching-dataset behaviors: N(π/4, 0.2²) and N(−π/4, 0.2²)."""
    policy = AnglePolicy()
    return [(policy, AnglePolicy.make_params(math.pi / 4), STITCH_STARTS[0]),
            (policy, AnglePolicy.make_params(-math.pi / 4), STITCH_STARTS[1])]


def stitching_target():
    """(SwitchingPolicy, params): up-right (π/4) while x < 2, then down-right (−π/4), both with std 0.2."""
    params = SwitchingPolicy.make_params(AnglePolicy.make_params(math.pi / 4), AnglePolicy.make_params(-math.pi / 4),
                                         STITCH_THRESHOLD)
    return SwitchingPolicy(), params


def overlap_behavior():
    """(AnglePolicy, params) of the overlap dataset: N(π/100, 0.2²)."""
    return AnglePolicy(), AnglePolicy.make_params(OVERLAP_BEHAVIOR_MU)


def overlap_target():
    """(AnglePolicy, params) of the overlap target: N(−π/100, 0.2²)."""
    return AnglePolicy(), AnglePolicy.make_params(OVERLAP_TARGET_MU)


@functools.partial(jax.jit, static_argnames=("policy", "length"))
def _rollout_arrays(policy, params, starts, key, length, noise_std):
    def body(obs, k):
        k_act, k_noise = jax.random.split(k)
        angle = policy.sample(params, obs, k_act)
        angle = angle + noise_std * jax.random.normal(k_noise, angle.shape, jnp.float32)
        nxt = step(obs, angle)
        return nxt, (obs, angle, nxt)

    _, (obs, act, nxt) = jax.lax.scan(body, starts, jax.random.split(key, length))
    return tuple(jnp.swapaxes(x, 0, 1) for x in (obs, act, nxt))


def rollout(policy, params, starts, key, length: int = EPISODE_LENGTH, noise_std: float = NOISE_STD) -> Transitions:
    """Roll out `policy` from `starts [N, 2]` for `length` steps -> Transitions of N episodes (N·length rows,
    episode-major, rewards 0, the last row of each episode a timeout). Stored actions include the noise β."""
    starts = jnp.asarray(starts, jnp.float32)
    if starts.ndim != 2 or starts.shape[-1] != OBS_DIM:
        raise ValueError(f"rollout starts must have shape [N, {OBS_DIM}], got {starts.shape}")
    length = positive_int(length, "rollout length")
    if not math.isfinite(noise_std) or noise_std < 0:
        raise ValueError(f"noise_std must be finite and >= 0, got {noise_std!r}")
    obs, act, nxt = (np.asarray(x) for x in _rollout_arrays(policy, params, starts, key, int(length),
                                                              jnp.float32(noise_std)))
    n = starts.shape[0]
    timeouts = np.zeros((n, length), bool)
    timeouts[:, -1] = True
    flat = n * length
    return Transitions(obs.reshape(flat, OBS_DIM), act.reshape(flat, ACT_DIM), np.zeros(flat, np.float32),
                       nxt.reshape(flat, OBS_DIM), np.zeros(flat, bool), timeouts.reshape(flat))


def _check_count(n_rollouts):
    return positive_int(n_rollouts, "n_rollouts")


def stitching_dataset(key, n_rollouts: int = 10_000, length: int = EPISODE_LENGTH,
                      noise_std: float = NOISE_STD) -> Transitions:
    """`n_rollouts` up-right episodes from (0, 0) followed by `n_rollouts` down-right episodes from (0, 4.5)."""
    n = _check_count(n_rollouts)
    parts = [rollout(policy, params, jnp.tile(jnp.asarray(start, jnp.float32), (n, 1)), k, length, noise_std)
             for (policy, params, start), k in zip(stitching_behaviors(), jax.random.split(key))]
    return Transitions.concatenate(parts)


def overlap_dataset(key, n_rollouts: int = 10_000, length: int = EPISODE_LENGTH,
                    noise_std: float = NOISE_STD) -> Transitions:
    """`n_rollouts` episodes of N(π/100, 0.2²) from (0, 0)."""
    n = _check_count(n_rollouts)
    policy, params = overlap_behavior()
    return rollout(policy, params, jnp.zeros((n, OBS_DIM), jnp.float32), key, length, noise_std)


def expected_path(policy, params, start, length: int = EPISODE_LENGTH):
    """Noise-free path following `mean_action` from `start [..., 2]`: `[..., length + 1, 2]` states."""
    start = _check_rows(start)

    def body(obs, _):
        nxt = step(obs, policy.mean_action(params, obs))
        return nxt, nxt

    _, path = jax.lax.scan(body, start, None, length=int(length))
    return jnp.concatenate([start[..., None, :], jnp.moveaxis(path, 0, -2)], axis=-2)


def heading(states):
    """Net heading angle (radians) of each path: states [..., L, 2] -> [...], atan2 of last minus first state."""
    states = jnp.asarray(states, jnp.float32)
    if states.ndim < 2 or states.shape[-1] != OBS_DIM or states.shape[-2] < 2:
        raise ValueError(f"heading needs paths [..., L >= 2, {OBS_DIM}], got {states.shape}")
    delta = states[..., -1, :] - states[..., 0, :]
    return jnp.arctan2(delta[..., 1], delta[..., 0])

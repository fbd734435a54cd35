"""Behavior cloning: maximum-likelihood Gaussian / tanh-Gaussian fit of an unknown logging policy.

Also holds the small pieces shared with `diffusion_policy.py`: reading (obs, act) from data and an optax
minibatch trainer that runs as jitted `lax.scan` segments.
"""

from __future__ import annotations

import math
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
import optax

from stitch_jax.checks import positive_int
from stitch_jax.policies.base import fold_input_normalization
from stitch_jax.policies.gaussian import GaussianPolicy
from stitch_jax.progress import Progress, ProgressArg

_SEGMENT = 500  # training steps per jitted scan call (one progress-bar tick)


def obs_actions(data) -> tuple[np.ndarray, np.ndarray]:
    """(obs [N,S], act [N,A]) float32 from a `Transitions` (anything with .observations/.actions) or a pair."""
    if hasattr(data, "observations") and hasattr(data, "actions"):
        obs, act = data.observations, data.actions
    elif isinstance(data, (tuple, list)) and len(data) == 2:
        obs, act = data
    else:
        raise TypeError(f"expected Transitions or an (obs, act) pair, got {type(data).__name__}")
    obs, act = np.asarray(obs, np.float32), np.asarray(act, np.float32)
    if obs.ndim != 2 or act.ndim != 2:
        raise ValueError(f"obs and act must be 2-D [N,S] and [N,A], got {obs.shape} and {act.shape}")
    if obs.shape[0] != act.shape[0] or obs.shape[0] == 0:
        raise ValueError(f"obs and act need the same number N >= 1 of rows, got {obs.shape[0]} and {act.shape[0]}")
    for name, x in (("obs", obs), ("act", act)):
        bad = ~np.isfinite(x).all(axis=1)
        if bad.any():
            raise ValueError(f"{name} has non-finite values, first at row {int(np.argmax(bad))}")
    return obs, act


def fit_minibatch(
    loss_fn: Callable,
    params,
    arrays: tuple,
    key: jax.Array,
    *,
    steps: int,
    batch_size: int,
    learning_rate: float,
    progress: ProgressArg = True,
    desc: str = "train",
):
    """Minimise `loss_fn(params, batch, key)` with Adam (learning rate cosine-decayed to 0 over `steps`) on
    uniformly drawn minibatches of `arrays` ([N, ...] each).

    Runs `steps` updates as jitted `lax.scan` segments of `_SEGMENT` steps (steps beyond `steps` in the last
    segment are masked out, so every segment has one compiled shape). `progress`: True (tqdm bar), False or a
    callback (`stitch_jax.progress`), told after each segment. Returns (params, losses [steps]).
    """
    steps, batch_size = positive_int(steps, "steps"), positive_int(batch_size, "batch_size")
    n = arrays[0].shape[0]
    optimizer = optax.adam(optax.cosine_decay_schedule(learning_rate, steps))
    segment = min(steps, _SEGMENT)
    n_segments = math.ceil(steps / segment)

    @jax.jit
    def run_segment(params, opt_state, arrays, keys, first_step):
        def step(carry, inputs):
            params, opt_state = carry
            k, index = inputs
            k_batch, k_loss = jax.random.split(k)
            rows = jax.random.randint(k_batch, (batch_size,), 0, n)
            batch = tuple(x[rows] for x in arrays)
            loss, grads = jax.value_and_grad(loss_fn)(params, batch, k_loss)
            updates, new_opt_state = optimizer.update(grads, opt_state, params)
            new_params = optax.apply_updates(params, updates)
            active = index < steps
            keep = lambda new, old: jnp.where(active, new, old)  # noqa: E731
            carry = (jax.tree.map(keep, new_params, params), jax.tree.map(keep, new_opt_state, opt_state))
            return carry, loss

        indices = first_step + jnp.arange(segment)
        (params, opt_state), losses = jax.lax.scan(step, (params, opt_state), (keys, indices))
        return params, opt_state, losses

    arrays = tuple(jnp.asarray(x) for x in arrays)
    opt_state = optimizer.init(params)
    keys = jax.random.split(key, n_segments * segment)
    keys = keys.reshape((n_segments, segment) + keys.shape[1:])
    losses = []
    with Progress(progress, total=n_segments, desc=desc) as bar:
        for i in range(n_segments):
            params, opt_state, seg_losses = run_segment(params, opt_state, arrays, keys[i], i * segment)
            losses.append(seg_losses)
            bar.update(1)
    losses = jnp.concatenate(losses)[:steps]
    if not bool(jnp.isfinite(losses).all()):
        first = int(jnp.argmax(~jnp.isfinite(losses)))
        raise ValueError(f"{desc}: loss became non-finite at step {first}; lower learning_rate or check the data")
    return params, losses


def fit_behavior_cloning(
    transitions,
    key: jax.Array,
    hidden: tuple[int, ...] = (256, 256),
    steps: int = 10_000,
    *,
    batch_size: int = 256,
    learning_rate: float = 1e-3,
    squash: str | None = "auto",
    activation: str = "relu",
    progress: bool = True,
) -> tuple[GaussianPolicy, dict]:
    """Maximum-likelihood GaussianPolicy fit to (obs [N,S], act [N,A]) from `Transitions` or an (obs, act) pair.

    squash="auto" uses tanh when every action lies in [-1, 1], else an unsquashed Gaussian. Observations (and,
    without squash, actions) are standardised for training and the standardisation is folded into the first
    layer (and the output heads), so the returned params act on raw observations and actions.
    """
    obs, act = obs_actions(transitions)
    if squash == "auto":
        squash = "tanh" if bool(np.all(np.abs(act) <= 1.0)) else None
    policy = GaussianPolicy(obs.shape[1], act.shape[1], hidden=hidden, squash=squash, activation=activation)
    mean = obs.mean(axis=0)
    std = np.maximum(obs.std(axis=0), 1e-6)
    if squash is None:
        act_mean, act_std = act.mean(axis=0), np.maximum(act.std(axis=0), 1e-6)
    else:
        act_mean, act_std = np.zeros(act.shape[1], np.float32), np.ones(act.shape[1], np.float32)

    def loss_fn(params, batch, _key):
        o, a = batch
        return -jnp.mean(policy.log_prob(params, o, a))

    k_init, k_fit = jax.random.split(key)
    data = ((obs - mean) / std, (act - act_mean) / act_std)
    params, _ = fit_minibatch(loss_fn, policy.init(k_init), data, k_fit, steps=steps, batch_size=batch_size,
                              learning_rate=learning_rate, progress=progress, desc="behavior cloning")
    first = ("hidden_0",) if policy.hidden else ("mean", "log_std")
    params = {**params, **{name: fold_input_normalization(params[name], mean, std) for name in first}}
    head = params["mean"]
    params["mean"] = {"kernel": head["kernel"] * act_std, "bias": head["bias"] * act_std + act_mean}
    params["log_std"] = {**params["log_std"], "bias": params["log_std"]["bias"] + np.log(act_std)}
    return policy, params

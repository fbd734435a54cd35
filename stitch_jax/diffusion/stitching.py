"""Long rollouts by stitching guided windows, with termination, and their discounted returns (spec §4).

A rollout of T_gen rows is built from ceil(T_gen / (T−1)) chunks (one `lax.scan` over chunks, fixed batch).
Each chunk is a window of T rows sampled by `sample_chunk`, conditioned on one state; its first T−1 rows are
stored and its row T−1 state conditions the next chunk (its action is discarded and regenerated there). The last
chunk is sampled at full length and only partly used.

Alive mask. `alive[i, t]` is True iff the states s_0 .. s_t of rollout i are all healthy under the task's
termination predicate (applied to raw states). Every stored row is checked exactly once: row 0 of a chunk is the
previous chunk's row T−1, which is not stored there. The first unhealthy row ends the rollout; its state is
stored but `alive` is False from there on. Rows after the end are still sampled (fixed shapes) and carry no
meaning: a dead rollout's later chunks restart from its initial state so that its values stay finite.

Returns. `discounted_returns` counts Σ_{t<T_gen} γᵗ r̂(s_t, a_t) over rows with alive[t], i.e. including the
transition (s_t, a_t) into the unhealthy state s_{t+1}, which the real environment pays. `reference=True`
reproduces the official code, which sums only t ≤ end−2 (end = number of alive rows): it drops the transition into
termination, and for a full-length rollout its last step (767 terms at T_gen = 768).
"""

import math
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp

from stitch_jax.checks import positive_int
from stitch_jax.diffusion.dynamics_guidance import Dynamics
from stitch_jax.diffusion.guidance import GuidanceConfig, Score
from stitch_jax.diffusion.sampler import SamplerConfig, SamplerStep, sample_chunk


class Rollouts(NamedTuple):
    """Stitched rollouts in raw units: states [N, T_gen, S], actions [N, T_gen, A], alive [N, T_gen] bool."""

    states: jnp.ndarray
    actions: jnp.ndarray
    alive: jnp.ndarray


def num_chunks(T_gen: int, horizon: int) -> int:
    """Number of windows of `horizon` rows needed for T_gen rows: ceil(T_gen / (horizon − 1))."""
    return math.ceil(T_gen / (horizon - 1))


def stitch(diffusion, init_states, key, T_gen: int, target_score: Score | None, behavior_score: Score | None,
           guidance: GuidanceConfig, is_terminal: Callable | None = None, *, sampler: SamplerConfig | None = None,
           x0_bounds=None, unroll: int = 1, record: Callable[[SamplerStep], Any] | None = None,
           dynamics: Dynamics | None = None):
    """Stitch `N = init_states.shape[0]` rollouts of T_gen rows from raw initial states `[N, S]` -> Rollouts.

    `is_terminal(obs [..., S]) -> bool [...]` on raw states, or None (never terminates). Scores, `guidance`,
    `sampler` (default DDPM), `x0_bounds` (the x̂₀ clip box `[2, S+A]`, raw units, with `sampler.clip_denoised`
    only) and `dynamics` (with `guidance.dynamics_scale > 0` only) as in `sample_chunk`; `unroll` is passed to the
    denoising scan. Jittable and vmappable (T_gen static).

    `record` as in `sample_chunk`: returns `(rollouts, records)` with every chunk's records stacked `[C, K, ...]`
    (C = `num_chunks`), the chunks of ended rollouts (restarted from their initial state) included: mask them with
    `rollouts.alive` (chunk c ≥ 1 continues a live rollout iff `alive[:, c·(T−1) − 1]`). None (default): the
    rollouts alone, and the same program as without the argument.
    """
    S = diffusion.obs_dim
    T = diffusion.config.horizon
    if T < 2:
        raise ValueError(f"stitching needs a window horizon T >= 2, got {T}")
    T_gen = positive_int(T_gen, "T_gen")
    init_states = jnp.asarray(init_states)
    if init_states.ndim != 2 or init_states.shape[-1] != S:
        raise ValueError(f"init_states must have shape [N, {S}] (obs_dim of the diffusion model), "
                         f"got {tuple(init_states.shape)}")

    def chunk(carry, chunk_key):
        cond, alive = carry
        window = sample_chunk(diffusion, cond, chunk_key, target_score, behavior_score, guidance, sampler=sampler,
                              x0_bounds=x0_bounds, unroll=unroll, record=record, dynamics=dynamics)
        window, records = (window, None) if record is None else window
        rows = window[:, :T - 1]
        if is_terminal is None:
            healthy = jnp.ones(rows.shape[:2], bool)
        else:
            healthy = jnp.logical_not(is_terminal(rows[..., :S]))
        alive_rows = jnp.logical_and(alive[:, None], jnp.cumprod(healthy, axis=1).astype(bool))
        still_alive = alive_rows[:, -1]
        next_cond = jnp.where(still_alive[:, None], window[:, T - 1, :S], init_states)
        return (next_cond, still_alive), (rows, alive_rows, records)

    n = init_states.shape[0]
    carry = (init_states, jnp.ones((n,), bool))
    _, (rows, alive, records) = jax.lax.scan(chunk, carry, jax.random.split(key, num_chunks(T_gen, T)))
    rows = jnp.swapaxes(rows, 0, 1).reshape(n, -1, rows.shape[-1])[:, :T_gen]
    alive = jnp.swapaxes(alive, 0, 1).reshape(n, -1)[:, :T_gen]
    rollouts = Rollouts(states=rows[..., :S], actions=rows[..., S:], alive=alive)
    return rollouts if record is None else (rollouts, records)


def discounted_returns(rewards, alive, gamma, *, reference: bool = False):
    """Σ_t γᵗ r_t over counted rows: rewards, alive [..., T_gen] -> [...]. See the module doc for `reference`.

    Rows that are not counted contribute exactly 0 even if their reward is NaN.
    """
    if rewards.shape != alive.shape:
        raise ValueError(f"rewards {rewards.shape} and alive {alive.shape} must have the same shape")
    counted = alive
    if reference:
        counted = jnp.concatenate([alive[..., 1:], jnp.zeros_like(alive[..., :1])], axis=-1)
    discount = jnp.asarray(gamma, jnp.float32) ** jnp.arange(rewards.shape[-1], dtype=jnp.float32)
    return jnp.sum(jnp.where(counted, discount * rewards, 0.0), axis=-1)

"""Training windows of T consecutive rows `[s_t, a_t]` inside one episode, gathered by index on the fly."""

import jax.numpy as jnp
import numpy as np

from stitch_jax.checks import positive_int
from stitch_jax.data.transitions import Transitions


def window_starts(transitions: Transitions, T: int, stride: int = 1) -> np.ndarray:
    """`[M]` int32 start indices of every window of `T` rows lying inside one episode.

    Windows may end on an episode's last (flagged) transition: unlike the reference, which drops every window
    touching an episode end, terminal transitions are part of training. Episodes shorter than `T` add nothing.
    """
    T, stride = positive_int(T, "window length T"), positive_int(stride, "window stride")
    starts, ends = transitions.episode_starts(), transitions.episode_ends()
    per_episode = [np.arange(s, e - T + 1, stride) for s, e in zip(starts, ends) if e - s >= T]
    if not per_episode:
        raise ValueError(
            f"no window of T={T} rows fits in any episode: the longest episode has "
            f"{int((ends - starts).max())} transitions")
    return np.concatenate(per_episode).astype(np.int32)


def gather_windows(transitions: Transitions, starts, T: int):
    """`[M, T, S+A]` windows of rows `[s_t, a_t]` starting at `starts [M]`; jit-friendly (`starts` may be traced)."""
    index = jnp.asarray(starts)[:, None] + jnp.arange(T)[None, :]
    return jnp.concatenate(
        [jnp.asarray(transitions.observations)[index], jnp.asarray(transitions.actions)[index]], axis=-1)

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


def pad_terminal_episodes(transitions: Transitions, rows: int) -> tuple[Transitions, np.ndarray]:
    """Every episode that ends in a terminal (a fall, not a timeout) followed by `rows` absorbing rows: the
    terminal state (its last transition's next observation) with zero actions and rewards. Returns the padded
    transitions (episodes intact, the padding inside its episode) and `is_padding [N']` (bool).

    Without it, a window's rows are only states from which the episode went on, so a model of them never generates
    the state of a fall: the row of the terminal state is what teaches it (absorbing states: Kostrikov et al.,
    "Discriminator-Actor-Critic", ICLR 2019).
    """
    rows = positive_int(rows, "terminal padding rows")
    terminal = transitions.terminals
    counts = 1 + rows * terminal.astype(np.int64)
    source = np.repeat(np.arange(len(transitions)), counts)
    position = np.arange(source.size) - (np.cumsum(counts) - counts)[source]  # 0 = the real row, 1.. = padding
    is_padding = position > 0
    padded = Transitions(
        observations=np.where(is_padding[:, None], transitions.next_observations[source],
                              transitions.observations[source]),
        actions=np.where(is_padding[:, None], 0.0, transitions.actions[source]),
        rewards=np.where(is_padding, 0.0, transitions.rewards[source]),
        next_observations=transitions.next_observations[source],
        terminals=terminal[source] & (position == rows),
        timeouts=transitions.timeouts[source] & ~terminal[source])
    return padded, is_padding


def training_windows(transitions: Transitions, T: int, stride: int = 1, terminal_padding: bool = False):
    """`(rows, starts [M])`: the transitions windows are gathered from and their window starts. With
    `terminal_padding`, episodes that end in a terminal get T − 1 absorbing rows (`pad_terminal_episodes`), so a
    window may run past the fall; every window still starts on a real row (row 0 is the conditioning state)."""
    if not terminal_padding:
        return transitions, window_starts(transitions, T, stride)
    padded, is_padding = pad_terminal_episodes(transitions, T - 1)
    starts = window_starts(padded, T, stride)
    return padded, starts[~is_padding[starts]]

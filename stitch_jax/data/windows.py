"""Training windows of T consecutive rows `[s_t, a_t]` inside one episode, gathered by index on the fly.

Two rules pick the window starts (`WINDOW_RULES`, `DiffusionConfig.windows`):

- "episode" (`window_starts`): every window of T rows inside one episode, including those that end on the
  episode's last (flagged) transition;
- "reference" (`reference_window_starts`): the rule of the original STITCH-OPE trainer
  (`opelab/examples/d4rl/diffusion_trainer.py`, `extract_valid_trajectories_v2`), which drops every window that
  contains a terminal or timeout flag anywhere, so no window holds an episode's last transition, and which never
  starts a window at N − T or later (its scan runs while start < N − T).
"""

import jax.numpy as jnp
import numpy as np

from stitch_jax.checks import positive_int
from stitch_jax.data.transitions import Transitions

WINDOW_RULES = ("episode", "reference")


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


def reference_window_starts(transitions: Transitions, T: int, stride: int = 1) -> np.ndarray:
    """`[M]` int32 window starts of the original trainer's scan over the flat rows (flags f = terminals | timeouts):

        i = 0
        while i < N - T:
            if any(f[i : i + T]): i += 1          (the window holds a flagged row: dropped)
            else: emit i; i += stride

    So with stride 1 the starts are every i < N − T whose window [i, i + T) holds no flagged row; with a larger
    stride the scan restarts one row at a time after each dropped window and may step over an episode start.
    """
    T, stride = positive_int(T, "window length T"), positive_int(stride, "window stride")
    n = len(transitions)
    flagged = np.concatenate([[0], np.cumsum(transitions.terminals | transitions.timeouts)])
    candidates = np.arange(max(n - T, 0))
    valid = flagged[candidates + T] == flagged[candidates]
    if not valid.any():
        raise ValueError(f"no window of T={T} rows without a terminal or timeout flag starts before row N - T = "
                         f"{n - T} (the original trainer's rule)")
    if stride == 1:
        return np.flatnonzero(valid).astype(np.int32)
    # the scan visits runs of consecutive valid starts in order: it enters a run at the first valid start at or
    # after its position and leaves it `stride` rows after the last start it emitted there
    edges = np.flatnonzero(np.diff(np.concatenate([[0], valid.astype(np.int8), [0]])))
    starts, position = [], 0
    for first, stop in zip(edges[::2], edges[1::2]):
        if position >= stop:
            continue
        run = np.arange(max(position, first), stop, stride)
        starts.append(run)
        position = int(run[-1]) + stride
    return np.concatenate(starts).astype(np.int32)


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


def training_windows(transitions: Transitions, T: int, stride: int = 1, terminal_padding: bool = False,
                     rule: str = "episode"):
    """`(rows, starts [M])`: the transitions windows are gathered from and their window starts. `rule` (one of
    `WINDOW_RULES`, see the module doc) picks the starts. With `terminal_padding` ("episode" rule only), episodes
    that end in a terminal get T − 1 absorbing rows (`pad_terminal_episodes`), so a window may run past the fall;
    every window still starts on a real row (row 0 is the conditioning state)."""
    if rule not in WINDOW_RULES:
        raise ValueError(f"window rule must be one of {WINDOW_RULES}, got {rule!r}")
    if rule == "reference":
        if terminal_padding:
            raise ValueError("terminal padding runs windows into the fall, which the 'reference' window rule drops: "
                             "use one or the other")
        return transitions, reference_window_starts(transitions, T, stride)
    if not terminal_padding:
        return transitions, window_starts(transitions, T, stride)
    padded, is_padding = pad_terminal_episodes(transitions, T - 1)
    starts = window_starts(padded, T, stride)
    return padded, starts[~is_padding[starts]]

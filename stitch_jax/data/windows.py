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


def training_window_starts(transitions: Transitions, T: int, stride: int = 1, rule: str = "episode") -> np.ndarray:
    """`[M]` int32 starts of the training windows of T rows by `rule` (one of `WINDOW_RULES`, see the module doc):
    `window_starts` for "episode", `reference_window_starts` for "reference"."""
    if rule not in WINDOW_RULES:
        raise ValueError(f"window rule must be one of {WINDOW_RULES}, got {rule!r}")
    if rule == "reference":
        return reference_window_starts(transitions, T, stride)
    return window_starts(transitions, T, stride)

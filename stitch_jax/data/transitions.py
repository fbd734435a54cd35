"""Flat offline transitions with validation, and their split into padded episodes."""

from typing import NamedTuple

import jax
import numpy as np

FIELDS = ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts")


class Episodes(NamedTuple):
    """Padded episodes: `[E, L_max, ·]` arrays, `mask [E, L_max]` marks real rows."""

    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    next_observations: np.ndarray
    terminals: np.ndarray
    timeouts: np.ndarray
    mask: np.ndarray
    lengths: np.ndarray
    starts: np.ndarray


def _first_bad(flags: np.ndarray) -> int:
    return int(np.argmax(flags.reshape(flags.shape[0], -1).any(axis=1)))


@jax.tree_util.register_pytree_node_class
class Transitions:
    """Flat transitions: `observations [N,S]`, `actions [N,A]`, `rewards [N]`, `next_observations [N,S]`,
    `terminals [N]`, `timeouts [N]` (bool). Validated at construction; a jax pytree (leaves in field order)."""

    def __init__(self, observations, actions, rewards, next_observations, terminals, timeouts):
        self.observations = np.asarray(observations, np.float32)
        self.actions = np.asarray(actions, np.float32)
        self.rewards = np.asarray(rewards, np.float32)
        self.next_observations = np.asarray(next_observations, np.float32)
        self.terminals = np.asarray(terminals).astype(bool)
        self.timeouts = np.asarray(timeouts).astype(bool)
        self.validate()

    def validate(self) -> None:
        """Raise ValueError naming the field (and first bad index) on inconsistent or non-finite data."""
        for name, ndim in zip(FIELDS, (2, 2, 1, 2, 1, 1)):
            value = getattr(self, name)
            if value.ndim != ndim:
                raise ValueError(f"Transitions.{name} must have {ndim} dims, got shape {value.shape}")
        n = self.observations.shape[0]
        if n == 0:
            raise ValueError("Transitions must contain at least one transition (one episode); got N=0")
        for name in FIELDS[1:]:
            if getattr(self, name).shape[0] != n:
                raise ValueError(
                    f"Transitions.{name} has {getattr(self, name).shape[0]} rows but observations has {n}")
        if self.next_observations.shape[1] != self.observations.shape[1]:
            raise ValueError(
                f"Transitions.next_observations has dim {self.next_observations.shape[1]} but observations has "
                f"dim {self.observations.shape[1]}")
        if self.actions.shape[1] == 0 or self.observations.shape[1] == 0:
            raise ValueError(f"Transitions need obs_dim > 0 and act_dim > 0, got {self.obs_dim} and {self.act_dim}")
        for name in FIELDS[:4]:
            bad = ~np.isfinite(getattr(self, name))
            if bad.any():
                raise ValueError(f"Transitions.{name} has a non-finite value (NaN/inf) at index {_first_bad(bad)}")

    @property
    def obs_dim(self) -> int:
        return self.observations.shape[1]

    @property
    def act_dim(self) -> int:
        return self.actions.shape[1]

    def __len__(self) -> int:
        return self.observations.shape[0]

    def __repr__(self) -> str:
        return f"Transitions(N={len(self)}, obs_dim={self.obs_dim}, act_dim={self.act_dim})"

    def tree_flatten(self):
        return tuple(getattr(self, name) for name in FIELDS), None

    @classmethod
    def tree_unflatten(cls, aux, leaves):
        obj = object.__new__(cls)
        for name, leaf in zip(FIELDS, leaves):
            setattr(obj, name, leaf)
        return obj

    @classmethod
    def concatenate(cls, parts: list["Transitions"]) -> "Transitions":
        """Stack transition sets end to end (each part's episodes stay intact)."""
        if not parts:
            raise ValueError("Transitions.concatenate needs at least one part")
        return cls(*(np.concatenate([getattr(p, name) for p in parts]) for name in FIELDS))

    def episode_ends(self) -> np.ndarray:
        """`[E]` flat index one past each episode's last row; episodes end at terminals | timeouts or at N."""
        flagged = np.flatnonzero(self.terminals | self.timeouts) + 1
        if flagged.size == 0 or flagged[-1] != len(self):
            flagged = np.append(flagged, len(self))
        return flagged

    def episode_starts(self) -> np.ndarray:
        """`[E]` flat index of each episode's first row."""
        return np.concatenate([[0], self.episode_ends()[:-1]]).astype(np.int64)

    def episodes(self) -> Episodes:
        """Split into episodes padded to the longest one (padding is zeros, `mask` False)."""
        starts, ends = self.episode_starts(), self.episode_ends()
        lengths = ends - starts
        rows = np.arange(lengths.max())
        mask = rows[None, :] < lengths[:, None]
        index = np.where(mask, starts[:, None] + rows[None, :], 0)

        def pad(x):
            out = x[index]
            return np.where(mask.reshape(mask.shape + (1,) * (x.ndim - 1)), out, np.zeros_like(out))

        return Episodes(*(pad(getattr(self, name)) for name in FIELDS), mask=mask, lengths=lengths, starts=starts)

"""Transitions from and to files: npz, D4RL HDF5 and local Minari datasets (read with h5py only)."""

import os
import pathlib
import tempfile

import h5py
import numpy as np

from stitch_jax.data.transitions import FIELDS, Transitions


def save_npz(path, transitions: Transitions) -> None:
    """Write all fields to `path` (.npz) atomically: a crash never leaves a half-written file under that name."""
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".npz.tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez(f, **{name: getattr(transitions, name) for name in FIELDS})
        os.replace(tmp, path)
    except BaseException:
        os.unlink(tmp)
        raise


def load_npz(path) -> Transitions:
    """Read a file written by `save_npz`."""
    with np.load(path) as data:
        missing = [name for name in FIELDS if name not in data]
        if missing:
            raise ValueError(f"{path}: missing arrays {missing} (expected {list(FIELDS)})")
        return Transitions(*(data[name] for name in FIELDS))


def _next_observations_within_episodes(observations, terminals, timeouts):
    """`next_observations[i] = observations[i+1]` inside an episode; at an episode's last row (no successor
    stored) the observation itself is repeated, which is only read through the done flag."""
    next_obs = np.concatenate([observations[1:], observations[-1:]], axis=0)
    last = terminals | timeouts
    last[-1] = True
    next_obs[last] = observations[last]
    return next_obs


def load_d4rl_hdf5(path) -> tuple[Transitions, dict]:
    """Load a D4RL-layout HDF5 file -> `(Transitions, metadata)`.

    Keys: `observations`, `actions`, `rewards`, `terminals`, `timeouts`, optional `next_observations` (derived
    within episodes when absent) and an optional `metadata/...` group returned as a flat dict of numpy values.
    """
    with h5py.File(path, "r") as f:
        required = ("observations", "actions", "rewards", "terminals")
        missing = [k for k in required if k not in f]
        if missing:
            raise ValueError(f"{path}: not a D4RL dataset, missing keys {missing} (D4RL files hold observations, "
                             f"actions, rewards, terminals and optionally timeouts, next_observations)")
        obs = f["observations"][()]
        terminals = f["terminals"][()].astype(bool)
        timeouts = f["timeouts"][()].astype(bool) if "timeouts" in f else np.zeros_like(terminals)
        next_obs = (f["next_observations"][()] if "next_observations" in f
                    else _next_observations_within_episodes(obs, terminals, timeouts))
        metadata = {}
        if "metadata" in f:
            f["metadata"].visititems(
                lambda name, item: metadata.__setitem__(name, item[()]) if isinstance(item, h5py.Dataset) else None)
        transitions = Transitions(obs, f["actions"][()], f["rewards"][()], next_obs, terminals, timeouts)
    return transitions, metadata


MINARI_EPISODE_KEYS = ("observations", "actions", "rewards", "terminations", "truncations")


def load_minari(path) -> Transitions:
    """Load a local Minari dataset directory (or its `main_data.hdf5`).

    Each group `episode_i` holds `observations [L+1, S]`, `actions [L, A]`, `rewards [L]`, `terminations [L]`
    and `truncations [L]`; episodes are concatenated in index order. Dict observation or action spaces (a group
    instead of an array) are a ValueError: flatten them when collecting.
    """
    path = pathlib.Path(path)
    if path.is_dir():
        candidates = [path / "data" / "main_data.hdf5", path / "main_data.hdf5"]
        found = [c for c in candidates if c.exists()]
        if not found:
            raise ValueError(f"{path}: no Minari data file (looked for {[str(c) for c in candidates]})")
        path = found[0]
    parts = []
    with h5py.File(path, "r") as f:
        names = sorted((k for k in f if k.startswith("episode_")), key=lambda k: int(k.split("_")[1]))
        if not names:
            raise ValueError(f"{path}: no episode_i groups found")
        for name in names:
            ep = f[name]
            missing = [k for k in MINARI_EPISODE_KEYS if k not in ep]
            if missing:
                raise ValueError(f"{path}:{name}: missing {missing}; a Minari episode holds "
                                 f"{list(MINARI_EPISODE_KEYS)}")
            nested = [k for k in ("observations", "actions") if isinstance(ep[k], h5py.Group)]
            if nested:
                raise ValueError(f"{path}:{name}: {nested[0]} is a dict space ({sorted(ep[nested[0]])}); only Box "
                                 f"(array) observations and actions can be read: flatten them when collecting")
            obs, act = ep["observations"][()], ep["actions"][()]
            if obs.shape[0] != act.shape[0] + 1:
                raise ValueError(
                    f"{path}:{name}: observations must be one longer than actions, got {obs.shape[0]} and "
                    f"{act.shape[0]}")
            terminations = ep["terminations"][()].astype(bool)
            truncations = ep["truncations"][()].astype(bool)
            truncations[-1] |= not terminations[-1]
            try:
                parts.append(Transitions(obs[:-1], act, ep["rewards"][()], obs[1:], terminations, truncations))
            except ValueError as err:
                raise ValueError(f"{path}:{name}: {err}") from None
    return Transitions.concatenate(parts)


def load_transitions(path) -> Transitions:
    """Transitions from `path`, whatever it holds: a Minari dataset directory, an HDF5 file with `episode_i`
    groups (Minari's `main_data.hdf5`) or D4RL's flat arrays (`load_d4rl_hdf5`, metadata dropped), or an npz
    written by `save_npz`. Missing or malformed files, missing fields (e.g. no actions) and non-finite values are
    a ValueError (FileNotFoundError for a missing path) that names the file."""
    path = pathlib.Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no dataset at {path}")
    try:
        if path.is_dir():
            return load_minari(path)
        if path.suffix == ".npz":
            return load_npz(path)
        if not h5py.is_hdf5(path):
            raise ValueError(f"{path}: not a dataset this reads (a D4RL or Minari HDF5 file, a Minari dataset "
                             f"directory or an npz from save_npz)")
        with h5py.File(path, "r") as f:
            minari = any(k.startswith("episode_") for k in f)
        return load_minari(path) if minari else load_d4rl_hdf5(path)[0]
    except ValueError as err:
        message = str(err)
        raise ValueError(message if message.startswith(str(path)) else f"{path}: {message}") from None

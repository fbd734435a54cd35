"""The resumable training loop shared by PPO and SAC: jitted chunks of updates, a policy snapshot after each; and
the pieces their configs and networks share (`TrainerConfig`, `ScalarMLP`).

A trainer (`training.ppo._PPO`, `training.sac._SAC`) is a `Trainer`: the pure pieces of one run, equal and hashed by
(class, task, config), so that its compiled programs are reused by every run of the same task and config in a
process (e.g. a resume after an interruption).

Checkpoint directory layout (`checkpoint_dir/`):
  state/   orbax checkpoint of the whole training state, snapshots and log (what a resume continues from)
  final/   snapshots and log only, written once training is over; a resume that finds it never reads `state/`,
           which may then be deleted (e.g. to move a finished training phase to another machine)
"""

from __future__ import annotations

import functools
import json
import pathlib
import time
from typing import NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from stitch_jax.checks import positive_int
from stitch_jax.dict_config import DictConfig
from stitch_jax.policies.gaussian import ACTIVATIONS, GaussianPolicy
from stitch_jax.progress import Progress, ProgressArg

STATE_VERSION = 1
RECORD_FIELDS = 5


class TrainingLog(NamedTuple):
    """Per-snapshot training record (numpy `[K]`): snapshot 0 is the initial policy (no episodes, return NaN).

    `update` counts the trainer's updates (PPO: rollout + epochs; SAC: one batched env step + its gradient steps),
    `env_steps` the env steps consumed. `mean_return` is the mean undiscounted return of the training episodes that
    ended during the chunk of updates before the snapshot (NaN where none ended), `episodes` their count.
    """

    update: np.ndarray
    env_steps: np.ndarray
    mean_return: np.ndarray
    episodes: np.ndarray
    wall_s: np.ndarray


class TrainerConfig(DictConfig):
    """Base of PPOConfig and SACConfig, which define `total_steps`, `hidden`, `activation` and `steps_per_update`
    (env steps one update consumes)."""

    @property
    def num_updates(self) -> int:
        return self.total_steps // self.steps_per_update

    def policy(self, task) -> GaussianPolicy:
        """The actor (and every snapshot's) policy object for `task`."""
        return GaussianPolicy(task.obs_dim, task.act_dim, hidden=self.hidden, squash="tanh",
                              activation=self.activation)


class ScalarMLP(nn.Module):
    """MLP `[..., D]` -> `[...]`: PPO's value function, each of SAC's twin Q functions (on concat(obs, act))."""

    hidden: tuple[int, ...]
    activation: str

    @nn.compact
    def __call__(self, x):
        for h in self.hidden:
            x = ACTIVATIONS[self.activation](nn.Dense(h)(x))
        return nn.Dense(1)(x)[..., 0]


class TrainingInterrupted(Exception):
    """Training stopped at its `deadline` after saving its state: call again with the same arguments."""


class Trainer:
    """Base of the trainers run by `train_in_chunks` (static: `task`, `config`).

    Subclasses set `name` (recorded in checkpoints), `policy` (the GaussianPolicy of the snapshots), `n_updates`
    and `steps_per_update` (env steps one update consumes), and define `init(key) -> state`,
    `run_updates(state, n) -> (state', snapshot params, sum of finished episode returns, number finished)` (n
    updates in one `lax.scan`) and `export_policy(state) -> params`; `config` is a DictConfig.
    """

    name: str

    def __init__(self, task, config):
        self.task, self.config = task, config

    def __eq__(self, other):
        return type(other) is type(self) and (self.task, self.config) == (other.task, other.config)

    def __hash__(self):
        return hash((type(self), self.task, self.config))


@functools.partial(jax.jit, static_argnums=0)
def _init(trainer: Trainer, key):
    return trainer.init(key)


@functools.partial(jax.jit, static_argnums=(0, 2))
def _run_chunk(trainer: Trainer, state, n: int):
    return trainer.run_updates(state, n)


def _state_config(trainer, snapshot_every: int, n_snapshots: int, done: int) -> dict:
    return {"version": STATE_VERSION, trainer.name: trainer.config.to_dict(), "snapshot_every": snapshot_every,
            "n_snapshots": n_snapshots, "updates_done": done}


def _stack(snapshots: list):
    return jax.tree.map(lambda *xs: jnp.stack(xs), *snapshots)


def _save(path: pathlib.Path, trainer, state, snapshots, records, snapshot_every, done, final: bool) -> None:
    from stitch_jax import checkpoint

    config = _state_config(trainer, snapshot_every, len(snapshots), done)
    tree = {"snapshots": _stack(snapshots), "records": np.asarray(records, np.float64)}
    checkpoint.save(path / "state", {"runner": state, **tree}, config)
    if final:
        checkpoint.save(path / "final", tree, config)


def _load(path: pathlib.Path, trainer, snapshot_every: int, key):
    """(state or None, snapshots list, records list, updates done, final) from `_save`, or None if absent;
    ValueError when it was written by another config."""
    from stitch_jax import checkpoint

    final = (path / "final" / "config.json").exists()
    where = path / ("final" if final else "state")
    if not (where / "config.json").exists():
        return None
    stored = json.loads((where / "config.json").read_text())
    want = _state_config(trainer, snapshot_every, stored.get("n_snapshots"), stored.get("updates_done"))
    if stored != want:
        diff = sorted(k for k in want if stored.get(k) != want[k])
        raise ValueError(f"{trainer.name.upper()} checkpoint {where} was written by another run (differs in {diff}); "
                         "delete it or train without resume")
    k = stored["n_snapshots"]
    like = {"snapshots": jax.eval_shape(lambda: trainer.policy.init_stack(jax.random.PRNGKey(0), k)),
            "records": np.zeros((k, RECORD_FIELDS), np.float64)}
    if not final:
        like["runner"] = jax.eval_shape(trainer.init, key)
    tree, _ = checkpoint.restore(where, like=like)
    state = None if final else jax.tree.map(jnp.asarray, tree["runner"])
    snapshots = [jax.tree.map(lambda a, i=i: jnp.asarray(a[i]), tree["snapshots"]) for i in range(k)]
    records = [(int(r[0]), int(r[1]), float(r[2]), int(r[3]), float(r[4])) for r in tree["records"]]
    return state, snapshots, records, stored["updates_done"], final


def train_in_chunks(trainer, key, snapshot_every: int | None = None, progress: ProgressArg = True,
                    max_seconds: float | None = None, max_updates: int | None = None, *, checkpoint_dir=None,
                    checkpoint_every_s: float = 60.0, deadline: float | None = None):
    """Run `trainer` with snapshots, checkpoints and resume; the contract of `train_ppo` / `train_sac`.

    Snapshots are taken at update 0 (the initial policy) and after every `snapshot_every` updates (default: 20
    snapshots after init over `trainer.n_updates`); a last partial chunk runs if `snapshot_every` does not divide
    the updates to run (one extra compile). With `max_seconds`, training stops after the first chunk that ends past
    that wall time of training (summed over resumed runs); `max_updates` stops after that many updates, which
    replays a time-capped run exactly.

    With `checkpoint_dir`, the whole state (trainer state with env states and key, snapshots, log) is saved there
    (orbax, atomically) after a chunk once `checkpoint_every_s` seconds have passed since the last save, and at the
    end (see the module doc for the layout); a later call with the same arguments resumes from it and gives the
    same result as an uninterrupted run. `deadline` (a `time.perf_counter()` value) saves and raises
    `TrainingInterrupted` after the first chunk past it.

    Returns `(params, snapshots, log)`: final params, snapshots stacked `[K, ...]` (`snapshots[-1]` = `params`),
    and a `TrainingLog` of `[K]` arrays.
    """
    n_updates, per_update = int(trainer.n_updates), int(trainer.steps_per_update)
    snapshot_every = positive_int(snapshot_every or max(1, n_updates // 20), "snapshot_every")
    if max_updates is not None and not 1 <= int(max_updates) <= n_updates:
        raise ValueError(f"max_updates must be in [1, {n_updates}], got {max_updates}")
    n_run = n_updates if max_updates is None else int(max_updates)
    chunks = [snapshot_every] * (n_run // snapshot_every)
    if n_run % snapshot_every:
        chunks.append(n_run % snapshot_every)
    path = None if checkpoint_dir is None else pathlib.Path(checkpoint_dir)
    restored = None if path is None else _load(path, trainer, snapshot_every, key)
    if restored is None:
        state = _init(trainer, key)
        snapshots = [trainer.export_policy(state)]
        records = [(0, 0, float("nan"), 0, 0.0)]
        done, final = 0, False
    else:
        state, snapshots, records, done, final = restored
    elapsed = records[-1][4]
    stopped = final or (elapsed > max_seconds if max_seconds is not None and done else False)
    start, last_save = time.perf_counter() - elapsed, time.perf_counter()
    bar = Progress(progress, total=n_run * per_update, initial=done * per_update, unit="step",
                   desc=f"{trainer.name} {trainer.task.name}", formats={"ret": "{:.1f}"}, unit_scale=True)
    for n in chunks[len(snapshots) - 1:] if not stopped else []:
        state, snap, ret_sum, n_done = _run_chunk(trainer, state, n)
        ret_sum, n_done = float(ret_sum), int(n_done)
        done += n
        mean_ret = ret_sum / n_done if n_done else float("nan")
        snapshots.append(snap)
        records.append((done, done * per_update, mean_ret, n_done, time.perf_counter() - start))
        bar.update(n * per_update, ret=mean_ret, upd=f"{done}/{n_updates}")
        finished = done >= n_run or (max_seconds is not None and time.perf_counter() - start > max_seconds)
        now = time.perf_counter()
        if path is not None and (finished or now - last_save >= checkpoint_every_s
                                 or (deadline is not None and now > deadline)):
            _save(path, trainer, state, snapshots, records, snapshot_every, done, final=finished)
            last_save = time.perf_counter()
        if finished:
            break
        if deadline is not None and now > deadline:
            bar.close()
            name = trainer.name.upper()
            raise TrainingInterrupted(f"{name} on {trainer.task.name} stopped at update {done}/{n_run} (deadline); "
                                      f"state saved in {path}" if path else f"{name} stopped at update {done}")
    bar.close()
    cols = list(zip(*records))
    log = TrainingLog(np.array(cols[0], np.int64), np.array(cols[1], np.int64), np.array(cols[2], np.float64),
                      np.array(cols[3], np.int64), np.array(cols[4], np.float64))
    return snapshots[-1], _stack(snapshots), log

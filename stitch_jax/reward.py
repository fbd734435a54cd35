"""Reward models scoring generated `(s, a)` rows: a learned MLP ensemble, or a task's true reward function.

`RewardModel.fit` trains `n_members` MLPs (different inits, each on its own bootstrap resample of the training
split) on normalised `concat(s, a)` with a z-scored reward target, keeps every member's parameters from its best
epoch on a held-out validation split and stops once no member has improved for `patience` epochs. Prediction is
the ensemble mean in raw reward units. Unlike the reference (one member, a 50% bootstrap, 1000 fixed Adam steps
on raw inputs, no validation), inputs are normalised and training is early-stopped.

`RewardModel.fit_reference` trains the original STITCH-OPE code's reward model instead
(`opelab/core/data.py` `train_reward_estimator`, `opelab/core/reward.py` `RewardEnsembleEstimator`): one 64-64 ReLU
MLP on raw `concat(s, a)` with a raw reward target, fitted on a resample with replacement of half the rows, by a
fixed number of Adam steps (1000, lr 1e-3) on minibatches of 32 drawn with replacement; no validation split.
"""

import functools
from typing import Any, Callable, NamedTuple

import flax.linen as nn
import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import optax

from stitch_jax.data.transitions import Transitions
from stitch_jax.data.normalize import Normalizer
from stitch_jax.progress import Progress, ProgressArg


class _MLP(nn.Module):
    """ReLU MLP `[..., D] -> [...]` with a linear scalar output."""

    hidden: tuple[int, ...]

    @nn.compact
    def __call__(self, x):
        for width in self.hidden:
            x = nn.relu(nn.Dense(width)(x))
        return nn.Dense(1)(x)[..., 0]


class FitHistory(NamedTuple):
    """Per-epoch training record: `train_loss [E, M]`, `val_loss [E, M]` (z-scored MSE), `best_epoch [M]`."""

    train_loss: np.ndarray
    val_loss: np.ndarray
    best_epoch: np.ndarray


def _check_batch(obs, act, obs_dim: int | None, act_dim: int | None, who: str):
    """Shape checks shared by the reward wrappers; returns jnp arrays and the broadcast batch shape."""
    obs, act = jnp.asarray(obs), jnp.asarray(act)
    if obs.ndim < 1 or act.ndim < 1:
        raise ValueError(f"{who}.predict needs obs [..., S] and act [..., A], got shapes {obs.shape} and {act.shape}")
    if obs_dim is not None and obs.shape[-1] != obs_dim:
        raise ValueError(f"{who}.predict: obs has last dim {obs.shape[-1]}, expected obs_dim={obs_dim}")
    if act_dim is not None and act.shape[-1] != act_dim:
        raise ValueError(f"{who}.predict: act has last dim {act.shape[-1]}, expected act_dim={act_dim}")
    if obs.shape[:-1] != act.shape[:-1]:
        raise ValueError(f"{who}.predict: obs batch shape {obs.shape[:-1]} != act batch shape {act.shape[:-1]}")
    for name, x in (("obs", obs), ("act", act)):
        try:
            concrete = np.asarray(x)
        except jax.errors.TracerArrayConversionError:
            continue
        if not np.isfinite(concrete).all():
            raise ValueError(f"{who}.predict: {name} contains a non-finite value (NaN/inf)")
    return obs, act, obs.shape[:-1]


@functools.partial(jax.jit, static_argnames=("hidden", "learning_rate", "batch_size"))
def _reference_steps(key_init, x, r, rows, keys, *, hidden, learning_rate, batch_size):
    """`RewardModel.fit_reference`'s training: the MLP initialised from `key_init`, then one Adam step per key on
    `batch_size` of `rows` (drawn with replacement) of raw inputs `x [n, D]` and rewards `r [n]` -> (params,
    per-step MSE [steps])."""
    mlp, optimizer = _MLP(hidden), optax.adam(learning_rate)
    params = mlp.init(key_init, x[:1])

    def step(carry, k):
        p, o = carry
        batch = rows[jax.random.randint(k, (batch_size,), 0, rows.shape[0])]
        value, grad = jax.value_and_grad(lambda q: jnp.mean((mlp.apply(q, x[batch]) - r[batch]) ** 2))(p)
        updates, o = optimizer.update(grad, o, p)
        return (optax.apply_updates(p, updates), o), value

    (params, _), values = jax.lax.scan(step, (params, optimizer.init(params)), keys)
    return params, values


@flax.struct.dataclass
class RewardModel:
    """Fitted ensemble: `params` stacked on a leading member axis `[M, ...]`; a pytree usable inside jit.

    `predict(obs [..., S], act [..., A]) -> [...]` is the ensemble mean in raw reward units.
    """

    params: Any
    normalizer: Normalizer
    reward_mean: jnp.ndarray
    reward_std: jnp.ndarray
    obs_dim: int = flax.struct.field(pytree_node=False)
    act_dim: int = flax.struct.field(pytree_node=False)
    hidden: tuple[int, ...] = flax.struct.field(pytree_node=False)

    @property
    def n_members(self) -> int:
        return jax.tree_util.tree_leaves(self.params)[0].shape[0]

    def predict_members(self, obs, act):
        """`[M, ...]` per-member predictions in raw reward units."""
        obs, act, _ = _check_batch(obs, act, self.obs_dim, self.act_dim, "RewardModel")
        x = self.normalizer.normalize(jnp.concatenate([obs, act], axis=-1).astype(jnp.float32))
        z = jax.vmap(lambda p: _MLP(self.hidden).apply(p, x))(self.params)
        return z * self.reward_std + self.reward_mean

    def predict(self, obs, act):
        """`[...]` ensemble-mean reward of rows `(obs [..., S], act [..., A])`."""
        return self.predict_members(obs, act).mean(axis=0)

    @classmethod
    def fit(cls, transitions: Transitions, key, **kwargs) -> "RewardModel":
        """Fit on `transitions` (see `fit_with_history` for the keyword arguments)."""
        return cls.fit_with_history(transitions, key, **kwargs)[0]

    @classmethod
    def fit_with_history(cls, transitions: Transitions, key, *, n_members: int = 5,
                         hidden: tuple[int, ...] = (64, 64), learning_rate: float = 1e-3, batch_size: int = 256,
                         max_epochs: int = 200, steps_per_epoch: int | None = None, patience: int = 20,
                         val_fraction: float = 0.1, bootstrap: bool = True, progress: ProgressArg = False,
                         ) -> tuple["RewardModel", FitHistory]:
        """Train the ensemble; returns `(model, history)`.

        An epoch is `steps_per_epoch` Adam steps (default: training rows // batch_size, at least 1), one jitted
        `lax.scan`, every member stepping in parallel on minibatches drawn with replacement from its bootstrap
        resample (or from the whole training split with `bootstrap=False`). `val_fraction` of the rows, chosen at
        random, are held out; each member keeps its parameters from the epoch of its lowest validation MSE.
        """
        if not isinstance(transitions, Transitions):
            raise TypeError(f"RewardModel.fit needs a Transitions, got {type(transitions).__name__}")
        if int(n_members) != n_members or n_members < 1:
            raise ValueError(f"n_members must be a positive integer, got {n_members!r}")
        if not 0.0 < val_fraction < 1.0:
            raise ValueError(f"val_fraction must lie in (0, 1), got {val_fraction!r}")
        if batch_size < 1 or max_epochs < 1 or patience < 1:
            raise ValueError(f"batch_size, max_epochs and patience must be >= 1, got {batch_size}, {max_epochs}, "
                             f"{patience}")
        n = len(transitions)
        n_val = int(round(n * val_fraction))
        if n_val < 1 or n - n_val < 2:
            raise ValueError(f"{n} transitions are too few for a validation split of {val_fraction}: need at least "
                             f"1 validation and 2 training rows")
        hidden = tuple(int(h) for h in hidden)
        x_raw = np.concatenate([transitions.observations, transitions.actions], axis=1)
        key_split, key_boot, key_init, key_train = jax.random.split(key, 4)
        order = np.asarray(jax.random.permutation(key_split, n))
        val_idx, train_idx = order[:n_val], order[n_val:]
        n_train = train_idx.shape[0]

        normalizer = Normalizer.fit(x_raw[train_idx])
        r_train = transitions.rewards[train_idx].astype(np.float64)
        reward_mean = jnp.asarray(r_train.mean(), jnp.float32)
        reward_std = jnp.asarray(max(r_train.std(), 1e-6), jnp.float32)
        x_all = normalizer.normalize(jnp.asarray(x_raw))
        z_all = (jnp.asarray(transitions.rewards) - reward_mean) / reward_std
        x_train, z_train = x_all[train_idx], z_all[train_idx]
        x_val, z_val = x_all[val_idx], z_all[val_idx]

        if bootstrap:
            member_rows = jax.random.randint(key_boot, (n_members, n_train), 0, n_train)
        else:
            member_rows = jnp.broadcast_to(jnp.arange(n_train), (n_members, n_train))
        steps = int(steps_per_epoch) if steps_per_epoch is not None else max(1, n_train // batch_size)
        if steps < 1:
            raise ValueError(f"steps_per_epoch must be >= 1, got {steps_per_epoch!r}")

        mlp = _MLP(hidden)
        params = jax.vmap(lambda k: mlp.init(k, x_train[:1]))(jax.random.split(key_init, n_members))
        optimizer = optax.adam(learning_rate)
        opt_state = jax.vmap(optimizer.init)(params)

        def mse(p, x, z):
            return jnp.mean((mlp.apply(p, x) - z) ** 2)

        def member_step(p, o, rows, k):
            batch = rows[jax.random.randint(k, (batch_size,), 0, n_train)]
            value, grad = jax.value_and_grad(mse)(p, x_train[batch], z_train[batch])
            updates, o = optimizer.update(grad, o, p)
            return optax.apply_updates(p, updates), o, value

        @jax.jit
        def run_epoch(params, opt_state, k):
            def body(carry, k_step):
                p, o = carry
                p, o, value = jax.vmap(member_step)(p, o, member_rows, jax.random.split(k_step, n_members))
                return (p, o), value

            (params, opt_state), values = jax.lax.scan(body, (params, opt_state), jax.random.split(k, steps))
            val = jax.vmap(mse, in_axes=(0, None, None))(params, x_val, z_val)
            return params, opt_state, values.mean(axis=0), val

        @jax.jit
        def keep_best(best, params, improved):
            return jax.tree_util.tree_map(
                lambda b, p: jnp.where(improved.reshape((-1,) + (1,) * (p.ndim - 1)), p, b), best, params)

        best_params = params
        best_val = np.full(n_members, np.inf)
        best_epoch = np.zeros(n_members, np.int64)
        train_hist, val_hist = [], []
        bar = Progress(progress, total=max_epochs, desc="reward model")
        for epoch in range(max_epochs):
            params, opt_state, train_loss, val_loss = run_epoch(params, opt_state, jax.random.fold_in(key_train, epoch))
            bar.update(1)
            train_loss, val_loss = np.asarray(train_loss), np.asarray(val_loss)
            if not (np.isfinite(train_loss).all() and np.isfinite(val_loss).all()):
                raise ValueError(f"reward model training diverged at epoch {epoch}: train loss {train_loss}, "
                                 f"val loss {val_loss} (try a smaller learning_rate)")
            train_hist.append(train_loss)
            val_hist.append(val_loss)
            improved = val_loss < best_val
            best_params = keep_best(best_params, params, jnp.asarray(improved))
            best_val = np.where(improved, val_loss, best_val)
            best_epoch = np.where(improved, epoch, best_epoch)
            if epoch - best_epoch.max() >= patience:
                break
        bar.close()

        model = cls(params=best_params, normalizer=normalizer, reward_mean=reward_mean, reward_std=reward_std,
                    obs_dim=transitions.obs_dim, act_dim=transitions.act_dim, hidden=hidden)
        return model, FitHistory(np.stack(train_hist), np.stack(val_hist), best_epoch)


    @classmethod
    def fit_reference(cls, transitions: Transitions, key, **kwargs) -> "RewardModel":
        """The original code's reward model (see the module doc and `fit_reference_with_history`)."""
        return cls.fit_reference_with_history(transitions, key, **kwargs)[0]

    @classmethod
    def fit_reference_with_history(cls, transitions: Transitions, key, *, hidden: tuple[int, ...] = (64, 64),
                                   learning_rate: float = 1e-3, batch_size: int = 32, steps: int = 1000,
                                   subsample_fraction: float = 0.5) -> tuple["RewardModel", np.ndarray]:
        """One MLP on raw inputs, as the original code trains it -> `(model, per-step training MSE [steps])`.

        The rows are those of the episodes that end in a terminal or timeout flag (the original splits the D4RL
        data into episodes at those flags and drops an unflagged tail). `int(subsample_fraction · n)` of them are
        drawn with replacement; each of the `steps` Adam steps takes `batch_size` of those, drawn with replacement,
        and minimises the MSE of the raw reward. The model is a one-member `RewardModel` with an identity
        normalizer and reward scale, so `predict` applies the MLP to the raw `concat(s, a)`. The steps run as one
        jitted `lax.scan`.
        """
        if not isinstance(transitions, Transitions):
            raise TypeError(f"RewardModel.fit_reference needs a Transitions, got {type(transitions).__name__}")
        for name, value in (("batch_size", batch_size), ("steps", steps)):
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                raise ValueError(f"RewardModel.fit_reference: {name} must be a positive int, got {value!r}")
        if not 0.0 < subsample_fraction <= 1.0:
            raise ValueError(f"RewardModel.fit_reference: subsample_fraction must lie in (0, 1], got "
                             f"{subsample_fraction!r}")
        flagged = np.flatnonzero(transitions.terminals | transitions.timeouts)
        if flagged.size == 0:
            raise ValueError("RewardModel.fit_reference: no transition has a terminal or timeout flag, so there is no "
                             "complete episode to train on (the original keeps only those)")
        n = int(flagged[-1]) + 1
        n_sample = int(subsample_fraction * n)
        if n_sample < 1:
            raise ValueError(f"RewardModel.fit_reference: {n} rows are too few for a subsample of "
                             f"{subsample_fraction}")
        hidden = tuple(int(h) for h in hidden)
        x = jnp.asarray(np.concatenate([transitions.observations[:n], transitions.actions[:n]], axis=1))
        r = jnp.asarray(transitions.rewards[:n])
        key_rows, key_init, key_train = jax.random.split(key, 3)
        rows = jax.random.randint(key_rows, (n_sample,), 0, n)
        params, losses = _reference_steps(key_init, x, r, rows, jax.random.split(key_train, int(steps)),
                                          hidden=hidden, learning_rate=float(learning_rate),
                                          batch_size=int(batch_size))
        losses = np.asarray(losses)
        if not np.isfinite(losses).all():
            raise ValueError(f"reference reward model training diverged at step {int(np.argmax(~np.isfinite(losses)))}"
                             f" (try a smaller learning_rate)")
        dim = transitions.obs_dim + transitions.act_dim
        model = cls(params=jax.tree_util.tree_map(lambda leaf: leaf[None], params),
                    normalizer=Normalizer(mean=jnp.zeros(dim, jnp.float32), std=jnp.ones(dim, jnp.float32)),
                    reward_mean=jnp.zeros((), jnp.float32), reward_std=jnp.ones((), jnp.float32),
                    obs_dim=transitions.obs_dim, act_dim=transitions.act_dim, hidden=hidden)
        return model, losses


@flax.struct.dataclass
class TrueReward:
    """A task's exact reward `fn(obs [..., S], act [..., A]) -> [...]` behind the `RewardModel.predict` interface.

    `fn` is static (a hashable function), so the wrapper can be closed over or passed into jit.
    """

    fn: Callable = flax.struct.field(pytree_node=False)

    def predict(self, obs, act):
        """`[...]` rewards of rows `(obs [..., S], act [..., A])`."""
        obs, act, batch = _check_batch(obs, act, None, None, "TrueReward")
        reward = jnp.asarray(self.fn(obs, act))
        if reward.shape != batch:
            raise ValueError(f"TrueReward: fn returned shape {reward.shape}, expected the batch shape {batch}")
        return reward

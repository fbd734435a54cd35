"""Training of the trajectory diffusion model: jitted blocks of `lax.scan` steps, Adam, EMA, orbax checkpoints.

Each step draws `batch_size` random window starts, gathers the windows `[B, T, S+A]` from the flat transitions
inside the jitted step, normalises them and takes one Adam step on the denoising loss; the EMA is updated after
every step. All randomness of step k comes from `fold_in(state.key, k)`, so a run resumed from a checkpoint
computes exactly what the uninterrupted run with the same key computes.

Training is data-parallel over the devices of a mesh (`stitch_jax.sharding.batch_mesh`, default all devices):
each step's minibatch rows are split across the devices, params, EMA and optimiser state are replicated, and the
gradient is the mean over all rows (`batch_size` must be a multiple of the device count). One device is the
one-entry mesh; more devices change the result only by float rounding of the sums.

Run directory layout: `run_dir/checkpoints/step_<k>/` (the latest only; see `stitch_jax.checkpoint`) and
`run_dir/train_log.jsonl` (one line per block: step, mean loss, steps/s). `export_trained_diffusion` writes the
sampling-only form, `out_dir/model/` (EMA params and normalizer, a quarter of a checkpoint's size: no raw params, no
Adam moments), which `load_trained_diffusion` reads like a run directory but which cannot resume training.
"""

import functools
import json
import pathlib
import shutil
import time
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax import lax

from stitch_jax import checkpoint
from stitch_jax.data.transitions import Transitions
from stitch_jax.data.normalize import Normalizer
from stitch_jax.data.windows import gather_windows, training_window_starts
from stitch_jax.diffusion.config import EXECUTION_FIELDS, DiffusionConfig
from stitch_jax.diffusion.losses import loss
from stitch_jax.diffusion.schedule import Schedule, cosine_schedule
from stitch_jax.diffusion.unet import TemporalUNet, init_params
from stitch_jax.keys import as_prng_key
from stitch_jax.progress import Progress
from stitch_jax.sharding import batch_mesh, check_divisible, check_mesh, replicate, replicated, split

CHECKPOINT_DIR = "checkpoints"
MODEL_DIR = "model"
LOG_FILE = "train_log.jsonl"


@flax.struct.dataclass
class DiffusionTrainState:
    """Everything training carries: `params` and `ema_params` (flax variable dicts), `opt_state` (optax Adam),
    `step` (int32 scalar: steps done) and `key` (uint32 [2]: the base key; step k uses fold_in(key, k))."""
    params: Any
    ema_params: Any
    opt_state: Any
    step: jax.Array
    key: jax.Array


@flax.struct.dataclass
class TrainedDiffusion:
    """A trained model ready for sampling: EMA `params`, `schedule`, `normalizer` over S+A; `model` rebuilds the
    TemporalUNet from the (static) config."""
    config: DiffusionConfig = flax.struct.field(pytree_node=False)
    obs_dim: int = flax.struct.field(pytree_node=False)
    act_dim: int = flax.struct.field(pytree_node=False)
    params: Any
    schedule: Schedule
    normalizer: Normalizer

    @property
    def model(self) -> TemporalUNet:
        return make_model(self.config, self.obs_dim + self.act_dim)


def make_model(config: DiffusionConfig, transition_dim: int) -> TemporalUNet:
    """The TemporalUNet described by `config` for rows of `transition_dim` = S + A features."""
    return TemporalUNet(horizon=config.horizon, transition_dim=transition_dim, dim=config.dim,
                        dim_mults=config.dim_mults, kernel_size=config.kernel_size, attention=config.attention,
                        conv=config.conv)


def learning_rate_fn(config: DiffusionConfig):
    """`count -> lr`: linear warm-up over `warmup_steps`, then constant, cosine (to 0 at `steps`) or half-cosine
    (to lr/2 at `steps`, the reference's CosineAnnealingLR(T_max = 2 x length) stepped every step)."""
    lr, warmup, total = config.learning_rate, config.warmup_steps, config.steps
    decay_steps = max(total - warmup, 1)

    def schedule(count):
        count = jnp.asarray(count, jnp.float32)
        warm = jnp.minimum(1.0, (count + 1.0) / warmup) if warmup > 0 else 1.0
        progress = jnp.clip((count - warmup) / decay_steps, 0.0, 1.0)
        if config.lr_schedule == "constant":
            decay = 1.0
        elif config.lr_schedule == "cosine":
            decay = 0.5 * (1.0 + jnp.cos(jnp.pi * progress))
        else:
            decay = 0.5 * (1.0 + jnp.cos(0.5 * jnp.pi * progress))
        return lr * warm * decay

    return schedule


def make_optimizer(config: DiffusionConfig) -> optax.GradientTransformation:
    """Adam (betas 0.9/0.999, eps 1e-8, as the reference's torch Adam) on `learning_rate_fn(config)`."""
    return optax.adam(learning_rate_fn(config))


def init_train_state(config: DiffusionConfig, obs_dim: int, act_dim: int, key) -> DiffusionTrainState:
    """Fresh state: params from split(key)[0], base training key split(key)[1], EMA = params, step 0."""
    return _init_train_state(as_prng_key(key), config=config, obs_dim=obs_dim, act_dim=act_dim)


@functools.partial(jax.jit, static_argnames=("config", "obs_dim", "act_dim"))
def _init_train_state(key, *, config, obs_dim, act_dim):
    init_key, train_key = jax.random.split(key)
    model = make_model(config, obs_dim + act_dim)
    params = init_params(model, init_key)
    return DiffusionTrainState(params=params, ema_params=jax.tree.map(jnp.copy, params),
                               opt_state=make_optimizer(config).init(params), step=jnp.zeros((), jnp.int32),
                               key=train_key)


@functools.partial(jax.jit, static_argnames=("config", "obs_dim", "n_steps", "mesh"), donate_argnums=(0,))
def train_block(state: DiffusionTrainState, transitions: Transitions, starts, normalizer: Normalizer, *,
                config: DiffusionConfig, obs_dim: int, n_steps: int, mesh=None):
    """Run `n_steps` training steps as one `lax.scan` -> (new state, per-step losses `[n_steps]`).

    `starts [M]` are the window starts (`window_starts`); `normalizer` is over S+A. The input state is donated.
    `mesh` (default `batch_mesh()`): the devices the minibatch rows `[batch_size, T, S+A]` are split over; ValueError
    unless `config.batch_size` is a multiple of their number.
    """
    mesh = batch_mesh() if mesh is None else check_mesh(mesh)
    check_divisible(config.batch_size, mesh, "DiffusionConfig.batch_size")
    rows, whole = split(mesh), replicated(mesh)
    model = make_model(config, transitions.observations.shape[1] + transitions.actions.shape[1])
    schedule = cosine_schedule(config.n_diffusion_steps)
    tx = make_optimizer(config)
    decay = config.ema_decay

    def step_fn(carry, _):
        params, ema, opt_state, step = carry
        k_index, k_loss = jax.random.split(jax.random.fold_in(state.key, step))
        idx = lax.with_sharding_constraint(jax.random.randint(k_index, (config.batch_size,), 0, starts.shape[0]),
                                           rows)
        x0 = normalizer.normalize(gather_windows(transitions, starts[idx], config.horizon))
        x0 = lax.with_sharding_constraint(x0, rows)  # each device gathers and differentiates its own rows
        value, grads = jax.value_and_grad(loss)(params, model, schedule, config, x0, obs_dim, k_loss)
        updates, opt_state = tx.update(grads, opt_state, params)
        params = optax.apply_updates(params, updates)
        ema = optax.incremental_update(ema, params, decay)  # decay * ema + (1 - decay) * params
        return lax.with_sharding_constraint((params, ema, opt_state, step + 1), whole), value

    carry = (state.params, state.ema_params, state.opt_state, state.step)
    (params, ema, opt_state, step), losses = lax.scan(step_fn, carry, None, length=n_steps,
                                                      unroll=min(config.scan_unroll, n_steps))
    return state.replace(params=params, ema_params=ema, opt_state=opt_state, step=step), losses


def _checkpoint_root(run_dir) -> pathlib.Path:
    return pathlib.Path(run_dir) / CHECKPOINT_DIR


def latest_checkpoint(run_dir):
    """Path of the newest complete checkpoint under `run_dir`, or None."""
    root = _checkpoint_root(run_dir)
    if not root.is_dir():
        return None
    found = sorted((int(p.name.split("_")[1]), p) for p in root.glob("step_*")
                   if p.name.split("_")[1].isdigit() and (p / "manifest.json").exists())
    return found[-1][1] if found else None


def _checkpoint_meta(config: DiffusionConfig, obs_dim: int, act_dim: int, step: int) -> dict:
    return {"diffusion": config.to_dict(), "obs_dim": obs_dim, "act_dim": act_dim, "step": step}


def _save(run_dir, state: DiffusionTrainState, normalizer: Normalizer, config, obs_dim, act_dim) -> None:
    step = int(state.step)
    root = _checkpoint_root(run_dir)
    path = root / f"step_{step:09d}"
    checkpoint.save(path, {"state": jax.device_get(state), "normalizer": jax.device_get(normalizer)},
                    _checkpoint_meta(config, obs_dim, act_dim, step))
    for old in root.glob("step_*"):
        if old != path and old.is_dir():
            shutil.rmtree(old, ignore_errors=True)


def _recorded_config(path, meta: dict) -> dict:
    """The DiffusionConfig fields checkpoint `path` records. A recorded `terminal_padding` (absorbing terminal rows
    in the training windows) is dropped when False, the windows this code trains on; True is a ValueError."""
    recorded = dict(meta.get("diffusion", {}))
    if recorded.pop("terminal_padding", False):
        raise ValueError(f"checkpoint {path} was trained with terminal_padding=True (absorbing terminal rows in its "
                         "windows), which DiffusionConfig no longer has; retrain it")
    return recorded


def _check_compatible(path, meta: dict, config: DiffusionConfig, obs_dim: int, act_dim: int) -> None:
    given = config.to_dict()
    # a field the checkpoint does not record is newer than it: the checkpoint was trained with its default
    stored = {**DiffusionConfig().to_dict(), **_recorded_config(path, meta)}
    diffs = [f"{k}: checkpoint {stored.get(k)!r} vs config {given[k]!r}" for k in given
             if k not in EXECUTION_FIELDS and stored.get(k) != given[k]]
    if diffs:
        raise ValueError(f"checkpoint {path} was trained with a different config ({'; '.join(diffs)}); use another "
                         "run_dir or the original config")
    if (meta.get("obs_dim"), meta.get("act_dim")) != (obs_dim, act_dim):
        raise ValueError(f"checkpoint {path} has obs_dim/act_dim {meta.get('obs_dim')}/{meta.get('act_dim')}, the "
                         f"data has {obs_dim}/{act_dim}")


def _check_same_data(path, stored: Normalizer, normalizer: Normalizer) -> None:
    """ValueError unless the normalizer stored at `path` is the one of the data given (same statistics)."""
    if not (np.allclose(stored.mean, normalizer.mean, rtol=1e-5, atol=1e-6)
            and np.allclose(stored.std, normalizer.std, rtol=1e-5, atol=1e-6)):
        raise ValueError(f"{path} was trained on different data (normalizer statistics differ)")


def _restore_state(path, fresh: DiffusionTrainState, normalizer: Normalizer) -> DiffusionTrainState:
    tree, _ = checkpoint.restore(path, like={"state": fresh, "normalizer": normalizer})
    state = jax.tree.map(jnp.asarray, tree["state"])
    if not np.array_equal(np.asarray(state.key), np.asarray(fresh.key)):
        raise ValueError(f"checkpoint {path} was trained with a different key/seed than the one given")
    _check_same_data(f"checkpoint {path}", tree["normalizer"], normalizer)
    return state


def _block_length(step: int, config: DiffusionConfig, stop: int) -> int:
    end = stop
    if config.checkpoint_every:
        end = min(end, (step // config.checkpoint_every + 1) * config.checkpoint_every)
    return min(config.block_steps, end - step)


def train_diffusion(config: DiffusionConfig, transitions: Transitions, key, *, run_dir=None, resume=False,
                    progress=True, stop_at: int | None = None, mesh=None) -> TrainedDiffusion:
    """Train the diffusion model of `config` on all windows of `transitions` -> TrainedDiffusion (EMA params).

    With `run_dir`, checkpoints are written every `checkpoint_every` steps and at the end; `resume=True`
    continues from the latest one (same config, key and data required, else ValueError) and ends where the
    uninterrupted run would. Without `resume`, a run_dir that already holds a checkpoint is a ValueError.
    `progress`: True (tqdm bar), False, or a callback taking `stitch_jax.progress.ProgressEvent`s (info: loss).
    `stop_at`: stop after min(stop_at, config.steps) steps (a checkpoint is written there when `run_dir` is given),
    with the learning-rate schedule of the whole `config.steps` run: the model of an "anytime" curve, and a later
    call with `resume=True` continues the same run.
    `mesh`: the devices training is data-parallel over (default `stitch_jax.sharding.batch_mesh()`: all of them);
    `config.batch_size` must be a multiple of their number (ValueError otherwise).
    """
    mesh = batch_mesh() if mesh is None else check_mesh(mesh)
    if not isinstance(config, DiffusionConfig):
        raise TypeError(f"train_diffusion: config must be a DiffusionConfig, got {type(config).__name__}")
    if not isinstance(transitions, Transitions):
        raise TypeError(f"train_diffusion: transitions must be a Transitions, got {type(transitions).__name__}")
    if stop_at is not None and (isinstance(stop_at, bool) or not isinstance(stop_at, (int, np.integer))
                                or stop_at < 1):
        raise ValueError(f"train_diffusion: stop_at must be a positive int or None, got {stop_at!r}")
    stop = config.steps if stop_at is None else min(int(stop_at), config.steps)
    check_divisible(config.batch_size, mesh, "DiffusionConfig.batch_size")
    obs_dim, act_dim = transitions.obs_dim, transitions.act_dim
    normalizer = Normalizer.for_transitions(transitions)
    starts = training_window_starts(transitions, config.horizon, config.window_stride, config.windows)
    latest = latest_checkpoint(run_dir) if run_dir is not None else None
    if latest is not None:
        if not resume:
            raise ValueError(f"{run_dir} already holds checkpoint {latest.name}; pass resume=True or use a fresh "
                             "run_dir")
        _check_compatible(latest, checkpoint.restore(latest)[1], config, obs_dim, act_dim)
    state = init_train_state(config, obs_dim, act_dim, key)
    if latest is not None:
        state = _restore_state(latest, state, normalizer)

    state = replicate(state, mesh)
    step = int(state.step)
    device_data = replicate((transitions, jnp.asarray(starts), normalizer), mesh)
    with Progress(progress, total=config.steps, initial=step, unit="step", desc="train diffusion",
                  formats={"loss": "{:.4f}"}, dynamic_ncols=True) as bar:
        while step < stop:
            n = _block_length(step, config, stop)
            started = time.perf_counter()
            state, losses = train_block(state, *device_data, config=config, obs_dim=obs_dim, n_steps=n, mesh=mesh)
            mean_loss = float(np.mean(jax.device_get(losses)))
            rate = n / max(time.perf_counter() - started, 1e-9)
            step += n
            if not np.isfinite(mean_loss):
                raise FloatingPointError(f"diffusion training loss became {mean_loss} in the block ending at step "
                                         f"{step}")
            bar.update(n, loss=mean_loss)
            if run_dir is not None:
                _log(run_dir, {"step": step, "loss": mean_loss, "steps_per_s": rate})
                if step == stop or (config.checkpoint_every and step % config.checkpoint_every == 0):
                    _save(run_dir, state, normalizer, config, obs_dim, act_dim)
    return TrainedDiffusion(config=config, obs_dim=obs_dim, act_dim=act_dim, params=state.ema_params,
                            schedule=cosine_schedule(config.n_diffusion_steps), normalizer=normalizer)


def _log(run_dir, record: dict) -> None:
    log = pathlib.Path(run_dir) / LOG_FILE
    log.parent.mkdir(parents=True, exist_ok=True)
    with log.open("a") as f:
        f.write(json.dumps(record) + "\n")


def _exported_model(run_dir) -> pathlib.Path | None:
    """`run_dir/model/` when it holds a complete exported model (`export_trained_diffusion`), else None."""
    path = pathlib.Path(run_dir) / MODEL_DIR
    return path if (path / "manifest.json").exists() else None


def load_trained_diffusion(run_dir) -> TrainedDiffusion:
    """TrainedDiffusion (EMA params) from the latest checkpoint under `run_dir`, or from the exported model
    `run_dir/model/` (`export_trained_diffusion`) when it holds no checkpoint."""
    path = latest_checkpoint(run_dir)
    exported = path is None
    if exported:
        path = _exported_model(run_dir)
        if path is None:
            raise FileNotFoundError(f"no diffusion checkpoint under {_checkpoint_root(run_dir)} and no exported "
                                    f"model at {pathlib.Path(run_dir) / MODEL_DIR}")
    meta = checkpoint.restore(path)[1]
    config = DiffusionConfig.from_dict(_recorded_config(path, meta))
    obs_dim, act_dim = int(meta["obs_dim"]), int(meta["act_dim"])
    like_state = jax.eval_shape(lambda: init_train_state(config, obs_dim, act_dim, jax.random.PRNGKey(0)))
    like_norm = Normalizer(mean=jnp.zeros(obs_dim + act_dim), std=jnp.ones(obs_dim + act_dim))
    like = {"params": like_state.ema_params} if exported else {"state": like_state}
    tree, _ = checkpoint.restore(path, like={**like, "normalizer": like_norm})
    params = tree["params"] if exported else tree["state"].ema_params
    return TrainedDiffusion(config=config, obs_dim=obs_dim, act_dim=act_dim,
                            params=jax.tree.map(jnp.asarray, params),
                            schedule=cosine_schedule(config.n_diffusion_steps),
                            normalizer=jax.tree.map(jnp.asarray, tree["normalizer"]))


def load_exported_diffusion(run_dir, config: DiffusionConfig, transitions: Transitions) -> TrainedDiffusion | None:
    """The exported model `run_dir/model/` when it is what `train_diffusion(config, transitions, ..., run_dir)`
    would end with (same config, all `config.steps` trained, same data statistics), None when there is none;
    ValueError when there is one from another config, length or dataset."""
    path = _exported_model(run_dir)
    if path is None:
        return None
    meta = checkpoint.restore(path)[1]
    _check_compatible(path, meta, config, transitions.obs_dim, transitions.act_dim)
    if meta.get("step") != config.steps:
        raise ValueError(f"exported model {path} was trained {meta.get('step')} steps, the config asks for "
                         f"{config.steps}")
    model = load_trained_diffusion(run_dir)
    _check_same_data(f"exported model {path}", model.normalizer, Normalizer.for_transitions(transitions))
    return model


def has_trained_diffusion(run_dir) -> bool:
    """Whether `run_dir` holds a training checkpoint or an exported model (what `load_trained_diffusion` reads)."""
    return latest_checkpoint(run_dir) is not None or _exported_model(run_dir) is not None


def export_trained_diffusion(trained: TrainedDiffusion, out_dir, *, step: int | None = None) -> pathlib.Path:
    """Write `trained` (EMA params, normalizer, config) to `out_dir/model/` for sampling only; returns that path.
    `out_dir` must not hold a model already (ValueError). `step`: the training steps it had, kept in the meta."""
    if not isinstance(trained, TrainedDiffusion):
        raise TypeError(f"export_trained_diffusion: expected a TrainedDiffusion, got {type(trained).__name__}")
    path = pathlib.Path(out_dir) / MODEL_DIR
    if path.exists():
        raise ValueError(f"{path} exists already; export to a fresh directory")
    meta = {"diffusion": trained.config.to_dict(), "obs_dim": trained.obs_dim, "act_dim": trained.act_dim,
            "step": step}
    checkpoint.save(path, {"params": jax.device_get(trained.params),
                           "normalizer": jax.device_get(trained.normalizer)}, meta)
    return path


def train_from_config_file(path, run_dir, data=None, *, task_data=None, resume=True,
                           progress=True) -> TrainedDiffusion:
    """Train from a JSON config into `run_dir`, resuming from its latest checkpoint by default.

    The JSON object holds DiffusionConfig fields plus the training data: "data" (an npz path written by
    `stitch_jax.data.save_npz`) or "task", resolved by `task_data(task) -> Transitions` (the CLI passes the
    committed suite's behavior dataset, `stitch_jax.suites.load_suite(task).dataset()`). A `data` argument
    (Transitions or npz path) overrides both. The key is PRNGKey(config.seed).
    """
    from stitch_jax.data.io import load_npz  # h5py behind it: only needed here

    with open(path) as f:
        raw = json.load(f)
    if not isinstance(raw, dict):
        raise ValueError(f"{path}: a config file must hold a JSON object, got {type(raw).__name__}")
    data_path, task = raw.pop("data", None), raw.pop("task", None)
    config = DiffusionConfig.from_dict(raw)
    if data is None and data_path is not None and task is not None:
        raise ValueError(f"{path}: give either \"data\" or \"task\", not both")
    if data is None and task is not None:
        if task_data is None:
            raise ValueError(f"{path}: the config names task {task!r}; pass task_data= to resolve its dataset")
        data = task_data(task)
    data = data_path if data is None else data
    if data is None:
        raise ValueError(f"{path}: no training data: give a \"data\" npz path or a \"task\" in the config, or "
                         "pass data=")
    if not isinstance(data, Transitions):
        if not pathlib.Path(data).exists():
            raise ValueError(f"training data file {data} (from {path}) does not exist")
        data = load_npz(data)
    pathlib.Path(run_dir).mkdir(parents=True, exist_ok=True)
    return train_diffusion(config, data, jax.random.PRNGKey(config.seed), run_dir=run_dir, resume=resume,
                           progress=progress)

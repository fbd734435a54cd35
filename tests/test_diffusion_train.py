"""Diffusion training end to end on a 2-D Gaussian-mixture window dataset (S = 1, A = 1, T = 4), CPU.

One config is shared by every test so the training block compiles once. Known answers: the data distribution
(the sampled model must match its per-dimension mean/std), bit-exact equality of a resumed and an uninterrupted
run, a lossless checkpoint round trip, and the errors for mismatched checkpoints and bad configs.
"""

import json

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from jax import lax

from stitch_jax import checkpoint
from stitch_jax.data.transitions import Transitions
from stitch_jax.data.io import save_npz
from stitch_jax.diffusion.config import DiffusionConfig
from stitch_jax.data.windows import gather_windows, window_starts
from stitch_jax.diffusion.losses import denoise_mean, loss
from stitch_jax.diffusion.train import (DiffusionTrainState, TrainedDiffusion, export_trained_diffusion,
                                        init_train_state, latest_checkpoint, load_trained_diffusion,
                                        train_diffusion, train_from_config_file)
from stitch_jax.diffusion.unet import TemporalUNet

WEIGHT, MEANS, SIGMA = 0.3, np.array([[-2.0, 1.5], [1.5, -1.0]]), 0.4  # mixture of two (s, a) Gaussians
CONFIG = DiffusionConfig(horizon=4, n_diffusion_steps=32, predict_epsilon=False, dim=16, dim_mults=(1,),
                         learning_rate=2e-3, lr_schedule="cosine", warmup_steps=100, batch_size=64, steps=3000,
                         ema_decay=0.99, block_steps=500, checkpoint_every=1500, seed=0)
KEY = jax.random.PRNGKey(0)


def mixture(n, seed):
    rng = np.random.default_rng(seed)
    first = rng.random(n) < WEIGHT
    return np.where(first[:, None], MEANS[0], MEANS[1]) + SIGMA * rng.normal(size=(n, 2))


def make_transitions(n=4000, episode=50, seed=0):
    x = mixture(n, seed)
    term = np.zeros(n, bool)
    term[episode - 1::episode] = True
    return Transitions(x[:, :1], x[:, 1:], np.zeros(n), x[:, :1], term, np.zeros(n, bool))


@pytest.fixture(scope="module")
def data():
    return make_transitions()


@pytest.fixture(scope="module")
def run(data, tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("uninterrupted")
    return run_dir, train_diffusion(CONFIG, data, KEY, run_dir=run_dir, progress=False)


@jax.jit
def sample_unguided(diffusion: TrainedDiffusion, cond_states, key):
    """Plain ancestral DDPM sampling with row 0's state inpainted: `cond_states [n, S]` raw -> `[n, T, S+A]` raw."""
    model, sch, s_dim = diffusion.model, diffusion.schedule, diffusion.obs_dim
    n = cond_states.shape[0]
    c = diffusion.normalizer.take(0, s_dim).normalize(cond_states)
    k0, key = jax.random.split(key)
    x = jax.random.normal(k0, (n, diffusion.config.horizon, s_dim + diffusion.act_dim)).at[:, 0, :s_dim].set(c)

    def body(x, inputs):
        t, k = inputs
        mean, std = denoise_mean(model, diffusion.params, sch, x, jnp.full((n,), t),
                                 diffusion.config.predict_epsilon)
        x = mean + jnp.where(t > 0, std, 0.0) * jax.random.normal(k, x.shape)
        return x.at[:, 0, :s_dim].set(c), None

    steps = diffusion.config.n_diffusion_steps
    x, _ = lax.scan(body, x, (jnp.arange(steps - 1, -1, -1), jax.random.split(key, steps)))
    return diffusion.normalizer.unnormalize(x)


def test_trained_model_reproduces_mixture_statistics(run, data):
    _, trained = run
    assert isinstance(trained.model, TemporalUNet)
    out = np.asarray(sample_unguided(trained, jnp.asarray(data.observations[:2000]), jax.random.PRNGKey(1)))
    assert out.shape == (2000, 4, 2)
    np.testing.assert_allclose(out[:, 0, 0], data.observations[:2000, 0], atol=1e-5)  # conditioning kept
    ref = mixture(400_000, seed=1)
    generated = {"state": out[:, 1:, 0].ravel(), "action": out[:, :, 1].ravel()}
    # tolerance: means within 0.1 standard deviations and stds within 8% of the mixture's (std ~1.65 and ~1.21);
    # an untrained or collapsed model misses by far more. Each generated set has 6000-8000 draws.
    for dim, (name, values) in enumerate(generated.items()):
        assert abs(values.mean() - ref[:, dim].mean()) < 0.1 * ref[:, dim].std(), name
        assert values.std() == pytest.approx(ref[:, dim].std(), rel=0.08), name
    # the two modes keep their weights (30 % of states near -2)
    assert np.mean(generated["state"] < -0.25) == pytest.approx(WEIGHT, abs=0.04)


def test_loss_decreases(run, data):
    run_dir, trained = run
    log = [json.loads(line) for line in (run_dir / "train_log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in log] == list(range(500, 3001, 500))
    assert log[-1]["loss"] < log[0]["loss"] and all(r["steps_per_s"] > 0 for r in log)
    # the same windows and noise draws: the trained (EMA) model's loss is far below the initial model's
    starts = window_starts(data, CONFIG.horizon)[::8]
    x0 = trained.normalizer.normalize(gather_windows(data, starts, CONFIG.horizon))
    eval_loss = jax.jit(lambda params: loss(params, trained.model, trained.schedule, CONFIG, x0, 1,
                                            jax.random.PRNGKey(3)))
    initial = init_train_state(CONFIG, 1, 1, KEY).params
    assert float(eval_loss(trained.params)) < 0.5 * float(eval_loss(initial))


def test_checkpoint_round_trip(run):
    run_dir, trained = run
    path = latest_checkpoint(run_dir)
    assert path.name == "step_000003000"
    assert [p.name for p in (run_dir / "checkpoints").iterdir()] == [path.name]  # older ones removed
    loaded = load_trained_diffusion(run_dir)
    assert loaded.config == CONFIG and (loaded.obs_dim, loaded.act_dim) == (1, 1)
    for a, b in zip(jax.tree_util.tree_leaves((trained.params, trained.normalizer, trained.schedule)),
                    jax.tree_util.tree_leaves((loaded.params, loaded.normalizer, loaded.schedule))):
        np.testing.assert_array_equal(a, b)
    raw, meta = checkpoint.restore(path)
    assert meta["step"] == 3000 and meta["diffusion"] == CONFIG.to_dict()
    assert int(raw["state"]["step"]) == 3000
    assert set(raw["state"]) == set(DiffusionTrainState.__dataclass_fields__)
    assert np.asarray(raw["state"]["key"]).dtype == np.uint32
    assert not jax.tree_util.tree_all(jax.tree.map(np.array_equal, raw["state"]["params"],
                                                   raw["state"]["ema_params"]))


class Interrupted(Exception):
    pass


def test_resume_equals_uninterrupted_run(run, data, tmp_path, monkeypatch):
    run_dir, trained = run
    real_save = checkpoint.save

    def save_then_crash(*args, **kwargs):
        real_save(*args, **kwargs)
        raise Interrupted

    monkeypatch.setattr(checkpoint, "save", save_then_crash)
    with pytest.raises(Interrupted):
        train_diffusion(CONFIG, data, KEY, run_dir=tmp_path, progress=False)
    monkeypatch.setattr(checkpoint, "save", real_save)
    assert latest_checkpoint(tmp_path).name == "step_000001500"
    resumed = train_diffusion(CONFIG, data, KEY, run_dir=tmp_path, resume=True, progress=False)
    for a, b in zip(jax.tree_util.tree_leaves(trained.params), jax.tree_util.tree_leaves(resumed.params)):
        np.testing.assert_array_equal(a, b)
    full, _ = checkpoint.restore(latest_checkpoint(run_dir))
    again, _ = checkpoint.restore(latest_checkpoint(tmp_path))
    for a, b in zip(jax.tree_util.tree_leaves(full), jax.tree_util.tree_leaves(again)):  # params, opt state, ...
        np.testing.assert_array_equal(a, b)


def test_stop_at_then_resume_equals_uninterrupted_run(run, data, tmp_path):
    run_dir, trained = run
    early = train_diffusion(CONFIG, data, KEY, run_dir=tmp_path, progress=False, stop_at=1000)
    assert latest_checkpoint(tmp_path).name == "step_000001000"  # stopped off the checkpoint grid, saved there
    assert not jax.tree_util.tree_all(jax.tree.map(np.array_equal, early.params, trained.params))
    resumed = train_diffusion(CONFIG, data, KEY, run_dir=tmp_path, resume=True, progress=False)
    for a, b in zip(jax.tree_util.tree_leaves(trained.params), jax.tree_util.tree_leaves(resumed.params)):
        np.testing.assert_array_equal(a, b)
    with pytest.raises(ValueError, match="stop_at"):
        train_diffusion(CONFIG, data, KEY, progress=False, stop_at=0)


def test_resume_of_finished_run_from_config_file(run, data, tmp_path):
    run_dir, trained = run
    npz = tmp_path / "gmm.npz"
    save_npz(npz, data)
    cfg_path = tmp_path / "gmm.json"
    cfg_path.write_text(json.dumps({**CONFIG.to_dict(), "data": str(npz)}))
    again = train_from_config_file(cfg_path, run_dir, progress=False)  # already at `steps`: nothing to train
    for a, b in zip(jax.tree_util.tree_leaves(trained.params), jax.tree_util.tree_leaves(again.params)):
        np.testing.assert_array_equal(a, b)


def test_resume_mismatches_raise(run, data):
    run_dir, _ = run
    with pytest.raises(ValueError, match="learning_rate"):
        train_diffusion(CONFIG.replace(learning_rate=1e-3), data, KEY, run_dir=run_dir, resume=True)
    with pytest.raises(ValueError, match="different key"):
        train_diffusion(CONFIG, data, jax.random.PRNGKey(7), run_dir=run_dir, resume=True)
    with pytest.raises(ValueError, match="different data"):
        train_diffusion(CONFIG, make_transitions(seed=5), KEY, run_dir=run_dir, resume=True)
    with pytest.raises(ValueError, match="resume=True"):
        train_diffusion(CONFIG, data, KEY, run_dir=run_dir)
    with pytest.raises(ValueError, match="obs_dim"):
        x = mixture(4000, 0)
        wide = Transitions(x, x[:, 1:], np.zeros(4000), x, np.arange(4000) % 50 == 49, np.zeros(4000, bool))
        train_diffusion(CONFIG, wide, KEY, run_dir=run_dir, resume=True)


def test_a_checkpoint_recording_terminal_padding_loads_only_when_it_was_off(run, tmp_path):
    """Checkpoint metadata may record `terminal_padding`: False (the windows trained on here) loads as without it,
    True is an error naming it."""
    import shutil

    run_dir, trained = run
    for padded in (False, True):
        copy = tmp_path / f"padded_{padded}"
        shutil.copytree(run_dir, copy)
        config_file = latest_checkpoint(copy) / "config.json"
        meta = json.loads(config_file.read_text())
        config_file.write_text(json.dumps({**meta, "diffusion": {**meta["diffusion"], "terminal_padding": padded}}))
        if padded:
            with pytest.raises(ValueError, match="trained with terminal_padding=True"):
                load_trained_diffusion(copy)
        else:
            assert load_trained_diffusion(copy).config == trained.config


@pytest.mark.parametrize("changes, match", [
    (dict(horizon=6, dim_mults=(1, 2, 4)), "divisible"),
    (dict(horizon=1, dim_mults=(1,)), "horizon"),
    (dict(lr_schedule="linear"), "lr_schedule"),
    (dict(ema_decay=1.0), "ema_decay"),
    (dict(batch_size=0), "batch_size"),
    (dict(learning_rate=-1.0), "learning_rate"),
    (dict(predict_epsilon=1), "predict_epsilon"),
    (dict(steps=1.5), "steps"),
    (dict(dim=12), "divisible by 8"),
    (dict(conv="fft"), "conv"),
])
def test_bad_config_raises(changes, match):
    with pytest.raises(ValueError, match=match):
        DiffusionConfig(**changes)


def test_config_dict_and_json_round_trip(tmp_path):
    d = CONFIG.to_dict()
    assert json.loads(json.dumps(d)) == d and DiffusionConfig.from_dict(d) == CONFIG
    path = tmp_path / "c.json"
    path.write_text(json.dumps({**d, "batch_sz": 3}))
    with pytest.raises(ValueError, match="batch_sz"):
        DiffusionConfig.from_json(path)
    path.write_text(json.dumps(d))
    assert DiffusionConfig.from_json(path) == CONFIG
    with pytest.raises(ValueError, match=r"unknown DiffusionConfig fields \['terminal_padding'\]"):
        DiffusionConfig.from_dict({**d, "terminal_padding": False})


def test_config_file_without_data_raises(tmp_path):
    path = tmp_path / "c.json"
    path.write_text(json.dumps(CONFIG.to_dict()))
    with pytest.raises(ValueError, match="no training data"):
        train_from_config_file(path, tmp_path / "run")
    path.write_text(json.dumps({**CONFIG.to_dict(), "data": "x.npz", "task": "pendulum"}))
    with pytest.raises(ValueError, match="not both"):
        train_from_config_file(path, tmp_path / "run")
    path.write_text(json.dumps({**CONFIG.to_dict(), "data": str(tmp_path / "missing.npz")}))
    with pytest.raises(ValueError, match="does not exist"):
        train_from_config_file(path, tmp_path / "run")


def test_train_diffusion_type_errors(data):
    with pytest.raises(TypeError, match="DiffusionConfig"):
        train_diffusion(CONFIG.to_dict(), data, KEY)
    with pytest.raises(TypeError, match="Transitions"):
        train_diffusion(CONFIG, np.zeros((10, 2)), KEY)


@pytest.mark.parametrize("decay", [0.0, 0.5, 0.9, 0.99, 0.995, 0.999])
def test_optax_incremental_update_is_the_hand_written_ema_bit_for_bit(decay):
    """train_block's EMA, optax.incremental_update(ema, params, decay), equals decay*e + (1-decay)*p to the bit
    (the swapped form incremental_update(params, ema, 1 - decay) does not: XLA fuses the sum in the other order)."""
    keys = jax.random.split(jax.random.PRNGKey(3), 2)
    params = {"w": jax.random.normal(keys[0], (64, 3)), "b": jnp.linspace(-3.0, 3.0, 7)}
    ema = {"w": jax.random.normal(keys[1], (64, 3)), "b": jnp.linspace(5.0, -1.0, 7)}
    want = jax.jit(lambda p, e: jax.tree.map(lambda e, p: decay * e + (1.0 - decay) * p, e, p))(params, ema)
    got = jax.jit(lambda p, e: optax.incremental_update(e, p, decay))(params, ema)
    for w, g in zip(jax.tree.leaves(want), jax.tree.leaves(got)):
        np.testing.assert_array_equal(np.asarray(g), np.asarray(w))


def test_exported_model_loads_like_the_run_dir(run, tmp_path):
    run_dir, trained = run
    from stitch_jax.cli import main
    main(["export-denoiser", str(run_dir), str(tmp_path / "slim")])
    loaded = load_trained_diffusion(tmp_path / "slim")
    assert loaded.config == CONFIG and (loaded.obs_dim, loaded.act_dim) == (1, 1)
    for a, b in zip(jax.tree_util.tree_leaves((trained.params, trained.normalizer, trained.schedule)),
                    jax.tree_util.tree_leaves((loaded.params, loaded.normalizer, loaded.schedule))):
        np.testing.assert_array_equal(a, b)
    assert checkpoint.restore(tmp_path / "slim" / "model")[1]["step"] == 3000
    size = lambda d: sum(f.stat().st_size for f in d.rglob("*") if f.is_file())  # noqa: E731
    assert size(tmp_path / "slim") < 0.4 * size(latest_checkpoint(run_dir))
    with pytest.raises(ValueError, match="exists already"):
        export_trained_diffusion(loaded, tmp_path / "slim")
    with pytest.raises(FileNotFoundError, match="no exported model"):
        load_trained_diffusion(tmp_path / "empty")


def test_export_denoiser_complete_refuses_an_unfinished_run(run, tmp_path, monkeypatch):
    """--complete exports a run whose latest checkpoint is at the config's last step and refuses one short of it
    (here the checkpoint's step read back as 2999 of 3000), writing nothing."""
    run_dir, _ = run
    from stitch_jax.cli import main
    main(["export-denoiser", "--complete", str(run_dir), str(tmp_path / "done")])
    assert checkpoint.restore(tmp_path / "done" / "model")[1]["step"] == CONFIG.steps
    restore = checkpoint.restore

    def short_restore(*args, **kwargs):
        state, meta = restore(*args, **kwargs)
        return state, {**meta, "step": CONFIG.steps - 1}

    monkeypatch.setattr(checkpoint, "restore", short_restore)
    with pytest.raises(SystemExit, match=f"at step {CONFIG.steps - 1} of {CONFIG.steps}"):
        main(["export-denoiser", "--complete", str(run_dir), str(tmp_path / "short")])
    assert not (tmp_path / "short").exists()

import h5py
import numpy as np
import pytest

from stitch_jax.data import Transitions, load_d4rl_hdf5, load_minari, load_npz, save_npz


def _random_transitions(rng, n=12, S=3, A=2):
    obs = rng.normal(size=(n, S)).astype(np.float32)
    terminals = np.zeros(n, bool)
    terminals[4] = True
    timeouts = np.zeros(n, bool)
    timeouts[9] = True
    return Transitions(obs, rng.uniform(-1, 1, (n, A)), rng.normal(size=n), rng.normal(size=(n, S)),
                       terminals, timeouts)


def test_npz_round_trip_is_exact(tmp_path):
    tr = _random_transitions(np.random.default_rng(0))
    save_npz(tmp_path / "d.npz", tr)
    back = load_npz(tmp_path / "d.npz")
    for name in ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts"):
        np.testing.assert_array_equal(getattr(back, name), getattr(tr, name))
    assert [p.name for p in tmp_path.iterdir()] == ["d.npz"]


def test_npz_missing_field_is_named(tmp_path):
    np.savez(tmp_path / "bad.npz", observations=np.ones((2, 2)))
    with pytest.raises(ValueError, match="missing arrays.*actions"):
        load_npz(tmp_path / "bad.npz")


def test_d4rl_layout_with_metadata_and_derived_next_observations(tmp_path):
    rng = np.random.default_rng(1)
    n, S, A = 10, 3, 2
    obs = rng.normal(size=(n, S)).astype(np.float32)
    terminals = np.zeros(n, bool)
    terminals[3] = True
    timeouts = np.zeros(n, bool)
    timeouts[7] = True
    with h5py.File(tmp_path / "d4rl.hdf5", "w") as f:
        f["observations"], f["actions"] = obs, rng.normal(size=(n, A)).astype(np.float32)
        f["rewards"], f["terminals"], f["timeouts"] = rng.normal(size=n), terminals, timeouts
        f["metadata/policy/fc0/weight"] = np.ones((4, S))
        f["metadata/algorithm"] = "SAC"
    tr, meta = load_d4rl_hdf5(tmp_path / "d4rl.hdf5")
    assert len(tr) == n and tr.obs_dim == S and tr.act_dim == A
    np.testing.assert_array_equal(tr.next_observations[:3], obs[1:4])
    np.testing.assert_array_equal(tr.next_observations[4:7], obs[5:8])
    np.testing.assert_array_equal(tr.episodes().lengths, [4, 4, 2])
    assert meta["policy/fc0/weight"].shape == (4, S) and meta["algorithm"] == b"SAC"


def test_d4rl_uses_stored_next_observations(tmp_path):
    tr = _random_transitions(np.random.default_rng(2))
    with h5py.File(tmp_path / "d.hdf5", "w") as f:
        for name in ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts"):
            f[name] = getattr(tr, name)
    back, meta = load_d4rl_hdf5(tmp_path / "d.hdf5")
    np.testing.assert_array_equal(back.next_observations, tr.next_observations)
    assert meta == {}


def test_d4rl_missing_key_and_nan(tmp_path):
    with h5py.File(tmp_path / "a.hdf5", "w") as f:
        f["observations"] = np.ones((3, 2))
    with pytest.raises(ValueError, match="missing keys.*actions"):
        load_d4rl_hdf5(tmp_path / "a.hdf5")
    with h5py.File(tmp_path / "b.hdf5", "w") as f:
        obs = np.ones((3, 2))
        obs[2, 1] = np.nan
        f["observations"], f["actions"], f["rewards"], f["terminals"] = obs, np.ones((3, 1)), np.ones(3), np.zeros(3)
    with pytest.raises(ValueError, match="observations has a non-finite value .* at index 2"):
        load_d4rl_hdf5(tmp_path / "b.hdf5")


def _write_minari(root, episodes):
    (root / "data").mkdir(parents=True)
    with h5py.File(root / "data" / "main_data.hdf5", "w") as f:
        for i, (obs, act, rew, term, trunc) in enumerate(episodes):
            g = f.create_group(f"episode_{i}")
            g["observations"], g["actions"], g["rewards"] = obs, act, rew
            g["terminations"], g["truncations"] = term, trunc


def test_minari_layout(tmp_path):
    rng = np.random.default_rng(3)
    eps = []
    for length, terminated in [(5, True), (3, False), (4, False)]:
        term = np.zeros(length, bool)
        trunc = np.zeros(length, bool)
        (term if terminated else trunc)[-1] = True
        eps.append((rng.normal(size=(length + 1, 2)), rng.normal(size=(length, 1)), rng.normal(size=length),
                    term, trunc))
    eps[2][4][-1] = False  # an episode ended by neither flag still stays its own episode
    _write_minari(tmp_path / "ds", eps)
    tr = load_minari(tmp_path / "ds")
    assert len(tr) == 12
    np.testing.assert_array_equal(tr.episodes().lengths, [5, 3, 4])
    np.testing.assert_allclose(tr.next_observations[:5], eps[0][0][1:], rtol=1e-6)
    np.testing.assert_allclose(tr.observations[5:8], eps[1][0][:-1], rtol=1e-6)
    assert tr.terminals[4] and tr.timeouts[7] and tr.timeouts[11]


def test_minari_observation_length_mismatch(tmp_path):
    _write_minari(tmp_path / "ds", [(np.ones((3, 2)), np.ones((3, 1)), np.ones(3), np.zeros(3), np.zeros(3))])
    with pytest.raises(ValueError, match="observations must be one longer than actions"):
        load_minari(tmp_path / "ds")
    with pytest.raises(ValueError, match="no Minari data file"):
        load_minari(tmp_path)

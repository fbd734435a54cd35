import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from stitch_jax import checkpoint


@flax.struct.dataclass
class State:
    params: dict
    step: jnp.ndarray


def _tree(seed=0):
    k1, k2 = jax.random.split(jax.random.PRNGKey(seed))
    return State(params={"dense": {"w": jax.random.normal(k1, (3, 4)), "b": jnp.zeros(4)},
                         "layers": [jax.random.normal(k2, (2,)), jnp.arange(3, dtype=jnp.int32)]},
                 step=jnp.asarray(7, jnp.int32))


def test_round_trip_is_bit_exact_with_like(tmp_path):
    tree = _tree()
    checkpoint.save(tmp_path / "ck", tree, {"lr": 3e-4, "dims": [1, 2]})
    back, config = checkpoint.restore(tmp_path / "ck", like=_tree(seed=1))
    assert config == {"lr": 3e-4, "dims": [1, 2]}
    assert isinstance(back, State)
    for a, b in zip(jax.tree_util.tree_leaves(tree), jax.tree_util.tree_leaves(back)):
        assert np.asarray(a).dtype == b.dtype
        np.testing.assert_array_equal(np.asarray(a), b)


def test_restore_without_like_gives_nested_dicts_and_lists(tmp_path):
    checkpoint.save(tmp_path / "ck", {"a": {"w": np.ones((2, 2))}, "b": [np.zeros(1), np.ones(2)]}, {})
    back, _ = checkpoint.restore(tmp_path / "ck")
    assert set(back) == {"a", "b"} and isinstance(back["b"], list)
    np.testing.assert_array_equal(back["b"][1], np.ones(2))


def test_shape_mismatch_names_the_leaf(tmp_path):
    checkpoint.save(tmp_path / "ck", _tree(), {})
    other = _tree().replace(params={"dense": {"w": jnp.zeros((3, 5)), "b": jnp.zeros(4)},
                                    "layers": [jnp.zeros(2), jnp.zeros(3, jnp.int32)]})
    with pytest.raises(ValueError, match=r"leaf .*\['dense'\]\['w'\] has shape \(3, 4\), expected \(3, 5\)"):
        checkpoint.restore(tmp_path / "ck", like=other)
    with pytest.raises(ValueError, match="has 5 leaves but the `like` tree has 1"):
        checkpoint.restore(tmp_path / "ck", like={"x": jnp.zeros(1)})


def test_overwrite_and_no_half_written_checkpoint(tmp_path, monkeypatch):
    checkpoint.save(tmp_path / "ck", {"x": np.ones(2)}, {"v": 1})
    checkpoint.save(tmp_path / "ck", {"x": np.full(2, 2.0)}, {"v": 2})
    back, config = checkpoint.restore(tmp_path / "ck")
    assert config == {"v": 2} and back["x"][0] == 2.0

    def fail(*args, **kwargs):
        raise RuntimeError("disk full")

    monkeypatch.setattr(checkpoint.ocp.PyTreeCheckpointer, "save", fail)
    with pytest.raises(RuntimeError, match="disk full"):
        checkpoint.save(tmp_path / "new", {"x": np.ones(2)}, {})
    with pytest.raises(RuntimeError, match="disk full"):
        checkpoint.save(tmp_path / "ck", {"x": np.ones(2)}, {"v": 3})
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ck"]
    assert checkpoint.restore(tmp_path / "ck")[1] == {"v": 2}


def test_missing_checkpoint_and_bad_config(tmp_path):
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        checkpoint.restore(tmp_path / "nope")
    with pytest.raises(TypeError, match="JSON-serialisable"):
        checkpoint.save(tmp_path / "ck", {"x": np.ones(1)}, {"f": object()})


def test_zero_size_leaves_round_trip(tmp_path):
    """MJX env states hold zero-size arrays (no contacts), which orbax alone refuses to save."""
    tree = {"contact": np.zeros((4, 0, 3), np.float32), "x": np.arange(3.0, dtype=np.float32),
            "empty_int": np.zeros((0,), np.int32)}
    checkpoint.save(tmp_path / "c", tree, {})
    got, _ = checkpoint.restore(tmp_path / "c", like=tree)
    for k in tree:
        assert got[k].shape == tree[k].shape and got[k].dtype == tree[k].dtype
    np.testing.assert_array_equal(got["x"], tree["x"])

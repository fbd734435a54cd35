import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from stitch_jax.data import Normalizer, Transitions, gather_windows, window_starts


def make(lengths, flags, S=2, A=1):
    """Episodes of the given lengths; `flags[i]` is 'terminal', 'timeout' or None (unflagged trailing one)."""
    n = sum(lengths)
    obs = np.arange(n * S, dtype=np.float32).reshape(n, S)
    act = -np.arange(n * A, dtype=np.float32).reshape(n, A)
    terminals, timeouts = np.zeros(n, bool), np.zeros(n, bool)
    end = 0
    for length, flag in zip(lengths, flags):
        end += length
        if flag == "terminal":
            terminals[end - 1] = True
        elif flag == "timeout":
            timeouts[end - 1] = True
    return Transitions(obs, act, np.ones(n), obs + 1, terminals, timeouts)


def test_episodes_split_on_flags_and_trailing_unflagged():
    tr = make([4, 2, 5, 3], ["terminal", "timeout", "terminal", None])
    ep = tr.episodes()
    np.testing.assert_array_equal(ep.lengths, [4, 2, 5, 3])
    np.testing.assert_array_equal(ep.starts, [0, 4, 6, 11])
    assert ep.observations.shape == (4, 5, 2) and ep.actions.shape == (4, 5, 1) and ep.rewards.shape == (4, 5)
    np.testing.assert_array_equal(ep.mask.sum(1), ep.lengths)
    np.testing.assert_array_equal(ep.observations[2, :5], tr.observations[6:11])
    assert (ep.observations[1, 2:] == 0).all()
    assert ep.terminals[0, 3] and ep.timeouts[1, 1] and not ep.terminals[3].any()


def test_window_counts_include_episode_end_and_skip_short_episodes():
    tr = make([4, 2, 5, 3], ["terminal", "timeout", "terminal", None])
    starts = window_starts(tr, T=3)
    # episode lengths 4, 2 (too short), 5, 3 -> 2 + 0 + 3 + 1 windows, each ending at or before the episode end
    np.testing.assert_array_equal(starts, [0, 1, 6, 7, 8, 11])
    assert starts.dtype == np.int32
    np.testing.assert_array_equal(window_starts(tr, T=3, stride=2), [0, 6, 8, 11])
    assert len(window_starts(tr, T=1)) == len(tr)


def test_windows_never_cross_episodes():
    tr = make([4, 2, 5, 3], ["terminal", "timeout", "terminal", None])
    starts, T = window_starts(tr, T=3), 3
    episode_of = np.repeat(np.arange(4), [4, 2, 5, 3])
    for s in starts:
        assert len(set(episode_of[s:s + T])) == 1


def test_gather_windows_rows_are_state_then_action_and_jit():
    tr = make([6], ["terminal"], S=2, A=1)
    w = jax.jit(gather_windows, static_argnums=2)(tr, jnp.array([0, 3]), 3)
    assert w.shape == (2, 3, 3)
    np.testing.assert_array_equal(w[1, 0], np.concatenate([tr.observations[3], tr.actions[3]]))
    np.testing.assert_array_equal(w[1, 2], np.concatenate([tr.observations[5], tr.actions[5]]))


def test_no_window_fits_is_a_clear_error():
    tr = make([2, 3], ["terminal", "timeout"])
    with pytest.raises(ValueError, match="no window of T=4.*longest episode has 3"):
        window_starts(tr, T=4)
    with pytest.raises(ValueError, match="positive integer"):
        window_starts(tr, T=0)


@pytest.mark.parametrize("field, value, message", [
    ("observations", np.ones((5, 2, 1)), "observations must have 2 dims"),
    ("actions", np.ones((4, 1)), "actions has 4 rows but observations has 5"),
    ("rewards", np.ones(6), "rewards has 6 rows"),
    ("next_observations", np.ones((5, 3)), "next_observations has dim 3"),
    ("terminals", np.zeros(3, bool), "terminals has 3 rows"),
])
def test_bad_shapes_name_the_field(field, value, message):
    fields = dict(observations=np.ones((5, 2)), actions=np.ones((5, 1)), rewards=np.ones(5),
                  next_observations=np.ones((5, 2)), terminals=np.zeros(5, bool), timeouts=np.zeros(5, bool))
    fields[field] = value
    with pytest.raises(ValueError, match=message):
        Transitions(**fields)


@pytest.mark.parametrize("field", ["observations", "actions", "rewards", "next_observations"])
def test_non_finite_values_name_field_and_first_index(field):
    fields = dict(observations=np.ones((5, 2)), actions=np.ones((5, 1)), rewards=np.ones(5),
                  next_observations=np.ones((5, 2)), terminals=np.zeros(5, bool), timeouts=np.zeros(5, bool))
    bad = fields[field].copy()
    bad[3] = np.nan
    bad[4] = np.inf
    fields[field] = bad
    with pytest.raises(ValueError, match=f"Transitions.{field} has a non-finite value .* at index 3"):
        Transitions(**fields)


def test_empty_dataset_is_rejected():
    with pytest.raises(ValueError, match="at least one transition"):
        Transitions(np.ones((0, 2)), np.ones((0, 1)), np.ones(0), np.ones((0, 2)), np.zeros(0), np.zeros(0))


def test_transitions_is_a_pytree_and_concatenates():
    a, b = make([3], ["terminal"]), make([2], [None])
    leaves = jax.tree_util.tree_leaves(a)
    assert len(leaves) == 6
    both = Transitions.concatenate([a, b])
    assert len(both) == 5
    np.testing.assert_array_equal(both.episodes().lengths, [3, 2])


@settings(max_examples=40, deadline=None)
@given(hnp.arrays(np.float32, hnp.array_shapes(min_dims=2, max_dims=2, min_side=1, max_side=20),
                  elements=st.floats(-1e4, 1e4, width=32)))
def test_normalizer_round_trip(x):
    norm = Normalizer.fit(x)
    z = norm.normalize(x)
    back = np.asarray(norm.unnormalize(z))
    np.testing.assert_allclose(back, x, rtol=1e-5, atol=1e-5 * (1 + np.abs(x).max()))
    assert np.all(np.asarray(norm.std) >= 1e-6)


def test_normalizer_z_scores_and_constant_dims():
    x = np.stack([np.arange(10.0), np.full(10, 3.0)], axis=1)
    norm = Normalizer.fit(x)
    z = np.asarray(norm.normalize(x))
    np.testing.assert_allclose(z[:, 0].mean(), 0, atol=1e-6)
    np.testing.assert_allclose(z[:, 0].std(), 1, atol=1e-5)
    np.testing.assert_allclose(z[:, 1], 0)
    np.testing.assert_allclose(np.asarray(norm.std)[1], 1e-6)
    assert norm.take(0, 1).mean.shape == (1,)
    jitted = jax.jit(lambda n, v: n.unnormalize(n.normalize(v)))(norm, jnp.asarray(x))
    np.testing.assert_allclose(jitted, x, atol=1e-5)


def test_normalizer_rejects_nan_and_bad_shapes():
    with pytest.raises(ValueError, match="non-finite value at row 1"):
        Normalizer.fit(np.array([[0.0], [np.nan]]))
    with pytest.raises(ValueError, match=r"\[N, D\]"):
        Normalizer.fit(np.ones(3))

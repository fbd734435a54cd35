"""Progress reporting: callbacks see every chunk, tqdm stays the default, bad arguments are named."""

import io

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from stitch_jax.policies.bc import fit_minibatch
from stitch_jax.progress import Progress, ProgressEvent


def test_callback_receives_cumulative_counts_and_info():
    events = []
    with Progress(events.append, total=10, initial=2, desc="loop", formats={"loss": "{:.2f}"}) as bar:
        bar.update(3, loss=0.5)
        bar.update(5)
    assert events == [ProgressEvent("loop", 5, 10, {"loss": 0.5}), ProgressEvent("loop", 10, 10, {})]
    assert bar.bar is None


def test_bool_gives_a_tqdm_bar_with_formatted_postfix():
    out = io.StringIO()
    with Progress(True, total=4, desc="loud", formats={"loss": "{:.2f}"}, file=out) as bar:
        bar.update(4, loss=0.123456)
    assert bar.done == 4 and "loud" in out.getvalue() and "4/4" in out.getvalue()
    assert "loss=0.12" in out.getvalue() and "0.123" not in out.getvalue()
    with Progress(False, total=4, desc="quiet") as bar:
        bar.update(4)
    assert bar.bar.disable and bar.done == 4
    with pytest.raises(TypeError, match="progress must be a bool or a callable"):
        Progress("yes", total=1, desc="x")


def test_fit_minibatch_reports_each_segment_to_a_callback():
    events = []
    loss = lambda p, batch, _k: jnp.sum((p - batch[0].mean(0)) ** 2)  # noqa: E731
    data = (np.ones((6, 2), np.float32),)
    fit_minibatch(loss, jnp.zeros(2), data, jax.random.PRNGKey(0), steps=1001, batch_size=2, learning_rate=0.1,
                  progress=events.append, desc="fit")
    assert [(e.desc, e.done, e.total) for e in events] == [("fit", 1, 3), ("fit", 2, 3), ("fit", 3, 3)]

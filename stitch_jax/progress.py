"""Progress of training loops: a callback receiving `ProgressEvent`s, or (the default) a tqdm bar.

Every training loop takes `progress`: True (a tqdm bar, as always), False (silent) or a callable
`fn(ProgressEvent) -> None` called after each chunk of work, e.g. to log to a file or a dashboard.
"""

import dataclasses
from typing import Any, Callable, Union

from tqdm.auto import tqdm


@dataclasses.dataclass(frozen=True)
class ProgressEvent:
    """`done` of `total` units (steps, epochs, ...) of the loop called `desc`; `info`: its latest figures."""

    desc: str
    done: int
    total: int
    info: dict


ProgressArg = Union[bool, Callable[[ProgressEvent], Any]]


class Progress:
    """A loop's reporter: `update(n, **info)` after each chunk of `n` units, `close()` at the end (or `with`).

    `progress` as in the module doc; `formats` maps an info name to the format of its tqdm postfix
    (e.g. `{"loss": "{:.4f}"}`); extra keyword arguments go to `tqdm`.
    """

    def __init__(self, progress: ProgressArg, *, total: int, desc: str, initial: int = 0, unit: str = "it",
                 formats: dict | None = None, **bar_kwargs):
        if not (isinstance(progress, bool) or callable(progress)):
            raise TypeError(f"progress must be a bool or a callable taking a ProgressEvent, got {progress!r}")
        self.callback = None if isinstance(progress, bool) else progress
        self.desc, self.total, self.done, self.formats = desc, int(total), int(initial), dict(formats or {})
        self.bar = None
        if self.callback is None:
            self.bar = tqdm(total=total, initial=initial, unit=unit, desc=desc, disable=not progress, **bar_kwargs)

    def update(self, n: int, **info) -> None:
        self.done += int(n)
        if self.callback is not None:
            self.callback(ProgressEvent(self.desc, self.done, self.total, info))
            return
        self.bar.update(n)
        if info:
            self.bar.set_postfix({k: self.formats.get(k, "{}").format(v) for k, v in info.items()}, refresh=False)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

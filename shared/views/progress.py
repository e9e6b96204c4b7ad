"""Progress bars for the long offline commands (`teleop tune`, `teleop compare`, `teleop bench --gaps` and
`--scaling`, scripts/stability_map.py, scripts/fault_matrix.py): one line on stderr with a count, the rate
and an ETA, drawn by tqdm (a well-kept library, not a hand-written bar).

Quiet unless stderr is a terminal: piped or redirected output (tests, CI, `2> log`) stays exactly as it
was, and ``--quiet`` silences it on a terminal too. ``TELEOP_PROGRESS=1`` forces it on (``0`` off), e.g.
to watch a run whose stderr goes to a file.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Iterable, Iterator
from typing import IO, Self, TypeVar

from tqdm import tqdm

T = TypeVar("T")


def enabled(quiet: bool = False, stream: IO[str] | None = None, force: bool | None = None) -> bool:
    """Whether to draw: ``force`` if given, else TELEOP_PROGRESS if set, else stderr is a TTY and not quiet."""
    if force is not None:
        return force
    env = os.environ.get("TELEOP_PROGRESS")
    if env in ("0", "1"):
        return env == "1"
    s = stream if stream is not None else sys.stderr
    return not quiet and bool(getattr(s, "isatty", lambda: False)())


def progress(items: Iterable[T], total: int | None = None, desc: str = "", *, quiet: bool = False,
             unit: str = "it", stream: IO[str] | None = None, force: bool | None = None) -> Iterator[T]:
    """``items`` unchanged, with a one-line bar "desc: 40%|####  | 412/1026 [00:31<00:47, 13.1it/s]" on
    ``stream`` (default stderr) while they are consumed; nothing is written when not ``enabled``."""
    s = stream if stream is not None else sys.stderr
    if not enabled(quiet, s, force):
        yield from items
        return
    if total is None and hasattr(items, "__len__"):
        total = len(items)  # type: ignore[arg-type]
    bar = tqdm(items, total=total, desc=desc, unit=unit, file=s, leave=True, dynamic_ncols=True,
               mininterval=0.5, smoothing=0.1)
    try:
        yield from bar
    finally:
        bar.close()


class _Silent:
    """The bar's interface when nothing is drawn."""

    def update(self, n: int = 1) -> None:
        pass

    def close(self) -> None:
        pass

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        pass


def counter(total: int | None, desc: str = "", *, quiet: bool = False, unit: str = "it",
            stream: IO[str] | None = None, force: bool | None = None) -> tqdm | _Silent:
    """A bar advanced by hand (``with counter(n, "designs") as bar: ... bar.update(k)``), for work done in
    unequal pieces (chunks of designs, runs of several cases); silent when not ``enabled``."""
    s = stream if stream is not None else sys.stderr
    if not enabled(quiet, s, force):
        return _Silent()
    return tqdm(total=total, desc=desc, unit=unit, file=s, leave=True, dynamic_ncols=True, mininterval=0.5,
                smoothing=0.1)


def note(text: str, stream: IO[str] | None = None) -> None:
    """A line on ``stream`` (default stderr) that does not break a bar being drawn there (tqdm.write)."""
    tqdm.write(text, file=stream if stream is not None else sys.stderr)
    (stream if stream is not None else sys.stderr).flush()

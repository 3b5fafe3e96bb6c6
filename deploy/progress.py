"""A progress bar for long work (tqdm on stderr), silent when asked or when not a terminal."""

from __future__ import annotations

import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager

__all__ = ["progress_bar"]


@contextmanager
def progress_bar(total: int, label: str, quiet: bool) -> Iterator[Callable[[int, int], None]]:
    """Yields `update(done, total)`; draws a bar unless `quiet` or stderr is not a terminal."""
    if quiet or not sys.stderr.isatty():
        yield lambda done, total: None
        return
    from tqdm import tqdm

    with tqdm(total=total, desc=label, unit="frame", file=sys.stderr, leave=False) as bar:

        def update(done: int, _total: int) -> None:
            bar.update(done + 1 - bar.n)

        yield update

"""A progress bar for long work (tqdm on stderr), silent when asked or when not a terminal."""

from __future__ import annotations

import sys
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from contextlib import contextmanager
from typing import TypeVar

__all__ = ["map_with_progress", "progress_bar"]

_T = TypeVar("_T")
_R = TypeVar("_R")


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


def map_with_progress(
    fn: Callable[[_T], _R], items: Sequence[_T], label: str, quiet: bool, workers: int = 1
) -> list[_R]:
    """`[fn(x) for x in items]` in order, in this process (`workers` <= 1) or in a pool of
    `workers` processes (`fn` and the items must pickle), with a bar of items done."""
    out: list[_R] = []
    with progress_bar(len(items), label, quiet) as bar:
        if workers <= 1:
            for i, x in enumerate(items):
                out.append(fn(x))
                bar(i, len(items))
        else:
            with ProcessPoolExecutor(max_workers=workers) as pool:
                for i, r in enumerate(pool.map(fn, items)):
                    out.append(r)
                    bar(i, len(items))
    return out

"""Spatial cells for radius-limited delivery: which cell a position is in, and which to listen to.

This module owns the cell geometry of the broadcast radius R (docs/architecture.md, "Broadcast
radius"): an agent publishes on the key of the cell it is in and subscribes to the 27 cells
around its own; the receiver then applies the exact distance check `within_radius`. With cells
of size `cell_size_for(R)` >= R, every peer within R of the receiver is in one of those 27
cells, so the transport never loses an in-radius message to the cell scheme. The frame is ENU,
lengths in metres. Pure: numpy and the standard library only; no zenoh, no I/O, no clocks.
"""

from __future__ import annotations

import math
from typing import Final, overload

import numpy as np
import numpy.typing as npt

from protocol.errors import ConfigError

__all__ = ["CELL_MARGIN", "Cell", "cell_of", "cell_size_for", "neighbour_cells", "within_radius"]

Cell = tuple[int, int, int]

# Cells are made this much (relative) larger than R: `floor(x / size)` and the distance check
# both round, and a peer exactly R away on a cell boundary could otherwise land two cells off.
# 1e-6 covers positions up to about 1e9 R from the origin and costs nothing measurable.
CELL_MARGIN: Final = 1e-6
_LIMIT: Final = 2.0**62  # cell indices must fit in int64


def cell_size_for(radius_m: float) -> float:
    """Cell edge (m) for broadcast radius `radius_m`: R, enlarged by `CELL_MARGIN`."""
    if isinstance(radius_m, bool) or not isinstance(radius_m, int | float):
        raise ConfigError("radius_m", "finite number > 0", radius_m)
    if not (math.isfinite(radius_m) and radius_m > 0):
        raise ConfigError("radius_m", "finite number > 0", radius_m)
    return float(radius_m) * (1.0 + CELL_MARGIN)


@overload
def cell_of(pos_m: tuple[float, ...] | list[float], cell_size_m: float) -> Cell: ...
@overload
def cell_of(pos_m: np.ndarray, cell_size_m: float) -> Cell | np.ndarray: ...


def cell_of(
    pos_m: tuple[float, ...] | list[float] | np.ndarray, cell_size_m: float
) -> Cell | np.ndarray:
    """The cell of `pos_m`: floor(pos / size) per axis.

    A (3,) position gives a tuple of 3 Python ints; (N, 3) positions give an (N, 3) int64
    array. Raises `ValueError` for a non-finite position or one too far out for int64 cells.
    """
    if not (math.isfinite(cell_size_m) and cell_size_m > 0):
        raise ConfigError("cell_size_m", "finite number > 0", cell_size_m)
    pos = np.asarray(pos_m, dtype=np.float64)
    if pos.shape[-1:] != (3,) or pos.ndim not in (1, 2):
        raise ValueError(f"pos_m: expected shape (3,) or (N, 3), got {pos.shape}")
    with np.errstate(over="ignore", invalid="ignore"):  # reported below, not warned
        q = np.floor(pos / cell_size_m)
    if not np.isfinite(q).all() or (np.abs(q) >= _LIMIT).any():
        raise ValueError("pos_m: positions must be finite and within 2**62 cells of the origin")
    cells = q.astype(np.int64)
    if pos.ndim == 1:
        return (int(cells[0]), int(cells[1]), int(cells[2]))
    return cells


def neighbour_cells(cell: tuple[int, int, int]) -> list[Cell]:
    """The 27 cells around `cell`, itself included, in (dx, dy, dz) lexicographic order.

    `cell` is at index 13, the middle of the list.
    """
    cx, cy, cz = (int(c) for c in cell)
    return [
        (cx + dx, cy + dy, cz + dz) for dx in (-1, 0, 1) for dy in (-1, 0, 1) for dz in (-1, 0, 1)
    ]


def within_radius(a: npt.ArrayLike, b: npt.ArrayLike, radius_m: float) -> bool:
    """True when positions `a` and `b` (3,), metres, are at most `radius_m` apart."""
    d = np.asarray(a, dtype=np.float64) - np.asarray(b, dtype=np.float64)
    return bool(float(d @ d) <= radius_m * radius_m)

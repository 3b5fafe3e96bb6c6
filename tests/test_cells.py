"""Spatial cells: the 27 cells around a receiver hold every peer within the broadcast radius."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import assume, example, given, settings
from hypothesis import strategies as st

from protocol.cells import cell_of, cell_size_for, neighbour_cells, within_radius
from protocol.errors import ConfigError


def test_cell_of_is_floor_division() -> None:
    assert cell_of((0.0, 0.0, 0.0), 10.0) == (0, 0, 0)
    assert cell_of((9.99, 10.0, -0.01), 10.0) == (0, 1, -1)
    assert cell_of((-10.0, -10.01, 25.0), 10.0) == (-1, -2, 2)
    assert all(type(c) is int for c in cell_of((1.0, 2.0, 3.0), 1.0))


def test_cell_of_batch() -> None:
    pos = np.array([[0.0, 0.0, 0.0], [9.99, 10.0, -0.01], [-10.0, -10.01, 25.0]])
    cells = cell_of(pos, 10.0)
    assert isinstance(cells, np.ndarray) and cells.dtype == np.int64
    assert cells.tolist() == [[0, 0, 0], [0, 1, -1], [-1, -2, 2]]
    assert [cell_of(tuple(p), 10.0) for p in pos] == [tuple(c) for c in cells.tolist()]
    assert cell_of(np.zeros((0, 3)), 1.0).shape == (0, 3)  # type: ignore[union-attr]


def test_cell_of_refuses_bad_input() -> None:
    with pytest.raises(ConfigError):
        cell_of((0.0, 0.0, 0.0), 0.0)
    with pytest.raises(ConfigError):
        cell_of((0.0, 0.0, 0.0), math.nan)
    with pytest.raises(ValueError):
        cell_of((0.0, math.nan, 0.0), 1.0)
    with pytest.raises(ValueError):
        cell_of((0.0, 1e300, 0.0), 1e-10)
    with pytest.raises(ValueError):
        cell_of((0.0, 0.0), 1.0)


def test_neighbour_cells() -> None:
    around = neighbour_cells((5, -2, 0))
    assert len(around) == 27 == len(set(around))
    assert around[13] == (5, -2, 0)
    assert around[0] == (4, -3, -1) and around[-1] == (6, -1, 1)
    assert all(max(abs(a - b) for a, b in zip(c, (5, -2, 0), strict=True)) <= 1 for c in around)


def test_cell_size_for() -> None:
    assert cell_size_for(50.0) >= 50.0
    assert cell_size_for(50.0) == pytest.approx(50.0, rel=1e-5)
    for bad in (0.0, -1.0, math.inf, math.nan, True, "50"):
        with pytest.raises(ConfigError):
            cell_size_for(bad)  # type: ignore[arg-type]


def test_within_radius() -> None:
    assert within_radius((0.0, 0.0, 0.0), (3.0, 4.0, 0.0), 5.0)
    assert not within_radius((0.0, 0.0, 0.0), (3.0, 4.0, 0.01), 5.0)
    assert within_radius(np.array([1.0, 1.0, 1.0]), np.array([1.0, 1.0, 1.0]), 0.0)


coord = st.floats(min_value=-1e5, max_value=1e5, allow_nan=False)
radius = st.floats(min_value=0.01, max_value=1e4, allow_nan=False)
unit = st.floats(min_value=-1.0, max_value=1.0, allow_nan=False)


@settings(max_examples=1000)
@given(
    st.tuples(coord, coord, coord),
    st.tuples(unit, unit, unit),
    st.floats(min_value=0.0, max_value=1.0) | st.just(1.0),
    radius,
)
@example((0.0, 0.0, 0.0), (1.0, 0.0, 0.0), 1.0, 1.0)
@example((-1e-300, 0.0, 0.0), (1.0, 0.0, 0.0), 1.0, 1.0)
@example((-5e-17, 0.0, 0.0), (1.0, 0.0, 0.0), 1.0, 1.0)
def test_every_peer_within_radius_is_in_the_27_cells(
    receiver: tuple[float, float, float],
    direction: tuple[float, float, float],
    fraction: float,
    radius_m: float,
) -> None:
    norm = math.sqrt(sum(d * d for d in direction))
    assume(norm > 1e-6)
    offset = [d / norm * fraction * radius_m for d in direction]
    peer = tuple(r + o for r, o in zip(receiver, offset, strict=True))
    assume(within_radius(receiver, peer, radius_m))
    size = cell_size_for(radius_m)
    assert cell_of(peer, size) in neighbour_cells(cell_of(receiver, size))


@settings(max_examples=500)
@given(st.integers(-(10**6), 10**6), st.integers(0, 2), radius, st.integers(1, 8))
def test_peers_straddling_a_cell_boundary_at_exactly_radius(
    k: int, axis: int, radius_m: float, ulps: int
) -> None:
    """The adversarial case: receiver just below a cell edge, peer exactly R further on."""
    size = cell_size_for(radius_m)
    x = k * size
    for _ in range(ulps):
        x = math.nextafter(x, -math.inf)
    receiver = [0.0, 0.0, 0.0]
    receiver[axis] = x
    peer = list(receiver)
    peer[axis] = x + radius_m
    assume(within_radius(receiver, peer, radius_m))
    assert cell_of(tuple(peer), size) in neighbour_cells(cell_of(tuple(receiver), size))


@given(st.lists(st.tuples(coord, coord, coord), min_size=1, max_size=20), radius)
def test_batch_equals_per_position(points: list[tuple[float, float, float]], r: float) -> None:
    size = cell_size_for(r)
    batch = cell_of(np.array(points), size)
    assert [tuple(c) for c in batch.tolist()] == [cell_of(p, size) for p in points]  # type: ignore[union-attr]

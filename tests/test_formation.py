"""agent.formation: Eqs 4-13 with exact offsets, spacings and triangle layers."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.distance import pdist

from agent.formation import (
    circle_offsets,
    line_offsets,
    rotation_z,
    slot_offsets,
    to_world,
    triangle_layer,
    triangle_offsets,
)
from protocol.scenario import LineAxis, Shape

TOL = 1e-9


def _line(n: int, spacing_m: float, axis: LineAxis = LineAxis.LATERAL) -> np.ndarray:
    return line_offsets(np.arange(n), np.full(n, n), spacing_m, axis)


def _circle(n: int, spacing_m: float) -> np.ndarray:
    return circle_offsets(np.arange(n), np.full(n, n), spacing_m)


# --------------------------------------------------------------------------- Eq 4: line


def test_line_single_agent_sits_at_centre() -> None:
    np.testing.assert_array_equal(_line(1, 6.0), [[0.0, 0.0, 0.0]])


def test_line_two_agents_at_plus_minus_half_spacing_lateral() -> None:
    np.testing.assert_allclose(_line(2, 6.0), [[0.0, -3.0, 0.0], [0.0, 3.0, 0.0]], atol=0)


def test_line_five_agents_lateral_exact() -> None:
    expected = np.zeros((5, 3))
    expected[:, 1] = [-12.0, -6.0, 0.0, 6.0, 12.0]
    np.testing.assert_allclose(_line(5, 6.0), expected, atol=0)


def test_line_five_agents_longitudinal_uses_forward_axis() -> None:
    expected = np.zeros((5, 3))
    expected[:, 0] = [-5.0, -2.5, 0.0, 2.5, 5.0]
    np.testing.assert_allclose(_line(5, 2.5, LineAxis.LONGITUDINAL), expected, atol=0)


def test_line_lateral_is_default_axis() -> None:
    np.testing.assert_array_equal(
        line_offsets(np.arange(3), np.full(3, 3), 4.0), _line(3, 4.0, LineAxis.LATERAL)
    )


# --------------------------------------------------------------------------- Eqs 5-6: circle


@pytest.mark.parametrize("n", range(2, 19))
def test_circle_radius_is_half_spacing_over_sin_pi_over_n(n: int) -> None:
    spacing = 6.0
    radius = np.linalg.norm(_circle(n, spacing), axis=1)
    np.testing.assert_allclose(radius, (spacing / 2.0) / np.sin(np.pi / n), rtol=1e-12)


@pytest.mark.parametrize("n", range(2, 19))
def test_circle_neighbour_spacing_is_exactly_d(n: int) -> None:
    spacing = 6.0
    pts = _circle(n, spacing)
    gaps = np.linalg.norm(pts - np.roll(pts, -1, axis=0), axis=1)
    np.testing.assert_allclose(gaps, spacing, atol=TOL)
    assert pdist(pts).min() == pytest.approx(spacing, abs=TOL)


def test_circle_slot_zero_is_forward_and_single_agent_at_centre() -> None:
    np.testing.assert_allclose(_circle(4, 6.0)[0], [3.0 * np.sqrt(2.0), 0.0, 0.0], rtol=1e-12)
    np.testing.assert_array_equal(_circle(1, 6.0), [[0.0, 0.0, 0.0]])


def test_circle_centroid_at_origin() -> None:
    np.testing.assert_allclose(_circle(7, 5.0).mean(axis=0), 0.0, atol=TOL)


# --------------------------------------------------------------------------- Eqs 7-13: triangle


def test_triangle_layers_of_slots_0_to_18() -> None:
    layer, idx = triangle_layer(np.arange(19))
    np.testing.assert_array_equal(layer, [1] * 3 + [2] * 6 + [3] * 9 + [4])
    np.testing.assert_array_equal(idx, [0, 1, 2, 0, 1, 2, 3, 4, 5, 0, 1, 2, 3, 4, 5, 6, 7, 8, 0])


def test_triangle_layer_sizes_are_3_6_9_12() -> None:
    layer, _ = triangle_layer(np.arange(30))
    np.testing.assert_array_equal(np.bincount(layer)[1:], [3, 6, 9, 12])


def test_triangle_layer_one_is_three_vertices_at_distance_d() -> None:
    d = 6.0
    angles = np.deg2rad([0.0, 120.0, 240.0])
    expected = np.stack([d * np.cos(angles), d * np.sin(angles), np.zeros(3)], -1)
    np.testing.assert_allclose(triangle_offsets(np.arange(3), d), expected, atol=TOL)


def test_triangle_layer_two_vertex_and_edge_midpoint() -> None:
    d = 6.0
    v0 = np.array([2 * d, 0.0, 0.0])
    v1 = 2 * d * np.array([np.cos(2 * np.pi / 3), np.sin(2 * np.pi / 3), 0.0])
    # Slot 3 is layer 2, Id 0: the vertex of side 0; slot 6 is Id 3: side 0, halfway to side 1.
    off = triangle_offsets(np.array([3, 6]), d)
    np.testing.assert_allclose(off, [v0, (v0 + v1) / 2.0], atol=TOL)


def test_triangle_of_three_has_spacing_sqrt3_d() -> None:
    d = 6.0
    np.testing.assert_allclose(pdist(triangle_offsets(np.arange(3), d)), np.sqrt(3) * d, atol=TOL)


@pytest.mark.parametrize("n", range(4, 31))
def test_triangle_min_spacing_is_exactly_d(n: int) -> None:
    d = 6.0
    assert pdist(triangle_offsets(np.arange(n), d)).min() == pytest.approx(d, abs=TOL)


@pytest.mark.parametrize("n", [3, 9, 18])
def test_complete_triangle_centroid_at_origin(n: int) -> None:
    np.testing.assert_allclose(triangle_offsets(np.arange(n), 6.0).mean(axis=0), 0.0, atol=TOL)


# --------------------------------------------------------------------------- all shapes


@pytest.mark.parametrize("shape", list(Shape))
@pytest.mark.parametrize("axis", list(LineAxis))
def test_every_shape_is_horizontal(shape: Shape, axis: LineAxis) -> None:
    n = 17
    off = slot_offsets(shape, np.arange(n), np.full(n, n), 6.0, axis)
    assert off.shape == (n, 3)
    np.testing.assert_array_equal(off[:, 2], 0.0)


@pytest.mark.parametrize(
    ("shape", "expected"),
    [(Shape.LINE, _line), (Shape.CIRCLE, _circle)],
)
def test_slot_offsets_dispatches(
    shape: Shape, expected: Callable[[int, float], np.ndarray]
) -> None:
    np.testing.assert_array_equal(
        slot_offsets(shape, np.arange(6), np.full(6, 6), 4.0), expected(6, 4.0)
    )


def test_slot_offsets_dispatches_triangle() -> None:
    np.testing.assert_array_equal(
        slot_offsets(Shape.TRIANGLE, np.arange(6), np.full(6, 6), 4.0),
        triangle_offsets(np.arange(6), 4.0),
    )


def test_slot_offsets_rejects_unknown_shape() -> None:
    with pytest.raises(ValueError, match="unknown formation shape"):
        slot_offsets("hexagon", np.arange(2), np.full(2, 2), 4.0)  # type: ignore[arg-type]


# --------------------------------------------------------------------------- frames


def test_rotation_z_90_degrees_exact() -> None:
    np.testing.assert_allclose(
        rotation_z(np.array([np.pi / 2])),
        [[[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]],
        atol=1e-15,
    )


def test_to_world_90_degrees_maps_local_x_to_world_y() -> None:
    centre = np.array([[10.0, 20.0, 30.0], [10.0, 20.0, 30.0]])
    local = np.array([[2.0, 0.0, 0.0], [0.0, 3.0, 1.0]])
    world = to_world(centre, np.array([np.pi / 2, np.pi / 2]), local)
    np.testing.assert_allclose(world, [[10.0, 22.0, 30.0], [7.0, 20.0, 31.0]], atol=1e-12)


def test_to_world_zero_heading_is_translation() -> None:
    centre = np.array([[1.0, 2.0, 3.0]])
    local = np.array([[4.0, -5.0, 6.0]])
    np.testing.assert_array_equal(to_world(centre, np.zeros(1), local), [[5.0, -3.0, 9.0]])


def test_to_world_preserves_pairwise_spacing() -> None:
    off = _circle(6, 6.0)
    world = to_world(np.full((6, 3), 7.0), np.full(6, 0.7), off)
    np.testing.assert_allclose(pdist(world), pdist(off), atol=TOL)


# --------------------------------------------------------------------------- properties

counts = st.integers(2, 60)
spacings = st.floats(0.5, 50.0, allow_nan=False, allow_infinity=False)


@settings(max_examples=60, deadline=None)
@given(n=counts, d=spacings, axis=st.sampled_from(list(LineAxis)))
def test_line_min_spacing_is_d(n: int, d: float, axis: LineAxis) -> None:
    assert pdist(_line(n, d, axis)).min() == pytest.approx(d, abs=1e-9)


@settings(max_examples=60, deadline=None)
@given(n=counts, d=spacings)
def test_circle_min_spacing_is_d(n: int, d: float) -> None:
    assert pdist(_circle(n, d)).min() == pytest.approx(d, abs=1e-9)

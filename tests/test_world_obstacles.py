"""world.obstacles and world.sensor: exact distances, surface invariants, configs, sensing."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol.errors import ConfigError
from protocol.scenario import ObstacleConfig, ObstacleKind
from world.obstacles import (
    Box,
    Cylinder,
    Obstacle,
    ObstacleField,
    Sphere,
    Union,
    obstacle_from_config,
    paper_cross,
)
from world.sensor import sense

R2 = math.sqrt(2.0)
H = math.sqrt(0.5)


def check(obs: Obstacle, point: tuple[float, ...], closest: tuple[float, ...], dist: float) -> None:
    p = np.array([point])
    np.testing.assert_allclose(obs.closest_point(p), [closest], atol=1e-12)
    np.testing.assert_allclose(obs.signed_distance(p), [dist], atol=1e-12)


# --- boxes ---------------------------------------------------------------------------------------

BOX = Box((0.0, 0.0, 0.0), (2.0, 4.0, 6.0))  # half extents 1, 2, 3


@pytest.mark.parametrize(
    ("point", "closest", "dist"),
    [
        ((3.0, 0.0, 0.0), (1.0, 0.0, 0.0), 2.0),  # face
        ((3.0, 5.0, 0.0), (1.0, 2.0, 0.0), math.sqrt(13.0)),  # edge
        ((3.0, 5.0, 7.0), (1.0, 2.0, 3.0), math.sqrt(29.0)),  # corner
        ((-0.5, -3.0, 1.0), (-0.5, -2.0, 1.0), 1.0),  # negative face
        ((0.5, 0.0, 0.0), (1.0, 0.0, 0.0), -0.5),  # inside, nearest the +x face
        ((0.0, 0.0, -2.5), (0.0, 0.0, -3.0), -0.5),  # inside, nearest the -z face
        ((0.0, 0.0, 0.0), (1.0, 0.0, 0.0), -1.0),  # centre: the thinnest axis, + side
        ((1.0, 0.5, 0.5), (1.0, 0.5, 0.5), 0.0),  # on the surface
    ],
)
def test_box_axis_aligned(
    point: tuple[float, ...], closest: tuple[float, ...], dist: float
) -> None:
    check(BOX, point, closest, dist)


BOX_90 = Box((10.0, 0.0, 0.0), (2.0, 4.0, 6.0), yaw_deg=90.0)  # world half extents 2, 1, 3


@pytest.mark.parametrize(
    ("point", "closest", "dist"),
    [
        ((10.0, 3.0, 0.0), (10.0, 1.0, 0.0), 2.0),
        ((13.0, 0.0, 0.0), (12.0, 0.0, 0.0), 1.0),
        ((10.0, 0.0, 0.0), (10.0, 1.0, 0.0), -1.0),
    ],
)
def test_box_rotated_90(point: tuple[float, ...], closest: tuple[float, ...], dist: float) -> None:
    check(BOX_90, point, closest, dist)


BOX_45 = Box((0.0, 0.0, 0.0), (2.0, 2.0, 2.0), yaw_deg=45.0)


@pytest.mark.parametrize(
    ("point", "closest", "dist"),
    [
        ((3.0, 0.0, 0.0), (R2, 0.0, 0.0), 3.0 - R2),  # toward a corner
        ((1.0, 1.0, 0.0), (H, H, 0.0), R2 - 1.0),  # toward a face
        ((0.0, 0.0, 5.0), (0.0, 0.0, 1.0), 4.0),  # above
    ],
)
def test_box_rotated_45(point: tuple[float, ...], closest: tuple[float, ...], dist: float) -> None:
    check(BOX_45, point, closest, dist)


def test_box_bounds() -> None:
    lo, hi = BOX_90.bounds()
    np.testing.assert_allclose(lo, [8.0, -1.0, -3.0], atol=1e-12)
    np.testing.assert_allclose(hi, [12.0, 1.0, 3.0], atol=1e-12)
    lo, hi = BOX_45.bounds()
    np.testing.assert_allclose(hi, [R2, R2, 1.0])


# --- spheres and cylinders -----------------------------------------------------------------------

SPHERE = Sphere((1.0, 2.0, 3.0), 2.0)


@pytest.mark.parametrize(
    ("point", "closest", "dist"),
    [
        ((1.0, 2.0, 8.0), (1.0, 2.0, 5.0), 3.0),
        ((4.0, 6.0, 3.0), (1.0 + 1.2, 2.0 + 1.6, 3.0), 3.0),
        ((1.0, 2.0, 2.5), (1.0, 2.0, 1.0), -1.5),
        ((1.0, 2.0, 3.0), (1.0, 2.0, 5.0), -2.0),  # centre: toward +z
    ],
)
def test_sphere(point: tuple[float, ...], closest: tuple[float, ...], dist: float) -> None:
    check(SPHERE, point, closest, dist)


CYL = Cylinder((0.0, 0.0, 0.0), radius_m=2.0, height_m=4.0)


@pytest.mark.parametrize(
    ("point", "closest", "dist"),
    [
        ((5.0, 0.0, 2.0), (2.0, 0.0, 2.0), 3.0),  # side
        ((3.0, 4.0, 2.0), (1.2, 1.6, 2.0), 3.0),  # side, diagonal
        ((1.0, 0.0, 7.0), (1.0, 0.0, 4.0), 3.0),  # top
        ((0.0, 1.0, -2.0), (0.0, 1.0, 0.0), 2.0),  # bottom
        ((0.0, 0.0, 6.0), (0.0, 0.0, 4.0), 2.0),  # on the axis, above
        ((5.0, 0.0, 8.0), (2.0, 0.0, 4.0), 5.0),  # rim
        ((1.5, 0.0, 2.0), (2.0, 0.0, 2.0), -0.5),  # inside, near the side
        ((0.0, 0.5, 3.5), (0.0, 0.5, 4.0), -0.5),  # inside, near the top
        ((0.5, 0.0, 0.25), (0.5, 0.0, 0.0), -0.25),  # inside, near the bottom
        ((0.0, 0.0, 2.0), (2.0, 0.0, 2.0), -2.0),  # centre on the axis: toward +x
    ],
)
def test_cylinder(point: tuple[float, ...], closest: tuple[float, ...], dist: float) -> None:
    check(CYL, point, closest, dist)


def test_cylinder_bounds() -> None:
    lo, hi = Cylinder((1.0, 2.0, 3.0), 2.0, 4.0).bounds()
    np.testing.assert_allclose(lo, [-1.0, 0.0, 3.0])
    np.testing.assert_allclose(hi, [3.0, 4.0, 7.0])


# --- unions: the paper's cross -------------------------------------------------------------------

CROSS = paper_cross((0.0, 0.0, 0.0))  # bar A 34 x 10 x 4, bar B 10 x 50 x 4


@pytest.mark.parametrize(
    ("point", "closest", "dist"),
    [
        ((0.0, 0.0, 9.0), (0.0, 0.0, 2.0), 7.0),  # above the centre: z - 2
        ((8.0, 20.0, 0.0), (5.0, 20.0, 0.0), 3.0),  # beside the long bar
        ((20.0, 0.0, 0.0), (17.0, 0.0, 0.0), 3.0),  # beyond the end of the short bar
        ((0.0, 28.0, 0.0), (0.0, 25.0, 0.0), 3.0),  # beyond the end of the long bar
        ((8.0, 8.0, 0.0), (8.0, 5.0, 0.0), 3.0),  # in the notch: tie, first part
        ((0.0, 20.0, 0.0), (0.0, 20.0, 2.0), -2.0),  # inside the long bar
        ((0.0, 0.0, 0.0), (0.0, 0.0, 2.0), -2.0),  # centre
    ],
)
def test_cross(point: tuple[float, ...], closest: tuple[float, ...], dist: float) -> None:
    check(CROSS, point, closest, dist)


@pytest.mark.parametrize("z", [2.5, 10.0, 30.0])
def test_cross_above_centre_is_z_minus_2(z: float) -> None:
    cross = paper_cross((51.0, 0.0, 20.0))
    d = cross.signed_distance(np.array([[51.0, 0.0, 20.0 + z]]))
    np.testing.assert_allclose(d, [z - 2.0])


def test_cross_bounds_are_the_paper_extent() -> None:
    lo, hi = paper_cross((51.0, 0.0, 20.0)).bounds()
    np.testing.assert_allclose(hi - lo, [34.0, 50.0, 4.0])
    np.testing.assert_allclose((hi + lo) / 2.0, [51.0, 0.0, 20.0])


# --- properties ----------------------------------------------------------------------------------

finite = st.floats(-30.0, 30.0, allow_nan=False, allow_infinity=False)
size = st.floats(0.5, 20.0, allow_nan=False, allow_infinity=False)
vec = st.tuples(finite, finite, finite)

boxes = st.builds(Box, vec, st.tuples(size, size, size), st.floats(-180.0, 180.0))
spheres = st.builds(Sphere, vec, size)
cylinders = st.builds(Cylinder, vec, size, size)
primitives = st.one_of(boxes, spheres, cylinders)
points = st.lists(vec, min_size=1, max_size=8).map(np.array)


@settings(max_examples=200, deadline=None)
@given(obs=primitives, p=points)
def test_primitive_closest_point_is_on_surface(obs: Obstacle, p: np.ndarray) -> None:
    q = obs.closest_point(p)
    np.testing.assert_allclose(obs.signed_distance(q), 0.0, atol=1e-9)
    np.testing.assert_allclose(
        np.linalg.norm(p - q, axis=1), np.abs(obs.signed_distance(p)), atol=1e-9
    )


@settings(max_examples=100, deadline=None)
@given(parts=st.lists(primitives, min_size=1, max_size=3), p=points)
def test_union_outside_closest_point_is_exact(parts: list[Obstacle], p: np.ndarray) -> None:
    union = Union(tuple(parts))
    d = union.signed_distance(p)
    q = union.closest_point(p)
    outside = d > 1e-6
    np.testing.assert_allclose(union.signed_distance(q[outside]), 0.0, atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(p - q, axis=1)[outside], d[outside], atol=1e-9)
    assert np.all(np.isfinite(q))


@settings(max_examples=100, deadline=None)
@given(obs=primitives)
def test_no_nan_at_centres(obs: Obstacle) -> None:
    lo, hi = obs.bounds()
    centre = (lo + hi) / 2.0
    base = np.array([centre[0], centre[1], lo[2]])
    p = np.stack([centre, base])
    q = obs.closest_point(p)
    assert np.all(np.isfinite(q))
    assert np.all(np.isfinite(obs.signed_distance(p)))
    np.testing.assert_allclose(obs.signed_distance(q), 0.0, atol=1e-9)


# --- configs -------------------------------------------------------------------------------------


def test_from_config_each_kind() -> None:
    box = obstacle_from_config(
        ObstacleConfig(ObstacleKind.BOX, centre_m=(1, 2, 3), size_m=(2, 4, 6), yaw_deg=30)
    )
    assert box == Box((1.0, 2.0, 3.0), (2.0, 4.0, 6.0), 30.0)
    sphere = obstacle_from_config(ObstacleConfig(ObstacleKind.SPHERE, radius_m=2.5))
    assert sphere == Sphere((0.0, 0.0, 0.0), 2.5)
    cyl = obstacle_from_config(ObstacleConfig(ObstacleKind.CYLINDER, radius_m=2, height_m=9))
    assert cyl == Cylinder((0.0, 0.0, 0.0), 2.0, 9.0)
    union = obstacle_from_config(
        ObstacleConfig(
            ObstacleKind.UNION,
            parts=(
                ObstacleConfig(ObstacleKind.SPHERE, radius_m=1.0),
                ObstacleConfig(ObstacleKind.BOX, centre_m=(5, 0, 0)),
            ),
        )
    )
    assert union == Union((Sphere((0, 0, 0), 1.0), Box((5, 0, 0), (1, 1, 1))))


@pytest.mark.parametrize(
    ("cfg", "path"),
    [
        (ObstacleConfig(ObstacleKind.SPHERE, radius_m=-1.0), "obs.radius_m"),
        (ObstacleConfig(ObstacleKind.CYLINDER, height_m=0.0), "obs.height_m"),
        (ObstacleConfig(ObstacleKind.BOX, size_m=(1.0, -1.0, 1.0)), "obs.size_m"),
        (ObstacleConfig(ObstacleKind.BOX, centre_m=(0.0, math.nan, 0.0)), "obs.centre_m[1]"),
        (ObstacleConfig(ObstacleKind.UNION), "obs.parts"),
        (
            ObstacleConfig(
                ObstacleKind.UNION, parts=(ObstacleConfig(ObstacleKind.SPHERE, radius_m=0.0),)
            ),
            "obs.parts[0].radius_m",
        ),
    ],
)
def test_from_config_rejects_bad_values(cfg: ObstacleConfig, path: str) -> None:
    with pytest.raises(ConfigError) as err:
        obstacle_from_config(cfg, "obs")
    assert err.value.path == path


# --- the field and the sensor --------------------------------------------------------------------

FIELD = ObstacleField((Sphere((10.0, 0.0, 0.0), 1.0), BOX, CROSS))


def test_field_shapes_and_values() -> None:
    p = np.array([[20.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 9.0]])
    assert len(FIELD) == 3
    d = FIELD.signed_distance(p)
    assert d.shape == (3, 3)
    np.testing.assert_allclose(d[:, 0], [9.0, 9.0, math.hypot(10.0, 9.0) - 1.0])
    assert FIELD.closest_points(p).shape == (3, 3, 3)
    np.testing.assert_allclose(FIELD.closest_points(p)[:, 1], BOX.closest_point(p))
    np.testing.assert_allclose(FIELD.min_clearance(p), np.min(d, axis=1))
    np.testing.assert_allclose(d[:, 2], [3.0, -2.0, 7.0])


def test_field_from_configs_and_bounds() -> None:
    field = ObstacleField.from_configs(
        [
            ObstacleConfig(ObstacleKind.SPHERE, centre_m=(10, 0, 0), radius_m=1.0),
            ObstacleConfig(ObstacleKind.BOX, centre_m=(-5, 0, 0), size_m=(2, 2, 2)),
        ]
    )
    lo, hi = field.bounds()
    np.testing.assert_allclose(lo, [-6.0, -1.0, -1.0])
    np.testing.assert_allclose(hi, [11.0, 1.0, 1.0])
    with pytest.raises(ConfigError) as err:
        ObstacleField.from_configs([ObstacleConfig(ObstacleKind.SPHERE, radius_m=-1.0)])
    assert err.value.path == "scenario.obstacles[0].radius_m"


def test_empty_field() -> None:
    field = ObstacleField()
    p = np.zeros((4, 3))
    assert len(field) == 0
    assert field.signed_distance(p).shape == (4, 0)
    assert field.closest_points(p).shape == (4, 0, 3)
    np.testing.assert_array_equal(field.min_clearance(p), np.full(4, np.inf))
    lo, hi = field.bounds()
    assert np.all(lo == np.inf) and np.all(hi == -np.inf)
    pts, mask = sense(field, p, 15.0)
    assert pts.shape == (4, 0, 3) and mask.shape == (4, 0) and mask.dtype == bool


def test_sensor_mask_respects_range() -> None:
    field = ObstacleField((Sphere((10.0, 0.0, 0.0), 1.0), Box((0.0, 30.0, 0.0), (2.0, 2.0, 2.0))))
    pos = np.array([[0.0, 0.0, 0.0], [0.0, 20.0, 0.0], [10.0, 0.0, 0.0]])
    pts, mask = sense(field, pos, 9.0)
    assert mask.tolist() == [[True, False], [False, True], [True, False]]
    np.testing.assert_allclose(pts[0, 0], [9.0, 0.0, 0.0])
    np.testing.assert_allclose(pts[1, 1], [0.0, 29.0, 0.0])
    np.testing.assert_array_equal(pts[~mask], 0.0)  # nothing out of range leaks
    _, mask_short = sense(field, pos, 8.99)
    assert mask_short.tolist() == [[False, False], [False, False], [True, False]]


@settings(max_examples=50, deadline=None)
@given(pos=points, range_m=st.floats(0.0, 60.0))
def test_sensor_mask_is_distance_within_range(pos: np.ndarray, range_m: float) -> None:
    pts, mask = sense(FIELD, pos, range_m)
    np.testing.assert_array_equal(mask, FIELD.signed_distance(pos) <= range_m)
    np.testing.assert_allclose(pts[mask], FIELD.closest_points(pos)[mask])


def test_sensor_rejects_negative_range() -> None:
    with pytest.raises(ValueError):
        sense(FIELD, np.zeros((1, 3)), -1.0)

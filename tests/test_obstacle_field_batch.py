"""ObstacleField's batched queries (axis-aligned boxes together, cylinders together) give each
obstacle's own answers, bit for bit: inside, outside, on faces, at box centres and on a
cylinder's axis."""

from __future__ import annotations

import numpy as np
import pytest

from protocol.obstacles import Box, Cylinder, ObstacleField, Sphere, Union


@pytest.mark.parametrize("seed", range(6))
def test_field_queries_equal_per_obstacle_queries(seed: int) -> None:
    rng = np.random.default_rng(seed)
    obstacles: list = []
    for _ in range(int(rng.integers(2, 8))):
        centre = tuple(rng.uniform(-20.0, 20.0, 3))
        size = tuple(rng.uniform(0.5, 15.0, 3))
        kind = int(rng.integers(0, 5))
        if kind <= 1:
            obstacles.append(Box(centre, size))
        elif kind == 2:
            obstacles.append(Box(centre, size, float(rng.uniform(1.0, 90.0))))
        elif kind == 3:
            obstacles.append(Cylinder(centre, 3.0, 10.0))
        else:
            obstacles.append(Union((Box(centre, size), Sphere(centre, 2.0))))
    obstacles.append(Box((1.0, 2.0, 3.0), (4.0, 4.0, 4.0)))
    field = ObstacleField(tuple(obstacles))
    p = rng.uniform(-30.0, 30.0, (300, 3))
    p[:3] = obstacles[-1].centre_m  # a box's centre: the degenerate tie
    p[3] = (3.0, 2.0, 3.0)  # on a face
    want_points = np.stack([o.closest_point(p) for o in obstacles], axis=1)
    want_dist = np.stack([o.signed_distance(p) for o in obstacles], axis=1)
    assert np.array_equal(field.closest_points(p), want_points)
    assert np.array_equal(field.signed_distance(p), want_dist)
    assert (field.signed_distance(p) < 0).any()  # some points are inside


@pytest.mark.parametrize("seed", range(4))
def test_cylinders_together_equal_each_cylinder(seed: int) -> None:
    rng = np.random.default_rng(100 + seed)
    cylinders = [
        Cylinder(tuple(rng.uniform(-20.0, 20.0, 3)), rng.uniform(0.5, 6.0), rng.uniform(1.0, 40.0))
        for _ in range(int(rng.integers(2, 12)))
    ]
    obstacles = [*cylinders, Box((0.0, 0.0, 0.0), (3.0, 3.0, 3.0)), Sphere((5.0, 5.0, 5.0), 1.0)]
    field = ObstacleField(tuple(obstacles))
    p = rng.uniform(-30.0, 30.0, (400, 3))
    c = cylinders[0]
    p[0] = c.centre_m  # on the axis, at the base: the degenerate tie
    p[1] = np.add(c.centre_m, (0.0, 0.0, c.height_m / 2.0))  # on the axis, half way up
    p[2] = np.add(c.centre_m, (c.radius_m, 0.0, c.height_m))  # on the rim
    p[3] = np.add(c.centre_m, (1e-300, 0.0, 1.0))  # a subnormal radial offset
    p[4:40] = np.asarray(c.centre_m) + rng.uniform(-1.0, 1.0, (36, 3)) * (c.radius_m, c.radius_m, 0)
    want_points = np.stack([o.closest_point(p) for o in obstacles], axis=1)
    want_dist = np.stack([o.signed_distance(p) for o in obstacles], axis=1)
    points, dist = field.closest_and_distance(p)
    assert np.array_equal(points, want_points) and np.array_equal(dist, want_dist)
    assert np.array_equal(field.closest_points(p), want_points)
    assert np.array_equal(field.signed_distance(p), want_dist)
    assert (dist[:, : len(cylinders)] < 0).any()  # some points are inside a cylinder


def test_field_pickles_and_compares_by_its_obstacles() -> None:
    import pickle

    field = ObstacleField((Box((0.0, 0.0, 0.0), (2.0, 2.0, 2.0)), Box((5.0, 0.0, 0.0), (1, 1, 1))))
    back = pickle.loads(pickle.dumps(field))
    assert back == field and repr(back) == repr(field)
    p = np.array([[0.2, 0.1, 0.0], [9.0, 1.0, 1.0]])
    assert np.array_equal(back.closest_points(p), field.closest_points(p))


def test_the_last_answer_serves_equal_obstacles_only() -> None:
    make = lambda r: ObstacleField((Cylinder((0.0, 0.0, 0.0), r, 9.0), Box((9.0, 0, 0), (2, 2, 2))))  # noqa: E731
    p = np.array([[5.0, 1.0, 2.0], [0.5, 0.0, 3.0]])
    first, again, other = make(2.0), make(2.0), make(3.0)
    c1, d1 = first.closest_and_distance(p)
    c2, d2 = again.closest_and_distance(p)  # equal obstacles, another field: the same answer
    assert c2 is c1 and d2 is d1 and not c1.flags.writeable
    c3, d3 = other.closest_and_distance(p)  # other obstacles, the same points: computed
    assert d3[0, 0] == pytest.approx(d1[0, 0] - 1.0)
    assert np.array_equal(other.closest_and_distance(p + 1.0)[1], other.signed_distance(p + 1.0))
    assert np.array_equal(make(2.0).closest_and_distance(p)[0], first.closest_points(p))

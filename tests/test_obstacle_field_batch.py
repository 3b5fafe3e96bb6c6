"""ObstacleField's batched queries (axis-aligned boxes together) give each obstacle's own
answers, bit for bit: inside, outside, on faces and at box centres."""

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


def test_field_pickles_and_compares_by_its_obstacles() -> None:
    import pickle

    field = ObstacleField((Box((0.0, 0.0, 0.0), (2.0, 2.0, 2.0)), Box((5.0, 0.0, 0.0), (1, 1, 1))))
    back = pickle.loads(pickle.dumps(field))
    assert back == field and repr(back) == repr(field)
    p = np.array([[0.2, 0.1, 0.0], [9.0, 1.0, 1.0]])
    assert np.array_equal(back.closest_points(p), field.closest_points(p))

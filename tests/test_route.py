"""agent.route: point and waypoint routes, arc length, the figure-eight's geometry, the carrot."""

from __future__ import annotations

import numpy as np
import pytest

from agent.route import Route, figure_eight_points
from protocol.scenario import RouteConfig, RouteKind

TOL = 1e-9
WAYPOINTS = ((0.0, 0.0, 20.0), (3.0, 4.0, 20.0), (3.0, 4.0, 32.0))


def waypoint_route(lookahead_m: float = 5.0) -> Route:
    return Route.from_config(
        RouteConfig(kind=RouteKind.WAYPOINTS, waypoints_m=WAYPOINTS), lookahead_m
    )


def figure_eight(radius_m: float = 65.0, laps: int = 1) -> Route:
    cfg = RouteConfig(
        kind=RouteKind.FIGURE_EIGHT, centre_m=(10.0, -5.0, 20.0), radius_m=radius_m, laps=laps
    )
    return Route.from_config(cfg, 5.0)


# --------------------------------------------------------------------------- point


def test_point_route_is_its_destination() -> None:
    r = Route.from_config(RouteConfig(destination_m=(150.0, 0.0, 20.0)), 5.0)
    assert r.length_m == 0.0
    np.testing.assert_array_equal(r.end_m, [150.0, 0.0, 20.0])
    np.testing.assert_array_equal(r.point_at(np.array([0.0, 7.0])), [[150.0, 0.0, 20.0]] * 2)


def test_point_route_carrot_never_moves() -> None:
    r = Route.from_config(RouteConfig(destination_m=(150.0, 0.0, 20.0)), 5.0)
    s = r.advance(np.zeros(1), np.array([[150.0, 0.0, 20.0]]), 1.0)
    np.testing.assert_array_equal(s, [0.0])


def test_point_route_first_direction_toward_destination() -> None:
    r = Route.from_config(RouteConfig(destination_m=(150.0, 0.0, 20.0)), 5.0)
    d = r.first_direction(np.array([[0.0, 0.0, 20.0], [150.0, 0.0, 20.0]]))
    np.testing.assert_array_equal(d, [[150.0, 0.0, 0.0], [0.0, 0.0, 0.0]])


# --------------------------------------------------------------------------- waypoints


def test_waypoints_arc_length() -> None:
    r = waypoint_route()
    np.testing.assert_allclose(r.cumulative_m, [0.0, 5.0, 17.0], atol=TOL)
    assert r.length_m == pytest.approx(17.0, abs=TOL)
    np.testing.assert_array_equal(r.end_m, WAYPOINTS[-1])


def test_waypoints_interpolation() -> None:
    p = waypoint_route().point_at(np.array([0.0, 2.5, 5.0, 11.0, 17.0]))
    expected = [
        [0.0, 0.0, 20.0],
        [1.5, 2.0, 20.0],
        [3.0, 4.0, 20.0],
        [3.0, 4.0, 26.0],
        [3.0, 4.0, 32.0],
    ]
    np.testing.assert_allclose(p, expected, atol=TOL)


def test_waypoints_clamped_to_ends() -> None:
    p = waypoint_route().point_at(np.array([-3.0, 100.0]))
    np.testing.assert_allclose(p, [WAYPOINTS[0], WAYPOINTS[-1]], atol=TOL)


def test_advance_moves_only_carrots_within_lookahead() -> None:
    r = waypoint_route(lookahead_m=5.0)
    centres = np.array([[0.0, 0.0, 20.0], [30.0, 0.0, 20.0], [3.0, 4.0, 32.0]])
    s = r.advance(np.array([0.0, 0.0, 16.5]), centres, 1.0)
    np.testing.assert_allclose(s, [1.0, 0.0, 17.0], atol=TOL)


def test_first_direction_near_first_point_follows_first_segment() -> None:
    d = waypoint_route().first_direction(np.array([[0.5, 0.0, 20.0], [-10.0, 0.0, 20.0]]))
    np.testing.assert_allclose(d, [[3.0, 4.0, 0.0], [10.0, 0.0, 0.0]], atol=TOL)


# --------------------------------------------------------------------------- figure-eight


def test_figure_eight_closes_on_itself() -> None:
    p = figure_eight().points_m
    np.testing.assert_allclose(p[0], p[-1], atol=TOL)
    np.testing.assert_allclose(p[0], [10.0, -5.0, 20.0], atol=TOL)


def test_figure_eight_passes_through_centre_between_circles() -> None:
    p = figure_eight_points(np.array([10.0, -5.0, 20.0]), 65.0, laps=1, per_circle=360)
    assert p.shape == (721, 3)
    np.testing.assert_allclose(p[360], [10.0, -5.0, 20.0], atol=TOL)


def test_figure_eight_lies_on_two_circles_of_radius_r() -> None:
    r_m, centre = 65.0, np.array([10.0, -5.0, 20.0])
    p = figure_eight(r_m).points_m
    left = np.linalg.norm(p - (centre + [0.0, r_m, 0.0]), axis=1)
    right = np.linalg.norm(p - (centre - [0.0, r_m, 0.0]), axis=1)
    np.testing.assert_allclose(left[:361], r_m, atol=TOL)
    np.testing.assert_allclose(right[360:], r_m, atol=TOL)
    np.testing.assert_allclose(p[:, 2], 20.0, atol=0)


def test_figure_eight_left_circle_first_then_right() -> None:
    p = figure_eight().points_m
    assert p[1:360, 1].min() > -5.0  # left (north) of the centre
    assert p[361:720, 1].max() < -5.0  # right (south) of the centre
    assert p[1, 0] > p[0, 0]  # heading +x from the centre


def test_figure_eight_arc_length_is_chord_sum() -> None:
    r_m = 65.0
    chord = 2.0 * r_m * np.sin(np.pi / 360.0)
    assert figure_eight(r_m).length_m == pytest.approx(720 * chord, rel=1e-12)
    assert figure_eight(r_m).length_m == pytest.approx(4.0 * np.pi * r_m, rel=1e-4)


def test_figure_eight_laps_repeat_the_loop() -> None:
    one, two = figure_eight(laps=1), figure_eight(laps=2)
    assert two.points_m.shape[0] == 2 * one.points_m.shape[0] - 1
    assert two.length_m == pytest.approx(2.0 * one.length_m, rel=1e-12)
    np.testing.assert_allclose(two.points_m[-1], one.points_m[0], atol=TOL)

"""Braking first (agent.braking): a vehicle that closes on an obstacle faster than its braking
limit is asked for no change along the surface, so that its acceleration goes to braking."""

from __future__ import annotations

import numpy as np

from agent.braking import brake_first, brake_joint
from agent.kernel import brake
from world.kinematics import VehicleLimits, step_vehicles

WALL_X = 10.0
A, MARGIN = 4.0, 1.5  # the braking limit's defaults


def _wall_point(pos: np.ndarray) -> np.ndarray:
    """The wall x = WALL_X's nearest point to each row, as an obstacle table (B, 1, 3)."""
    p = pos.copy()
    p[:, 0] = WALL_X
    return p[:, None, :]


def _closest_approach(first: bool) -> float:
    """A vehicle flying at the wall at 4 m/s, commanded on towards it (braked) and, once within
    3 m, 9.6 m/s down along it (the dive the tangential escape asks for head on): its least
    distance to the wall."""
    limits = VehicleLimits(max_speed_m_s=10.0, max_accel_m_s2=10.0, response_time_s=0.15)
    pos, vel = np.array([[4.0, 0.0, 20.0]]), np.array([[4.0, 0.0, 0.0]])
    mask = np.ones((1, 1), dtype=np.bool_)
    least = np.inf
    for _ in range(150):  # 3 s at 50 Hz
        points = _wall_point(pos)
        dive = -9.6 if WALL_X - pos[0, 0] < 3.0 else 0.0
        cmd = brake(np.array([[6.0, 0.0, dive]]), pos, points, mask, None, A, MARGIN)
        if first:
            cmd = brake_first(cmd, vel, pos, points, mask, A, MARGIN)
        pos, vel = step_vehicles(pos, vel, cmd, np.zeros((1, 3)), limits, 0.02)
        least = min(least, WALL_X - float(pos[0, 0]))
    return least


def test_braking_first_keeps_the_margin_a_sideways_dive_would_eat() -> None:
    without, with_rule = _closest_approach(False), _closest_approach(True)
    assert without < 1.0  # the dive takes the acceleration: the vehicle ends up close
    assert with_rule > 1.0 and with_rule > without + 0.3


def test_a_vehicle_within_its_limit_keeps_its_command_bit_for_bit() -> None:
    pos = np.array([[0.0, 0.0, 20.0], [5.0, 0.0, 20.0]])
    vel = np.array([[2.0, 0.0, 0.0], [-1.0, 3.0, 0.0]])  # slow, and moving away
    cmd = np.array([[3.0, 1.0, -9.0], [2.0, 0.0, 5.0]])
    out = brake_first(cmd, vel, pos, _wall_point(pos), np.ones((2, 1), bool), A, MARGIN)
    assert out is cmd


def test_over_the_limit_the_sideways_part_is_the_measured_one() -> None:
    pos, vel = np.array([[8.0, 0.0, 20.0]]), np.array([[3.0, 1.0, 0.5]])
    cmd = np.array([[0.0, 4.0, -9.0]])
    out = brake_first(cmd, vel, pos, _wall_point(pos), np.ones((1, 1), bool), A, MARGIN)
    np.testing.assert_allclose(out, [[0.0, 1.0, 0.5]])
    # A point the mask leaves out does not count.
    same = brake_first(cmd, vel, pos, _wall_point(pos), np.zeros((1, 1), bool), A, MARGIN)
    assert same is cmd


def test_in_a_corner_the_sideways_part_is_braked_towards_the_other_surface() -> None:
    """Under the junction of two faces (x = 10 ahead, z = 25 above), closing on both faster than
    their limits: the face closed on fastest is braked first, and the measured motion kept along
    it must not close on the other face faster than that face's limit either."""
    pos = np.array([[7.5, 0.0, 22.0]])  # 2.5 m from the face ahead, 3 m below the other
    vel = np.array([[4.0, 0.0, 4.5]])
    points = np.array([[[WALL_X, 0.0, 22.0], [7.5, 0.0, 25.0]]])
    mask = np.ones((1, 2), dtype=np.bool_)
    cmd = brake(np.array([[6.0, 0.0, 6.0]]), pos, points, mask, None, A, MARGIN)
    out = brake_first(cmd, vel, pos, points, mask, A, MARGIN)
    d = np.linalg.norm(points[0] - pos[0], axis=-1)
    allowed = np.sqrt(2.0 * A * (d - MARGIN))
    closing = (points[0] - pos[0]) / d[:, None] @ out[0]
    assert (closing <= allowed + 1e-9).all()
    assert vel[0, 0] > allowed[0] and vel[0, 2] > allowed[1]  # the case: over both limits


def _closing_excess(v: np.ndarray, pos: np.ndarray, point: np.ndarray, margin: float) -> float:
    """How much faster than its braking limit `v` closes on a still `point` (<= 0: within)."""
    diff = point - pos
    d = float(np.linalg.norm(diff))
    return float(diff @ v / d - np.sqrt(2.0 * A * max(d - margin, 0.0)))


def test_one_projection_keeps_both_the_obstacle_and_the_peer_limit() -> None:
    """A wall point 3 m ahead (+x, obstacle margin 1.5 m) and a stopped peer 1.6 m away up and
    back (agent margin 1.5 m), flying (5, 5) m/s: braking towards the wall and then the peer
    (or the other way round) leaves one limit broken, the second projection undoing the first;
    one projection over both keeps both."""
    pos = np.zeros((1, 3))
    v = np.array([[5.0, 5.0, 0.0]])
    wall = np.array([[[3.0, 0.0, 0.0]]])
    peer = np.array([[[-0.6 * 1.6, 0.8 * 1.6, 0.0]]])
    yes, still = np.ones((1, 1), dtype=np.bool_), np.zeros((1, 1, 3))

    def excesses(out: np.ndarray) -> tuple[float, float]:
        return (
            _closing_excess(out[0], pos[0], wall[0, 0], MARGIN),
            _closing_excess(out[0], pos[0], peer[0, 0], MARGIN),
        )

    wall_then_peer = brake(
        brake(v, pos, wall, yes, None, A, MARGIN), pos, peer, yes, still, A, MARGIN
    )
    peer_then_wall = brake(
        brake(v, pos, peer, yes, still, A, MARGIN), pos, wall, yes, None, A, MARGIN
    )
    assert excesses(wall_then_peer)[0] > 0.3  # the peer's projection pushed it back at the wall
    assert excesses(peer_then_wall)[1] > 0.3  # the wall's pushed it back at the peer
    joint = brake_joint(v, pos, wall, yes, MARGIN, peer, yes, still, MARGIN, A)
    assert max(excesses(joint)) <= 1e-9
    assert joint[0, 1] > 0.0  # still moving along the wall, not stopped


def test_braking_first_brakes_the_kept_motion_towards_a_peer_ahead() -> None:
    """Closing on a wall above its limit while moving along it at 5 m/s towards a stopped peer
    2.5 m ahead: the measured motion braking first keeps is braked towards the peer as well."""
    pos, vel = np.array([[8.0, 0.0, 20.0]]), np.array([[3.5, 5.0, 0.0]])
    cmd = np.array([[0.0, 5.0, 0.0]])
    points = _wall_point(pos)
    peer = np.array([[[8.0, 2.5, 20.0]]])
    yes, still = np.ones((1, 1), dtype=np.bool_), np.zeros((1, 1, 3))
    alone = brake_first(cmd, vel, pos, points, yes, A, MARGIN)
    both = brake_first(cmd, vel, pos, points, yes, A, MARGIN, peers=(peer, yes, still, MARGIN))
    assert _closing_excess(alone[0], pos[0], peer[0, 0], MARGIN) > 1.0
    assert _closing_excess(both[0], pos[0], peer[0, 0], MARGIN) <= 1e-9
    assert _closing_excess(both[0], pos[0], points[0, 0], MARGIN) <= 1e-9

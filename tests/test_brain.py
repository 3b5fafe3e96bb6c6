"""agent.brain: one kernel for one agent or N, initialisation (Eq 3), membership and slots."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import pytest

from agent.brain import Brains, TickInput, TickOutput
from agent.tables import PeerState
from deploy.inproc import radius_pairs
from protocol.scenario import (
    AgentsConfig,
    AlgorithmConfig,
    CommsConfig,
    FormationConfig,
    ObstacleConfig,
    ObstacleKind,
    Orientation,
    RouteConfig,
    Scenario,
    Shape,
)
from protocol.types import Mode
from world.kinematics import VehicleLimits, step_vehicles
from world.obstacles import ObstacleField
from world.sensor import sense
from world.spawn import spawn

DT_S = 0.125  # exact in binary, so that tick times are exact


def no_messages() -> PeerState:
    return PeerState(
        sender=np.zeros(0, np.int64),
        seq=np.zeros(0, np.int64),
        stamp_s=np.zeros(0),
        pos_m=np.zeros((0, 3)),
        vel_m_s=np.zeros((0, 3)),
        error_m=np.zeros((0, 3)),
        centre_m=np.zeros((0, 3)),
        heading_rad=np.zeros(0),
        mode=np.zeros(0, np.int8),
        structure_ok=np.zeros(0, bool),
        formed=np.zeros(0, bool),
    )


def peer_messages(senders: list[int], pos_m: list[tuple[float, float, float]]) -> PeerState:
    m = len(senders)
    return dataclasses.replace(
        no_messages(),
        sender=np.array(senders, np.int64),
        seq=np.ones(m, np.int64),
        stamp_s=np.zeros(m),
        pos_m=np.array(pos_m, dtype=np.float64),
        vel_m_s=np.zeros((m, 3)),
        error_m=np.zeros((m, 3)),
        centre_m=np.zeros((m, 3)),
        heading_rad=np.zeros(m),
        mode=np.zeros(m, np.int8),
        structure_ok=np.zeros(m, bool),
        formed=np.zeros(m, bool),
    )


def brains(ids: list[int], algorithm: AlgorithmConfig | None = None, **formation: Any) -> Brains:
    return Brains(
        np.array(ids, np.int64),
        algorithm or AlgorithmConfig(),
        FormationConfig(**formation),
        RouteConfig(),
        CommsConfig(),
        DT_S,
        1,
    )


def still_input(
    now_s: float,
    pos_m: np.ndarray,
    inbox: PeerState | None = None,
    inbox_rows: list[int] | None = None,
) -> TickInput:
    """Agents at `pos_m`, not moving, sensing no obstacle (one empty slot), with `inbox`
    delivered to `inbox_rows` (default: every message to row 0), no obstacle readings in it."""
    n = pos_m.shape[0]
    inbox = no_messages() if inbox is None else inbox
    m = len(inbox)
    return TickInput(
        now_s=now_s,
        pos_m=pos_m,
        vel_m_s=np.zeros((n, 3)),
        sensed_points_m=np.zeros((n, 1, 3)),
        sensed_mask=np.zeros((n, 1), bool),
        inbox_rows=np.zeros(m, np.int64) if inbox_rows is None else np.array(inbox_rows, np.int64),
        inbox=inbox,
        inbox_points_m=np.zeros((m, 1, 3)),
        inbox_mask=np.zeros((m, 1), bool),
    )


def tick(b: Brains, now_s: float, pos_m: np.ndarray, inbox: PeerState | None = None) -> TickOutput:
    return b.tick(still_input(now_s, pos_m, inbox))


# --------------------------------------------------------------------------- B = N vs N x B = 1


def small_scenario(radius_m: float) -> Scenario:
    return Scenario(
        seed=3,
        agents=AgentsConfig(
            count=5, start_centre_m=(0.0, 0.0, 20.0), start_extent_m=(20.0, 20.0, 4.0)
        ),
        formation=FormationConfig(shape=Shape.CIRCLE, orientation=Orientation.TRAVEL),
        route=RouteConfig(destination_m=(80.0, 0.0, 20.0)),
        obstacles=(
            ObstacleConfig(kind=ObstacleKind.SPHERE, centre_m=(14.0, 0.0, 20.0), radius_m=3.0),
        ),
        comms=CommsConfig(broadcast_radius_m=radius_m),
    )


def _inbox_for(
    out: TickOutput, rows: np.ndarray, cols: np.ndarray, i: int
) -> tuple[np.ndarray, PeerState, np.ndarray, np.ndarray]:
    sel = cols[rows == i]
    return (
        np.zeros(sel.shape[0], np.int64),
        out.broadcast.take(sel),
        out.obstacle_points_m[sel],
        out.obstacle_mask[sel],
    )


@pytest.mark.parametrize(("radius_m", "t0_s"), [(60.0, 0.0), (12.0, 1.0)])
def test_n_rows_equal_n_single_row_brains(radius_m: float, t0_s: float) -> None:
    s = small_scenario(radius_m)
    n, dt = s.agents.count, s.dt_s
    pos, vel = spawn(s.agents, np.random.default_rng(s.seed))
    parts = ObstacleField.from_configs(s.obstacles).convex_parts()
    limits = VehicleLimits.from_config(s.vehicle)
    args = (s.algorithm, s.formation, s.route, s.comms, dt, len(parts))
    swarm = Brains(np.arange(n), *args)
    singles = [Brains(np.array([i]), *args) for i in range(n)]
    for b in singles:
        b.set_members(np.arange(n))
    np.testing.assert_array_equal([b.slot[0] for b in singles], swarm.slot)

    outbox: TickOutput | None = None
    modes = []
    for k in range(50):
        now = t0_s + k * dt
        points, mask = sense(parts, pos, s.sensor.range_m)
        if outbox is None:
            rows = cols = np.zeros(0, np.int64)
            inbox, in_pts, in_mask = no_messages(), points[:0], mask[:0]
        else:
            rows, cols = radius_pairs(outbox.broadcast.pos_m, pos, radius_m)
            inbox = outbox.broadcast.take(cols)
            in_pts, in_mask = outbox.obstacle_points_m[cols], outbox.obstacle_mask[cols]
        out = swarm.tick(TickInput(now, pos, vel, points, mask, rows, inbox, in_pts, in_mask))
        for i, b in enumerate(singles):
            r_i, inbox_i, pts_i, mask_i = (
                (np.zeros(0, np.int64), no_messages(), points[:0], mask[:0])
                if outbox is None
                else _inbox_for(outbox, rows, cols, i)
            )
            sl = slice(i, i + 1)
            one = b.tick(
                TickInput(now, pos[sl], vel[sl], points[sl], mask[sl], r_i, inbox_i, pts_i, mask_i)
            )
            np.testing.assert_allclose(one.command_m_s, out.command_m_s[sl], rtol=0, atol=1e-9)
            np.testing.assert_array_equal(one.mode, out.mode[sl])
            np.testing.assert_allclose(one.ideal_m, out.ideal_m[sl], rtol=0, atol=1e-9)
            np.testing.assert_allclose(
                one.broadcast.centre_m, out.broadcast.centre_m[sl], rtol=0, atol=1e-9
            )
            np.testing.assert_allclose(
                one.broadcast.error_m, out.broadcast.error_m[sl], rtol=0, atol=1e-9
            )
        modes.append(out.mode.copy())
        pos, vel = step_vehicles(pos, vel, out.command_m_s, np.zeros_like(pos), limits, dt)
        outbox = out
    assert swarm.structure.initialised.any()
    assert (np.array(modes) == Mode.AVOIDANCE).any()  # the run exercised both modes
    assert (np.array(modes) == Mode.FORMATION).any()


# --------------------------------------------------------------------------- initialisation


def test_lone_agent_initialises_after_init_wait_s() -> None:
    b = brains([0])
    b.set_members(np.arange(3))  # two members it never hears from
    done = []
    for k in range(8):
        tick(b, 10.0 + k * DT_S, np.zeros((1, 3)))
        done.append(bool(b.structure.initialised[0]))
    # init_wait_s = 0.5 s = 4 ticks of 0.125 s after the first tick.
    assert done == [False] * 4 + [True] * 4


def test_lone_agent_initialises_after_init_wait_s_when_time_starts_at_zero() -> None:
    b = brains([0])
    b.set_members(np.arange(3))
    for k in range(8):
        tick(b, k * DT_S, np.zeros((1, 3)))
    assert b.structure.initialised[0]


def test_agent_hearing_every_member_initialises_at_once() -> None:
    b = brains([0])
    b.set_members(np.arange(3))
    tick(b, 0.0, np.zeros((1, 3)), peer_messages([1, 2], [(3.0, 0.0, 20.0), (0.0, 6.0, 20.0)]))
    assert b.structure.initialised[0]


def test_centre_initialised_by_eq_3_mean_of_known_positions() -> None:
    still = AlgorithmConfig(w_destination=0.0, w_restore=0.0)  # the structure does not move
    b = brains([0], still)
    b.set_members(np.arange(3))
    pos = np.array([[3.0, 3.0, 17.0]])
    tick(b, 0.0, pos, peer_messages([1, 2], [(6.0, 0.0, 20.0), (0.0, 9.0, 23.0)]))
    np.testing.assert_allclose(b.structure.anchor_m, [[3.0, 4.0, 20.0]], atol=1e-12)
    np.testing.assert_allclose(b.structure.centre_m, [[3.0, 4.0, 20.0]], atol=1e-12)


def test_no_command_motion_before_initialisation() -> None:
    b = brains([0])
    b.set_members(np.arange(3))
    out = tick(b, 10.0, np.zeros((1, 3)))
    assert not b.structure.initialised[0]
    np.testing.assert_array_equal(out.command_m_s, [[0.0, 0.0, 0.0]])
    np.testing.assert_array_equal(out.broadcast.structure_ok, [False])


# --------------------------------------------------------------------------- membership


def test_departed_peer_is_dropped() -> None:
    b = brains([0])
    b.set_members(np.arange(3))
    tick(b, 0.0, np.zeros((1, 3)), peer_messages([1, 2], [(5.0, 0, 20), (0, 5.0, 20)]))
    assert b.peers.count().tolist() == [2]
    b.drop_peers(np.array([2]))
    valid = b.peers.valid[0]
    assert b.peers.entries.sender[0, valid].tolist() == [1]


def test_slots_are_ranks_among_member_ids() -> None:
    b = brains([3, 9, 7])
    np.testing.assert_array_equal(b.slot, [0, 2, 1])
    np.testing.assert_array_equal(b.count, [3, 3, 3])


def test_set_members_with_missing_id_reslots_the_rest() -> None:
    b = brains([9])
    b.set_members(np.array([3, 7, 9, 12]))
    assert (b.slot.tolist(), b.count.tolist()) == ([2], [4])
    b.set_members(np.array([3, 9, 12]))  # 7 left
    assert (b.slot.tolist(), b.count.tolist()) == ([1], [3])


def test_own_ids_are_always_members() -> None:
    b = brains([3, 7])
    b.set_members(np.array([3]))
    np.testing.assert_array_equal(b.members, [3, 7])
    np.testing.assert_array_equal(b.slot, [0, 1])


def test_ideal_positions_are_slot_offsets_around_eq_3_centre() -> None:
    still = AlgorithmConfig(w_destination=0.0, w_restore=0.0)
    b = brains([0, 1, 2], still, shape=Shape.LINE, spacing_m=6.0)
    pos = np.array([[1.0, 5.0, 20.0], [-3.0, 1.0, 19.0], [2.0, -6.0, 21.0]])  # mean (0, 0, 20)
    senders = [1, 2, 0, 2, 0, 1]
    inbox = peer_messages(senders, [tuple(pos[j]) for j in senders])
    out = b.tick(still_input(0.0, pos, inbox, inbox_rows=[0, 0, 1, 1, 2, 2]))
    assert b.structure.initialised.all()
    expected = [[0.0, -6.0, 20.0], [0.0, 0.0, 20.0], [0.0, 6.0, 20.0]]
    np.testing.assert_allclose(out.ideal_m, expected, atol=1e-12)
    np.testing.assert_allclose(out.broadcast.error_m, np.array(expected) - pos, atol=1e-12)


# --------------------------------------------------------------------------- mission changes


def test_apply_mission_changes_shape_and_spacing_and_re_slots() -> None:
    still = AlgorithmConfig(w_destination=0.0, w_restore=0.0)
    b = brains([0, 1, 2], still, shape=Shape.CIRCLE, spacing_m=5.0)
    route_before = b.route
    b.apply_mission(shape=Shape.LINE, spacing_m=8.0)
    assert (b.formation.shape, b.formation.spacing_m) == (Shape.LINE, 8.0)
    assert b.route is route_before  # no destination: the route stays
    pos = np.array([[1.0, 5.0, 20.0], [-3.0, 1.0, 19.0], [2.0, -6.0, 21.0]])  # mean (0, 0, 20)
    senders = [1, 2, 0, 2, 0, 1]
    inbox = peer_messages(senders, [tuple(pos[j]) for j in senders])
    out = b.tick(still_input(0.0, pos, inbox, inbox_rows=[0, 0, 1, 1, 2, 2]))
    expected = [[0.0, -8.0, 20.0], [0.0, 0.0, 20.0], [0.0, 8.0, 20.0]]
    np.testing.assert_allclose(out.ideal_m, expected, atol=1e-12)


def test_apply_mission_with_a_destination_restarts_a_point_route_for_every_row() -> None:
    b = brains([0, 1])
    b.structure = dataclasses.replace(b.structure, route_s_m=np.array([12.0, 30.0]))
    shape = b.formation.shape
    b.apply_mission(destination_m=(0.0, -40.0, 25.0))
    assert b.route.end_m == pytest.approx((0.0, -40.0, 25.0))
    np.testing.assert_array_equal(b.structure.route_s_m, [0.0, 0.0])
    assert b.formation.shape == shape
    assert not b.route_done().any()


def test_hover_zeroes_only_the_rows_it_is_given() -> None:
    b = brains([0, 1])
    b.vel_state_m_s = np.array([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]])
    b.hover(np.array([1]))
    np.testing.assert_array_equal(b.vel_state_m_s, [[1.0, 2.0, 3.0], [0.0, 0.0, 0.0]])

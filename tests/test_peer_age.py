"""agent.peer_age: late peer data widens the margins and caps the speed; data on time changes
nothing. Two agents swapping sides hear each other one second late: without the rule they
close inside 1 m, with it they keep apart; heard on time, the rule gives the same commands bit
for bit."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from agent.brain import Brains
from agent.kernel import ControlInput, control, late_speed_cap
from agent.peer_age import late_s, widen
from agent.records import TickInput
from agent.tables import PeerState
from protocol.scenario import (
    ALGORITHM_PRESETS,
    AlgorithmConfig,
    AlgorithmPreset,
    CommsConfig,
    FormationConfig,
    RouteConfig,
)

DT = 0.02
CFG = AlgorithmConfig()
OFF = replace(CFG, peer_accel_m_s2=0.0)


def test_the_nominal_age_is_not_late() -> None:
    # Sent at tick k, used at tick k + 1: one tick old; two ticks (one more period) still nominal.
    now = 100 * DT
    stamps = np.array([[99 * DT, 98 * DT, 97 * DT, 50 * DT]])
    late = late_s(now, stamps, DT, 0.0)
    assert late[0, 0] == 0.0 and late[0, 1] == 0.0
    np.testing.assert_allclose(late[0, 2:], [3 * DT, 50 * DT], atol=1e-12)
    # Within `late_after_s` data is not late; beyond it, late by its whole age.
    np.testing.assert_allclose(late_s(now, stamps, DT, 0.5), [[0.0, 0.0, 0.0, 50 * DT]])


def test_no_late_neighbour_returns_the_inputs_themselves() -> None:
    pos = np.zeros((1, 3))
    peer = np.array([[[2.0, 0.0, 0.0]]])
    vel = np.array([[[1.0, 0.0, 0.0]]])
    mask = np.ones((1, 1), dtype=np.bool_)
    risk = mask.copy()
    got = widen(pos, peer, vel, mask, risk, np.zeros((1, 1)), 10.0, 3.0, 3.0)
    assert got.peer_pos_m is peer and got.risk_agents is risk
    assert got.spread_m is None and got.speed_cap_m_s is None
    # Switched off (the printed preset), late data counts as on time.
    off = widen(pos, peer, vel, mask, risk, np.ones((1, 1)), 0.0, 3.0, 3.0)
    assert off.spread_m is None and off.peer_pos_m is peer
    assert ALGORITHM_PRESETS[AlgorithmPreset.PRINTED]["peer_accel_m_s2"] == 0.0


def test_a_late_neighbour_is_carried_forward_and_widened() -> None:
    pos = np.zeros((1, 3))
    peer = np.array([[[9.0, 0.0, 0.0], [5.0, 0.0, 0.0]]])
    vel = np.array([[[-2.0, 0.0, 0.0], [0.0, 0.0, 0.0]]])
    mask = np.ones((1, 2), dtype=np.bool_)
    risk = np.zeros((1, 2), dtype=np.bool_)
    late = np.array([[0.5, 0.0]])
    got = widen(pos, peer, vel, mask, risk, late, 10.0, 3.0, 3.0)
    # 9 - 2 * 0.5 = 8 m ahead, ball radius 10 * 0.25 / 2 = 1.25 m: outside 3 + 1.25 m.
    np.testing.assert_allclose(got.peer_pos_m[0, 0], [8.0, 0.0, 0.0])
    np.testing.assert_array_equal(got.peer_pos_m[0, 1], peer[0, 1])
    assert got.spread_m is not None and got.speed_cap_m_s is not None
    np.testing.assert_allclose(got.spread_m[0], [1.25, 0.0])
    assert not got.risk_agents.any()
    np.testing.assert_allclose(got.speed_cap_m_s, [3.0 / 0.5])
    # A second later the ball is capped at the reach and the neighbour is a collision risk.
    got = widen(pos, peer, vel, mask, risk, np.array([[1.5, 0.0]]), 10.0, 3.0, 3.0)
    np.testing.assert_allclose(got.peer_pos_m[0, 0], [6.0, 0.0, 0.0])
    assert got.spread_m is not None and got.spread_m[0, 0] == 3.0
    assert got.risk_agents[0, 0] and not got.risk_agents[0, 1]


def test_the_speed_cap_is_relative_to_the_slot() -> None:
    slot = np.array([[4.0, 0.0, 0.0], [4.0, 0.0, 0.0]])
    vel = np.array([[4.0, 6.0, 0.0], [5.0, 0.0, 0.0]])
    got = late_speed_cap(vel, slot, np.array([3.0, 3.0]))
    np.testing.assert_allclose(got[0], [4.0, 3.0, 0.0])
    assert got[1].tobytes() == vel[1].tobytes()  # within its cap: unchanged


def _swap_sides(cfg: AlgorithmConfig, delay_ticks: int, ticks: int = 300) -> tuple[float, list]:
    """Two agents, hovering 20 m apart (0.2 m off the line between them) for as long as their
    broadcasts take, fly to each other's place and hear each other `delay_ticks` ticks after a
    broadcast: (their smallest distance, every command)."""
    pos = np.array([[-10.0, 0.1, 20.0], [10.0, -0.1, 20.0]])
    goal = pos[::-1].copy()
    vel = np.zeros((2, 3))
    history = [((k - delay_ticks + 1) * DT, pos, vel) for k in range(delay_ticks)]
    closest, commands = np.inf, []
    for k in range(ticks):
        now = (k + 1) * DT
        history.append((now, pos.copy(), vel.copy()))
        stamp, seen_pos, seen_vel = history[-1 - delay_ticks]
        peer_pos = seen_pos[::-1].reshape(2, 1, 3)
        peer_vel = seen_vel[::-1].reshape(2, 1, 3)
        near = np.ones((2, 1), dtype=np.bool_)
        d = np.linalg.norm(peer_pos[:, 0] - pos, axis=-1)[:, None]
        late = widen(
            pos,
            peer_pos,
            peer_vel,
            near,
            near & (d <= cfg.exclusion_radius_m),
            late_s(now, np.full((2, 1), stamp), DT, cfg.late_after_s),
            cfg.peer_accel_m_s2,
            cfg.late_reach_m,
            cfg.exclusion_radius_m,
        )
        cmd, _ = control(
            ControlInput(
                pos_m=pos,
                vel_m_s=vel,
                error_m=goal - pos,
                structure_vel_m_s=np.zeros((2, 3)),
                dest_error_m=goal - pos,
                peer_pos_m=late.peer_pos_m,
                peer_vel_m_s=peer_vel,
                neighbours=near,
                risk_agents=late.risk_agents,
                obstacle_points_m=np.zeros((2, 0, 3)),
                risk_obstacles=np.zeros((2, 0), dtype=np.bool_),
                sensed_obstacles=np.zeros((2, 0), dtype=np.bool_),
                escape_preference=np.array([[0.0, 0.0, 1.0], [0.0, 0.0, -1.0]]),
                ids=np.array([0, 1]),
                peer_ids=np.array([[1], [0]]),
                peer_spread_m=late.spread_m,
                late_speed_cap_m_s=late.speed_cap_m_s,
            ),
            cfg,
        )
        commands.append(cmd.tobytes())
        vel = cmd  # a vehicle that follows its command exactly
        pos = pos + vel * DT
        closest = min(closest, float(np.linalg.norm(pos[0] - pos[1])))
    return closest, commands


def test_one_second_late_data_without_the_rule_closes_inside_a_metre() -> None:
    closest, _ = _swap_sides(OFF, delay_ticks=50)
    assert closest < 1.0


def test_one_second_late_data_with_the_rule_keeps_them_apart() -> None:
    closest, _ = _swap_sides(CFG, delay_ticks=50)
    assert closest > 1.5


def test_data_on_time_gives_the_same_commands_bit_for_bit() -> None:
    on_time = _swap_sides(CFG, delay_ticks=1)
    assert on_time == _swap_sides(OFF, delay_ticks=1)
    assert on_time[0] > 1.5  # on time the agents keep apart anyway
    # One tick more (one lost broadcast) is still nominal.
    assert _swap_sides(CFG, delay_ticks=2) == _swap_sides(OFF, delay_ticks=2)


def _brains_command(cfg: AlgorithmConfig, age_s: float) -> np.ndarray:
    """Agent 0's first command, hearing agent 1 (5 m off, coming at 3 m/s) `age_s` late."""
    b = Brains(np.array([0]), cfg, FormationConfig(), RouteConfig(), CommsConfig(), DT, 1, None)
    b.set_members(np.array([0, 1]))
    now = 50 * DT
    one = np.ones(1)
    inbox = PeerState(
        sender=np.array([1]),
        seq=np.array([1]),
        stamp_s=now - age_s * one,
        pos_m=np.array([[5.0, 0.0, 20.0]]),
        vel_m_s=np.array([[-3.0, 0.0, 0.0]]),
        error_m=np.zeros((1, 3)),
        centre_m=np.array([[2.5, 0.0, 20.0]]),
        heading_rad=np.zeros(1),
        mode=np.zeros(1, dtype=np.int8),
        structure_ok=np.ones(1, dtype=np.bool_),
        formed=np.zeros(1, dtype=np.bool_),
    )
    out = b.tick(
        TickInput(
            now_s=now,
            pos_m=np.array([[0.0, 0.0, 20.0]]),
            vel_m_s=np.array([[2.0, 0.0, 0.0]]),
            sensed_points_m=np.zeros((1, 1, 3)),
            sensed_mask=np.zeros((1, 1), dtype=np.bool_),
            inbox_rows=np.zeros(1, dtype=np.int64),
            inbox=inbox,
            inbox_points_m=np.zeros((1, 1, 3)),
            inbox_mask=np.zeros((1, 1), dtype=np.bool_),
        )
    )
    return out.command_m_s


def test_brains_apply_the_rule_to_late_neighbours_only() -> None:
    for age in (DT, 2 * DT, 0.2):  # on time, and within late_after_s
        assert _brains_command(CFG, age).tobytes() == _brains_command(OFF, age).tobytes()
    late, as_if_on_time = _brains_command(CFG, 1.0), _brains_command(OFF, 1.0)
    # Carried forward 0.8 s the neighbour is 2.6 m off: the agent backs away from it.
    assert as_if_on_time[0, 0] > 0.0 > late[0, 0]

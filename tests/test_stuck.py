"""world.stuck on synthetic recordings, and the run summary that names stuck agents."""

from __future__ import annotations

import numpy as np

from deploy.outputs import outcome_text
from world.recording import Recording
from world.stuck import stuck_agents, stuck_frames

DT = 0.02


def recording(pos: np.ndarray, ideal: np.ndarray) -> Recording:
    """A recording of (F, N, 3) positions and ideal positions, everything else zero."""
    f, n, _ = pos.shape
    zeros3, zeros = np.zeros((f, n, 3)), np.zeros((f, n))
    return Recording(
        dt_s=DT,
        positions_m=pos,
        velocities_m_s=zeros3,
        commands_m_s=zeros3,
        modes=zeros.astype(np.int8),
        ideal_m=ideal,
        centre_m=zeros3,
        heading_rad=zeros,
        wind_m_s=zeros3,
        alive=np.ones((f, n), dtype=np.bool_),
        route_done=np.zeros((f, n), dtype=np.bool_),
    )


def test_an_agent_held_short_of_its_slot_for_10_s_is_stuck() -> None:
    # Agent 0 flies to its slot at x = 50 and arrives; agent 1 stops at x = 40, 10 m short, from
    # t = 8 s to t = 18 s, then closes in.
    t = np.arange(0, 25.0 + DT / 2, DT)
    ideal = np.zeros((t.size, 2, 3))
    ideal[:, :, 0] = 50.0
    pos = np.zeros_like(ideal)
    pos[:, 0, 0] = np.minimum(5.0 * t, 50.0)
    pos[:, 1, 0] = np.where(
        t < 8, 5.0 * t, np.where(t < 18, 40.0, np.minimum(40 + 5 * (t - 18), 50))
    )
    stuck = stuck_agents(recording(pos, ideal), 1.0)
    assert [a.agent for a in stuck] == [1]
    (a,) = stuck
    assert 9.5 <= a.longest_s <= 10.5
    assert a.stuck_s == a.longest_s
    assert np.allclose(a.at_m, (40.0, 0.0, 0.0), atol=0.5)


def test_an_agent_that_detours_and_comes_back_is_not_stuck() -> None:
    # The slot moves +x at 4 m/s; the agent swings 15 m aside for 8 s (losing ground on its slot
    # all that time, flying at several m/s) and comes back.
    t = np.arange(0, 30.0, DT)
    ideal = np.zeros((t.size, 1, 3))
    ideal[:, 0, 0] = 4.0 * t
    pos = ideal.copy()
    swing = (t > 10) & (t < 18)
    pos[swing, 0, 1] = 15.0 * np.sin(np.pi * (t[swing] - 10) / 8)
    pos[swing, 0, 0] -= 6.0 * np.sin(np.pi * (t[swing] - 10) / 8)
    rec = recording(pos, ideal)
    assert rec.formation_error_m.max() > 10.0
    assert stuck_agents(rec, 1.0) == []
    assert not stuck_frames(rec, 1.0).any()


def test_an_agent_within_tolerance_is_never_stuck() -> None:
    t = np.arange(0, 20.0, DT)
    ideal = np.zeros((t.size, 1, 3))
    pos = ideal + np.array([1.5, 0.0, 0.0])  # parked 1.5 m off: inside tolerance + lag
    assert stuck_agents(recording(pos, ideal), 1.0) == []


def test_summary_names_the_stuck_agents_of_a_run_that_did_not_arrive() -> None:
    metrics = {
        "arrived": False,
        "outcome": "timed_out",
        "stuck": [
            {"agent": 3, "stuck_s": 12.0, "longest_s": 12.0, "at_m": [10.0, 0.0, 20.0]},
            {"agent": 7, "stuck_s": 201.0, "longest_s": 200.2, "at_m": [155.04, 19.6, 25.0]},
        ],
    }
    assert outcome_text(metrics) == (
        "did not arrive (timed_out): agent 7 stuck for 200 s at (155, 20, 25), "
        "agent 3 stuck for 12 s at (10, 0, 20)"
    )
    assert outcome_text(metrics, most=1).endswith("at (155, 20, 25) and 1 more")
    assert outcome_text({**metrics, "stuck": []}) == "did not arrive (timed_out): no agent stuck"
    assert outcome_text({**metrics, "stuck": [], "final_formation_error_m": 2.34}) == (
        "did not arrive (timed_out): no agent stuck, final formation error 2.3 m"
    )
    assert outcome_text({**metrics, "arrived": True, "outcome": "arrived"}) == "arrived"

"""The leader-follower baseline (agent.leader, `[algorithm] controller = "leader-follower"`):
who leads, what a follower tracks, a formation that holds, a lost leader, on both backends."""

from __future__ import annotations

import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from agent.brain import Brains, TickInput
from agent.leader import choose_leader
from agent.tables import PeerState, PeerTable
from deploy.inproc import run_inproc
from deploy.launcher import Launcher
from deploy.outputs import fly, scenario_metrics
from deploy.paper_leader import with_controller
from protocol.errors import ConfigError
from protocol.scenario import (
    AgentsConfig,
    AlgorithmConfig,
    CommsConfig,
    Controller,
    FormationConfig,
    RouteConfig,
    RunConfig,
    Scenario,
)
from protocol.scenario_file import load_scenario, parse_scenario, scenario_to_dict
from world.metrics import separation_series
from world.recording import Recording

LF = Controller.LEADER_FOLLOWER


def _states(senders: list[int], pos_m: list[tuple[float, float, float]], **kw: object) -> PeerState:
    m = len(senders)
    fields = {
        "sender": np.array(senders, dtype=np.int64),
        "seq": np.ones(m, np.int64),
        "stamp_s": np.zeros(m),
        "pos_m": np.array(pos_m, dtype=np.float64),
        "vel_m_s": np.zeros((m, 3)),
        "error_m": np.zeros((m, 3)),
        "centre_m": np.array(pos_m, dtype=np.float64),
        "heading_rad": np.zeros(m),
        "mode": np.zeros(m, np.int8),
        "structure_ok": np.ones(m, bool),
        "formed": np.ones(m, bool),
    }
    fields.update({k: np.asarray(v) for k, v in kw.items()})
    return PeerState(**fields)  # type: ignore[arg-type]


def test_the_controller_is_chosen_in_the_algorithm_table_and_validated() -> None:
    assert AlgorithmConfig().controller == Controller.BOIDS
    s = parse_scenario('[algorithm]\ncontroller = "leader-follower"\nleader_gain = 2.0\n')
    assert s.algorithm.controller == LF and s.algorithm.leader_gain == 2.0
    assert parse_scenario('[algorithm]\npreset = "leader-follower"\n').algorithm.controller == LF
    with pytest.raises(ConfigError, match=r"^scenario\.algorithm\.controller: .*got 'pilot'"):
        parse_scenario('[algorithm]\ncontroller = "pilot"\n')
    with pytest.raises(ConfigError, match=r"^scenario\.algorithm\.leader_gain: "):
        parse_scenario("[algorithm]\nleader_gain = -1.0\n")


def test_the_lowest_heard_id_leads_and_an_agent_that_hears_nobody_holds() -> None:
    # Rows: agent 0 hears 1 and 2; agent 2 hears 1 and 3; agent 3 hears nobody; agent 4
    # hears nobody either (not the lowest member: it holds); agent 0 alone would still lead.
    table = PeerTable.empty(5, 4).merge(
        np.array([0, 0, 1, 1]),
        _states([1, 2, 1, 3], [(0, 0, 0)] * 4),
        now_s=0.0,
        stale_after_s=1.0,
    )
    c = choose_leader(np.array([0, 2, 3, 4, 5]), 0, table)
    np.testing.assert_array_equal(c.leader_id, [0, 1, 3, 4, 5])
    np.testing.assert_array_equal(c.leads, [True, False, False, False, False])
    np.testing.assert_array_equal(c.follows, [False, True, False, False, False])
    np.testing.assert_array_equal(c.holds, [False, False, True, True, True])
    alone = choose_leader(np.array([0]), 0, PeerTable.empty(1, 4))
    assert alone.leads.all()


def _tick(b: Brains, now_s: float, pos: np.ndarray, inbox: PeerState | None) -> np.ndarray:
    n = 0 if inbox is None else len(inbox)
    out = b.tick(
        TickInput(
            now_s=now_s,
            pos_m=pos,
            vel_m_s=np.zeros((1, 3)),
            sensed_points_m=np.zeros((1, 1, 3)),
            sensed_mask=np.zeros((1, 1), bool),
            inbox_rows=np.zeros(n, np.int64),
            inbox=PeerState.none() if inbox is None else inbox,
            inbox_points_m=np.zeros((n, 1, 3)),
            inbox_mask=np.zeros((n, 1), bool),
        )
    )
    return np.concatenate([out.command_m_s[0], out.ideal_m[0]])


def test_a_follower_tracks_its_slot_from_the_leader_then_holds_when_it_hears_none() -> None:
    cfg = AlgorithmConfig(controller=LF, leader_gain=1.0, leader_feedforward=1.0, alpha=1.0)
    form = FormationConfig()  # a line of spacing D across the heading
    d = form.spacing_m
    b = Brains(np.array([2]), cfg, form, RouteConfig(), CommsConfig(), 0.02, 1)
    b.set_members(np.array([0, 1, 2]))
    pos = np.array([[-0.92, 2 * d + 0.5, 20.0]])  # 1 m behind its slot, 0.5 m outside
    leader = _states([0], [(0.0, 0.0, 20.0)], vel_m_s=[[4.0, 0.0, 0.0]], stamp_s=[0.0])
    out = _tick(b, 0.02, pos, leader)
    # Slot 2 of 3 is 2 D to the left of slot 0 at heading 0, carried 0.02 s forward.
    ideal = np.array([4.0 * 0.02, 2 * d, 20.0])
    np.testing.assert_allclose(out[3:], ideal, atol=1e-9)
    # u = k_ff v_L + k_p (slot - p), with no smoothing (alpha = 1) and within the limits.
    np.testing.assert_allclose(out[:3], [5.0, -0.5, 0.0], atol=1e-9)
    # Heard no more: once the leader's entry is older than the timeout, the follower holds.
    for k in range(2, 80):
        out = _tick(b, 0.02 * k, pos, None)
    assert np.linalg.norm(out[:3]) < 1e-6


def small(n: int = 5, duration_s: float = 60.0, controller: Controller = LF) -> Scenario:
    s = load_scenario("formation")
    s = replace(
        s,
        name="small",
        agents=AgentsConfig(count=n, start_extent_m=(24.0, 24.0, 6.0)),
        route=RouteConfig(destination_m=(100.0, 0.0, 20.0)),
        run=RunConfig(max_duration_s=duration_s, stop_on_arrival=True),
    )
    return with_controller(s, controller)


def _errors(rec: Recording) -> np.ndarray:
    err = np.linalg.norm(rec.ideal_m - rec.positions_m, axis=-1)
    return np.where(rec.alive.astype(bool), err, 0.0)


def test_a_leader_follower_formation_holds_in_process() -> None:
    s = small()
    run = run_inproc(s)
    m = scenario_metrics(run)
    assert m["arrived"] and m["collisions"]["total"] == 0
    f = m["formation_frames"]
    assert f is not None
    held = f + int(5 / s.dt_s)
    assert _errors(run.recording)[held:].max() < 1.0  # held while the leader flies the route
    assert separation_series(run.recording)[held:].min() > 0.8 * s.formation.spacing_m
    end = run.recording.positions_m[-1]
    assert np.linalg.norm(end.mean(axis=0) - np.array([100.0, 0.0, 20.0])) < 5.0


def test_a_lost_leader_is_replaced_by_the_next_id_and_lone_followers_hold() -> None:
    s = small()
    lost_at = 15.0
    k0 = int(lost_at / s.dt_s)
    base = scenario_metrics(run_inproc(s))
    run = run_inproc(s, lost={0: lost_at})
    m = scenario_metrics(run)
    rec = run.recording
    assert not rec.alive[-1, 0] and rec.alive[-1, 1:].all()
    # Agent 1 takes over once agent 0 is unheard for the peer timeout: the others arrive, in
    # formation, about when they would have with the first leader.
    assert m["arrived"] and m["collisions"]["total"] == 0
    assert abs(m["frames"] - base["frames"]) <= 0.05 * base["frames"]
    assert _errors(rec)[k0 + int(3 / s.dt_s) :].max() < 1.0
    # Cut off from every peer, agent 4 (not the lowest member) holds where it was.
    alone = run_inproc(
        replace(s, run=replace(s.run, max_duration_s=30.0)),
        lost={i: lost_at for i in range(4)},
    )
    p = alone.recording.positions_m[:, 4]
    settled = k0 + int((s.comms.stale_after_s + 3.0) / s.dt_s)
    assert np.linalg.norm(p[-1] - p[settled]) < 0.5
    assert not scenario_metrics(alone)["arrived"]


def test_lost_agents_are_named_by_valid_ids() -> None:
    with pytest.raises(ConfigError, match=r"^lost: "):
        run_inproc(small(n=3), lost={7: 1.0})


pytestmark_slow = pytest.mark.slow


def _wait_frame(out: Path, frame: int, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            if json.loads((out / "progress.json").read_text())["frame"] >= frame:
                return
        except (OSError, ValueError):
            pass
        time.sleep(0.05)
    raise AssertionError(f"the world did not reach frame {frame}")


@pytestmark_slow
def test_processes_hold_the_formation_and_replace_a_killed_leader(tmp_path: Path) -> None:
    s = small(n=4, duration_s=45.0)
    s = replace(s, route=RouteConfig(destination_m=(80.0, 0.0, 20.0)))
    (tmp_path / "scenario.json").write_text(json.dumps(scenario_to_dict(s)))
    with Launcher(tmp_path / "scenario.json", s.agents.count, tmp_path) as launcher:
        _wait_frame(tmp_path, 500, 120.0)  # formed (about 240 frames) and flying the route
        launcher.kill("agent-0")
        launcher.wait_world(240.0)
    rec = Recording.load(tmp_path / "trajectories.npz")
    assert not rec.alive[-1, 0] and rec.alive[-1, 1:].all()
    err = _errors(rec)
    assert err[400:500].max() < 1.0  # the formation held behind the first leader
    assert err[-1, 1:].max() < 1.0  # and behind the next one
    survivors = rec.positions_m[-1, 1:]
    assert np.linalg.norm(survivors.mean(axis=0)[:2] - np.array([80.0, 0.0])) < 8.0
    d = np.linalg.norm(rec.positions_m[:, :, None] - rec.positions_m[:, None], axis=-1)
    d[:, np.arange(4), np.arange(4)] = np.inf
    both = rec.alive[:, :, None] & rec.alive[:, None, :]
    assert d[both].min() > s.metrics.collision_distance_m


@pytestmark_slow
def test_leader_follower_flies_over_mavlink(tmp_path: Path) -> None:
    s = small(n=3, duration_s=50.0)
    s = replace(s, route=RouteConfig(destination_m=(60.0, 0.0, 20.0)))
    m = scenario_metrics(fly(s, backend="processes", out_dir=tmp_path, vehicles="mavlink"))
    assert m["arrived"] and m["collisions"]["total"] == 0
    assert m["formation_frames"] is not None
    assert m["final_formation_error_m"] < 1.0


def test_skyflock_paper_leader_follower_runs_the_comparison(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    import deploy.paper_leader
    from deploy import cli

    calls: list[tuple[Path, int | None]] = []

    def record(out: Path, *, seeds: int | None, quiet: bool) -> int:
        calls.append((out, seeds))
        return 0

    monkeypatch.setattr(deploy.paper_leader, "run_leader_follower", record)
    out = tmp_path / "p"
    assert cli.main(["paper", "leader-follower", "--seeds", "2", "--out", str(out)]) == 0
    assert calls == [(out, 2)]
    assert cli.main(["paper", "leader-follower", "--algorithm-preset", "printed"]) == 2
    assert "--algorithm-preset: expected none with leader-follower" in capsys.readouterr().err
    assert len(calls) == 1

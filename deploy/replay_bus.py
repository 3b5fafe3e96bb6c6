"""A bus recording (deploy.record_bus) rebuilt as a `world.recording.Recording`, frame by frame.

Frame k is the world's tick k, as in a run's own recording:
- with vehicle states on the bus (bus vehicles): positions and velocities are the world's
  `VehicleState` of tick k (the simulated truth, exactly what the world recorded); the command,
  mode, ideal position, structure centre and heading, and route-done flag of frame k come from
  the agent's `VelocityCommand` answering tick k (a command stamped tick 0 under the realtime
  clock answers the last state its vehicle was sent), held from the previous frame when it is
  missing, as the world holds them; the command itself is zero then, as the world flies it;
- without them (MAVLink vehicles: the agents talk to their own autopilots, off the bus): the
  agents' `AgentBroadcast`s, by their tick (lockstep) or, when every tick is 0 (realtime), by
  receive time in steps of dt. Position and velocity are then the agent's own (its autopilot's
  estimate), the ideal position is position + the broadcast's formation error, the command is not
  known (the broadcast's velocity stands in) and neither is route-done (False: `arrived` cannot
  hold); `ESTIMATED_FROM_BROADCASTS` lists the metrics this touches.
An agent counts as alive from the first frame it answered (a command, or a broadcast) to the
last. The wind does not cross the bus: it is recorded as zero. The last frame is the tick of
the world's `done` run control when there is one.
"""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path
from typing import Any, Final

import numpy as np

from deploy.record_bus import BUS_TOPICS
from deploy.replay import ESTIMATED_ALWAYS, Flight, ReplayError, iter_json
from protocol.scenario import Scenario
from protocol.scenario_file import scenario_from_dict
from world.recording import Recording

__all__ = ["BUS_TOPICS", "ESTIMATED_FROM_BROADCASTS", "read_bus_flight"]

ESTIMATED_FROM_BROADCASTS: Final = (
    "positions and velocities are the agents' own (their autopilots' estimates, as broadcast): "
    "separation, collisions, obstacle clearance, ground height and fence breaches, formation "
    "error, formation and recovery frames, arrival and jitter all rest on them; the commands "
    "and route-done flags are not on the bus (arrived is never true); the wind is not recorded"
)
NO_WIND: Final = "the wind does not cross the bus: wind_m_s is recorded as zero"

Row = dict[str, Any]


def read_bus_flight(path: Path, override: Scenario | None) -> Flight:
    """The flight of a bus recording; `override` replaces the scenario it carries."""
    scenario = override
    states: list[Row] = []
    commands: list[tuple[int, Row]] = []  # (frame, command)
    broadcasts: list[Row] = []
    done_tick: int | None = None
    last_state_tick: dict[int, int] = defaultdict(int)
    for topic, _, msg in iter_json(path):
        if topic == "/run/scenario" and override is None:
            scenario = scenario_from_dict(msg)
        elif topic == BUS_TOPICS["VehicleState"]:
            states.append(msg)
            v = int(msg["vehicle"])
            last_state_tick[v] = max(last_state_tick[v], int(msg["tick"]))
        elif topic == BUS_TOPICS["VelocityCommand"]:
            tick = int(msg["tick"])
            commands.append((tick if tick > 0 else last_state_tick[int(msg["vehicle"])], msg))
        elif topic == BUS_TOPICS["AgentBroadcast"]:
            broadcasts.append(msg)
        elif topic == BUS_TOPICS["RunControl"] and msg["state"] == "done" and done_tick is None:
            done_tick = int(msg["tick"])
    notes = [NO_WIND]
    if scenario is None:
        scenario = Scenario()
        notes.append(
            "the recording names no scenario (record or replay it with --scenario): the "
            "default scenario's tolerances, radii and obstacles (none) are used"
        )
    if states:
        rec = _from_states(scenario, states, commands, done_tick)
        return Flight(rec, scenario, "bus: vehicle states", None, [ESTIMATED_ALWAYS], notes)
    if broadcasts:
        rec = _from_broadcasts(scenario, broadcasts, done_tick)
        estimates = [ESTIMATED_ALWAYS, ESTIMATED_FROM_BROADCASTS]
        return Flight(rec, scenario, "bus: broadcasts", None, estimates, notes)
    raise ReplayError(f"{path}: no vehicle state and no agent broadcast in the recording")


def _blank(F: int, N: int) -> dict[str, np.ndarray]:
    out = {
        k: np.zeros((F, N, 3))
        for k in (
            "positions_m",
            "velocities_m_s",
            "commands_m_s",
            "ideal_m",
            "centre_m",
            "wind_m_s",
        )
    }
    out["heading_rad"] = np.zeros((F, N))
    out["modes"] = np.zeros((F, N), dtype=np.int8)
    out["alive"] = np.zeros((F, N), dtype=np.bool_)
    out["route_done"] = np.zeros((F, N), dtype=np.bool_)
    return out


def _hold(a: np.ndarray, have: np.ndarray) -> np.ndarray:
    """`a` (F, N, ...) with each agent's rows where `have` is False (F, N) copied from its last
    row where it is True (left as they are before the first)."""
    F = have.shape[0]
    idx = np.where(have, np.arange(F)[:, None], 0)
    idx = np.maximum.accumulate(idx, axis=0)
    return np.take_along_axis(a, idx.reshape(idx.shape + (1,) * (a.ndim - 2)), axis=0)


def _alive_span(have: np.ndarray) -> np.ndarray:
    """(F, N): True from each agent's first True to its last."""
    seen = np.logical_or.accumulate(have, axis=0)
    left = np.logical_or.accumulate(have[::-1], axis=0)[::-1]
    return seen & left


def _frames(scenario: Scenario, N: int, last: int, done_tick: int | None) -> tuple[int, int]:
    F = (last if done_tick is None else min(last, done_tick)) + 1
    return F, max(N, scenario.agents.count)


def _from_states(
    scenario: Scenario, states: list[Row], commands: list[tuple[int, Row]], done_tick: int | None
) -> Recording:
    N = 1 + max(int(m["vehicle"]) for m in states)
    F, N = _frames(scenario, N, max(int(m["tick"]) for m in states), done_tick)
    a = _blank(F, N)
    have_state = np.zeros((F, N), dtype=np.bool_)
    for m in states:
        k, i = int(m["tick"]), int(m["vehicle"])
        if k < F and i < N:
            a["positions_m"][k, i] = m["pos_m"]
            a["velocities_m_s"][k, i] = m["vel_m_s"]
            have_state[k, i] = True
    have_cmd = np.zeros((F, N), dtype=np.bool_)
    for k, m in commands:
        i = int(m["vehicle"])
        if k < F and i < N:
            a["commands_m_s"][k, i] = m["vel_m_s"]
            a["modes"][k, i] = m["mode"]
            a["ideal_m"][k, i] = m["ideal_m"]
            a["centre_m"][k, i] = m["centre_m"]
            a["heading_rad"][k, i] = m["heading_rad"]
            a["route_done"][k, i] = m.get("route_done", False)
            have_cmd[k, i] = True
    for key in ("positions_m", "velocities_m_s"):
        a[key] = _hold(a[key], have_state)
    for key in ("modes", "ideal_m", "centre_m", "heading_rad", "route_done"):
        a[key] = _hold(a[key], have_cmd)
    a["alive"] = _alive_span(have_cmd)
    return Recording(dt_s=scenario.dt_s, meta={"backend": "bus recording"}, **a)


def _from_broadcasts(scenario: Scenario, broadcasts: list[Row], done_tick: int | None) -> Recording:
    dt = scenario.dt_s
    lockstep = any(int(m["tick"]) > 0 for m in broadcasts)
    t0 = min(float(m["recv_s"]) for m in broadcasts)

    def frame(m: Row) -> int:
        return int(m["tick"]) if lockstep else round((float(m["recv_s"]) - t0) / dt)

    N = 1 + max(int(m["sender"]) for m in broadcasts)
    F, N = _frames(scenario, N, max(frame(m) for m in broadcasts), done_tick)
    a = _blank(F, N)
    have = np.zeros((F, N), dtype=np.bool_)
    for m in broadcasts:
        k, i = frame(m), int(m["sender"])
        if k < F and i < N:
            pos = np.asarray(m["pos_m"], dtype=np.float64)
            a["positions_m"][k, i] = pos
            a["velocities_m_s"][k, i] = m["vel_m_s"]
            a["commands_m_s"][k, i] = m["vel_m_s"]
            a["ideal_m"][k, i] = pos + np.asarray(m["error_m"]) if m["structure_ok"] else pos
            a["centre_m"][k, i] = m["centre_m"]
            a["heading_rad"][k, i] = m["heading_rad"]
            a["modes"][k, i] = m["mode"]
            have[k, i] = True
    for key in a:
        if key not in ("alive", "route_done", "wind_m_s"):
            a[key] = _hold(a[key], have)
    a["alive"] = _alive_span(have)
    return Recording(dt_s=dt, meta={"backend": "bus recording (broadcasts)"}, **a)

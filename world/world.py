"""The simulated world both backends fly: the vehicles, the wind, the obstacles and the sensor,
one frame record, and one set of stop rules.

A backend drives it the same way every tick: read `sense()` and `ground_velocity()` for the
agents, gather their answers (in-process from `agent.brain.Brains` directly, the world node from
the bus), `record(...)` the frame, which applies the stop rules and says whether the run ends,
and else `step(commands)` the kinematics one tick. `result()` then gives the `RunResult`.

Stop rules (`[run]`, checked after each recorded frame k, in this order; `world.rules` defines
the tests): `stop_on_arrival` and the swarm has arrived; `stop_on_formation` and the formation
is complete; `stop_after_recovery` and some encounter with an obstacle (some alive agent within
`algorithm.obstacle_radius_m` of it) has recovered at k (`world.rules.Recovery`: the frame a
run's metrics call recovered); every agent that was alive has left; frame k is
`Scenario.frames`, the last of `max_duration_s`. The outcome is `arrived` whenever the arrival
rule holds at the last frame, else the reason the run ended.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import numpy as np
import numpy.typing as npt

from protocol.geofence import Geofence
from protocol.ground import Ground
from protocol.scenario import Scenario
from world.kinematics import VehicleLimits, ground_velocity, step_vehicles
from world.obstacles import ObstacleField
from world.recording import Recorder, Recording
from world.rules import Outcome, Recovery, arrived, formation_complete
from world.sensor import sense, sense_ground
from world.spawn import spawn
from world.wind import Wind

__all__ = ["Integrator", "Outcome", "Progress", "RunResult", "World"]

Progress = Callable[[int, int], None]
Integrator = Callable[
    [np.ndarray, np.ndarray, np.ndarray, np.ndarray, VehicleLimits, float],
    tuple[np.ndarray, np.ndarray],
]
"""`(pos, vel, cmd, wind, limits, dt) -> (pos, vel)`, e.g. `world.kinematics.step_vehicles`."""


@dataclasses.dataclass
class RunResult:
    """A finished run, whichever backend flew it."""

    scenario: Scenario
    recording: Recording
    field: ObstacleField
    arrived: bool  # the arrival rule at the last frame (world.rules.arrived)
    outcome: Outcome
    drops: dict[str, int] = dataclasses.field(
        default_factory=dict
    )  # peer messages the world dropped
    wall_s: float = 0.0  # wall time of the tick loop (real-time factor = frames * dt / wall_s)
    fence_fit: dict[str, Any] = dataclasses.field(default_factory=dict)  # how the mission fits

    def summary(self) -> dict[str, Any]:
        """The JSON-able facts beside the recording (the world node's `world_result.json`)."""
        return {
            "arrived": self.arrived,
            "outcome": self.outcome.value,
            "drops": dict(self.drops),
            "frames": self.recording.frames,
            "wall_s": self.wall_s,
        }

    @classmethod
    def from_summary(
        cls, scenario: Scenario, recording: Recording, summary: dict[str, Any]
    ) -> RunResult:
        return cls(
            scenario,
            recording,
            ObstacleField.from_configs(scenario.obstacles),
            bool(summary["arrived"]),
            Outcome(summary["outcome"]),
            {str(k): int(v) for k, v in summary.get("drops", {}).items()},
            float(summary.get("wall_s", 0.0)),
        )


class World:
    """The vehicles of one run and its rules; see the module docstring for the tick protocol.

    `start_pos_m` places the vehicles (MAVLink: at their autopilots' homes) instead of the
    scenario's random spawn.
    """

    def __init__(
        self,
        scenario: Scenario,
        meta: dict[str, Any],
        *,
        start_pos_m: npt.ArrayLike | None = None,
        progress: Progress | None = None,
    ) -> None:
        s = scenario
        self.s = s
        self.dt = s.dt_s
        self.n = s.agents.count
        if start_pos_m is None:
            self.pos, self.vel = spawn(s.agents, np.random.default_rng(s.seed))
        else:
            self.pos = np.array(start_pos_m, dtype=np.float64).reshape(self.n, 3)
            self.vel = np.zeros_like(self.pos)
        self.wind = Wind.from_config(s.wind, np.random.default_rng([s.seed, 1]))
        self.field = ObstacleField.from_configs(s.obstacles)
        self.sensed_field = self.field.convex_parts()
        self.ground = Ground.from_config(s.ground)
        self.geofence = Geofence.from_config(s.fence, self.ground)
        self.limits = VehicleLimits.from_config(s.vehicle)
        self.frames = s.frames
        self.w = self.wind.velocity_m_s(0.0, self.pos)  # the wind of the last integration
        self.progress = progress
        self.tick = -1  # the last frame recorded
        self.outcome: Outcome | None = None  # set when the run ends
        self.arrived = False
        self._rec = Recorder(self.dt, {**meta, "route_end_m": list(s.route.end_m)})
        self._end_m = np.asarray(s.route.end_m, dtype=np.float64)
        self._seen_alive = False
        self._recovery = Recovery(len(self.field))

    # Sensing --------------------------------------------------------------------------------
    @property
    def readings(self) -> int:
        """P, the readings per vehicle: the obstacles' convex parts, then the ground."""
        return len(self.sensed_field) + 1

    def sense(self) -> tuple[np.ndarray, np.ndarray]:
        """Every vehicle's obstacle reading: (points (N, P, 3), mask (N, P)); the last is the
        ground's (`world.sensor.sense_ground`)."""
        points, mask = sense(self.sensed_field, self.pos, self.s.sensor.range_m)
        g_points, g_mask = sense_ground(self.ground, self.pos, self.s.sensor.range_m)
        return np.concatenate([points, g_points], axis=1), np.concatenate([mask, g_mask], axis=1)

    def ground_velocity(self) -> np.ndarray:
        return ground_velocity(self.vel, self.w)

    # One frame ------------------------------------------------------------------------------
    def record(
        self,
        *,
        commands_m_s: np.ndarray,
        modes: np.ndarray,
        ideal_m: np.ndarray,
        centre_m: np.ndarray,
        heading_rad: np.ndarray,
        route_done: np.ndarray,
        alive: np.ndarray,
    ) -> bool:
        """Record the next frame (the vehicles as they are, what each agent reported for it) and
        apply the stop rules; True when the run ends with this frame (`outcome` is then set)."""
        if self.outcome is not None:
            raise RuntimeError("World.record: the run has ended")
        self.tick += 1
        k = self.tick
        self._rec.append(
            positions_m=self.pos,
            velocities_m_s=self.ground_velocity(),
            commands_m_s=commands_m_s,
            modes=modes,
            ideal_m=ideal_m,
            centre_m=centre_m,
            heading_rad=heading_rad,
            wind_m_s=self.w,
            alive=alive,
            route_done=route_done,
        )
        if self.progress is not None:
            self.progress(k, self.frames)
        end = self._stop_reason(ideal_m, centre_m, route_done, np.asarray(alive, dtype=np.bool_))
        if end is None:
            return False
        self.outcome = Outcome.ARRIVED if self.arrived else end
        return True

    def _stop_reason(
        self, ideal_m: np.ndarray, centre_m: np.ndarray, route_done: np.ndarray, alive: np.ndarray
    ) -> Outcome | None:
        s, tol = self.s, self.s.algorithm.formation_tolerance_m
        self.arrived = arrived(
            self.pos,
            ideal_m,
            centre_m,
            route_done,
            alive,
            end_m=self._end_m,
            arrive_radius_m=s.route.arrive_radius_m,
            tolerance_m=tol,
        )
        if s.run.stop_on_arrival and self.arrived:
            return Outcome.ARRIVED
        complete = formation_complete(self.pos, ideal_m, alive, tol)
        if s.run.stop_on_formation and complete:
            return Outcome.STOPPED
        if s.run.stop_after_recovery and len(self.field):
            sd = self.field.signed_distance(self.pos[alive])  # (alive agents, obstacles)
            near = (sd <= s.algorithm.obstacle_radius_m).any(axis=0)
            if self._recovery.update(near, complete):
                return Outcome.STOPPED
        self._seen_alive |= bool(alive.any())
        if self._seen_alive and not alive.any():
            return Outcome.AGENTS_LOST
        if self.tick >= self.frames:
            return Outcome.TIMED_OUT
        return None

    def step(
        self,
        commands_m_s: np.ndarray,
        *,
        wind_time_s: float | None = None,
        integrate: Integrator = step_vehicles,
    ) -> None:
        """One tick of `dt`: the wind where the vehicles are (at the last frame's time unless
        `wind_time_s` is given), then the kinematics under `commands_m_s`."""
        t = self.tick * self.dt if wind_time_s is None else wind_time_s
        self.w = self.wind.velocity_m_s(max(0.0, t), self.pos)
        self.pos, self.vel = integrate(
            self.pos, self.vel, commands_m_s, self.w, self.limits, self.dt
        )

    def result(self, *, drops: dict[str, int] | None = None, wall_s: float = 0.0) -> RunResult:
        if self.outcome is None:
            raise RuntimeError("World.result: the run has not ended")
        return RunResult(
            self.s,
            self._rec.finish(),
            self.field,
            self.arrived,
            self.outcome,
            dict(drops or {}),
            wall_s,
        )

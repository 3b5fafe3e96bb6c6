"""Vehicle kinematics: N multicopters tracking velocity setpoints, one vectorised step.

This module owns the motion model of the simulated vehicles and nothing else. It is a pure kernel:
numpy and the standard library only, no I/O, no clocks, no logging; it must not import `agent` or
`deploy` (it reads only `protocol`).

Model, per vehicle and per tick of `dt_s` seconds (world frame ENU, metres, seconds):

1. A command row with any non-finite component (NaN, +-inf) means "hold": it is replaced by the
   vehicle's current air velocity, so a bad setpoint never propagates into the state.
2. The command's norm is clamped to `max_speed_m_s`.
3. First-order lag with time constant `response_time_s`: desired acceleration
   `(cmd - vel) / max(response_time_s, dt_s)` (the `max` keeps a lag shorter than a tick from
   overshooting), its norm clamped to `max_accel_m_s2`.
4. `new_vel = vel + accel * dt`, its norm clamped to `max_speed_m_s`.
5. Semi-implicit Euler on the ground velocity: `new_pos = pos + (new_vel + wind) * dt`.

`vel` is the velocity relative to the air mass (what the autopilot controls); the ground velocity
is `vel + wind` (`ground_velocity`). Arrays are batch-first: (N, 3) float64. The speed clamp of
step 4 is the projection onto the speed ball, so a vehicle starting within its limits never changes
velocity by more than `max_accel_m_s2 * dt_s` per tick.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from protocol.scenario import VehicleConfig
from protocol.scenario_check import check_section

__all__ = [
    "VehicleLimits",
    "clamp_norm",
    "ground_velocity",
    "hold_invalid_commands",
    "step_vehicles",
]

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class VehicleLimits:
    """What a vehicle can do: top air speed (m/s), top acceleration (m/s^2), lag constant (s).

    The bounds are the scenario schema's (`VehicleConfig`), checked by `from_config`.
    """

    max_speed_m_s: float
    max_accel_m_s2: float
    response_time_s: float

    @classmethod
    def from_config(cls, cfg: VehicleConfig) -> VehicleLimits:
        """The limits of a scenario's `vehicle` table; `ConfigError` if it breaks the schema."""
        cfg = check_section(cfg, "scenario.vehicle")
        return cls(
            max_speed_m_s=float(cfg.max_speed_m_s),
            max_accel_m_s2=float(cfg.max_accel_m_s2),
            response_time_s=float(cfg.response_time_s),
        )


def clamp_norm(vectors: npt.ArrayLike, max_norm: float) -> FloatArray:
    """Scale each row (..., 3) whose Euclidean norm exceeds `max_norm` down to `max_norm`.

    Rows at or under the limit (including zero rows) are returned unchanged; never divides by 0.
    """
    v = np.asarray(vectors, dtype=np.float64)
    norm = np.linalg.norm(v, axis=-1, keepdims=True)
    over = norm > max_norm
    scale = np.divide(max_norm, norm, out=np.ones_like(norm), where=over)
    return v * scale


def hold_invalid_commands(cmd_m_s: npt.ArrayLike, vel_m_s: npt.ArrayLike) -> FloatArray:
    """Replace every command row (N, 3) with a non-finite component by the current velocity."""
    cmd = np.asarray(cmd_m_s, dtype=np.float64)
    vel = np.asarray(vel_m_s, dtype=np.float64)
    valid = np.all(np.isfinite(cmd), axis=-1, keepdims=True)
    return np.where(valid, cmd, vel)


def ground_velocity(air_vel_m_s: npt.ArrayLike, wind_m_s: npt.ArrayLike) -> FloatArray:
    """Ground velocity (N, 3), m/s ENU: air-relative velocity plus the wind at the vehicle."""
    return np.asarray(air_vel_m_s, dtype=np.float64) + np.asarray(wind_m_s, dtype=np.float64)


def _lag_acceleration(
    cmd_m_s: FloatArray, vel_m_s: FloatArray, limits: VehicleLimits, dt_s: float
) -> FloatArray:
    """First-order lag toward the command, the acceleration's norm clamped (N, 3) m/s^2."""
    tau_s = max(limits.response_time_s, dt_s)
    return clamp_norm((cmd_m_s - vel_m_s) / tau_s, limits.max_accel_m_s2)


def step_vehicles(
    pos_m: npt.ArrayLike,
    vel_m_s: npt.ArrayLike,
    cmd_m_s: npt.ArrayLike,
    wind_m_s: npt.ArrayLike,
    limits: VehicleLimits,
    dt_s: float,
) -> tuple[FloatArray, FloatArray]:
    """Advance N vehicles by one tick of `dt_s` seconds (see the module docstring for the model).

    pos_m (N, 3) m, vel_m_s (N, 3) air-relative m/s, cmd_m_s (N, 3) air-relative setpoint m/s,
    wind_m_s (N, 3) m/s, all ENU. Returns `(new_pos_m, new_air_vel_m_s)`, both (N, 3).
    A command row with any non-finite component holds the current velocity.
    """
    if not (np.isfinite(dt_s) and dt_s > 0.0):
        raise ValueError(f"dt_s must be a finite float > 0, got {dt_s!r}")
    pos = np.asarray(pos_m, dtype=np.float64)
    vel = np.asarray(vel_m_s, dtype=np.float64)
    wind = np.asarray(wind_m_s, dtype=np.float64)
    cmd = clamp_norm(hold_invalid_commands(cmd_m_s, vel), limits.max_speed_m_s)
    accel = _lag_acceleration(cmd, vel, limits, dt_s)
    new_vel = clamp_norm(vel + accel * dt_s, limits.max_speed_m_s)
    new_pos = pos + ground_velocity(new_vel, wind) * dt_s
    return new_pos, new_vel

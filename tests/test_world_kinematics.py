"""world.kinematics: limits, lag, wind drift, hold on bad commands, batch equals per-vehicle."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from protocol.errors import ConfigError
from protocol.scenario import VehicleConfig
from world.kinematics import (
    VehicleLimits,
    clamp_norm,
    ground_velocity,
    hold_invalid_commands,
    step_vehicles,
)

LIMITS = VehicleLimits.from_config(VehicleConfig())  # 12 m/s, 8 m/s^2, 0.15 s
DT_S = 0.02
TOL = 1e-9

coords = st.floats(-100.0, 100.0, allow_nan=False, allow_infinity=False)


def vec_batch(n: int) -> st.SearchStrategy[np.ndarray]:
    return arrays(np.float64, (n, 3), elements=coords)


def zeros(n: int) -> np.ndarray:
    return np.zeros((n, 3))


def test_limits_from_config() -> None:
    cfg = VehicleConfig(max_speed_m_s=10.0, max_accel_m_s2=5.0, response_time_s=0.2)
    assert VehicleLimits.from_config(cfg) == VehicleLimits(10.0, 5.0, 0.2)


@pytest.mark.parametrize(
    ("speed", "accel", "tau", "path"),
    [
        (0.0, 1.0, 0.1, "scenario.vehicle.max_speed_m_s"),
        (1.0, -1.0, 0.1, "scenario.vehicle.max_accel_m_s2"),
        (1.0, 1.0, -0.1, "scenario.vehicle.response_time_s"),
        (1.0, 1.0, 0.0, "scenario.vehicle.response_time_s"),  # the schema's > 0, as in a file
        (1.0, math.inf, 0.1, "scenario.vehicle.max_accel_m_s2"),
    ],
)
def test_limits_reject_bad_values(speed: float, accel: float, tau: float, path: str) -> None:
    cfg = VehicleConfig(max_speed_m_s=speed, max_accel_m_s2=accel, response_time_s=tau)
    with pytest.raises(ConfigError) as info:
        VehicleLimits.from_config(cfg)
    assert info.value.path == path


def test_clamp_norm_exact() -> None:
    v = np.array([[3.0, 4.0, 0.0], [0.0, 0.0, 0.0], [0.3, 0.4, 0.0]])
    out = clamp_norm(v, 1.0)
    np.testing.assert_allclose(out, [[0.6, 0.8, 0.0], [0.0, 0.0, 0.0], [0.3, 0.4, 0.0]])


@settings(max_examples=100, deadline=None)
@given(cmd=vec_batch(5), vel_dir=vec_batch(5))
def test_speed_never_exceeds_max(cmd: np.ndarray, vel_dir: np.ndarray) -> None:
    vel = clamp_norm(vel_dir, LIMITS.max_speed_m_s)
    pos = zeros(5)
    for _ in range(20):
        pos, vel = step_vehicles(pos, vel, cmd * 10.0, zeros(5), LIMITS, DT_S)
        assert np.all(np.linalg.norm(vel, axis=1) <= LIMITS.max_speed_m_s + TOL)


@settings(max_examples=100, deadline=None)
@given(cmd=vec_batch(5), vel_dir=vec_batch(5))
def test_acceleration_never_exceeds_max(cmd: np.ndarray, vel_dir: np.ndarray) -> None:
    vel = clamp_norm(vel_dir, LIMITS.max_speed_m_s)
    _, new_vel = step_vehicles(zeros(5), vel, cmd, zeros(5), LIMITS, DT_S)
    accel = np.linalg.norm(new_vel - vel, axis=1) / DT_S
    assert np.all(accel <= LIMITS.max_accel_m_s2 + 1e-6)


def test_first_order_lag_exact_step() -> None:
    # Below the accel limit: dv = (cmd - v) * dt / tau = 0.1 * 0.02 / 0.15.
    cmd = np.array([[0.1, 0.0, 0.0]])
    _, vel = step_vehicles(zeros(1), zeros(1), cmd, zeros(1), LIMITS, DT_S)
    np.testing.assert_allclose(vel, [[0.1 * DT_S / 0.15, 0.0, 0.0]])


def test_accel_limited_step_exact() -> None:
    cmd = np.array([[0.0, 10.0, 0.0]])
    _, vel = step_vehicles(zeros(1), zeros(1), cmd, zeros(1), LIMITS, DT_S)
    np.testing.assert_allclose(vel, [[0.0, LIMITS.max_accel_m_s2 * DT_S, 0.0]])


def test_lag_shorter_than_tick_reaches_command_in_one_step() -> None:
    fast = VehicleLimits(max_speed_m_s=12.0, max_accel_m_s2=1000.0, response_time_s=0.0)
    cmd = np.array([[1.0, -2.0, 0.5]])
    _, vel = step_vehicles(zeros(1), zeros(1), cmd, zeros(1), fast, DT_S)
    np.testing.assert_allclose(vel, cmd)


def test_steady_state_reaches_command() -> None:
    cmd = np.array([[5.0, -3.0, 1.0], [0.0, 0.0, 0.0]])
    pos, vel = zeros(2), np.array([[0.0, 0.0, 0.0], [4.0, 4.0, 0.0]])
    for _ in range(500):  # 10 s, many time constants
        pos, vel = step_vehicles(pos, vel, cmd, zeros(2), LIMITS, DT_S)
    np.testing.assert_allclose(vel, cmd, atol=1e-9)


def test_command_above_max_speed_is_clamped() -> None:
    cmd = np.array([[100.0, 0.0, 0.0]])
    pos, vel = zeros(1), zeros(1)
    for _ in range(500):
        pos, vel = step_vehicles(pos, vel, cmd, zeros(1), LIMITS, DT_S)
    np.testing.assert_allclose(vel, [[LIMITS.max_speed_m_s, 0.0, 0.0]], atol=1e-9)


def test_zero_wind_zero_command_holds_position() -> None:
    pos0 = np.array([[1.0, 2.0, 3.0], [-4.0, 5.0, 20.0]])
    pos, vel = pos0.copy(), zeros(2)
    for _ in range(100):
        pos, vel = step_vehicles(pos, vel, zeros(2), zeros(2), LIMITS, DT_S)
    np.testing.assert_array_equal(pos, pos0)
    np.testing.assert_array_equal(vel, zeros(2))


def test_wind_drifts_position_by_wind_times_dt() -> None:
    wind = np.array([[0.0, 2.0, 0.0], [-1.0, 0.0, 0.5]])
    pos0 = np.array([[1.0, 2.0, 3.0], [0.0, 0.0, 10.0]])
    pos, vel = step_vehicles(pos0, zeros(2), zeros(2), wind, LIMITS, DT_S)
    np.testing.assert_allclose(pos, pos0 + wind * DT_S)
    np.testing.assert_array_equal(vel, zeros(2))
    np.testing.assert_allclose(ground_velocity(vel, wind), wind)


def test_position_integrates_new_ground_velocity() -> None:
    vel0 = np.array([[3.0, 0.0, 0.0]])
    wind = np.array([[0.0, 1.0, 0.0]])
    pos, vel = step_vehicles(zeros(1), vel0, vel0, wind, LIMITS, DT_S)
    np.testing.assert_allclose(vel, vel0)
    np.testing.assert_allclose(pos, [[3.0 * DT_S, 1.0 * DT_S, 0.0]])


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_command_holds_velocity(bad: float) -> None:
    vel0 = np.array([[1.0, 2.0, 0.0], [0.0, 0.0, 0.0]])
    cmd = np.array([[bad, 0.0, 0.0], [1.0, 0.0, 0.0]])
    pos, vel = step_vehicles(zeros(2), vel0, cmd, zeros(2), LIMITS, DT_S)
    assert np.all(np.isfinite(pos)) and np.all(np.isfinite(vel))
    np.testing.assert_array_equal(vel[0], vel0[0])
    np.testing.assert_allclose(pos[0], vel0[0] * DT_S)
    assert vel[1, 0] > 0.0  # the valid row still tracks its command


def test_hold_invalid_commands_rowwise() -> None:
    cmd = np.array([[np.nan, 1.0, 1.0], [1.0, 1.0, 1.0]])
    vel = np.array([[7.0, 8.0, 9.0], [0.0, 0.0, 0.0]])
    np.testing.assert_array_equal(hold_invalid_commands(cmd, vel), [[7.0, 8.0, 9.0], [1, 1, 1]])


@settings(max_examples=50, deadline=None)
@given(pos=vec_batch(6), vel=vec_batch(6), cmd=vec_batch(6), wind=vec_batch(6))
def test_batch_equals_single_calls(
    pos: np.ndarray, vel: np.ndarray, cmd: np.ndarray, wind: np.ndarray
) -> None:
    batch_pos, batch_vel = step_vehicles(pos, vel, cmd, wind, LIMITS, DT_S)
    for i in range(pos.shape[0]):
        one_pos, one_vel = step_vehicles(
            pos[i : i + 1], vel[i : i + 1], cmd[i : i + 1], wind[i : i + 1], LIMITS, DT_S
        )
        np.testing.assert_array_equal(batch_pos[i : i + 1], one_pos)
        np.testing.assert_array_equal(batch_vel[i : i + 1], one_vel)


def test_rejects_bad_dt() -> None:
    with pytest.raises(ValueError):
        step_vehicles(zeros(1), zeros(1), zeros(1), zeros(1), LIMITS, 0.0)

"""Frames: the one place where NED meets the world's ENU, and where geodetic meets local.

skyflock's world frame is ENU (x east, y north, z up) in metres around a geodetic origin that
every vehicle of a swarm shares. MAVLink speaks NED (x north, y east, z down) relative to each
autopilot's own home, and WGS84 latitude, longitude and altitude for global positions. Nothing
outside this module converts between them.

Geodetic conversion is exact (WGS84 ellipsoid, through ECEF, with Heikkinen's closed-form
inverse), so that vehicles hundreds of metres or kilometres apart still share one frame to
millimetres. MAVLink's altitudes are AMSL; here they are taken as heights above the ellipsoid
(the geoid offset is a constant for a swarm's few kilometres and cancels in a local frame).

Pure: numpy and the standard library only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from protocol.scenario import Altitude, Latitude, Longitude
from protocol.scenario_check import check_value

__all__ = ["GeodeticOrigin", "enu_to_ned", "ned_to_enu"]

_A = 6378137.0  # WGS84 semi-major axis, m
_F = 1.0 / 298.257223563
_B = _A * (1.0 - _F)
_E2 = _F * (2.0 - _F)  # first eccentricity squared
_EP2 = (_A * _A - _B * _B) / (_B * _B)  # second eccentricity squared


def ned_to_enu(v: npt.ArrayLike) -> np.ndarray:
    """(..., 3) NED vectors as ENU: (n, e, d) -> (e, n, -d). Its own inverse's mirror."""
    a = np.asarray(v, dtype=np.float64)
    return np.stack([a[..., 1], a[..., 0], -a[..., 2]], axis=-1)


def enu_to_ned(v: npt.ArrayLike) -> np.ndarray:
    """(..., 3) ENU vectors as NED: (e, n, u) -> (n, e, -u)."""
    a = np.asarray(v, dtype=np.float64)
    return np.stack([a[..., 1], a[..., 0], -a[..., 2]], axis=-1)


def _ecef(lat_rad: np.ndarray, lon_rad: np.ndarray, alt_m: np.ndarray) -> np.ndarray:
    s = np.sin(lat_rad)
    n = _A / np.sqrt(1.0 - _E2 * s * s)
    c = np.cos(lat_rad)
    return np.stack(
        [
            (n + alt_m) * c * np.cos(lon_rad),
            (n + alt_m) * c * np.sin(lon_rad),
            (n * (1.0 - _E2) + alt_m) * s,
        ],
        axis=-1,
    )


def _geodetic(xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """ECEF -> (lat rad, lon rad, alt m), Heikkinen's exact closed form."""
    x, y, z = xyz[..., 0], xyz[..., 1], xyz[..., 2]
    r = np.hypot(x, y)
    f = 54.0 * _B * _B * z * z
    g = r * r + (1.0 - _E2) * z * z - _E2 * (_A * _A - _B * _B)
    c = _E2 * _E2 * f * r * r / (g * g * g)
    s = np.cbrt(1.0 + c + np.sqrt(c * c + 2.0 * c))
    p = f / (3.0 * (s + 1.0 / s + 1.0) ** 2 * g * g)
    q = np.sqrt(1.0 + 2.0 * _E2 * _E2 * p)
    r0 = -(p * _E2 * r) / (1.0 + q) + np.sqrt(
        0.5 * _A * _A * (1.0 + 1.0 / q)
        - p * (1.0 - _E2) * z * z / (q * (1.0 + q))
        - 0.5 * p * r * r
    )
    u = np.sqrt((r - _E2 * r0) ** 2 + z * z)
    v = np.sqrt((r - _E2 * r0) ** 2 + (1.0 - _E2) * z * z)
    z0 = _B * _B * z / (_A * v)
    alt = u * (1.0 - _B * _B / (_A * v))
    lat = np.arctan((z + _EP2 * z0) / r)
    lon = np.arctan2(y, x)
    return lat, lon, alt


@dataclass(frozen=True)
class GeodeticOrigin:
    """The swarm's shared origin: world ENU (0, 0, 0) is at this latitude, longitude, altitude."""

    lat_deg: float
    lon_deg: float
    alt_m: float

    def __post_init__(self) -> None:
        # The bounds of the scenario's `[mavlink]` origin (`protocol.scenario`); ConfigError.
        check_value("origin.lat_deg", self.lat_deg, Latitude)
        check_value("origin.lon_deg", self.lon_deg, Longitude)
        check_value("origin.alt_m", self.alt_m, Altitude)

    def _rotation(self) -> np.ndarray:
        lat, lon = math.radians(self.lat_deg), math.radians(self.lon_deg)
        sl, cl, so, co = math.sin(lat), math.cos(lat), math.sin(lon), math.cos(lon)
        # Rows: east, north, up, in ECEF.
        return np.array([[-so, co, 0.0], [-sl * co, -sl * so, cl], [cl * co, cl * so, sl]])

    def _ecef0(self) -> np.ndarray:
        return _ecef(
            np.radians(self.lat_deg), np.radians(self.lon_deg), np.asarray(self.alt_m, float)
        )

    def to_enu(
        self, lat_deg: npt.ArrayLike, lon_deg: npt.ArrayLike, alt_m: npt.ArrayLike
    ) -> np.ndarray:
        """Geodetic positions as (..., 3) world ENU metres."""
        xyz = _ecef(
            np.radians(np.asarray(lat_deg, float)),
            np.radians(np.asarray(lon_deg, float)),
            np.asarray(alt_m, float),
        )
        return (xyz - self._ecef0()) @ self._rotation().T

    def to_geodetic(self, enu_m: npt.ArrayLike) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(..., 3) world ENU metres as (latitude deg, longitude deg, altitude m)."""
        xyz = np.asarray(enu_m, dtype=np.float64) @ self._rotation() + self._ecef0()
        lat, lon, alt = _geodetic(xyz)
        return np.degrees(lat), np.degrees(lon), alt

"""Frames: the one place where NED meets the world's ENU, and where geodetic meets local.

skyflock's world frame is ENU (x east, y north, z up) in metres around a geodetic origin that
every vehicle of a swarm shares. MAVLink speaks NED (x north, y east, z down) relative to each
autopilot's own home, and WGS84 latitude, longitude and altitude for global positions. Nothing
outside this module converts between them.

Geodetic conversion is pymap3d's (WGS84 ellipsoid, through ECEF), exact enough that vehicles
hundreds of metres or kilometres apart still share one frame to millimetres: against the closed
form (Heikkinen's inverse) this module used before, it agrees to 4e-9 m over origins at latitudes
-80..80 and points 10 km around them. MAVLink's altitudes are AMSL; here they are taken as
heights above the ellipsoid (the geoid offset is a constant for a swarm's few kilometres and
cancels in a local frame).

Pure: numpy, pymap3d and the standard library only.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
import pymap3d as pm

from protocol.scenario import Altitude, Latitude, Longitude
from protocol.scenario_check import check_value

__all__ = ["GeodeticOrigin", "enu_to_ned", "ned_to_enu"]


def ned_to_enu(v: npt.ArrayLike) -> np.ndarray:
    """(..., 3) NED vectors as ENU: (n, e, d) -> (e, n, -d). Its own inverse's mirror."""
    a = np.asarray(v, dtype=np.float64)
    return np.stack([a[..., 1], a[..., 0], -a[..., 2]], axis=-1)


def enu_to_ned(v: npt.ArrayLike) -> np.ndarray:
    """(..., 3) ENU vectors as NED: (e, n, u) -> (n, e, -u)."""
    a = np.asarray(v, dtype=np.float64)
    return np.stack([a[..., 1], a[..., 0], -a[..., 2]], axis=-1)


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

    def to_enu(
        self, lat_deg: npt.ArrayLike, lon_deg: npt.ArrayLike, alt_m: npt.ArrayLike
    ) -> np.ndarray:
        """Geodetic positions as (..., 3) world ENU metres."""
        e, n, u = pm.geodetic2enu(
            np.asarray(lat_deg, float),
            np.asarray(lon_deg, float),
            np.asarray(alt_m, float),
            self.lat_deg,
            self.lon_deg,
            self.alt_m,
        )
        return np.stack([np.asarray(e), np.asarray(n), np.asarray(u)], axis=-1)

    def to_geodetic(self, enu_m: npt.ArrayLike) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(..., 3) world ENU metres as (latitude deg, longitude deg, altitude m)."""
        p = np.asarray(enu_m, dtype=np.float64)
        lat, lon, alt = pm.enu2geodetic(
            p[..., 0], p[..., 1], p[..., 2], self.lat_deg, self.lon_deg, self.alt_m
        )
        return np.asarray(lat), np.asarray(lon), np.asarray(alt)

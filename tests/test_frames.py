"""NED/ENU and geodetic conversions (protocol.frames): exact round trips, known values."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol.errors import ConfigError
from protocol.frames import GeodeticOrigin, enu_to_ned, ned_to_enu

finite = st.floats(-1e4, 1e4, allow_nan=False)
vec = st.tuples(finite, finite, finite)
origins = st.builds(
    GeodeticOrigin,
    st.floats(-80.0, 80.0),
    st.floats(-180.0, 180.0),
    st.floats(-100.0, 4000.0),
)


def test_ned_enu_axes() -> None:
    # north 1, east 2, down 3 is east 2, north 1, up -3
    assert ned_to_enu([1.0, 2.0, 3.0]).tolist() == [2.0, 1.0, -3.0]
    assert enu_to_ned([2.0, 1.0, -3.0]).tolist() == [1.0, 2.0, 3.0]


@given(vec)
def test_ned_enu_round_trip(v: tuple[float, float, float]) -> None:
    assert ned_to_enu(enu_to_ned(v)).tolist() == list(v)
    assert enu_to_ned(ned_to_enu(v)).tolist() == list(v)


@settings(max_examples=200)
@given(origins, vec)
def test_geodetic_round_trip_to_a_millimetre(origin: GeodeticOrigin, p: tuple) -> None:
    lat, lon, alt = origin.to_geodetic(np.array(p))
    back = origin.to_enu(lat, lon, alt)
    assert np.allclose(back, p, atol=1e-3)


def test_origin_is_zero_and_axes_point_east_north_up() -> None:
    o = GeodeticOrigin(47.397742, 8.545594, 488.0)
    assert np.allclose(o.to_enu(47.397742, 8.545594, 488.0), 0.0, atol=1e-6)
    east = o.to_enu(*o.to_geodetic(np.array([100.0, 0.0, 0.0])))
    lat, lon, alt = o.to_geodetic(np.array([0.0, 111.2, 0.0]))
    assert lat > 47.397742 + 0.0009 and abs(lon - 8.545594) < 1e-9  # 111 m north: +0.001 deg
    assert np.allclose(east, [100.0, 0.0, 0.0], atol=1e-6)
    _, _, up = o.to_geodetic(np.array([0.0, 0.0, 25.0]))
    assert float(up) == pytest.approx(513.0, abs=1e-6)


def test_two_homes_share_one_frame() -> None:
    """A vehicle's local NED offset from its own home lands on one world point."""
    o = GeodeticOrigin(-33.9, 151.2, 20.0)
    home = np.array([350.0, -120.0, 0.0])
    lat, lon, alt = o.to_geodetic(home)
    home_again = o.to_enu(lat, lon, alt)
    local_ned = enu_to_ned(np.array([10.0, 5.0, 20.0]))
    assert np.allclose(home_again + ned_to_enu(local_ned), [360.0, -115.0, 20.0], atol=1e-6)


@pytest.mark.parametrize(
    ("lat", "lon", "alt", "field"),
    [
        (95.0, 0.0, 0.0, "origin.lat_deg"),
        (0.0, 200.0, 0.0, "origin.lon_deg"),
        (0.0, 0.0, float("nan"), "origin.alt_m"),
    ],
)
def test_bad_origin_names_the_field(lat: float, lon: float, alt: float, field: str) -> None:
    with pytest.raises(ConfigError, match=field.replace(".", r"\.")):
        GeodeticOrigin(lat, lon, alt)


def test_geodetic_values_match_the_closed_form_to_a_micrometre() -> None:
    """pymap3d against values of Heikkinen's closed-form inverse (WGS84), kept as numbers."""
    o = GeodeticOrigin(-33.9, 151.2, 20.0)
    lat, lon, alt = o.to_geodetic(np.array([350.0, -120.0, 30.0]))
    assert float(lat) == pytest.approx(-33.90108178840873, abs=1e-11)  # 1e-11 deg: 1 um
    assert float(lon) == pytest.approx(151.20378409227996, abs=1e-11)
    assert float(alt) == pytest.approx(50.01072594400128, abs=1e-6)
    enu = o.to_enu(-33.89, 151.21, 100.0)
    assert np.allclose(enu, [925.05147152, 1109.17733194, 79.83619857], atol=1e-6)


def test_geodetic_conversion_is_batch_first() -> None:
    o = GeodeticOrigin(47.397742, 8.545594, 488.0)
    pts = np.array([[0.0, 0.0, 0.0], [100.0, -50.0, 10.0], [-3.0, 4.0, 5.0]])
    lat, lon, alt = o.to_geodetic(pts)
    assert lat.shape == lon.shape == alt.shape == (3,)
    assert o.to_enu(lat, lon, alt).shape == (3, 3)
    assert np.allclose(o.to_enu(lat, lon, alt), pts, atol=1e-6)

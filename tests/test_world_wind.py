"""world.wind: Perlin noise properties and the seeded one-axis wind field."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol.errors import ConfigError
from protocol.scenario import WindAxis, WindConfig
from world.wind import Wind, fade, make_gradients, perlin1d

ON = WindConfig(enabled=True, axis=WindAxis.Y, intensity_m_s=2.0, turbulence=0.5, frequency_hz=1.0)
POS = np.array([[0.0, 0.0, 20.0], [50.0, -10.0, 20.0], [300.0, 200.0, 30.0]])
TIMES_S = np.linspace(0.0, 120.0, 2401)


def wind(cfg: WindConfig = ON, seed: int = 7) -> Wind:
    return Wind.from_config(cfg, np.random.default_rng(seed))


def series(w: Wind, pos: np.ndarray = POS) -> np.ndarray:
    """Wind (T, N, 3) over TIMES_S."""
    return np.stack([w.velocity_m_s(float(t), pos) for t in TIMES_S])


def test_fade_endpoints() -> None:
    np.testing.assert_allclose(fade(np.array([0.0, 0.5, 1.0])), [0.0, 0.5, 1.0])


def test_perlin_zero_on_lattice_and_bounded() -> None:
    g = make_gradients(np.random.default_rng(0), 64)
    np.testing.assert_allclose(perlin1d(np.arange(-10.0, 100.0), g), 0.0, atol=1e-12)
    n = perlin1d(np.linspace(-50.0, 150.0, 20001), g)
    assert np.all(np.abs(n) <= 1.0)
    assert np.std(n) > 0.1


def test_perlin_extreme_gradients_reach_one() -> None:
    g = np.array([1.0, -1.0])
    np.testing.assert_allclose(perlin1d(np.array([0.5]), g), [1.0])


def test_perlin_is_periodic_in_table_size() -> None:
    g = make_gradients(np.random.default_rng(1), 16)
    t = np.linspace(0.0, 16.0, 101)
    np.testing.assert_allclose(perlin1d(t, g), perlin1d(t + 16.0, g), atol=1e-9)


@settings(max_examples=100, deadline=None)
@given(t=st.floats(-1e3, 1e3, allow_nan=False))
def test_perlin_is_continuous(t: float) -> None:
    g = make_gradients(np.random.default_rng(2), 256)
    a, b = perlin1d(np.array([t, t + 1e-6]), g)
    assert abs(a - b) <= 5.75e-6  # |slope| <= 2 (1 + max fade') = 5.75


def test_deterministic_per_seed() -> None:
    np.testing.assert_array_equal(series(wind(seed=3)), series(wind(seed=3)))


def test_different_seeds_differ() -> None:
    assert not np.allclose(series(wind(seed=3)), series(wind(seed=4)))


@pytest.mark.parametrize(("axis", "index"), [(WindAxis.X, 0), (WindAxis.Y, 1), (WindAxis.Z, 2)])
def test_only_the_chosen_axis_is_non_zero(axis: WindAxis, index: int) -> None:
    cfg = WindConfig(enabled=True, axis=axis, intensity_m_s=1.0, turbulence=0.3, frequency_hz=0.7)
    w = series(wind(cfg))
    others = [i for i in range(3) if i != index]
    np.testing.assert_array_equal(w[..., others], 0.0)
    assert np.max(np.abs(w[..., index])) > 0.1


@pytest.mark.parametrize(("intensity", "turbulence", "freq"), [(1.0, 0.3, 0.7), (2.0, 0.5, 1.0)])
def test_magnitude_bounded_by_intensity(intensity: float, turbulence: float, freq: float) -> None:
    cfg = WindConfig(True, WindAxis.Y, intensity, turbulence, freq)
    speed = np.abs(series(wind(cfg))[..., 1])
    assert np.max(speed) <= intensity + 1e-12
    assert np.max(speed) > 0.25 * intensity  # it actually blows


def test_continuity_small_dt_small_change() -> None:
    w = wind()
    dt_s = 1e-4
    for t in np.linspace(0.0, 60.0, 301):
        a = w.velocity_m_s(float(t), POS)
        b = w.velocity_m_s(float(t) + dt_s, POS)
        # |dn/dt| <= 2 (1 + max fade') = 5.75 per noise unit; the fastest octave runs at 8 f.
        assert np.max(np.abs(a - b)) <= ON.intensity_m_s * 5.75 * 8.0 * ON.frequency_hz * dt_s


def test_far_apart_agents_feel_different_gusts() -> None:
    w = series(wind())
    assert not np.allclose(w[:, 0, 1], w[:, 2, 1])


def test_zero_turbulence_is_the_base_layer_only() -> None:
    smooth = WindConfig(True, WindAxis.X, 1.0, 0.0, 0.7)
    w = wind(smooth)
    t_s = 3.3
    base = perlin1d(np.array([0.7 * t_s + w.offsets[0]]), w.gradients[0])
    np.testing.assert_allclose(w.velocity_m_s(t_s, np.zeros((1, 3)))[0, 0], base[0])


def test_disabled_gives_zeros() -> None:
    off = WindConfig(enabled=False, intensity_m_s=5.0)
    np.testing.assert_array_equal(series(wind(off)), 0.0)
    assert wind(off).velocity_m_s(1.0, POS).shape == (3, 3)


def test_disabled_consumes_the_same_randomness() -> None:
    rng_on, rng_off = np.random.default_rng(9), np.random.default_rng(9)
    Wind.from_config(ON, rng_on)
    Wind.from_config(WindConfig(enabled=False), rng_off)
    assert rng_on.random() == rng_off.random()


@pytest.mark.parametrize(
    ("cfg", "path"),
    [
        (WindConfig(True, intensity_m_s=-1.0), "scenario.wind.intensity_m_s"),
        (WindConfig(True, turbulence=1.5), "scenario.wind.turbulence"),
        (WindConfig(True, frequency_hz=float("nan")), "scenario.wind.frequency_hz"),
    ],
)
def test_rejects_bad_config(cfg: WindConfig, path: str) -> None:
    with pytest.raises(ConfigError) as err:
        wind(cfg)
    assert err.value.path == path

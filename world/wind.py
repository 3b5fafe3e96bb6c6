"""Perlin-noise wind along one axis (the paper's section 5.6: intensity, turbulence, frequency).

This module owns the wind field of the simulated world. It is a pure kernel: numpy and the standard
library only, no I/O, no clocks, no global random state (randomness comes from the
`numpy.random.Generator` given to `Wind.from_config`); it must not import `agent` or `deploy`.

The paper names only the parameters; the formula is skyflock's choice. With `I = intensity_m_s`,
`T = turbulence` (0..1), `f = frequency_hz`, time `t` (s) and position `(x, y)` (m, ENU):

    phase(x, y) = (x + y) / L,  L = 200 m (agents far apart feel slightly different gusts)
    base(t)     = n_0(f t + phase)
    gust(t)     = sum_{k=1..3} 2^-k n_k(2^k f t + phase) / sum_{k=1..3} 2^-k
    w(t, x, y)  = I ((1 - T) base(t) + T gust(t))

along `axis`, zero on the other two axes. Each `n_k` is 1-D gradient (Perlin) noise with its own
gradient table and a random offset (so that `t = 0` is not a lattice zero), values in [-1, 1]
(exactly: slopes lie in [-1, 1] and the noise is scaled by 2), C2-smooth (quintic fade). Hence
|w| <= I everywhere. A disabled config gives zero wind; `from_config` draws the same amount from
the generator whether or not the wind is enabled, so enabling wind does not shift other streams.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from protocol.scenario import WindAxis, WindConfig
from protocol.scenario_check import check_section

__all__ = [
    "GUST_OCTAVES",
    "SPATIAL_SCALE_M",
    "TABLE_SIZE",
    "Wind",
    "fade",
    "make_gradients",
    "perlin1d",
]

FloatArray = npt.NDArray[np.float64]

GUST_OCTAVES = 3
SPATIAL_SCALE_M = 200.0
TABLE_SIZE = 1024

_AXIS_INDEX = {WindAxis.X: 0, WindAxis.Y: 1, WindAxis.Z: 2}


def fade(f: npt.ArrayLike) -> FloatArray:
    """Perlin's quintic fade 6f^5 - 15f^4 + 10f^3 (0 -> 0, 1 -> 1, zero 1st and 2nd derivative)."""
    x = np.asarray(f, dtype=np.float64)
    return x * x * x * (x * (x * 6.0 - 15.0) + 10.0)


def make_gradients(rng: np.random.Generator, size: int = TABLE_SIZE) -> FloatArray:
    """A gradient table (size,) of slopes uniform in [-1, 1]; the noise repeats every `size`."""
    return rng.uniform(-1.0, 1.0, size=size)


def perlin1d(t: npt.ArrayLike, gradients: npt.ArrayLike) -> FloatArray:
    """1-D gradient noise at `t` (any shape, lattice spacing 1) from a gradient table (P,).

    Zero at integer `t`, values in [-1, 1], periodic with period P.
    """
    g = np.asarray(gradients, dtype=np.float64)
    x = np.asarray(t, dtype=np.float64)
    cell = np.floor(x)
    f = x - cell
    i0 = np.mod(cell, g.size).astype(np.intp)
    i1 = np.mod(i0 + 1, g.size)
    s = fade(f)
    return 2.0 * ((1.0 - s) * g[i0] * f + s * g[i1] * (f - 1.0))


@dataclass(frozen=True, eq=False)
class Wind:
    """A seeded wind field; `velocity_m_s(t_s, pos_m)` gives the wind at N positions.

    `gradients` (1 + GUST_OCTAVES, P) and `offsets` (1 + GUST_OCTAVES,): row 0 is the base
    layer, rows 1..3 the gust octaves.
    """

    enabled: bool
    axis_index: int
    intensity_m_s: float
    turbulence: float
    frequency_hz: float
    gradients: FloatArray
    offsets: FloatArray
    spatial_scale_m: float = SPATIAL_SCALE_M

    @classmethod
    def from_config(cls, cfg: WindConfig, rng: np.random.Generator) -> Wind:
        cfg = check_section(cfg, "scenario.wind")  # the schema's rules; ConfigError if broken
        layers = 1 + GUST_OCTAVES
        gradients = np.stack([make_gradients(rng) for _ in range(layers)])
        offsets = rng.uniform(0.0, float(TABLE_SIZE), size=layers)
        return cls(
            enabled=bool(cfg.enabled),
            axis_index=_AXIS_INDEX[WindAxis(cfg.axis)],
            intensity_m_s=float(cfg.intensity_m_s),
            turbulence=float(cfg.turbulence),
            frequency_hz=float(cfg.frequency_hz),
            gradients=gradients,
            offsets=offsets,
        )

    def _layer(self, k: int, phase: FloatArray, t_s: float) -> FloatArray:
        """Noise layer k (0 = base) at frequency 2^k f, shifted by the spatial phase (N,)."""
        arg = (2.0**k) * self.frequency_hz * t_s + phase + self.offsets[k]
        return perlin1d(arg, self.gradients[k])

    def _gust(self, phase: FloatArray, t_s: float) -> FloatArray:
        """The normalised fractal sum of the fast octaves (N,), in [-1, 1]."""
        amps = 0.5 ** np.arange(1, GUST_OCTAVES + 1)
        total = sum(a * self._layer(k, phase, t_s) for k, a in enumerate(amps, start=1))
        return np.asarray(total, dtype=np.float64) / float(np.sum(amps))

    def speed_m_s(self, t_s: float, pos_m: npt.ArrayLike) -> FloatArray:
        """Signed wind speed (N,) along the wind axis at time `t_s` and positions (N, 3)."""
        pos = np.asarray(pos_m, dtype=np.float64).reshape(-1, 3)
        if not self.enabled:
            return np.zeros(pos.shape[0])
        phase = (pos[:, 0] + pos[:, 1]) / self.spatial_scale_m
        base = self._layer(0, phase, t_s)
        gust = self._gust(phase, t_s)
        return self.intensity_m_s * ((1.0 - self.turbulence) * base + self.turbulence * gust)

    def velocity_m_s(self, t_s: float, pos_m: npt.ArrayLike) -> FloatArray:
        """Wind velocity (N, 3) m/s ENU at time `t_s` (s) and positions (N, 3) m."""
        speed = self.speed_m_s(t_s, pos_m)
        out = np.zeros((speed.shape[0], 3))
        out[:, self.axis_index] = speed
        return out

"""The ground surface: its height and slope under any (x, y), the same for the world and the agents.

The ground is always there. `[ground]` (`protocol.scenario.GroundConfig`) chooses its shape:
`flat` (z = 0 everywhere, the default), `heightmap` (a grid of heights read from a `.npy` or
`.csv` file, bilinear between cells, held at the grid's edge beyond it) or `terrain` (a smooth
seeded surface: eight cosine waves of random direction and phase, wavelengths between one and
three `feature_m`, scaled so that the height stays in [0, `relief_m`]). The world counts a vehicle
below it as a ground impact and its sensor reads it like an obstacle; the agents keep their
floor above it (`agent.fence`).

Pure: numpy and the standard library; reading a heightmap file is the only I/O, done once when
the surface is built (`Ground.from_config`), with a `ConfigError` naming `ground.file`.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

from protocol.errors import ConfigError
from protocol.scenario import GroundConfig, GroundKind

__all__ = ["Ground", "TERRAIN_WAVES"]

TERRAIN_WAVES = 8


@dataclass(frozen=True)
class Ground:
    """A ground surface z = h(x, y). Build it with `from_config` (or `Ground()`: flat at 0).

    `height_m(pos)` and `gradient(pos)` take (..., 2) or (..., 3) positions (metres ENU; z is
    ignored) and return (...) heights and (..., 2) slopes dh/dx, dh/dy.
    """

    kind: GroundKind = GroundKind.FLAT
    grid_m: npt.NDArray[np.float64] | None = None  # heightmap (ny, nx)
    origin_m: tuple[float, float] = (0.0, 0.0)
    cell_m: float = 1.0
    wave_k: npt.NDArray[np.float64] | None = None  # terrain (K, 2) wave vectors, rad/m
    wave_phase: npt.NDArray[np.float64] | None = None  # (K,)
    relief_m: float = 0.0

    @classmethod
    def from_config(cls, cfg: GroundConfig, path: str = "scenario.ground") -> Ground:
        if cfg.kind is GroundKind.HEIGHTMAP:
            return cls(
                GroundKind.HEIGHTMAP,
                grid_m=_read_grid(cfg.file, f"{path}.file"),
                origin_m=(float(cfg.origin_m[0]), float(cfg.origin_m[1])),
                cell_m=float(cfg.cell_m),
            )
        if cfg.kind is GroundKind.TERRAIN:
            rng = np.random.default_rng(cfg.seed)
            angle = rng.uniform(0.0, 2.0 * np.pi, TERRAIN_WAVES)
            wavelength = cfg.feature_m * rng.uniform(1.0, 3.0, TERRAIN_WAVES)
            k = (2.0 * np.pi / wavelength)[:, None] * np.stack([np.cos(angle), np.sin(angle)], -1)
            phase = rng.uniform(0.0, 2.0 * np.pi, TERRAIN_WAVES)
            return cls(GroundKind.TERRAIN, wave_k=k, wave_phase=phase, relief_m=cfg.relief_m)
        return cls()

    @property
    def flat(self) -> bool:
        return self.kind is GroundKind.FLAT

    def height_m(self, pos: npt.ArrayLike) -> npt.NDArray[np.float64]:
        xy = np.asarray(pos, dtype=np.float64)[..., :2]
        if self.kind is GroundKind.TERRAIN:
            assert self.wave_k is not None and self.wave_phase is not None
            arg = xy @ self.wave_k.T + self.wave_phase
            return 0.5 * self.relief_m * (1.0 + np.cos(arg).mean(axis=-1))
        if self.kind is GroundKind.HEIGHTMAP:
            h, _ = self._bilinear(xy)
            return h
        return np.zeros(xy.shape[:-1])

    def gradient(self, pos: npt.ArrayLike) -> npt.NDArray[np.float64]:
        xy = np.asarray(pos, dtype=np.float64)[..., :2]
        if self.kind is GroundKind.TERRAIN:
            assert self.wave_k is not None and self.wave_phase is not None
            arg = xy @ self.wave_k.T + self.wave_phase
            return -0.5 * self.relief_m * (np.sin(arg) @ self.wave_k) / TERRAIN_WAVES
        if self.kind is GroundKind.HEIGHTMAP:
            _, g = self._bilinear(xy)
            return g
        return np.zeros(xy.shape)

    def _bilinear(
        self, xy: npt.NDArray[np.float64]
    ) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
        grid = self.grid_m
        assert grid is not None
        ny, nx = grid.shape
        u = (xy[..., 0] - self.origin_m[0]) / self.cell_m
        v = (xy[..., 1] - self.origin_m[1]) / self.cell_m
        inside_u = (u >= 0) & (u <= nx - 1)
        inside_v = (v >= 0) & (v <= ny - 1)
        u = np.clip(u, 0.0, nx - 1.0)
        v = np.clip(v, 0.0, ny - 1.0)
        i = np.minimum(np.floor(u).astype(np.int64), max(nx - 2, 0))
        j = np.minimum(np.floor(v).astype(np.int64), max(ny - 2, 0))
        i1, j1 = np.minimum(i + 1, nx - 1), np.minimum(j + 1, ny - 1)
        fu, fv = u - i, v - j
        h00, h10, h01, h11 = grid[j, i], grid[j, i1], grid[j1, i], grid[j1, i1]
        h = (h00 * (1 - fu) + h10 * fu) * (1 - fv) + (h01 * (1 - fu) + h11 * fu) * fv
        dhdu = (h10 - h00) * (1 - fv) + (h11 - h01) * fv
        dhdv = (h01 - h00) * (1 - fu) + (h11 - h10) * fu
        g = np.stack([np.where(inside_u, dhdu, 0.0), np.where(inside_v, dhdv, 0.0)], -1)
        return h, g / self.cell_m


def _read_grid(file: str, path: str) -> npt.NDArray[np.float64]:
    p = Path(file)
    try:
        grid = np.load(p) if p.suffix == ".npy" else np.loadtxt(p, delimiter=",", ndmin=2)
    except (OSError, ValueError) as exc:
        raise ConfigError(
            path, "a readable .npy or .csv grid of heights", f"{file} ({exc})"
        ) from None
    grid = np.asarray(grid, dtype=np.float64)
    if grid.ndim != 2 or min(grid.shape) < 2 or not np.isfinite(grid).all():
        raise ConfigError(path, "a 2-D grid of finite heights, at least 2 x 2", file)
    return grid

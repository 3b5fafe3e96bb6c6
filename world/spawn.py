"""Initial vehicle states: random positions in the start box, random speeds (section 3.2).

Pure numpy; the caller passes the `numpy.random.Generator`. Positions are drawn by rejection so
that no two vehicles start closer than `min_start_separation_m`; a box too small for that is an
error naming the field. Must not import agent or deploy.
"""

from __future__ import annotations

import numpy as np

from protocol.errors import ConfigError
from protocol.scenario import AgentsConfig

__all__ = ["spawn"]


def spawn(cfg: AgentsConfig, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(positions (N, 3) m, velocities (N, 3) m/s) for `cfg.count` vehicles."""
    centre = np.asarray(cfg.start_centre_m, dtype=np.float64)
    half = np.asarray(cfg.start_extent_m, dtype=np.float64) / 2.0
    pos = np.empty((cfg.count, 3))
    placed = 0
    for _ in range(200 * cfg.count + 1000):
        if placed == cfg.count:
            break
        p = centre + rng.uniform(-1.0, 1.0, 3) * half
        if placed == 0 or np.min(np.linalg.norm(pos[:placed] - p, axis=1)) >= (
            cfg.min_start_separation_m
        ):
            pos[placed] = p
            placed += 1
    if placed < cfg.count:
        raise ConfigError(
            "scenario.agents.start_extent_m",
            f"a box that fits {cfg.count} agents {cfg.min_start_separation_m} m apart",
            list(cfg.start_extent_m),
        )
    direction = rng.normal(size=(cfg.count, 3))
    direction /= np.maximum(np.linalg.norm(direction, axis=1, keepdims=True), 1e-12)
    speed = rng.uniform(0.0, cfg.start_speed_max_m_s, size=(cfg.count, 1))
    return pos, direction * speed

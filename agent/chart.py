"""The obstacle map an agent carries with its mission, and its readings merged with the sensor's.

A scenario's `[obstacle_map]` (`protocol.scenario.ObstacleMapConfig`) says which of its obstacles
are charted; every agent has the scenario (the resolved `scenario.json` in processes, the mission
file on a companion computer), so every agent has the map without a message. Per tick an agent
reads the charted obstacles around its own position with `protocol.obstacles.sense`, the rule the
world's simulated sensor applies, on the same convex parts: a charted part's reading is the
sensor's, bit for bit, wherever both reach.

Merge (`Chart.merge`): an obstacle part is one row of the agent's obstacle table, keyed by the
part's index among the scenario's convex parts (a union counts its parts), whoever read it. For a
charted part the map's reading is taken where the map has one, else the sensor's; an uncharted
part has the sensor's reading only. A part is never read twice, so a charted obstacle the sensor
also sees repels once. An empty map (`charted = "none"`) returns the sensor's readings as they
are: today's flights, bit for bit. On aircraft, whose autopilots stream no obstacle readings,
the map is the only source.

A pure kernel: numpy and protocol only, no I/O, no clocks, no logging; it must not import `world`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from protocol.obstacles import ObstacleField, sense
from protocol.scenario import ObstacleKind, Scenario

__all__ = ["Chart"]


@dataclass(frozen=True)
class Chart:
    """The charted parts of a scenario's obstacles: `field` (the charted convex parts), `ids`
    (each one's index among all the scenario's convex parts, the reading's part id), `range_m`."""

    field: ObstacleField
    ids: np.ndarray  # (C,) int64
    range_m: float

    @classmethod
    def from_scenario(cls, s: Scenario) -> Chart:
        parts = ObstacleField.from_configs(s.obstacles).convex_parts()
        charted = set(s.charted)
        owner: list[int] = []  # the obstacle index of each convex part
        for i, o in enumerate(s.obstacles):
            owner.extend([i] * (len(o.parts) if o.kind == ObstacleKind.UNION else 1))
        ids = np.array([p for p, i in enumerate(owner) if i in charted], dtype=np.int64)
        field = ObstacleField(tuple(parts.obstacles[p] for p in ids))
        return cls(field, ids, float(s.obstacle_map.range_m))

    def __len__(self) -> int:
        return len(self.field)

    def readings(self, pos_m: np.ndarray, capacity: int) -> tuple[np.ndarray, np.ndarray]:
        """The map's readings from B positions (B, 3): points (B, capacity, 3) and mask
        (B, capacity), at each charted part's id; zero and False elsewhere."""
        pos = np.asarray(pos_m, dtype=np.float64).reshape(-1, 3)
        points = np.zeros((pos.shape[0], capacity, 3))
        mask = np.zeros((pos.shape[0], capacity), dtype=np.bool_)
        keep = self.ids < capacity
        if len(self) and keep.any():
            p, m = sense(self.field, pos, self.range_m)
            points[:, self.ids[keep]] = p[:, keep]
            mask[:, self.ids[keep]] = m[:, keep]
        return points, mask

    def merge(
        self, pos_m: np.ndarray, sensed_points_m: np.ndarray, sensed_mask: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """The sensor's readings (B, P, 3), (B, P) with the map's merged in (module docstring):
        for a charted part the map's reading where it has one, else the sensor's."""
        if not len(self):
            return sensed_points_m, sensed_mask
        points, mask = self.readings(pos_m, sensed_mask.shape[1])
        merged_points = np.where(mask[..., None], points, sensed_points_m)
        return merged_points, mask | sensed_mask

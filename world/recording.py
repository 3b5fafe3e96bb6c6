"""A run's full record, frame by frame, and its file format (`trajectories.npz`).

Frame 0 is the initial state; frame k is the state after k control ticks of `dt_s` seconds.
Arrays (F = number of frames recorded, N = agents), all float64 unless stated:

| key                | shape      | meaning                                                      |
|--------------------|------------|--------------------------------------------------------------|
| positions_m        | (F, N, 3)  | true vehicle position, ENU                                   |
| velocities_m_s     | (F, N, 3)  | true vehicle ground velocity, ENU                            |
| commands_m_s       | (F, N, 3)  | velocity setpoint the agent sent in that frame               |
| modes              | (F, N) i1  | protocol.types.Mode (0 formation, 1 avoidance)               |
| ideal_m            | (F, N, 3)  | the agent's own estimate of its ideal formation position     |
| centre_m           | (F, N, 3)  | the agent's own estimate of the virtual structure's centre   |
| heading_rad        | (F, N)     | the agent's own estimate of the structure's heading (ENU yaw)|
| wind_m_s           | (F, N, 3)  | wind velocity acting on each vehicle                         |
| alive              | (F, N) b1  | the agent was flying (False after it was killed or left)     |
| route_done         | (F, N) b1  | the agent reported its route done (formed, carrot at the end)|

`trajectories.npz` (numpy's zip of .npy files, readable without skyflock) holds these keys plus
`dt_s` (scalar), `meta_json` (a JSON string: scenario name, seed, backend, skyflock version) and
`format_version` (int scalar), which says which of these keys the file has:

| format_version  | arrays                                                                   |
|-----------------|--------------------------------------------------------------------------|
| 1 (no such key) | all but `route_done` (`load` fills it with False and logs a warning)     |
| 2               | all of the table above                                                   |

A file of a version newer than `FORMAT_VERSION` is refused (`RecordingFormatError`).
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

import numpy as np

from protocol.errors import SkyflockError

__all__ = ["ARRAY_KEYS", "FORMAT_VERSION", "Recording", "RecordingFormatError", "Recorder"]

log = logging.getLogger(__name__)

FORMAT_VERSION: Final = 2
"""The version `save` writes; `load` reads it and every older one (the module's table)."""

ARRAY_KEYS = (
    "positions_m",
    "velocities_m_s",
    "commands_m_s",
    "modes",
    "ideal_m",
    "centre_m",
    "heading_rad",
    "wind_m_s",
    "alive",
    "route_done",
)
_ADDED_IN: Final = {
    "route_done": 2
}  # keys a version added, filled in when an older file lacks them


class RecordingFormatError(SkyflockError):
    """A trajectories file this skyflock cannot read (written by a newer one)."""


@dataclass(frozen=True)
class Recording:
    dt_s: float
    positions_m: np.ndarray
    velocities_m_s: np.ndarray
    commands_m_s: np.ndarray
    modes: np.ndarray
    ideal_m: np.ndarray
    centre_m: np.ndarray
    heading_rad: np.ndarray
    wind_m_s: np.ndarray
    alive: np.ndarray
    route_done: np.ndarray
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def frames(self) -> int:
        """Number of control ticks recorded (the initial state is not a tick)."""
        return int(self.positions_m.shape[0]) - 1

    @property
    def agents(self) -> int:
        return int(self.positions_m.shape[1])

    @property
    def formation_error_m(self) -> np.ndarray:
        """(F, N): distance of each agent from its own ideal position."""
        return np.linalg.norm(self.positions_m - self.ideal_m, axis=-1)

    def save(self, path: Path) -> None:
        arrays = {k: getattr(self, k) for k in ARRAY_KEYS}
        np.savez_compressed(
            path,
            format_version=np.int64(FORMAT_VERSION),
            dt_s=np.float64(self.dt_s),
            meta_json=np.array(json.dumps(self.meta)),
            **arrays,
        )

    @classmethod
    def load(cls, path: Path) -> Recording:
        """Read a file of any known version; a key an older one lacks gets its neutral value."""
        with np.load(path, allow_pickle=False) as z:
            version = int(z["format_version"]) if "format_version" in z.files else 1
            if version > FORMAT_VERSION:
                raise RecordingFormatError(
                    f"{path}: recording format version {version}; this skyflock reads versions "
                    f"up to {FORMAT_VERSION} (written by a newer skyflock?)"
                )
            arrays = {k: z[k] for k in ARRAY_KEYS if k in z.files}
            for key, since in _ADDED_IN.items():
                if key not in arrays and version < since:
                    log.warning(
                        "%s: format version %d has no %s; taken as False", path, version, key
                    )
                    arrays[key] = np.zeros(arrays["alive"].shape, dtype=np.bool_)
            missing = sorted(set(ARRAY_KEYS) - set(arrays))
            if missing:
                raise RecordingFormatError(
                    f"{path}: recording format version {version} lacks {', '.join(missing)}"
                )
            return cls(dt_s=float(z["dt_s"]), meta=json.loads(str(z["meta_json"])), **arrays)


class Recorder:
    """Collects one row per frame; `finish()` stacks them into a `Recording`."""

    def __init__(self, dt_s: float, meta: dict[str, Any] | None = None) -> None:
        self._dt_s = dt_s
        self._meta = dict(meta or {})
        self._rows: dict[str, list[np.ndarray]] = {k: [] for k in ARRAY_KEYS}

    def append(self, **row: np.ndarray) -> None:
        missing = set(ARRAY_KEYS) - set(row)
        if missing:
            raise KeyError(f"Recorder.append: missing {sorted(missing)}")
        for k in ARRAY_KEYS:
            self._rows[k].append(np.array(row[k], copy=True))

    def finish(self) -> Recording:
        dtypes = {"modes": np.int8, "alive": np.bool_, "route_done": np.bool_}
        stacked: dict[str, np.ndarray] = {
            k: np.stack(v).astype(dtypes.get(k, np.float64)) for k, v in self._rows.items()
        }
        return Recording(dt_s=self._dt_s, meta=self._meta, **stacked)

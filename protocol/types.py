"""Small value types shared by every side of the contract."""

from __future__ import annotations

import enum

__all__ = ["Mode"]


class Mode(enum.IntEnum):
    """Per-agent mode chosen by Algorithm 1 (stored as int8 in recordings, int on the wire)."""

    FORMATION = 0
    AVOIDANCE = 1

"""Limits every side of the contract shares: one module, so that no two copies can disagree.

Pure: the standard library only, no imports from the rest of skyflock (everything may read it).
"""

from __future__ import annotations

import sys
from typing import Final

__all__ = [
    "FLOAT_MAX",
    "INT64_MAX",
    "MAX_AGENTS",
    "MAX_FENCE_VERTICES",
    "MAX_FENCE_VOLUMES",
    "MAX_ARRAY_LEN",
    "MAX_FRAMES",
    "MAX_LAPS",
    "MAX_MAP_LEN",
    "MAX_MESSAGE_BYTES",
    "MAX_OBSTACLE_PARTS",
    "max_bursty_dropout",
]

# One wire message carries at most this many obstacle readings, so a scenario has at most this
# many convex obstacle parts (a union counts its parts) and an agent's obstacle table no more rows.
MAX_OBSTACLE_PARTS: Final = 64

# Ints on the wire and in a scenario are bounded to int64 (receivers store them in numpy arrays).
INT64_MAX: Final = 2**63 - 1

# The largest swarm a scenario may ask for: every side allocates per-agent arrays (the world's
# (frames, agents) recording, the agents' tables), so a count beyond this is refused as a config
# error before anything is allocated.
MAX_AGENTS: Final = 100_000

# The longest run, in frames (ticks): the recording holds (frames, agents) rows, so a duration
# and a control rate whose product is beyond this are refused (10^7 frames: 55 h at 50 Hz).
MAX_FRAMES: Final = 10_000_000
# A fence has at most this many keep-out volumes and a fence polygon this many vertices: every
# agent evaluates each of them every tick.
MAX_FENCE_VOLUMES: Final = 64
MAX_FENCE_VERTICES: Final = 256
# The most laps of a figure-eight route (its polyline is built whole).
MAX_LAPS: Final = 1000

# The largest wire message, bytes; a payload beyond it is dropped unread.
MAX_MESSAGE_BYTES: Final = 65536
# Unpacker limits for a whole payload (unknown keys included) when a rejected payload is
# classified; a hostile header cannot make the unpacker allocate more than these.
MAX_ARRAY_LEN: Final = 4096
MAX_MAP_LEN: Final = 256

# The largest finite float: a float bounded by +-FLOAT_MAX is finite (NaN fails every bound).
FLOAT_MAX: Final = sys.float_info.max


def max_bursty_dropout(burst: float) -> float:
    """The largest long-run loss fraction a Gilbert-Elliott chain of mean burst length `burst`
    (> 1 messages) can give.

    The bad state loses every message, the good one none; P(bad -> good) r = 1 / burst and
    P(good -> bad) p = dropout r / (1 - dropout). p <= 1 holds exactly when
    dropout <= burst / (1 + burst).
    """
    return burst / (1.0 + burst)

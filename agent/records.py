"""The records a `Brains` tick reads and writes: what goes in, what comes out, and each agent's
estimate of the virtual structure. Frozen dataclasses of numpy arrays, batch-first (B agent rows).

This module imports numpy, the standard library and `agent.tables` only.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from agent.tables import PeerState

__all__ = ["Structure", "TickInput", "TickOutput"]


@dataclass(frozen=True)
class Structure:
    """Each agent's own estimate of the virtual structure. Shapes (B,) or (B, 3)."""

    initialised: np.ndarray
    formed: np.ndarray
    centre_m: np.ndarray
    vel_m_s: np.ndarray
    heading_rad: np.ndarray
    turn_rate_rad_s: np.ndarray
    anchor_m: np.ndarray
    start_s: np.ndarray
    route_s_m: np.ndarray

    @classmethod
    def empty(cls, rows: int) -> Structure:
        return cls(
            initialised=np.zeros(rows, dtype=np.bool_),
            formed=np.zeros(rows, dtype=np.bool_),
            centre_m=np.zeros((rows, 3)),
            vel_m_s=np.zeros((rows, 3)),
            heading_rad=np.zeros(rows),
            turn_rate_rad_s=np.zeros(rows),
            anchor_m=np.zeros((rows, 3)),
            start_s=np.zeros(rows),
            route_s_m=np.zeros(rows),
        )


@dataclass(frozen=True)
class TickInput:
    """What B agents measured and what they received since their last tick.

    B agent rows, O obstacle slots, M delivered messages, K distinct broadcasts. Message m goes to
    row `inbox_rows[m]` and is `inbox[m]`, or `inbox[inbox_index[m]]` when an index is given (one
    broadcast delivered to many rows); `inbox_points_m` and `inbox_mask` are indexed the same
    way (one row per message, or one per broadcast with `inbox_index`).
    Positions and velocities in the world frame (x east, y north, z up)."""

    now_s: float  # the agents' time: simulated (lockstep) or wall-clock seconds (realtime)
    pos_m: np.ndarray  # (B, 3) own position
    vel_m_s: np.ndarray  # (B, 3) own ground velocity
    sensed_points_m: np.ndarray  # (B, O, 3) own obstacle readings, by part
    sensed_mask: np.ndarray  # (B, O) which readings are valid
    inbox_rows: np.ndarray  # (M,) int64 receiving row of each message
    inbox: PeerState  # (M,) or (K,) with `inbox_index`
    inbox_points_m: np.ndarray  # (M, O, 3) or (K, O, 3): the obstacle readings each carries
    inbox_mask: np.ndarray  # (M, O) or (K, O)
    inbox_index: np.ndarray | None = None  # (M,) int64 into `inbox`, or None: message m is row m


@dataclass(frozen=True)
class TickOutput:
    command_m_s: np.ndarray  # (B, 3) velocity setpoint for each vehicle
    mode: np.ndarray  # (B,) int8 protocol.types.Mode
    ideal_m: np.ndarray  # (B, 3)
    broadcast: PeerState  # (B,) what each agent tells its peers
    obstacle_points_m: np.ndarray  # (B, O, 3) own readings, broadcast too
    obstacle_mask: np.ndarray  # (B, O)

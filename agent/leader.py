"""The leader-follower baseline (`[algorithm] controller = "leader-follower"`), batch-first.

The paper compares its leaderless algorithm with a "pilotage" (leader-follower) formation
(Fig 8) without describing that controller. This is the standard one for holonomic vehicles:
the separation-bearing (l-psi) formation of Desai, Ostrowski and Kumar (IEEE T-RA 17(6), 2001)
keeps each follower at a fixed offset expressed in its leader's heading frame; on a vehicle that
takes velocity setpoints its feedback-linearised law is the offset tracking with the leader's
velocity fed forward (Ren and Beard, "Distributed Consensus in Multi-vehicle Cooperative
Control", Springer 2008, ch. 7):

    u_i = k_ff v_L + k_p (p_L + R(psi_L) (d_i - d_L) - p_i)

with p_L, v_L, psi_L the leader's broadcast position (carried forward by the message's age),
velocity and heading, d_i the follower's slot offset and d_L the leader's. `agent.brain.Brains`
feeds this reference to the same kernel as the paper's algorithm (`agent.kernel.control`, with
W_from = k_p = `leader_gain`), so avoidance, separation, smoothing, braking and the speed limits
are the same.

Who leads: the lowest id among the agent itself and the members it hears (peer-table entries
younger than `[comms] stale_after_s`). The leader flies the structure's route with no feedback
from its followers (it waits for none of them, only for itself). A leader that is lost (its
process killed, or unheard for the peer timeout) drops out of the table, and the next lowest id
takes over with the structure it copied from the old leader's broadcasts (centre, heading,
route progress). An agent that hears nobody holds its position, unless it is the lowest member
(a swarm of one leads itself).

This module imports numpy, the standard library and agent's pure modules only.
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

import numpy as np

from agent.formation import slot_offsets, to_world
from agent.records import Structure
from agent.route import Route
from agent.tables import PeerTable
from protocol.scenario import FormationConfig

__all__ = [
    "FollowReference",
    "LeaderChoice",
    "choose_leader",
    "follow_reference",
    "follower_structure",
]

_NO_ID = np.iinfo(np.int64).max


@dataclass(frozen=True)
class LeaderChoice:
    """Per row (B,): the leader's id, its table column (-1: the row leads), and the roles."""

    leader_id: np.ndarray
    column: np.ndarray
    leads: np.ndarray
    follows: np.ndarray
    holds: np.ndarray


def choose_leader(ids: np.ndarray, lowest_member: int, peers: PeerTable) -> LeaderChoice:
    """The lowest id among each row and the senders it hears (module docstring)."""
    senders = np.where(peers.valid, peers.entries.sender, _NO_ID)
    column = np.argmin(senders, axis=1)
    lowest_heard = senders[np.arange(ids.shape[0]), column]
    follows = lowest_heard < ids
    heard_any = peers.valid.any(axis=1)
    leads = ~follows & (heard_any | (ids <= lowest_member))
    return LeaderChoice(
        leader_id=np.where(follows, lowest_heard, ids),
        column=np.where(follows, column, -1),
        leads=leads,
        follows=follows,
        holds=~follows & ~leads,
    )


@dataclass(frozen=True)
class FollowReference:
    """What a follower row tracks (rows that do not follow hold zeros)."""

    ideal_m: np.ndarray  # (B, 3) p_L + R(psi_L) (d_i - d_L)
    vel_m_s: np.ndarray  # (B, 3) the leader's velocity v_L
    centre_m: np.ndarray  # (B, 3) the leader's structure centre, carried forward
    heading_rad: np.ndarray  # (B,) psi_L
    structure_ok: np.ndarray  # (B,) the leader has its structure
    formed: np.ndarray  # (B,) the leader says the formation was complete


def follow_reference(
    choice: LeaderChoice,
    peers: PeerTable,
    now_s: float,
    stale_after_s: float,
    own_offset_m: np.ndarray,
    members: np.ndarray,
    count: np.ndarray,
    formation: FormationConfig,
) -> FollowReference:
    """Each follower's slot in its leader's frame, from the leader's last broadcast."""
    rows = np.arange(choice.leader_id.shape[0])
    col = np.maximum(choice.column, 0)
    e = peers.entries
    f = choice.follows
    age = np.clip(now_s - e.stamp_s[rows, col], 0.0, stale_after_s)[:, None]
    vel = np.where(f[:, None], e.vel_m_s[rows, col], 0.0)
    pos = e.pos_m[rows, col] + vel * age
    heading = np.where(f, e.heading_rad[rows, col], 0.0)
    leader_slot = np.searchsorted(members, choice.leader_id)
    leader_offset = slot_offsets(
        formation.shape, leader_slot, count, formation.spacing_m, formation.line_axis
    )
    ideal = to_world(pos, heading, own_offset_m - leader_offset)
    return FollowReference(
        ideal_m=np.where(f[:, None], ideal, 0.0),
        vel_m_s=vel,
        centre_m=np.where(f[:, None], e.centre_m[rows, col] + vel * age, 0.0),
        heading_rad=heading,
        structure_ok=f & e.structure_ok[rows, col],
        formed=f & e.formed[rows, col],
    )


def follower_structure(
    advanced: Structure,
    before: Structure,
    choice: LeaderChoice,
    ref: FollowReference,
    route: Route,
    step_m: float,
) -> Structure:
    """Each row's structure after a tick: a leader's as it advanced it alone (`advanced`), a
    follower's copied from its leader (so that it can take over), a holding row's unchanged."""
    f, h = choice.follows, choice.holds
    f3 = f[:, None]
    formed = np.where(f, before.formed | ref.formed, advanced.formed)
    route_s = np.where(
        f & formed, route.advance(before.route_s_m, ref.centre_m, step_m), advanced.route_s_m
    )
    out = replace(
        advanced,
        initialised=np.where(f, ref.structure_ok, advanced.initialised),
        formed=formed,
        centre_m=np.where(f3, ref.centre_m, advanced.centre_m),
        vel_m_s=np.where(f3, ref.vel_m_s, advanced.vel_m_s),
        heading_rad=np.where(f, ref.heading_rad, advanced.heading_rad),
        turn_rate_rad_s=np.where(f, 0.0, advanced.turn_rate_rad_s),
        route_s_m=route_s,
    )
    if not h.any():
        return out
    keep = {}
    for fld in fields(Structure):
        old, new = getattr(before, fld.name), getattr(out, fld.name)
        keep[fld.name] = np.where(h.reshape((-1,) + (1,) * (old.ndim - 1)), old, new)
    return Structure(**keep)

"""One control tick of B agents: tables in, velocity commands and broadcasts out.

`Brains` owns, per agent row, the six tables, the agent's own estimate of the virtual structure
(centre, velocity, heading, route progress), its velocity state and its mission (formation,
route). Each `tick` takes one `TickInput` (what the agents measured: own vehicle state, own
obstacle sensor; and what they received since the last tick) and returns what they command and
broadcast. An operator's mission changes go through `apply_mission`; nothing outside assigns
these internals. An agent process has B = 1; the in-process runner has B = N. Nothing here
knows about transports, processes, clocks or files.

Virtual structure (section 3, readings in docs/algorithm.md):
- Eq 3: the centre starts at the mean of the positions the agent knows (its own and its
  positions table) once it knows every member or `init_wait_s` has passed.
- Eq 18 mended (docs/algorithm.md, note 7): V_c = clamp(V_dest - W_restore * mean(D_j)), with
  V_dest = W_destination (target - centre): the structure is pulled toward its target and waits
  for agents that lag (`structure_feedback = "sum"`: the printed sum and sign).
- Leaderless consistency: each agent nudges its centre and heading toward the mean of its
  peers' estimates by `consensus_gain` per tick (peers broadcast their estimates).
- Section 3.2: until the formation is first complete the target is a virtual point circling the
  initial centre; then the route's target replaces it (`InitialFormation`).

Liveness (agent.liveness): the structure's bounded wait and the first formation's bound
(`_bounded_wait`, `_bounded_formation_wait`), stuck detection and escape (`_escape`), the rally
point of agents that never heard a peer (`_alone`, `_rallying`). The leader-follower baseline
(agent.leader, `[algorithm] controller = "leader-follower"`) replaces the structure update by
`_follow`: a leader advances its structure alone, a follower tracks its slot's offset from its
leader. The fence (agent.fence, when given): its limit is the last step of a command, and it
turns the escape's preferred detour up near the floor. Braking first (agent.braking) follows
the escape, before the fence. This module is over 400 lines for the
state glue of these; their rules live in those modules.

This module imports numpy, the standard library and protocol's pure type modules only.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from agent.assignment import (
    SwapState,
    SwapTiming,
    assign_tick,
    members_changed,
    phase_length,
)
from agent.braking import brake_first
from agent.fence import Fence, floor_stopped, limit_command, prefer_open
from agent.formation import slot_offsets, to_world
from agent.kernel import ControlInput, clamp_speed, control
from agent.leader import choose_leader, follow_reference, follower_structure
from agent.liveness import (
    EscapeState,
    WaitState,
    any_lagging,
    escape_tick,
    never_heard,
    rally_input,
    restore_error,
    update_wait,
)
from agent.peer_age import late_s, widen
from agent.records import Structure, TickInput, TickOutput
from agent.route import Route
from agent.tables import ObstacleTable, PeerState, PeerTable, classify, compact
from protocol.scenario import (
    AlgorithmConfig,
    CommsConfig,
    Controller,
    FormationConfig,
    InitialFormation,
    Orientation,
    RouteConfig,
    RouteKind,
    Shape,
    SlotAssignment,
    StructureFeedback,
)
from protocol.types import Mode
from protocol.vec import norm

__all__ = ["Brains", "Structure", "TickInput", "TickOutput"]


def _clamp_norm(v: np.ndarray, limit: float) -> np.ndarray:
    n = norm(v)[..., None]
    return v * np.minimum(1.0, limit / np.maximum(n, 1e-12))


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2.0 * np.pi) - np.pi


def _weights(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(mask as 0/1 floats, count per row) of a (B, K) mask, for `_masked_mean`."""
    return mask.astype(np.float64), mask.sum(axis=1)


def _masked_mean(
    x: np.ndarray, mask: np.ndarray, weights: tuple[np.ndarray, np.ndarray] | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Mean over axis 1 of (B, K, ...) where mask (B, K); returns (mean, count). `weights`:
    `_weights(mask)`, when several means share the mask."""
    w, n = _weights(mask) if weights is None else weights
    total = np.einsum("bk,bk...->b...", w, x)
    return total / np.maximum(n, 1).reshape((-1,) + (1,) * (x.ndim - 2)), n


class Brains:
    """The agent logic for B agents with ids `ids`; one instance per process or per swarm."""

    def __init__(
        self,
        ids: np.ndarray,
        algorithm: AlgorithmConfig,
        formation: FormationConfig,
        route: RouteConfig,
        comms: CommsConfig,
        dt_s: float,
        obstacle_capacity: int,
        rally_m: tuple[float, float, float] | None = None,
        *,
        fence: Fence | None = None,
    ) -> None:
        """`rally_m`: the mission's rally point for agents that hear no peer (agent.liveness);
        None: no rally point, such an agent starts a structure of its own (Eq 3)."""
        self.ids = np.asarray(ids, dtype=np.int64)
        self.cfg = algorithm
        self.leader_follower = algorithm.controller == Controller.LEADER_FOLLOWER
        # The baseline tracks its reference with its own gain through the same kernel.
        self.kernel_cfg = (
            replace(algorithm, w_from=algorithm.leader_gain) if self.leader_follower else algorithm
        )
        self.formation = formation
        self.comms = comms
        self.dt_s = dt_s
        self.fence = fence  # hard limits on every command (agent.fence), the last step
        # The obstacle readings the potential field and the escape use: the ground's is the
        # fence's to keep (agent.fence), not the field's.
        self._field_columns = np.ones(obstacle_capacity, dtype=np.bool_)
        if fence is not None and 0 <= fence.ground_reading < obstacle_capacity:
            self._field_columns[fence.ground_reading] = False
        lookahead = max(algorithm.structure_speed_m_s / max(algorithm.w_destination, 1e-6), 5.0)
        self.route = Route.from_config(route, lookahead)
        b = self.ids.shape[0]
        self.peers = PeerTable.empty(b, comms.table_capacity)
        self.obstacles = ObstacleTable.empty(b, obstacle_capacity)
        self.structure = Structure.empty(b)
        self.vel_state_m_s = np.zeros((b, 3))
        self.seq = np.zeros(b, dtype=np.int64)
        self.first_tick_s: float | None = None
        self.wait = WaitState.empty(b)
        self.escape = EscapeState.empty(b)
        self.rally_m = None if rally_m is None else np.asarray(rally_m, dtype=np.float64)
        self.heard = np.zeros(b, dtype=np.bool_)  # any peer since the start: sticky
        self.rallied = np.zeros(b, dtype=np.bool_)  # reached the rally point hearing nobody
        self.floor_up = np.zeros(b, dtype=np.bool_)  # the floor stopped it in this avoidance
        # Slot assignment (agent.assignment): `swap` exchanges slots; the baseline keeps ids.
        self.swapping = (
            algorithm.slot_assignment == SlotAssignment.SWAP and not self.leader_follower
        )
        self.swaps = SwapState.empty(b, comms.table_capacity)
        link_s = (comms.latency_ms + comms.jitter_ms) / 1000.0
        phase_s = phase_length(algorithm.slot_phase_s, dt_s, link_s)
        self.swap_timing = SwapTiming(phase_s, algorithm.slot_objective)
        self.last_mode = np.zeros(b, dtype=np.int8)
        self.members = np.unique(self.ids)
        self.slot = np.searchsorted(self.members, self.ids)
        self._offsets_key: tuple[object, ...] | None = None
        self._offsets = np.zeros((b, 3))
        self.set_members(self.ids)

    # Membership ---------------------------------------------------------------------------
    def set_members(self, member_ids: np.ndarray) -> None:
        """The ids that make up the formation (from liveliness); slots are ranks among them."""
        members = np.union1d(np.asarray(member_ids, dtype=np.int64), self.ids)
        if self.swapping:
            self.swaps, self.slot = members_changed(
                self.swaps,
                self.slot,
                self.members,
                members,
                self.ids,
                self.structure.initialised,
                self.swap_timing,
            )
        else:
            self.slot = np.searchsorted(members, self.ids)
        self.members = members
        self.count = np.full(self.ids.shape, members.shape[0])
        # Turning the structure moves the outermost slot at omega * r: keep that within half
        # the agents' spare speed, so that they can follow a turn without lagging.
        all_offsets = slot_offsets(
            self.formation.shape,
            np.arange(members.shape[0]),
            np.full(members.shape[0], members.shape[0]),
            self.formation.spacing_m,
            self.formation.line_axis,
        )
        self.all_offsets_m = all_offsets
        reach = float(np.linalg.norm(all_offsets, axis=-1).max(initial=0.0))
        spare = max(self.cfg.v_max_m_s - self.cfg.structure_speed_m_s, 0.5)
        self.max_turn_rate_rad_s = min(
            np.deg2rad(self.formation.max_turn_rate_deg_s), 0.5 * spare / max(reach, 1e-6)
        )

    def drop_peers(self, departed: np.ndarray) -> None:
        self.peers = self.peers.drop_senders(departed)

    # Mission --------------------------------------------------------------------------------
    def apply_mission(
        self,
        *,
        shape: Shape | None = None,
        spacing_m: float | None = None,
        destination_m: tuple[float, float, float] | None = None,
        route: RouteConfig | None = None,
    ) -> None:
        """An operator's live change; None leaves that part as it is. A new shape or spacing
        re-slots the members; a destination replaces the route with a point route to it, and
        `route` (a change fitted to the fence, agent.fence.fit_change) with that route, which
        every row follows from its start."""
        form = self.formation
        if shape is not None:
            form = replace(form, shape=Shape(shape))
        if spacing_m is not None:
            form = replace(form, spacing_m=float(spacing_m))
        self.formation = form
        if destination_m is not None or route is not None:
            if route is None:
                x, y, z = map(float, destination_m)  # type: ignore[arg-type]
                route = RouteConfig(kind=RouteKind.POINT, destination_m=(x, y, z))
            self.route = Route.from_config(route, self.route.lookahead_m)
            self.structure = replace(self.structure, route_s_m=np.zeros(self.ids.shape[0]))
        self.set_members(self.members)

    def hover(self, rows: np.ndarray) -> None:
        """Zero the velocity state of `rows` (after a command that could not be flown)."""
        vel = self.vel_state_m_s.copy()
        vel[rows] = 0.0
        self.vel_state_m_s = vel

    def route_done(self) -> np.ndarray:
        """(B,) whether each row's structure is formed and at the end of its route."""
        st = self.structure
        return st.formed & (st.route_s_m >= self.route.length_m - 1e-6)

    # One tick -----------------------------------------------------------------------------
    def tick(self, inp: TickInput) -> TickOutput:
        """Drain the inbox into the tables, update the structure, run Algorithm 1."""
        cfg = self.cfg
        now_s, pos_m, vel_m_s = inp.now_s, inp.pos_m, inp.vel_m_s
        sensed_points_m, sensed_mask = inp.sensed_points_m, inp.sensed_mask
        inbox_rows = inp.inbox_rows
        if self.first_tick_s is None:
            self.first_tick_s = now_s
        stale = self.comms.stale_after_s
        # The tables are this object's own (no other reference): merged in place.
        self.peers = self.peers.merge(
            inbox_rows, inp.inbox, now_s, stale, inp.inbox_index, in_place=True
        )
        self.heard = self.heard | (self.peers.count() > 0)
        own_rows = np.arange(self.ids.shape[0])
        obs = self.obstacles.update(pos_m, own_rows, sensed_points_m, sensed_mask, now_s, stale)
        if len(inbox_rows):
            obs = obs.update(
                pos_m, inbox_rows, inp.inbox_points_m, inp.inbox_mask, now_s, stale, inp.inbox_index
            )
        self.obstacles = obs
        if self.swapping:
            st = self.structure
            self.swaps, self.slot = assign_tick(
                self.swaps,
                self.slot,
                now_s,
                self.swap_timing,
                self.ids,
                pos_m,
                st.centre_m,
                st.heading_rad,
                st.initialised,
                self.all_offsets_m,
                self.formation,
                self.peers,
                self.last_mode == Mode.FORMATION,
            )
        offsets = self._slot_offsets()
        self._initialise(now_s, pos_m)
        st = self.structure
        ideal = to_world(st.centre_m, st.heading_rad, offsets)
        error = np.where(st.initialised[:, None], ideal - pos_m, 0.0)
        if self.leader_follower:
            ideal, error, slot_vel = self._follow(now_s, pos_m, offsets, error)
        else:
            self._advance_structure(now_s, error)
            ideal, error, slot_vel = self._slot_reference(pos_m, offsets)
        st = self.structure
        rally = self._rallying(now_s)
        if rally.any():
            assert self.rally_m is not None
            error_k, slot_vel = rally_input(pos_m, error, slot_vel, rally, self.rally_m)
            there = np.linalg.norm(error_k, axis=-1) <= 2.0 * cfg.formation_tolerance_m
            self.rallied = self.rallied | (rally & there)
        else:
            error_k = error
        private = classify(
            pos_m,
            self.peers,
            self.obstacles,
            cfg.neighbour_radius_m,
            cfg.exclusion_radius_m,
            cfg.obstacle_radius_m,
        )
        target = self._target(now_s)
        # The kernel sees the neighbour table only (risk agents are a subset of it).
        idx, near = compact(private.neighbours)
        # Gathered as rows of the flat table (`np.take`): several times cheaper than a
        # two-index gather, the same values.
        flat = np.arange(idx.shape[0])[:, None] * self.peers.capacity + idx
        e = self.peers.entries

        def take(a: np.ndarray) -> np.ndarray:
            return a.reshape((-1,) + a.shape[2:]).take(flat, axis=0)

        peer_vel = take(e.vel_m_s)
        # Neighbours heard late: carried forward, margins widened, speed capped (agent.peer_age).
        late = widen(
            pos_m,
            take(e.pos_m),
            peer_vel,
            near,
            take(private.risk_agents) & near,
            late_s(now_s, take(e.stamp_s), self.dt_s, cfg.late_after_s),
            cfg.peer_accel_m_s2,
            cfg.late_reach_m,
            cfg.exclusion_radius_m,
        )
        kernel_in = ControlInput(
            pos_m=pos_m,
            vel_m_s=self.vel_state_m_s,
            error_m=error_k,
            structure_vel_m_s=slot_vel,
            dest_error_m=target - pos_m,
            peer_pos_m=late.peer_pos_m,
            peer_vel_m_s=peer_vel,
            neighbours=near,
            risk_agents=late.risk_agents,
            obstacle_points_m=self.obstacles.point_m,
            risk_obstacles=private.risk_obstacles & self._field_columns,
            sensed_obstacles=self.obstacles.valid & self._field_columns,
            escape_preference=self._escape_preference(
                offsets, np.where(st.initialised[:, None], ideal, pos_m)
            ),
            ids=self.ids,
            peer_ids=take(e.sender),
            peer_spread_m=late.spread_m,
            late_speed_cap_m_s=late.speed_cap_m_s,
        )
        cmd, mode = control(kernel_in, self.kernel_cfg)
        if cfg.stuck_escape:
            cmd, mode = self._escape(kernel_in, cmd, mode)
        if cfg.brake_accel_m_s2 > 0.0:  # braking first (agent.braking), with the braking limit
            cmd = self._brake_first(kernel_in, cmd, vel_m_s)
        self.last_mode = mode
        # Before the structure exists the agent only avoids; otherwise it slows to a hover.
        idle = ~st.initialised & ~rally & (mode == Mode.FORMATION)
        cmd = np.where(idle[:, None], (1.0 - cfg.alpha) * self.vel_state_m_s, cmd)
        if self.fence is not None:
            wanted = cmd
            cmd, _ = limit_command(self.fence, pos_m, cmd, vel_m_s - self.vel_state_m_s)
            # Stopped by the floor while avoiding: its detour goes up from now on (agent.fence).
            avoiding = mode == Mode.AVOIDANCE
            self.floor_up = (self.floor_up | floor_stopped(wanted, cmd)) & avoiding
        self.vel_state_m_s = cmd
        self.seq = self.seq + 1
        self._update_formed(error)
        if cfg.bounded_wait:
            self._bounded_formation_wait(now_s)
        st = self.structure
        broadcast = PeerState(
            sender=self.ids.copy(),
            seq=self.seq.copy(),
            stamp_s=np.full(self.ids.shape, now_s),
            pos_m=np.array(pos_m, dtype=np.float64),
            vel_m_s=np.array(vel_m_s, dtype=np.float64),
            error_m=error,
            centre_m=st.centre_m.copy(),
            heading_rad=st.heading_rad.copy(),
            mode=mode,
            structure_ok=st.initialised.copy(),
            formed=st.formed.copy(),
        )
        return TickOutput(cmd, mode, ideal, broadcast, sensed_points_m, sensed_mask)

    # Virtual structure ----------------------------------------------------------------------
    def _slot_offsets(self) -> np.ndarray:
        """(B, 3) each row's slot offset in the structure's frame (agent.formation), computed
        again only when the formation, the slots or the member count change."""
        key = (self.formation, self.slot.tobytes(), self.count.tobytes())
        if self._offsets_key != key:
            f = self.formation
            self._offsets = slot_offsets(f.shape, self.slot, self.count, f.spacing_m, f.line_axis)
            self._offsets.flags.writeable = False  # shared by the ticks until the key changes
            self._offsets_key = key
        return self._offsets

    def _slot_reference(
        self, pos_m: np.ndarray, offsets: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(ideal position, D_i, the slot's velocity) from each row's structure."""
        st = self.structure
        ideal = to_world(st.centre_m, st.heading_rad, offsets)
        error = np.where(st.initialised[:, None], ideal - pos_m, 0.0)
        # Eq 15's V_i read as the rigid structure's velocity at the agent's slot.
        lever = ideal - st.centre_m
        slot_vel = st.vel_m_s + st.turn_rate_rad_s[:, None] * np.stack(
            [-lever[:, 1], lever[:, 0], np.zeros_like(lever[:, 0])], -1
        )
        return ideal, error, slot_vel

    def _follow(
        self, now_s: float, pos_m: np.ndarray, offsets: np.ndarray, error: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The leader-follower baseline (agent.leader): a leader advances its structure alone,
        a follower tracks its slot's offset from its leader, a row that hears nobody holds."""
        choice = choose_leader(self.ids, int(self.members[0]), self.peers)
        before = self.structure
        self._advance_structure(now_s, error, listen=False)
        ref = follow_reference(
            choice,
            self.peers,
            now_s,
            self.comms.stale_after_s,
            offsets,
            self.members,
            self.count,
            self.formation,
        )
        step = self.cfg.structure_speed_m_s * self.dt_s
        self.structure = follower_structure(self.structure, before, choice, ref, self.route, step)
        own_ideal, _, own_vel = self._slot_reference(pos_m, offsets)
        f = choice.follows[:, None]
        ideal = np.where(f, ref.ideal_m, own_ideal)
        active = self.structure.initialised & ~choice.holds
        error = np.where(active[:, None], ideal - pos_m, 0.0)
        ff = self.cfg.leader_feedforward
        slot_vel = np.where(f, ff * ref.vel_m_s, np.where(active[:, None], own_vel, 0.0))
        return ideal, error, slot_vel

    def _initialise(self, now_s: float, pos_m: np.ndarray) -> None:
        st = self.structure
        first = now_s if self.first_tick_s is None else self.first_tick_s
        waited = now_s - first >= self.cfg.init_wait_s
        alone = self._alone()
        ready = ~st.initialised & ((self.peers.count() + 1 >= self.count) | (waited & ~alone))
        if not ready.any():
            return
        mean_pos, n = _masked_mean(self.peers.entries.pos_m, self.peers.valid)
        centre = (mean_pos * n[:, None] + pos_m) / (n + 1)[:, None]  # Eq 3
        if self.formation.orientation == Orientation.TRAVEL:
            d = self.route.first_direction(centre)
            heading = np.arctan2(d[:, 1], d[:, 0])
        else:
            heading = np.full(centre.shape[0], np.deg2rad(self.formation.heading_deg))
        r = ready[:, None]
        self.structure = replace(
            st,
            initialised=st.initialised | ready,
            centre_m=np.where(r, centre, st.centre_m),
            anchor_m=np.where(r, centre, st.anchor_m),
            heading_rad=np.where(ready, heading, st.heading_rad),
            start_s=np.where(ready, now_s, st.start_s),
        )

    def _alone(self) -> np.ndarray:
        """(B,) rows that have heard no peer since the start and wait for one (agent.liveness);
        a row that has heard peers and lost them is not alone: it keeps its structure. One
        that reached the rally point and still heard nobody stops waiting: Eq 3 starts its own
        structure there and it flies the route, to meet the others on it."""
        enabled = self.cfg.rally_point and self.rally_m is not None
        return never_heard(self.heard | self.rallied, self.count, enabled)

    def _rallying(self, now_s: float) -> np.ndarray:
        """(B,) alone rows past `init_wait_s`: they head for the rally point."""
        first = now_s if self.first_tick_s is None else self.first_tick_s
        waited = now_s - first >= self.cfg.init_wait_s
        return self._alone() & ~self.structure.initialised & waited

    def _target(self, now_s: float) -> np.ndarray:
        st = self.structure
        route_target = self.route.point_at(st.route_s_m)
        mode = self.cfg.initial_formation
        if mode == InitialFormation.NONE:
            return route_target
        if mode == InitialFormation.HOLD:
            early = st.anchor_m
        else:
            phase = self.cfg.virtual_target_rate_rad_s * (now_s - st.start_s)
            ring = np.stack([np.cos(phase), np.sin(phase), np.zeros_like(phase)], -1)
            early = st.anchor_m + self.cfg.virtual_target_radius_m * ring
        return np.where(st.formed[:, None], route_target, early)

    def _advance_structure(
        self, now_s: float, own_error_m: np.ndarray, listen: bool = True
    ) -> None:
        """`listen=False`: the structure of a leader, which hears no feedback and no consensus."""
        cfg, st, dt = self.cfg, self.structure, self.dt_s
        e = self.peers.entries
        known = self.peers.valid & e.structure_ok & listen
        # A peer's estimate is as old as its broadcast: carry it forward with our own structure
        # velocity (the structure is shared), or latency drags every estimate back.
        age = np.clip(now_s - e.stamp_s, 0.0, self.comms.stale_after_s)
        weights = _weights(known)
        peer_centre, n = _masked_mean(
            e.centre_m + st.vel_m_s[:, None, :] * age[..., None], known, weights
        )
        peer_err, _ = _masked_mean(self.peers.entries.error_m, known, weights)
        mean_err = (peer_err * n[:, None] + own_error_m) / (n + 1)[:, None]
        target = self._target(now_s)
        v_dest = _clamp_norm(cfg.w_destination * (target - st.centre_m), cfg.structure_speed_m_s)
        v_c = _clamp_norm(v_dest - cfg.w_restore * mean_err, cfg.structure_speed_m_s)  # Eq 18
        if cfg.bounded_wait:
            v_c = self._bounded_wait(v_dest, v_c, own_error_m, known)
        has = (n > 0)[:, None]
        if cfg.structure_feedback == StructureFeedback.SUM:  # Eq 18 as printed: the sum, its sign
            v_c = _clamp_norm(
                v_dest + cfg.w_restore * mean_err * (n + 1)[:, None], cfg.structure_speed_m_s
            )
        # Predict our own centre to now, then nudge it toward the peers' (also carried to now).
        centre = st.centre_m + v_c * dt
        centre = centre + np.where(has, cfg.consensus_gain * (peer_centre - centre), 0.0)
        heading, turn_rate = self._turn(st, v_dest, known, weights)
        route_s = np.where(
            st.formed,
            self.route.advance(st.route_s_m, centre, cfg.structure_speed_m_s * dt),
            st.route_s_m,
        )
        on = st.initialised
        self.structure = replace(
            st,
            centre_m=np.where(on[:, None], centre, st.centre_m),
            vel_m_s=np.where(on[:, None], v_c, 0.0),
            heading_rad=np.where(on, heading, st.heading_rad),
            turn_rate_rad_s=np.where(on, turn_rate, 0.0),
            route_s_m=route_s,
        )

    def _bounded_wait(
        self, v_dest: np.ndarray, v_c: np.ndarray, own_error_m: np.ndarray, known: np.ndarray
    ) -> np.ndarray:
        """Eq 18 with the bounded wait (agent.liveness): V_c once the wait has ended."""
        cfg, st = self.cfg, self.structure
        speed_dest = np.linalg.norm(v_dest, axis=-1)
        held = st.formed & (speed_dest > 0.5) & (np.linalg.norm(v_c, axis=-1) < 0.5 * speed_dest)
        lagging = any_lagging(self.peers.entries.error_m, known, own_error_m, cfg.lag_m)
        self.wait = update_wait(self.wait, held, lagging, self.dt_s, cfg.bounded_wait_s)
        if not self.wait.released.any():
            return v_c  # no row released: the released rows' V_c is not needed
        mean_err, _ = restore_error(
            self.peers.entries.error_m, known, own_error_m, self.wait.released, cfg.lag_m
        )
        released = _clamp_norm(v_dest - cfg.w_restore * mean_err, cfg.structure_speed_m_s)
        return np.where(self.wait.released[:, None], released, v_c)

    def _bounded_formation_wait(self, now_s: float) -> None:
        """Section 3.2 with a bound: the route's target replaces the virtual one `form_wait_s`
        after the structure exists, formation complete or not (agent.liveness)."""
        st = self.structure
        late = st.initialised & (now_s - st.start_s >= self.cfg.form_wait_s)
        self.structure = replace(st, formed=st.formed | late)

    def _escape(
        self, k: ControlInput, cmd: np.ndarray, mode: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Stuck detection and escape (agent.liveness) after Algorithm 1's command."""
        self.escape, cmd, mode = escape_tick(
            self.escape, k, cmd, mode, self.structure.initialised, self.dt_s, self.cfg
        )
        return cmd, mode

    def _brake_first(self, k: ControlInput, cmd: np.ndarray, vel_m_s: np.ndarray) -> np.ndarray:
        """A vehicle closing on a known obstacle faster than its braking limit is asked for no
        change along the surface (agent.braking), whatever its mode; the part it keeps is braked
        towards the obstacles and the neighbours in one projection."""
        cfg = self.cfg
        spread = k.peer_spread_m
        margin_agent = (
            cfg.brake_margin_agent_m if spread is None else cfg.brake_margin_agent_m + spread
        )
        out = brake_first(
            cmd,
            np.asarray(vel_m_s, dtype=np.float64),
            k.pos_m,
            k.obstacle_points_m,
            k.sensed_obstacles,
            cfg.brake_accel_m_s2,
            cfg.brake_margin_m,
            peers=(k.peer_pos_m, k.neighbours, k.peer_vel_m_s, margin_agent),
        )
        return out if out is cmd else clamp_speed(out, 0.0, cfg.v_max_m_s)

    def _turn(
        self,
        st: Structure,
        v_dest: np.ndarray,
        known: np.ndarray,
        weights: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """(new heading, the turn rate the structure itself commands, consensus excluded).

        Peers' headings are not carried forward by their age: a rate that includes the
        consensus correction, multiplied by a latency of several ticks, feeds back on itself."""
        heading = st.heading_rad
        if self.formation.orientation == Orientation.TRAVEL:
            speed_xy = np.hypot(v_dest[:, 0], v_dest[:, 1])
            desired = np.where(
                (speed_xy > 0.5) & st.formed, np.arctan2(v_dest[:, 1], v_dest[:, 0]), heading
            )
            step = self.max_turn_rate_rad_s * self.dt_s
            heading = heading + np.clip(_wrap(desired - heading), -step, step)
        turn_rate = _wrap(heading - st.heading_rad) / self.dt_s
        # Consensus on heading: circular mean of the peers' estimates.
        h = self.peers.entries.heading_rad
        weights = _weights(known) if weights is None else weights
        c, n = _masked_mean(np.cos(h), known, weights)
        s, _ = _masked_mean(np.sin(h), known, weights)
        delta = np.where(n > 0, _wrap(np.arctan2(s, c) - heading), 0.0)
        return _wrap(heading + self.cfg.consensus_gain * delta), turn_rate

    def _update_formed(self, own_error_m: np.ndarray) -> None:
        st = self.structure
        tol = self.cfg.formation_tolerance_m
        known = self.peers.valid
        err = self.peers.entries.error_m
        peer_ok = ~known | (
            self.peers.entries.structure_ok & (np.einsum("bki,bki->bk", err, err) <= tol**2)
        )
        complete = st.initialised & (norm(own_error_m) <= tol)
        complete &= peer_ok.all(axis=1)
        heard = (known & self.peers.entries.formed).any(axis=1)
        formed = st.formed | complete | (heard & st.initialised)
        self.structure = replace(st, formed=formed)

    def _escape_preference(self, offsets: np.ndarray, ideal_m: np.ndarray) -> np.ndarray:
        """Per-agent detour direction: toward its own side of the formation, and up for even
        slots, down for odd ones (so that a swarm parts above and below a flat obstacle); up,
        not down, where the fence's floor is near the slot `ideal_m` or has stopped the agent
        in its current avoidance (`floor_up`; agent.fence.prefer_open)."""
        lateral = np.sign(offsets[:, 1])
        lateral = np.where(lateral == 0, np.where(self.slot % 2 == 0, 1.0, -1.0), lateral)
        vertical = np.where(self.slot % 2 == 0, 1.0, -1.0)
        h = self.structure.heading_rad
        left = np.stack([-np.sin(h), np.cos(h), np.zeros_like(h)], -1)
        pref = lateral[:, None] * left * 0.5 + vertical[:, None] * np.array([0.0, 0.0, 1.0])
        pref = pref / norm(pref)[:, None]
        if self.fence is None:
            return pref
        return prefer_open(self.fence, ideal_m, pref, self.cfg.obstacle_radius_m, self.floor_up)

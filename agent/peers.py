"""The agent's peer side of the bus: whom it hears, what it hears, where it speaks.

`PeerLink` owns, for one agent node:
- the spatial-cell subscriptions and the broadcast publisher (`follow_cell`): the node subscribes
  to the 27 cells (size R) around its own and publishes on its own cell's key. Near a cell's
  border it also subscribes to the cells around the neighbouring one, within `move_margin_m`
  (two ticks of the fastest ground speed): a subscription declared at tick k is in place for
  the broadcasts of tick k + 1 only, and those must reach every receiver within R of its
  position at tick k + 2, so a border crossing never costs an in-radius broadcast;
- the first broadcasts: before its position is known the node listens to every broadcast of
  the swarm (`peer_all`), declared before its liveliness token, so that the world, which waits
  for every token before its first tick, finds every agent listening; after `FIRST_TICKS`
  ticks, the cells alone. A broadcast heard on both is used once;
- the members of the formation, from the liveliness watch (`membership`): a member whose token
  vanished leaves only after `grace_s` seconds of bus-up time without it coming back
  (`protocol.bus.Departures`), so a router loss, which takes every token at once and gives them
  back on reconnection, re-slots nobody; a real departure costs the formation `grace_s` more;
- the receive path (`receive`): drain, decode, the sender and plausibility checks, the link
  impairment model, the radius rule (a broadcast whose sender was farther than R is never used),
  sequence gaps and receive ages. A peer's bad message is dropped through `drop(reason, detail)`
  (counted by reason, logged at a limited rate by the node); it never reaches the tables.

It also turns the accepted broadcasts into the arrays the tables merge (`peer_state`,
`readings`). It knows nothing of `Brains` or the vehicle; the node passes it the tick.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from agent.report import NodeStats
from agent.tables import PeerState
from protocol.bus import Bus, Departures, LivelinessWatch, Publisher, Subscription
from protocol.cells import cell_of, cell_size_for
from protocol.clock import Clock, Pacing
from protocol.errors import PeerMessageError
from protocol.impairment import ImpairedInbox, LinkImpairment
from protocol.keys import Keys
from protocol.messages import AgentBroadcast, decode
from protocol.scenario import Scenario

__all__ = ["FIRST_TICKS", "KEY_IDS_MAX", "MEMBERSHIP_GRACE_S", "PeerLink", "peer_state", "readings"]

# A departure counts after this long without the token (bus up); a Zenoh client finds a restarted
# router within protocol.zenoh_bus.RETRY_MAX_MS and its tokens are declared again at once.
MEMBERSHIP_GRACE_S = 1.0
KEY_IDS_MAX = 4096  # peer keys remembered (keys of departed or moving peers are forgotten)
AGES_MAX = 50_000  # receive-age samples kept for the summary
FIRST_TICKS = 3  # ticks the node listens to every broadcast (its cells are declared by then)
MOVE_TICKS = 2  # a cell subscription must cover where the node is this many ticks later


def peer_state(msgs: list[AgentBroadcast]) -> PeerState:
    """The broadcasts as the (M,) arrays the tables merge.

    One pass over the messages: their integer fields into one (M, 5) int64 array, their float
    fields into one (M, 14) float64 array (the wire's values, exactly), then a contiguous copy
    of each field's columns."""
    m = len(msgs)
    ints = np.array(
        [(b.sender, b.seq, b.mode, b.structure_ok, b.formed) for b in msgs], dtype=np.int64
    ).reshape(m, 5)
    floats = np.array(
        [(b.stamp_s, *b.pos_m, *b.vel_m_s, *b.error_m, *b.centre_m, b.heading_rad) for b in msgs],
        dtype=np.float64,
    ).reshape(m, 14)
    return PeerState(
        sender=ints[:, 0].copy(),
        seq=ints[:, 1].copy(),
        stamp_s=floats[:, 0].copy(),
        pos_m=floats[:, 1:4].copy(),
        vel_m_s=floats[:, 4:7].copy(),
        error_m=floats[:, 7:10].copy(),
        centre_m=floats[:, 10:13].copy(),
        heading_rad=floats[:, 13].copy(),
        mode=ints[:, 2].astype(np.int8),
        structure_ok=ints[:, 3].astype(np.bool_),
        formed=ints[:, 4].astype(np.bool_),
    )


def readings(
    obstacles: tuple[tuple[int, float, float, float], ...], capacity: int
) -> tuple[np.ndarray, np.ndarray]:
    """Obstacle readings (part id, x, y, z) as (capacity, 3) points and a (capacity,) mask."""
    pts, mask = np.zeros((capacity, 3)), np.zeros(capacity, dtype=np.bool_)
    for part, x, y, z in obstacles:
        if 0 <= part < capacity:
            pts[part] = (x, y, z)
            mask[part] = True
    return pts, mask


class PeerLink:
    """Agent `agent_id`'s peers on `bus`: cells, membership and the receive path."""

    def __init__(
        self,
        agent_id: int,
        scenario: Scenario,
        bus: Bus,
        keys: Keys,
        clock: Clock,
        stats: NodeStats,
        *,
        extent_m: float,
        drop: Callable[[str, str], None],
        grace_s: float = MEMBERSHIP_GRACE_S,
    ) -> None:
        self.id = agent_id
        self.scenario = scenario
        self.bus = bus
        self.keys = keys
        self.clock = clock
        self.stats = stats
        self.radius_m = scenario.comms.broadcast_radius_m
        self.cell_size_m = cell_size_for(self.radius_m)
        self.inbox: ImpairedInbox[AgentBroadcast] = ImpairedInbox(
            LinkImpairment.from_config(scenario.comms, scenario.seed), agent_id
        )
        self.members: set[int] = {agent_id}
        self.departures = Departures(grace_s)
        self.bus_up = True  # as of the last `membership()`
        self.publisher: Publisher | None = None  # on our own cell's key, once it is known
        self._extent_m = extent_m
        self._drop = drop
        self._cell: tuple[int, int, int] | None = None
        self._span: tuple[tuple[int, ...], tuple[int, ...]] | None = None
        self._subs: dict[tuple[int, int, int], Subscription] = {}
        self._watch: LivelinessWatch = bus.watch(keys.alive_all())
        self._everyone: Subscription | None = bus.subscribe(keys.peer_all(), capacity=4096)
        self._first_heard: set[tuple[int, int]] = set()  # (sender, seq) of the first ticks
        self._receives = 0  # ticks received so far
        v = scenario.vehicle.max_speed_m_s
        if scenario.wind.enabled:
            v += 2.0 * scenario.wind.intensity_m_s
        self.move_margin_m = MOVE_TICKS * scenario.dt_s * v
        self._last_seq: dict[int, int] = {}
        self._key_ids: dict[str, int] = {}  # peer key -> sender id (keys repeat every tick)
        self._held: list[AgentBroadcast] = []

    # Where to listen and speak ----------------------------------------------------------------
    def follow_cell(self, pos_m: np.ndarray) -> None:
        """Subscribe to the cells around our own (and, near a border, around the neighbouring
        ones within `move_margin_m`) and publish on our own cell's key."""
        x, y, z = pos_m.tolist()
        finite = math.isfinite(x + y + z)  # else `cell_of` below says what is wrong
        if finite and self._span_of(x, y, z) == self._span:
            return  # most ticks: the cells and the key stay
        cell = tuple(int(c) for c in cell_of(pos_m, self.cell_size_m))  # checks the position
        span = self._span_of(x, y, z)
        lo, hi = span
        wanted: set[tuple[int, int, int]] = set()
        for cx in range(lo[0] - 1, hi[0] + 2):
            for cy in range(lo[1] - 1, hi[1] + 2):
                for cz in range(lo[2] - 1, hi[2] + 2):
                    wanted.add((cx, cy, cz))
        for c in list(self._subs):
            if c not in wanted:
                self._subs.pop(c).close()
        for c in sorted(wanted):
            if c not in self._subs:
                self._subs[c] = self.bus.subscribe(self.keys.peer_cell_sub(c))
        self._span = span
        if cell == self._cell:
            return
        if self.publisher is not None:
            self.publisher.close()
        self.publisher = self.bus.publisher(self.keys.peer(cell, self.id))
        self._cell = cell  # type: ignore[assignment]

    def _span_of(self, x: float, y: float, z: float) -> tuple[tuple[int, ...], tuple[int, ...]]:
        """The lowest and highest cells within `move_margin_m` of (x, y, z)."""
        d, size = self.move_margin_m, self.cell_size_m
        lo = (math.floor((x - d) / size), math.floor((y - d) / size), math.floor((z - d) / size))
        hi = (math.floor((x + d) / size), math.floor((y + d) / size), math.floor((z + d) / size))
        return lo, hi

    # Who the members are -------------------------------------------------------------------
    def membership(self) -> tuple[list[int], bool]:
        """Apply the liveliness changes: (the members that left, whether the members changed).
        A vanished member is pending (still a member) until `Departures` says it left."""
        changed = False
        now = self.clock.monotonic()
        self.bus_up = self.bus.up()
        for key, alive in self._watch.drain():
            try:
                i = self.keys.parse_alive(key)
            except PeerMessageError as exc:
                self._drop(exc.reason, key)
                continue
            if not 0 <= i < self.scenario.agents.count:
                self._drop("unknown_member", key)
                continue
            if alive:
                if not self.departures.returned(i) and i not in self.members:
                    self.members.add(i)
                    changed = True
            elif i in self.members and i != self.id:
                self.departures.vanished(i, now)
        departed = [i for i in self.departures.due(now, self.bus_up) if i in self.members]
        for i in departed:
            self.members.discard(i)
            changed = True
        return departed, changed

    # What they said ------------------------------------------------------------------------
    def receive(self, now_s: float, pos_m: np.ndarray, tick: int) -> list[AgentBroadcast]:
        """The broadcasts to use at tick `tick` (agent time `now_s`, own position `pos_m`).
        Under lockstep a message's delay counts from the tick after the one it was sent at,
        whether it came in before this agent's own tick (from a faster peer) or after: a delay
        then costs the same ticks in every run, as in the in-process runner."""
        lockstep = self.clock.pacing is Pacing.LOCKSTEP
        dt = self.scenario.dt_s
        subs = list(self._subs.values())
        if self._everyone is not None:
            subs.insert(0, self._everyone)
        first = self._first_heard
        self._receives += 1
        early = self._receives <= FIRST_TICKS + 2
        for sub in subs:
            for key, data in sub.drain():
                msg = self._accept(key, data)
                if msg is not None:
                    if early:  # heard on `peer_all` and on a cell: used once
                        if (msg.sender, msg.seq) in first:
                            continue
                        first.add((msg.sender, msg.seq))
                    self.stats.received += 1
                    at = max(now_s, (msg.tick + 1) * dt) if lockstep else now_s
                    self.inbox.offer(msg.sender, msg.seq, msg, at)
        out = []
        st = self.stats
        own = (float(pos_m[0]), float(pos_m[1]), float(pos_m[2]))
        realtime = self.clock.pacing is Pacing.REALTIME
        if self._everyone is not None and self._receives >= FIRST_TICKS:
            self._everyone.close()
            self._everyone = None
        if not early:
            first.clear()
        ready = self._held + self.inbox.drain(now_s)
        self._held = []
        for msg in ready:
            if msg.sender not in self.members:
                continue  # departed (or not yet announced): not a member of the formation
            if lockstep and msg.tick >= tick:
                self._held.append(msg)  # sent for this tick by a faster peer: next tick's news
                continue
            if math.dist(msg.pos_m, own) > self.radius_m:
                st.beyond_radius += 1
                self._last_seq.pop(msg.sender, None)
                continue
            last = self._last_seq.get(msg.sender)
            if last is not None and msg.seq > last + 1:
                st.in_radius_gaps += msg.seq - last - 1
            if last is None or msg.seq > last:
                self._last_seq[msg.sender] = msg.seq
            st.in_radius_received += 1
            if realtime and len(st.ages_s) < AGES_MAX:
                st.ages_s.append(self.clock.wall() - msg.stamp_s)
            out.append(msg)
        out.sort(key=lambda b: (b.sender, b.seq))  # the order of arrival is the transport's
        return out

    def _accept(self, key: str, data: bytes) -> AgentBroadcast | None:
        """The broadcast in `data` from a peer, or None (our own, or dropped with a reason)."""
        key_id = self._key_ids.get(key)
        if key_id is None:
            try:
                _, key_id = self.keys.parse_peer(key)
            except PeerMessageError as exc:
                self._drop(exc.reason, key)
                return None
            if len(self._key_ids) > KEY_IDS_MAX:
                self._key_ids.clear()
            self._key_ids[key] = key_id
        if key_id == self.id:
            return None
        try:
            msg = decode(data, AgentBroadcast)
        except PeerMessageError as exc:
            self._drop(exc.reason, f"{key}: {exc.detail}")
            return None
        if msg.sender != key_id:
            self._drop("spoofed", f"{key} carries sender {msg.sender}")
            return None
        if not self._plausible(msg):
            self._drop("implausible", f"{key}: values beyond any flight")
            return None
        return msg

    def _plausible(self, msg: AgentBroadcast) -> bool:
        """Finite is not enough: a peer's values must be ones a flight can have."""
        limit = self._extent_m
        return (
            0 <= msg.sender < self.scenario.agents.count
            and max(map(abs, msg.pos_m)) < limit
            and max(map(abs, msg.centre_m)) < limit
            and math.hypot(*msg.error_m) < limit
            and math.hypot(*msg.vel_m_s) < 10.0 * self.scenario.vehicle.max_speed_m_s
        )

    def close(self) -> None:
        """Close the watch, the cell subscriptions and the publisher."""
        self._watch.close()
        if self._everyone is not None:
            self._everyone.close()
            self._everyone = None
        for sub in self._subs.values():
            sub.close()
        self._subs.clear()
        if self.publisher is not None:
            self.publisher.close()
            self.publisher = None
        self._cell = None
        self._span = None

"""`skyflock monitor --foxglove`: the flying swarm, live, over the Foxglove WebSocket protocol.

`LiveSwarm` keeps the latest broadcast and status of every agent from the bus (a Zenoh client
like every skyflock process); `FoxgloveLive` serves foxglove-sdk's WebSocket server (on
127.0.0.1:8765 by default, under both names of the protocol, `foxglove.sdk.v1` and the older
`foxglove.websocket.v1`, through deploy.foxglove_bridge; nothing here talks to a cloud
service) and, at `rate_hz`, publishes the scene of deploy.foxglove_scene: agents coloured by
mode, each agent's slot and structure estimate, the obstacles (of `--scenario`, again every
second so that a client connecting later sees them), the links between agents within the
broadcast radius R, the poses, and `/agents/status` (JSON, each agent's latest `AgentStatus`).
Open it in the Foxglove app or Lichtblick: "Open connection", Foxglove WebSocket,
`ws://127.0.0.1:8765`.

What the agents broadcast is what is drawn: a position is the agent's own (with MAVLink
vehicles, its autopilot's estimate), the slot is position + the broadcast's formation error.
An agent silent for `STALE_S` is drawn grey; one whose liveliness token is gone is removed.
"""

from __future__ import annotations

import logging
import signal
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import FrameType
from typing import Any, Final

import foxglove
import msgspec
import numpy as np
from foxglove.channels import PosesInFrameChannel, SceneUpdateChannel

from deploy import foxglove_scene as scene
from deploy.foxglove_bridge import SubprotocolBridge
from deploy.record_mcap import json_channel
from protocol.bus import Bus
from protocol.errors import PeerMessageError
from protocol.keys import Keys
from protocol.messages import AgentBroadcast, AgentStatus, decode
from protocol.obstacles import ObstacleField
from protocol.security import SecureProfile

__all__ = [
    "LAYOUT",
    "STALE_S",
    "FoxgloveLive",
    "LiveSwarm",
    "Snapshot",
    "run_foxglove_monitor",
    "serve",
]

log = logging.getLogger(__name__)

STALE_S: Final = 2.0
# A Foxglove/Lichtblick layout (import it from file): a 3D panel with the scene's topics shown,
# following frame `world`, the camera on the demo's cross, and the agents' status beside it.
LAYOUT: Final = Path(__file__).with_name("foxglove_layout.json")
OBSTACLES_EVERY_S: Final = 1.0


@dataclass(frozen=True)
class Snapshot:
    """The swarm as last heard: one row per agent, in id order."""

    ids: list[int]
    pos_m: np.ndarray
    vel_m_s: np.ndarray
    modes: np.ndarray
    fresh: np.ndarray  # heard from within STALE_S
    ideal_m: np.ndarray
    centre_m: np.ndarray
    heading_rad: np.ndarray
    gone: list[int]  # agents whose liveliness token went away since the last snapshot


class LiveSwarm:
    """The latest broadcast and status of every agent of swarm `keys` on `bus`."""

    def __init__(self, bus: Bus, keys: Keys) -> None:
        self.keys = keys
        self.broadcasts: dict[int, tuple[AgentBroadcast, float]] = {}
        self.statuses: dict[int, AgentStatus] = {}
        self.bad = 0
        self._gone: set[int] = set()
        self._peers = bus.subscribe(keys.peer_all(), capacity=1 << 16)
        self._status = bus.subscribe(keys.monitor(), capacity=4096)
        self._watch = bus.watch(keys.alive_all())

    def poll(self, now_s: float) -> None:
        for _, data in self._peers.drain():
            try:
                b = decode(data, AgentBroadcast)
            except PeerMessageError:
                self.bad += 1
                continue
            self.broadcasts[b.sender] = (b, now_s)
            self._gone.discard(b.sender)
        for _, data in self._status.drain():
            try:
                st = decode(data, AgentStatus)
            except PeerMessageError:
                self.bad += 1
                continue
            self.statuses[st.agent] = st
        for key, alive in self._watch.drain():
            try:
                agent = self.keys.parse_alive(key)
            except PeerMessageError:
                self.bad += 1
                continue
            if not alive:
                self.broadcasts.pop(agent, None)
                self.statuses.pop(agent, None)
                self._gone.add(agent)

    def snapshot(self, now_s: float) -> Snapshot:
        ids = sorted(self.broadcasts)
        rows = [self.broadcasts[i] for i in ids]
        n = len(rows)
        pos = np.array([b.pos_m for b, _ in rows], dtype=np.float64).reshape(n, 3)
        err = np.array([b.error_m for b, _ in rows], dtype=np.float64).reshape(n, 3)
        ok = np.array([b.structure_ok for b, _ in rows], dtype=np.bool_)
        gone, self._gone = sorted(self._gone), set()
        return Snapshot(
            ids=ids,
            pos_m=pos,
            vel_m_s=np.array([b.vel_m_s for b, _ in rows], dtype=np.float64).reshape(n, 3),
            modes=np.array([int(b.mode) for b, _ in rows], dtype=np.int64),
            fresh=np.array([now_s - seen <= STALE_S for _, seen in rows], dtype=np.bool_),
            ideal_m=np.where(ok[:, None], pos + err, pos),
            centre_m=np.array([b.centre_m for b, _ in rows], dtype=np.float64).reshape(n, 3),
            heading_rad=np.array([b.heading_rad for b, _ in rows], dtype=np.float64),
            gone=gone,
        )

    def close(self) -> None:
        self._peers.close()
        self._status.close()
        self._watch.close()


class FoxgloveLive:
    """A Foxglove WebSocket server on `host`:`port` (0: any free port, see `port`) publishing
    snapshots of a swarm."""

    def __init__(
        self,
        *,
        host: str = "127.0.0.1",
        port: int = 8765,
        field: ObstacleField | None = None,
        radius_m: float = 60.0,
        name: str = "skyflock",
    ) -> None:
        self.ctx = foxglove.Context()
        self.field = field if field is not None else ObstacleField()
        self.radius_m = radius_m
        # The sdk's server on a loopback port of its own, the bridge on the public address: it
        # accepts both names of the protocol (deploy.foxglove_bridge says why).
        self.server = foxglove.start_server(name=name, host="127.0.0.1", port=0, context=self.ctx)
        try:
            self.bridge = SubprotocolBridge(host=host, port=port, upstream_port=self.server.port)
        except BaseException:
            self.server.stop()
            raise
        self.channels = {
            key: SceneUpdateChannel(topic, context=self.ctx)
            for key, topic in scene.TOPICS.items()
            if key != "poses"
        }
        self.poses = PosesInFrameChannel(scene.TOPICS["poses"], context=self.ctx)
        self.status = json_channel(self.ctx, "/agents/status", "skyflock.AgentStatus")
        self._obstacles_s = -1e9

    @property
    def port(self) -> int:
        return self.bridge.port

    def publish(self, now_s: float, snap: Snapshot, statuses: dict[int, AgentStatus]) -> None:
        t = round(now_s * 1e9)
        ch = self.channels
        ids = snap.ids
        if now_s - self._obstacles_s >= OBSTACLES_EVERY_S:
            self._obstacles_s = now_s
            ch["obstacles"].log(scene.obstacles_update(now_s, self.field), log_time=t)
        ch["agents"].log(
            scene.agents_update(
                now_s, snap.pos_m, snap.vel_m_s, snap.modes, snap.fresh, ids, snap.gone
            ),
            log_time=t,
        )
        ch["slots"].log(scene.slots_update(now_s, snap.ideal_m, snap.fresh, ids), log_time=t)
        ch["structure"].log(
            scene.structure_update(now_s, snap.centre_m, snap.heading_rad, snap.fresh, ids),
            log_time=t,
        )
        ch["links"].log(
            scene.links_update(now_s, snap.pos_m[snap.fresh], self.radius_m), log_time=t
        )
        self.poses.log(scene.poses(now_s, snap.pos_m, snap.vel_m_s), log_time=t)
        for agent in ids:
            st = statuses.get(agent)
            if st is not None:
                self.status.log(msgspec.to_builtins(st), log_time=t)

    def close(self) -> None:
        self.bridge.close()
        self.server.stop()


def serve(
    view: LiveSwarm,
    live: FoxgloveLive,
    rate_hz: float,
    duration_s: float | None,
    stopped: Callable[[], bool],
    wall_clock: Callable[[], float] = time.time,
) -> int:
    """Poll `view` and publish a snapshot `rate_hz` times a second (on the monotonic clock,
    without drift) until `stopped()` or `duration_s`; return how many were published."""
    start = time.monotonic()
    period = 1.0 / rate_hz
    count = 0
    while not stopped() and (duration_s is None or time.monotonic() - start < duration_s):
        now = wall_clock()
        view.poll(now)
        live.publish(now, view.snapshot(now), view.statuses)
        count += 1
        time.sleep(max(0.0, start + count * period - time.monotonic()))
    return count


def run_foxglove_monitor(
    *,
    connect: Sequence[str],
    swarm: str,
    host: str,
    port: int,
    rate_hz: float,
    duration_s: float | None,
    scenario_ref: str | None = None,
    zenoh_config: Path | None = None,
    secure: SecureProfile | None = None,
) -> int:
    """Serve swarm `swarm` live until Ctrl-C, SIGTERM or `duration_s` (on a secured swarm as
    the read-only identity `secure`, if given)."""
    from protocol.scenario import Scenario
    from protocol.scenario_file import load_scenario
    from protocol.zenoh_bus import ZenohBus

    s = load_scenario(scenario_ref) if scenario_ref is not None else Scenario()
    stop: list[int] = []

    def on_signal(signum: int, frame: FrameType | None) -> None:
        stop.append(signum)

    previous: dict[int, Any] = {
        sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)
    }
    bus = ZenohBus(connect, config_file=zenoh_config, secure=secure)
    live: FoxgloveLive | None = None
    swarm_view: LiveSwarm | None = None
    try:
        swarm_view = LiveSwarm(bus, Keys(swarm))
        live = FoxgloveLive(
            host=host,
            port=port,
            field=ObstacleField.from_configs(s.obstacles),
            radius_m=s.comms.broadcast_radius_m,
        )
        print(
            f"serving swarm {swarm!r} on ws://{host}:{live.port} (Foxglove or Lichtblick: "
            f"Open connection, Foxglove WebSocket; a layout with the 3D scene: {LAYOUT}); "
            "Ctrl-C stops",
            flush=True,
        )
        serve(swarm_view, live, rate_hz, duration_s, lambda: bool(stop))
    finally:
        if live is not None:
            live.close()
        if swarm_view is not None:
            swarm_view.close()
        bus.close()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return 0

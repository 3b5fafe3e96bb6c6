"""`skyflock monitor --foxglove` (deploy.foxglove_live): the live view over the Foxglove
WebSocket protocol, fed by three agents' broadcasts on an in-memory bus.

A `websockets` client is the viewer: the server accepts subprotocol `foxglove.sdk.v1` and the
older `foxglove.websocket.v1` (deploy.foxglove_bridge), refuses any other, advertises the
scene's channels with Foxglove's schemas, and streams scene updates at the configured rate,
agents coloured by mode.
"""

from __future__ import annotations

import json
import struct
import threading
import time
from collections.abc import Iterator

import pytest
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect

from deploy import cli
from deploy.foxglove_live import FoxgloveLive, LiveSwarm, serve
from deploy.foxglove_scene import MODE_COLOURS
from deploy.foxglove_wire import fields, scene_entities
from protocol.bus import MemoryHub
from protocol.keys import Keys
from protocol.messages import AgentBroadcast, encode
from protocol.obstacles import Box, ObstacleField
from protocol.types import Mode

RATE_HZ = 20.0


def _broadcast(sender: int, mode: Mode) -> bytes:
    return encode(
        AgentBroadcast(
            sender=sender,
            seq=1,
            tick=0,
            stamp_s=0.0,
            pos_m=(5.0 * sender, 0.0, 20.0),
            vel_m_s=(1.0, 0.0, 0.0),
            error_m=(0.0, 1.0, 0.0),
            centre_m=(5.0, 0.0, 20.0),
            heading_rad=0.0,
            mode=mode,
            structure_ok=True,
            formed=True,
            status="ok",
        )
    )


@pytest.fixture
def live() -> Iterator[tuple[int, list[int]]]:
    """A server on a free port publishing at RATE_HZ, three agents flying; yields (port,
    [published count])."""
    hub = MemoryHub()
    keys = Keys("live")
    view = LiveSwarm(hub.client(), keys)
    server = FoxgloveLive(port=0, field=ObstacleField((Box((0, 30, 20), (4, 4, 8)),)), radius_m=6.0)
    pub = hub.client()
    for agent, mode in ((0, Mode.FORMATION), (1, Mode.AVOIDANCE), (2, Mode.FORMATION)):
        pub.put(keys.peer((0, 0, 0), agent), _broadcast(agent, mode))
    done = threading.Event()
    count: list[int] = []
    # The broadcasts were sent once: a wall clock that stands still keeps them fresh (not grey).
    thread = threading.Thread(
        target=lambda: count.append(
            serve(view, server, RATE_HZ, 60.0, done.is_set, wall_clock=lambda: 1000.0)
        )
    )
    thread.start()
    try:
        yield server.port, count
    finally:
        done.set()
        thread.join(10.0)
        server.close()
        view.close()


@pytest.mark.parametrize("name", ["foxglove.websocket.v1", "foxglove.sdk.v1"])
def test_both_names_of_the_protocol_are_served(live: tuple[int, list[int]], name: str) -> None:
    """Viewers on @foxglove/ws-protocol 0.7 (such as Lichtblick before its December 2025
    releases) ask for the old name only; the sdk's own server refuses it."""
    port, _ = live
    with connect(f"ws://127.0.0.1:{port}", subprotocols=[name], open_timeout=10) as ws:  # type: ignore[list-item]
        assert ws.subprotocol == name
        info = json.loads(ws.recv(timeout=10))
        assert info["op"] == "serverInfo" and info["name"] == "skyflock"
        channels: dict[str, int] = {}
        deadline = time.monotonic() + 10.0
        while "/scene/agents" not in channels and time.monotonic() < deadline:
            msg = ws.recv(timeout=10)
            if isinstance(msg, str) and json.loads(msg)["op"] == "advertise":
                channels.update({c["topic"]: c["id"] for c in json.loads(msg)["channels"]})
        sub = [{"id": 7, "channelId": channels["/scene/agents"]}]
        ws.send(json.dumps({"op": "subscribe", "subscriptions": sub}))
        while True:
            msg = ws.recv(timeout=10)
            if isinstance(msg, bytes) and msg[0] == 0x01:  # message data, relayed as binary
                break
    assert struct.unpack_from("<I", msg, 1) == (7,)
    assert [e[3][0] for e in scene_entities(msg[13:])] == [b"agent/0", b"agent/1", b"agent/2"]


def test_another_subprotocol_is_refused(live: tuple[int, list[int]]) -> None:
    port, _ = live
    with pytest.raises(InvalidStatus) as err:
        connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.v2"], open_timeout=10)  # type: ignore[list-item]
    assert err.value.response.status_code == 400


def test_channels_are_advertised_and_scenes_stream_at_the_rate(
    live: tuple[int, list[int]],
) -> None:
    port, _ = live
    uri = f"ws://127.0.0.1:{port}"
    with connect(uri, subprotocols=["foxglove.sdk.v1"], open_timeout=10) as ws:  # type: ignore[list-item]
        assert ws.subprotocol == "foxglove.sdk.v1"
        channels: dict[str, dict] = {}
        deadline = time.monotonic() + 10.0
        while len(channels) < 7 and time.monotonic() < deadline:
            msg = ws.recv(timeout=10)
            if isinstance(msg, str) and json.loads(msg)["op"] == "advertise":
                channels.update({c["topic"]: c for c in json.loads(msg)["channels"]})
        assert {
            topic: c["schemaName"] for topic, c in channels.items() if topic.startswith("/scene")
        } == {
            "/scene/agents": "foxglove.SceneUpdate",
            "/scene/slots": "foxglove.SceneUpdate",
            "/scene/structure": "foxglove.SceneUpdate",
            "/scene/obstacles": "foxglove.SceneUpdate",
            "/scene/links": "foxglove.SceneUpdate",
        }
        assert channels["/agents/poses"]["schemaName"] == "foxglove.PosesInFrame"
        agents, links = channels["/scene/agents"]["id"], channels["/scene/links"]["id"]
        subscribe = [{"id": 1, "channelId": agents}, {"id": 2, "channelId": links}]
        ws.send(json.dumps({"op": "subscribe", "subscriptions": subscribe}))
        got: dict[int, list[tuple[float, bytes]]] = {1: [], 2: []}
        start = time.monotonic()
        while time.monotonic() - start < 2.0:
            msg = ws.recv(timeout=5)
            if isinstance(msg, bytes) and msg[0] == 0x01:  # message data
                (sub,) = struct.unpack_from("<I", msg, 1)
                got[sub].append((time.monotonic(), msg[13:]))
    scenes = got[1]
    # 2 s at 20 Hz: 40 updates, within a generous band for a loaded host
    assert 20 <= len(scenes) <= 48
    span = scenes[-1][0] - scenes[0][0]
    rate = (len(scenes) - 1) / span
    assert 0.6 * RATE_HZ <= rate <= 1.3 * RATE_HZ
    entities = scene_entities(scenes[-1][1])
    assert [e[3][0] for e in entities] == [b"agent/0", b"agent/1", b"agent/2"]
    colours = []
    for e in entities:
        sphere = fields(e[9][0])  # spheres: pose 1, size 2, color 3
        rgba = fields(sphere[3][0])
        colours.append(tuple(round(rgba.get(k, [0.0])[0], 2) for k in (1, 2, 3, 4)))
    expect = [MODE_COLOURS[int(m)] for m in (Mode.FORMATION, Mode.AVOIDANCE, Mode.FORMATION)]
    assert colours == [tuple(round(c, 2) for c in rgba) for rgba in expect]
    # links within R = 6 m: agents 5 m apart (0-1, 1-2), not 0-2 (10 m): 2 segments, 4 points
    (link,) = scene_entities(got[2][-1][1])
    line = fields(link[11][0])
    assert len(line[5]) == 4


def test_monitor_foxglove_options_reach_the_server(monkeypatch: pytest.MonkeyPatch) -> None:
    calls: list[dict] = []
    monkeypatch.setattr(
        "deploy.foxglove_live.run_foxglove_monitor", lambda **kw: calls.append(kw) or 0
    )
    argv = ["monitor", "--foxglove", "--port", "9001", "--host", "127.0.0.2", "--rate", "5"]
    argv += ["--scenario", "cross", "--swarm", "s9", "--duration", "3"]
    assert cli.main(argv) == 0
    (kw,) = calls
    assert (kw["port"], kw["host"], kw["rate_hz"], kw["scenario_ref"]) == (
        9001,
        "127.0.0.2",
        5.0,
        "cross",
    )
    assert kw["swarm"] == "s9" and kw["duration_s"] == 3.0
    assert cli.main([*argv[:-2], "--rate", "0"]) == 2  # a clear error, not a server


def test_a_silent_agent_turns_grey_and_a_departed_one_leaves() -> None:
    hub = MemoryHub()
    keys = Keys("stale")
    view = LiveSwarm(hub.client(), keys)
    pub = hub.client()
    for agent in (0, 1):
        hub.liveliness(keys.alive(agent), True)
        pub.put(keys.peer((0, 0, 0), agent), _broadcast(agent, Mode.FORMATION))
    pub.put(keys.peer((0, 0, 0), 2), b"\xc1")  # not msgpack: counted, not drawn
    view.poll(100.0)
    snap = view.snapshot(101.0)
    assert snap.ids == [0, 1] and snap.fresh.tolist() == [True, True] and view.bad == 1
    assert snap.ideal_m[1].tolist() == [5.0, 1.0, 20.0]  # position + formation error
    assert view.snapshot(100.0 + 2.5).fresh.tolist() == [False, False]  # silent > 2 s: grey
    hub.liveliness(keys.alive(1), False)
    view.poll(103.0)
    snap = view.snapshot(103.0)
    assert snap.ids == [0] and snap.gone == [1]
    assert view.snapshot(103.0).gone == []  # deleted from the scene once
    view.close()


def test_the_shipped_layout_shows_every_scene_topic_in_frame_world() -> None:
    from deploy.foxglove_live import LAYOUT
    from deploy.foxglove_scene import FRAME_ID, TOPICS

    layout = json.loads(LAYOUT.read_text())
    (panel,) = [c for key, c in layout["configById"].items() if key.startswith("3D!")]
    scene_topics = {t for key, t in TOPICS.items() if key != "poses"}
    shown = {t for t, c in panel["topics"].items() if c["visible"]}
    assert shown == scene_topics
    assert panel["followTf"] == FRAME_ID
    assert layout["configById"].keys() >= {layout["layout"]["first"], layout["layout"]["second"]}

"""A run's flight.mcap (deploy.record_mcap) and its replay (deploy.replay), in process.

Three agents, a four-second flight beside two obstacles: the file reads back with the plain
`mcap` reader, with Foxglove's schemas for the scene and JSON schemas for the rest, one state
message and one pose per agent per frame; the decoded poses are the npz's positions, and
`skyflock replay` gives the run's own metrics.json.
"""

from __future__ import annotations

import json
from collections import Counter
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from deploy.cli import build_parser, main
from deploy.foxglove_wire import poses_in_frame, scene_entities, viewer_schema_problem
from deploy.outputs import fly_and_report
from deploy.record_mcap import WIND_SCHEMA, scene_every, viewer_schema
from deploy.replay import ReplayError, read_flight, replay_metrics
from protocol.scenario import (
    AgentsConfig,
    ObstacleConfig,
    ObstacleKind,
    RouteConfig,
    RunConfig,
    Scenario,
)
from protocol.scenario_file import load_scenario
from world.recording import Recording


def three() -> Scenario:
    s = load_scenario("formation")
    return replace(
        s,
        name="mcap",
        agents=AgentsConfig(count=3, start_extent_m=(8.0, 8.0, 2.0)),
        route=RouteConfig(destination_m=(30.0, 0.0, 20.0)),
        obstacles=(
            ObstacleConfig(kind=ObstacleKind.BOX, centre_m=(15.0, 30.0, 20.0), size_m=(4, 4, 8)),
            ObstacleConfig(
                kind=ObstacleKind.CYLINDER, centre_m=(15.0, -30.0, 0.0), radius_m=2, height_m=30
            ),
        ),
        run=RunConfig(max_duration_s=4.0, stop_on_arrival=False),
    )


@pytest.fixture(scope="module")
def flown(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("run")
    fly_and_report(three(), out, backend="inproc", plots=False, quiet=True)
    return out


EXPECTED = {
    "/run/meta": ("skyflock.RunMeta", "json", "jsonschema"),
    "/run/scenario": ("skyflock.Scenario", "json", "jsonschema"),
    "/run/metrics": ("skyflock.Metrics", "json", "jsonschema"),
    "/run/result": ("skyflock.RunResult", "json", "jsonschema"),
    "/agents/state": ("skyflock.AgentState", "json", "jsonschema"),
    "/world/wind": ("skyflock.Wind", "json", "jsonschema"),
    "/agents/poses": ("foxglove.PosesInFrame", "protobuf", "protobuf"),
    "/scene/agents": ("foxglove.SceneUpdate", "protobuf", "protobuf"),
    "/scene/slots": ("foxglove.SceneUpdate", "protobuf", "protobuf"),
    "/scene/structure": ("foxglove.SceneUpdate", "protobuf", "protobuf"),
    "/scene/obstacles": ("foxglove.SceneUpdate", "protobuf", "protobuf"),
}


def test_channels_and_schemas(flown: Path) -> None:
    with (flown / "flight.mcap").open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    got = {
        c.topic: (
            summary.schemas[c.schema_id].name,
            c.message_encoding,
            summary.schemas[c.schema_id].encoding,
        )
        for c in summary.channels.values()
    }
    assert got == EXPECTED
    state = next(c for c in summary.channels.values() if c.topic == "/agents/state")
    schema = json.loads(summary.schemas[state.schema_id].data)
    assert {"pos_m", "vel_m_s", "command_m_s", "mode", "ideal_m", "centre_m"} <= set(
        schema["properties"]
    )


def test_one_message_per_agent_per_frame_and_the_poses_are_the_npz(flown: Path) -> None:
    rec = Recording.load(flown / "trajectories.npz")
    F, N = rec.frames + 1, rec.agents
    states: Counter[tuple[int, int]] = Counter()
    poses: list[list[tuple[float, float, float]]] = []
    scene_ids: list[list[str]] = []
    obstacles: list[list[dict]] = []
    with (flown / "flight.mcap").open("rb") as f:
        for _, channel, message in make_reader(f).iter_messages(log_time_order=True):
            if channel.topic == "/agents/state":
                m = json.loads(message.data)
                states[(m["frame"], m["agent"])] += 1
                k, i = m["frame"], m["agent"]
                assert message.log_time == round(k * rec.dt_s * 1e9)
                assert m["pos_m"] == rec.positions_m[k, i].tolist()
                assert m["mode"] == rec.modes[k, i] and m["ideal_m"] == rec.ideal_m[k, i].tolist()
            elif channel.topic == "/agents/poses":
                frame_id, positions = poses_in_frame(message.data)
                assert frame_id == "world"
                poses.append(positions)
            elif channel.topic == "/scene/agents":
                scene_ids.append([e[3][0].decode() for e in scene_entities(message.data)])
            elif channel.topic == "/scene/obstacles":
                obstacles.append(scene_entities(message.data))
    assert set(states.values()) == {1} and len(states) == F * N
    np.testing.assert_array_equal(np.array(poses), rec.positions_m)  # exact: float64 both ways
    every = scene_every(rec.dt_s)  # the scene at about 10 Hz, and the last frame
    assert every == 5 and len(scene_ids) == len(range(0, F, every)) + ((F - 1) % every != 0)
    assert scene_ids == [[f"agent/{i}" for i in range(N)]] * len(scene_ids)
    (obs,) = obstacles
    assert [e[3][0] for e in obs] == [b"obstacle/0", b"obstacle/1"]
    assert 8 in obs[0] and 10 in obs[1]  # a cube, a cylinder


def test_replay_gives_the_runs_metrics(flown: Path, tmp_path: Path) -> None:
    assert main(["replay", str(flown / "flight.mcap"), "--out", str(tmp_path), "--no-plots"]) == 0
    replayed = json.loads((tmp_path / "metrics.json").read_text())
    info = replayed.pop("replay")
    assert info["source"] == "run" and info["verdict"] == "recorded"
    assert replayed == json.loads((flown / "metrics.json").read_text())
    flight = read_flight(flown / "flight.mcap")
    rec = Recording.load(flown / "trajectories.npz")
    for key in ("positions_m", "commands_m_s", "modes", "alive", "route_done", "wind_m_s"):
        np.testing.assert_array_equal(getattr(flight.recording, key), getattr(rec, key))
    assert replay_metrics(flight)["formation_frames"] == replayed["formation_frames"]


def test_no_mcap_flag_and_bad_files(tmp_path: Path) -> None:
    assert build_parser().parse_args(["run", "--no-mcap"]).no_mcap
    assert not build_parser().parse_args(["run"]).no_mcap
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap file")
    with pytest.raises(ReplayError, match="junk.mcap"):
        read_flight(junk)
    assert main(["replay", str(tmp_path / "missing.mcap")]) == 2


def test_the_picture_is_drawn_from_the_scene_messages(flown: Path, tmp_path: Path) -> None:
    from deploy.mcap_picture import draw, read_scene

    scene = read_scene(flown / "flight.mcap")
    rec = Recording.load(flown / "trajectories.npz")
    every = scene_every(rec.dt_s)
    np.testing.assert_array_equal(
        scene["pos_m"][:-1], rec.positions_m[::every][: len(scene["pos_m"]) - 1]
    )
    assert [kind for kind, *_ in scene["obstacles"]] == ["cube", "cylinder"]
    out = draw(scene, tmp_path / "flight.png")
    assert out.stat().st_size > 10_000


def test_every_json_channel_is_one_the_viewers_can_type(flown: Path) -> None:
    """Foxglove's and Lichtblick's JSON reader refuses a topic whose schema it cannot type
    (the per-vehicle wind, an array of arrays, failed `/world/wind` in Lichtblick)."""
    with (flown / "flight.mcap").open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    channels = [c for c in summary.channels.values() if c.message_encoding == "json"]
    assert {c.topic for c in channels} >= {"/agents/state", "/world/wind", "/run/scenario"}
    for c in channels:
        schema = json.loads(summary.schemas[c.schema_id].data)
        assert viewer_schema_problem(schema) is None, c.topic
    assert viewer_schema_problem(WIND_SCHEMA) == (
        "Unsupported type 'array' for array item wind_m_s"
    )
    # what the schema cannot type stays in the messages
    with (flown / "flight.mcap").open("rb") as f:
        _, _, first = next(make_reader(f).iter_messages(topics=["/world/wind"]))
    assert len(json.loads(first.data)["wind_m_s"]) == 3  # one per agent


def test_viewer_schema_types_refs_optionals_enums_and_tuples() -> None:
    schema = {
        "type": "object",
        "properties": {
            "mode": {"$ref": "#/$defs/Mode"},
            "spacing_m": {"anyOf": [{"type": "number"}, {"type": "null"}], "default": None},
            "state": {"enum": ["done", "hold"]},
            "pos_m": {
                "type": "array",
                "prefixItems": [{"type": "number"}] * 3,
                "items": False,
                "minItems": 3,
            },
            "points": {"type": "array", "items": {"type": "array", "items": {"type": "number"}}},
            "either": {"anyOf": [{"type": "number"}, {"type": "string"}]},
        },
        "$defs": {"Mode": {"enum": [0, 1]}},
    }
    assert viewer_schema_problem(schema) is not None
    assert viewer_schema(schema) == {
        "type": "object",
        "properties": {
            "mode": {"enum": [0, 1], "type": "integer"},
            "spacing_m": {"type": "number"},
            "state": {"enum": ["done", "hold"], "type": "string"},
            "pos_m": {
                "type": "array",
                "items": {"type": "number"},
                "minItems": 3,
            },
        },
    }
    assert viewer_schema_problem(viewer_schema(schema)) is None

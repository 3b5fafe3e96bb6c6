"""`flight.mcap`: a finished run as an MCAP file that Foxglove or Lichtblick open with no set-up.

`write_run_mcap` writes, for every recorded frame k at log time k * dt (simulated time, from 0),
the poses `/agents/poses` (`foxglove.PosesInFrame`) and, on JSON channels with JSON schemas, one
`/agents/state` message per agent (`AGENT_STATE_SCHEMA`: the npz's row of that agent, exactly:
JSON floats round-trip) and one `/world/wind` message (the wind on each vehicle); at
`SCENE_RATE_HZ` (every `scene_every(dt)` frames, and the last) the scene of
deploy.foxglove_scene (`/scene/agents`, `/scene/slots`, `/scene/structure`). Once:
`/scene/obstacles` and `/run/scenario` (the resolved scenario,
`protocol.scenario_file.scenario_to_dict`) at time 0, and `/run/metrics` (metrics.json) and
`/run/result` (the world's verdict: arrived, outcome, fence fit) after the last frame.
`deploy.replay` reads them back.

Every file gets its own `foxglove.Context`, so a writer never catches another sink's channels
(the live server's, a second recording's).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Final

import foxglove
import msgspec
import numpy as np
from foxglove.channels import PosesInFrameChannel, SceneUpdateChannel

from deploy import foxglove_scene as scene
from protocol.scenario_file import scenario_to_dict
from world.recording import Recording
from world.world import RunResult

__all__ = [
    "AGENT_STATE_SCHEMA",
    "FORMAT",
    "OBJECT_SCHEMA",
    "RUN_TOPICS",
    "SCENE_RATE_HZ",
    "WIND_SCHEMA",
    "json_channel",
    "ns",
    "open_writer",
    "scene_every",
    "write_run_mcap",
]

FORMAT: Final = "skyflock.flight/1"
"""The `profile` of the file's MCAP header and the `format` of `/run/meta`."""

RUN_TOPICS: Final = {
    "meta": "/run/meta",
    "state": "/agents/state",
    "wind": "/world/wind",
    "scenario": "/run/scenario",
    "metrics": "/run/metrics",
    "result": "/run/result",
}

_VEC3: Final = {"type": "array", "items": {"type": "number"}, "minItems": 3, "maxItems": 3}
AGENT_STATE_SCHEMA: Final = {
    "title": "skyflock.AgentState",
    "description": "One agent in one frame: the row of trajectories.npz (ENU, m, m/s, rad).",
    "type": "object",
    "properties": {
        "agent": {"type": "integer"},
        "frame": {"type": "integer"},
        "t_s": {"type": "number"},
        "pos_m": _VEC3,
        "vel_m_s": _VEC3,
        "command_m_s": _VEC3,
        "mode": {"type": "integer", "description": "0 formation, 1 avoidance"},
        "ideal_m": _VEC3,
        "centre_m": _VEC3,
        "heading_rad": {"type": "number"},
        "wind_m_s": _VEC3,
        "alive": {"type": "boolean"},
        "route_done": {"type": "boolean"},
    },
    "required": ["agent", "frame", "t_s", "pos_m", "vel_m_s", "alive"],
}
WIND_SCHEMA: Final = {
    "title": "skyflock.Wind",
    "description": "The wind on every vehicle in one frame, ENU m/s, in agent order.",
    "type": "object",
    "properties": {
        "frame": {"type": "integer"},
        "t_s": {"type": "number"},
        "mean_m_s": _VEC3,
        "wind_m_s": {"type": "array", "items": _VEC3},
    },
}
OBJECT_SCHEMA: Final = {"type": "object"}
SCENE_RATE_HZ: Final = 10.0
"""The rate of the scene entities (`/scene/agents`, `/scene/slots`, `/scene/structure`): every
frame's state is in `/agents/state` and `/agents/poses`; drawing 50 scenes a second would
triple the cost of the file for no visible gain (bench/recording_cost.py)."""
_JSON: Final = msgspec.json.Encoder()  # shortest round-trip floats, like json.dumps, faster


def ns(t_s: float) -> int:
    """Seconds as the integer nanoseconds of an MCAP log time (negative clamped to 0)."""
    return max(0, round(t_s * 1e9))


_VIEWER_TYPES: Final = ("boolean", "string", "number", "integer", "object", "array")


def viewer_schema(schema: dict[str, Any]) -> dict[str, Any]:
    """`schema` (an object's JSON schema) in the part of JSON Schema that Foxglove's and
    Lichtblick's JSON channel reader can type; a schema outside it fails the whole topic there
    ("Unsupported type ... for array item ..."). That reader wants, for every property, a `type`
    among `_VIEWER_TYPES` (or a `oneOf` of numeric `const`s), and for an array, `items` that are
    not arrays. So `$ref`s are resolved from `$defs`; an optional (`anyOf` with null) becomes its
    other type; an `enum` of strings or of integers becomes that type; a tuple (`prefixItems`)
    of one item type becomes an array of it. A property still outside (an array of arrays, a
    union) is left out of the schema: the messages keep it, the viewers show it untyped."""
    defs = schema.get("$defs", {})

    def resolve(p: dict[str, Any]) -> dict[str, Any]:
        while "$ref" in p:
            p = defs[p["$ref"].rsplit("/", 1)[-1]]
        return p

    def typed(p: dict[str, Any]) -> dict[str, Any] | None:
        p = resolve(p)
        alternatives = p.get("anyOf", p.get("oneOf"))
        if alternatives is not None:
            others = [a for a in map(resolve, alternatives) if a.get("type") != "null"]
            if all(isinstance(a.get("const"), int) for a in others) and "oneOf" in p:
                return p
            return typed(others[0]) if len(others) == 1 else None
        if "enum" in p and "type" not in p:
            values = p["enum"]
            if all(isinstance(v, str) for v in values):
                return {**p, "type": "string"}
            ints = all(isinstance(v, int) and not isinstance(v, bool) for v in values)
            return {**p, "type": "integer"} if ints else None
        if isinstance(p.get("type"), list):
            named = [k for k in p["type"] if k != "null"]
            return typed({**p, "type": named[0]}) if len(named) == 1 else None
        if p.get("type") == "object":
            return obj(p)
        if p.get("type") == "array":
            items = p.get("items")
            if not isinstance(items, dict):  # a tuple: `prefixItems`, and `items: false`
                parts = [typed(i) for i in p.get("prefixItems", [])]
                same = {json.dumps(i, sort_keys=True) for i in parts if i is not None}
                items = parts[0] if len(same) == 1 and None not in parts else None
            else:
                items = typed(items)
            if items is None or items.get("type") == "array":
                return None
            return {k: v for k, v in p.items() if k != "prefixItems"} | {"items": items}
        return p if p.get("type") in _VIEWER_TYPES else None

    def obj(p: dict[str, Any]) -> dict[str, Any]:
        props = {k: typed(v) for k, v in p.get("properties", {}).items()}
        out = {k: v for k, v in p.items() if k not in ("properties", "$defs")}
        return out | {"properties": {k: v for k, v in props.items() if v is not None}}

    return obj(resolve(schema))


def json_channel(
    ctx: foxglove.Context, topic: str, title: str, schema: dict[str, Any] | None = None
) -> foxglove.Channel:
    """A JSON channel with a JSON schema named `title` (default: any object), in the part of
    JSON Schema the viewers read (`viewer_schema`)."""
    return foxglove.Channel(
        topic, schema={**viewer_schema(schema or OBJECT_SCHEMA), "title": title}, context=ctx
    )


def open_writer(path: Path, ctx: foxglove.Context) -> foxglove.mcap.MCAPWriter:
    """An MCAP writer on `path` (replaced if it exists) for the channels of `ctx` only."""
    path.parent.mkdir(parents=True, exist_ok=True)
    options = foxglove.mcap.MCAPWriteOptions(profile=FORMAT, compression_threads=0)
    return foxglove.open_mcap(path, allow_overwrite=True, context=ctx, writer_options=options)


def write_run_mcap(path: Path, run: RunResult, metrics: dict[str, Any]) -> Path:
    """Write `run` (its recording, scenario, obstacles) and its `metrics` to `path`."""
    rec, s = run.recording, run.scenario
    ctx = foxglove.Context()
    writer = open_writer(path, ctx)
    try:
        meta = json_channel(ctx, RUN_TOPICS["meta"], "skyflock.RunMeta")
        scenario_ch = json_channel(ctx, RUN_TOPICS["scenario"], "skyflock.Scenario")
        state = json_channel(ctx, RUN_TOPICS["state"], "skyflock.AgentState", AGENT_STATE_SCHEMA)
        wind = json_channel(ctx, RUN_TOPICS["wind"], "skyflock.Wind", WIND_SCHEMA)
        agents = SceneUpdateChannel(scene.TOPICS["agents"], context=ctx)
        slots = SceneUpdateChannel(scene.TOPICS["slots"], context=ctx)
        structure = SceneUpdateChannel(scene.TOPICS["structure"], context=ctx)
        obstacles = SceneUpdateChannel(scene.TOPICS["obstacles"], context=ctx)
        poses = PosesInFrameChannel(scene.TOPICS["poses"], context=ctx)

        meta.log(
            {
                "format": FORMAT,
                "source": "run",
                "dt_s": rec.dt_s,
                "agents": rec.agents,
                "frames": rec.frames,
                "recording_meta": rec.meta,
            },
            log_time=0,
        )
        scenario_ch.log(scenario_to_dict(s), log_time=0)
        obstacles.log(scene.obstacles_update(0.0, run.field), log_time=0)
        every = scene_every(rec.dt_s)
        for k in range(rec.frames + 1):
            _write_frame(k, rec, state, wind, poses)
            if k % every == 0 or k == rec.frames:
                _write_scene(k, rec, agents, slots, structure)
        end = ns(rec.frames * rec.dt_s)
        json_channel(ctx, RUN_TOPICS["metrics"], "skyflock.Metrics").log(
            json.loads(json.dumps(metrics)), log_time=end
        )
        json_channel(ctx, RUN_TOPICS["result"], "skyflock.RunResult").log(
            {**run.summary(), "fence_fit": run.fence_fit}, log_time=end
        )
    finally:
        writer.close()
    return path


def scene_every(dt_s: float) -> int:
    """Every how many frames the scene entities are written: at about `SCENE_RATE_HZ`."""
    return max(1, round(1.0 / (SCENE_RATE_HZ * dt_s)))


def _write_scene(
    k: int,
    rec: Recording,
    agents: SceneUpdateChannel,
    slots: SceneUpdateChannel,
    structure: SceneUpdateChannel,
) -> None:
    t_s = k * rec.dt_s
    t = ns(t_s)
    pos, vel, alive = rec.positions_m[k], rec.velocities_m_s[k], rec.alive[k]
    agents.log(scene.agents_update(t_s, pos, vel, rec.modes[k], alive), log_time=t)
    slots.log(scene.slots_update(t_s, rec.ideal_m[k], alive), log_time=t)
    structure.log(
        scene.structure_update(t_s, rec.centre_m[k], rec.heading_rad[k], alive), log_time=t
    )


def _write_frame(
    k: int,
    rec: Recording,
    state: foxglove.Channel,
    wind: foxglove.Channel,
    poses: PosesInFrameChannel,
) -> None:
    t_s = k * rec.dt_s
    t = ns(t_s)
    pos, vel = rec.positions_m[k], rec.velocities_m_s[k]
    modes, alive = rec.modes[k], rec.alive[k]
    rows = zip(
        pos.tolist(),
        vel.tolist(),
        rec.commands_m_s[k].tolist(),
        modes.tolist(),
        rec.ideal_m[k].tolist(),
        rec.centre_m[k].tolist(),
        rec.heading_rad[k].tolist(),
        rec.wind_m_s[k].tolist(),
        alive.tolist(),
        rec.route_done[k].tolist(),
        strict=True,
    )
    for i, (p, v, c, m, ideal, centre, h, w, a, done) in enumerate(rows):
        state.log(
            _JSON.encode(
                {
                    "agent": i,
                    "frame": k,
                    "t_s": t_s,
                    "pos_m": p,
                    "vel_m_s": v,
                    "command_m_s": c,
                    "mode": m,
                    "ideal_m": ideal,
                    "centre_m": centre,
                    "heading_rad": h,
                    "wind_m_s": w,
                    "alive": a,
                    "route_done": done,
                }
            ),
            log_time=t,
        )
    w_k = rec.wind_m_s[k]
    wind.log(
        {
            "frame": k,
            "t_s": t_s,
            "mean_m_s": np.mean(w_k, axis=0).tolist(),
            "wind_m_s": w_k.tolist(),
        },
        log_time=t,
    )
    poses.log(scene.poses(t_s, pos, vel), log_time=t)

"""`skyflock replay FILE.mcap`: score a recording exactly like a simulated run.

A recording is either a run's `flight.mcap` (deploy.record_mcap: `/agents/state` holds every
agent's row of every frame, so the `world.recording.Recording` comes back exactly) or a bus
recording of `skyflock record` (deploy.record_bus; rebuilt frame by frame by
deploy.replay_bus). Either way the metrics come from the same code as a run's
(`deploy.outputs.scenario_metrics`, i.e. world.metrics) and the plots from deploy.plots, and
`metrics.json` gains a `replay` entry: the file, its source, and `estimates`, the list of what in
it rests on the agents' own estimates rather than the simulated truth.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from mcap.reader import make_reader

from protocol.errors import ConfigError, SkyflockError
from protocol.scenario import Scenario
from protocol.scenario_file import load_scenario, scenario_from_dict
from world.obstacles import ObstacleField
from world.recording import Recording
from world.rules import Outcome
from world.world import RunResult

__all__ = ["Flight", "ReplayError", "iter_json", "read_flight", "replay_metrics", "run_replay"]

ESTIMATED_ALWAYS = (
    "ideal_m, centre_m and heading_rad are each agent's own estimate of its slot and of the "
    "structure (as in a simulated run): formation error, formation and recovery frames use them"
)


class ReplayError(SkyflockError):
    """A file `skyflock replay` cannot score (not MCAP, or no flight in it)."""


@dataclass
class Flight:
    """What a recording says: the frames, the scenario they were flown under, and how it knows."""

    recording: Recording
    scenario: Scenario
    source: str  # "run", "bus: vehicle states" or "bus: broadcasts"
    result: dict[str, Any] | None = None  # the world's verdict (a run's /run/result)
    estimates: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)


def iter_json(path: Path, topics: list[str] | None = None) -> Iterator[tuple[str, int, Any]]:
    """`(topic, log_time_ns, decoded JSON)` of every JSON message of `path`, in log-time order."""
    try:
        with path.open("rb") as f:
            reader = make_reader(f)
            for _, channel, message in reader.iter_messages(topics=topics, log_time_order=True):
                if channel.message_encoding == "json":
                    yield channel.topic, message.log_time, json.loads(message.data)
    except FileNotFoundError as exc:
        raise ConfigError("FILE", "an existing .mcap file", str(path)) from exc
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ReplayError(f"{path}: a JSON message does not decode: {exc}") from exc
    except Exception as exc:  # the mcap reader's own errors: not an MCAP file, truncated
        if isinstance(exc, SkyflockError):
            raise
        raise ReplayError(f"{path}: not a readable MCAP file: {exc}") from exc


def _topics(path: Path) -> set[str]:
    try:
        with path.open("rb") as f:
            summary = make_reader(f).get_summary()
    except FileNotFoundError as exc:
        raise ConfigError("FILE", "an existing .mcap file", str(path)) from exc
    except Exception as exc:
        raise ReplayError(f"{path}: not a readable MCAP file: {exc}") from exc
    if summary is None:
        raise ReplayError(f"{path}: no summary section (a recording that was not finalised)")
    return {c.topic for c in summary.channels.values()}


def read_flight(path: Path, scenario: Scenario | None = None) -> Flight:
    """The flight in `path`; `scenario` overrides the one the file carries (a bus recording
    made without `--scenario` has none)."""
    from deploy.record_mcap import RUN_TOPICS

    topics = _topics(path)
    if RUN_TOPICS["state"] in topics:
        return _read_run(path, scenario)
    from deploy.replay_bus import BUS_TOPICS, read_bus_flight

    if topics & set(BUS_TOPICS.values()):
        return read_bus_flight(path, scenario)
    raise ReplayError(f"{path}: neither a skyflock run's flight.mcap nor a bus recording")


def _read_run(path: Path, override: Scenario | None) -> Flight:
    from deploy.record_mcap import RUN_TOPICS

    meta: dict[str, Any] | None = None
    scenario = override
    result = None
    arrays: dict[str, np.ndarray] = {}
    for topic, _, msg in iter_json(path):
        if topic == RUN_TOPICS["meta"]:
            meta = msg
            F, N = int(msg["frames"]) + 1, int(msg["agents"])
            for key in ("positions_m", "velocities_m_s", "commands_m_s", "ideal_m", "centre_m"):
                arrays[key] = np.zeros((F, N, 3))
            arrays["wind_m_s"] = np.zeros((F, N, 3))
            arrays["heading_rad"] = np.zeros((F, N))
            arrays["modes"] = np.zeros((F, N), dtype=np.int8)
            arrays["alive"] = np.zeros((F, N), dtype=np.bool_)
            arrays["route_done"] = np.zeros((F, N), dtype=np.bool_)
        elif topic == RUN_TOPICS["scenario"] and override is None:
            scenario = scenario_from_dict(msg)
        elif topic == RUN_TOPICS["result"]:
            result = msg
        elif topic == RUN_TOPICS["state"]:
            if meta is None:
                raise ReplayError(f"{path}: {topic} before {RUN_TOPICS['meta']}")
            k, i = int(msg["frame"]), int(msg["agent"])
            for key, name in (
                ("positions_m", "pos_m"),
                ("velocities_m_s", "vel_m_s"),
                ("commands_m_s", "command_m_s"),
                ("ideal_m", "ideal_m"),
                ("centre_m", "centre_m"),
                ("wind_m_s", "wind_m_s"),
                ("heading_rad", "heading_rad"),
                ("modes", "mode"),
                ("alive", "alive"),
                ("route_done", "route_done"),
            ):
                arrays[key][k, i] = msg[name]
    if meta is None or scenario is None:
        raise ReplayError(f"{path}: no {RUN_TOPICS['meta']} or {RUN_TOPICS['scenario']}")
    rec = Recording(dt_s=float(meta["dt_s"]), meta=dict(meta.get("recording_meta", {})), **arrays)
    return Flight(rec, scenario, "run", result, [ESTIMATED_ALWAYS])


def replay_metrics(flight: Flight) -> dict[str, Any]:
    """metrics.json for `flight`: deploy.outputs.scenario_metrics over its recording, with the
    world's verdict when the file has it and else the arrival rule at its last frame."""
    return _replay(flight)[1]


def _replay(flight: Flight) -> tuple[RunResult, dict[str, Any]]:
    """The run `flight` records (its verdict as above) and its metrics.json."""
    from deploy.outputs import scenario_metrics
    from world.metrics import compute_metrics

    s, rec = flight.scenario, flight.recording
    field = ObstacleField.from_configs(s.obstacles)
    if flight.result is not None:
        arrived, outcome = bool(flight.result["arrived"]), Outcome(flight.result["outcome"])
        fit = dict(flight.result.get("fence_fit") or {})
    else:
        arrived = bool(
            compute_metrics(
                rec,
                field,
                formation_tolerance_m=s.algorithm.formation_tolerance_m,
                obstacle_radius_m=s.algorithm.obstacle_radius_m,
                collision_distance_m=s.metrics.collision_distance_m,
                destination_m=np.asarray(s.route.end_m),
                arrive_radius_m=s.route.arrive_radius_m,
            )["arrived"]
        )
        if arrived:
            outcome = Outcome.ARRIVED
        elif rec.frames >= s.frames:
            outcome = Outcome.TIMED_OUT
        else:
            outcome = Outcome.STOPPED
        fit = {}
    run = RunResult(s, rec, field, arrived, outcome, fence_fit=fit)
    metrics = scenario_metrics(run)
    metrics["replay"] = {
        "source": flight.source,
        "verdict": "recorded" if flight.result is not None else "recomputed",
        "estimates": list(flight.estimates),
        "notes": list(flight.notes),
    }
    return run, metrics


def run_replay(
    path: Path, *, out: Path | None, plots: bool, scenario_ref: str | None, mcap: bool = True
) -> int:
    """Score `path` into `out` (default: beside it, `replay/`); print the summary. A bus
    recording also gives `flight.mcap` there (unless not `mcap`): the flight in a run's format,
    with the 3D scene (agents, slots, structure, obstacles) that a bus recording does not carry,
    so a recorded field flight opens in Foxglove or Lichtblick like a simulated one."""
    from deploy.commands import SUMMARY_KEYS, rounded
    from deploy.outputs import outcome_text

    scenario = load_scenario(scenario_ref) if scenario_ref is not None else None
    flight = read_flight(path, scenario)
    run, metrics = _replay(flight)
    out_dir = out if out is not None else path.parent / "replay"
    out_dir.mkdir(parents=True, exist_ok=True)
    metrics["replay"]["file"] = str(path)
    (out_dir / "metrics.json").write_text(json.dumps(metrics, indent=2))
    scene: Path | None = None
    if mcap and flight.source != "run" and (out_dir / "flight.mcap").resolve() != path.resolve():
        from deploy.record_mcap import write_run_mcap

        scene = write_run_mcap(out_dir / "flight.mcap", run, metrics)
    s = flight.scenario
    if plots:
        from deploy.plots import write_run_plots

        write_run_plots(
            flight.recording,
            ObstacleField.from_configs(s.obstacles),
            out_dir,
            title=f"{s.name} (replay): {flight.recording.agents} agents, {s.formation.shape}",
            collision_distance_m=s.metrics.collision_distance_m,
            formation_tolerance_m=s.algorithm.formation_tolerance_m,
        )
    summary = {k: metrics[k] for k in SUMMARY_KEYS}
    summary["collisions"] = metrics["collisions"]["total"]
    print(json.dumps(rounded(summary), indent=2))
    print(f"source: {flight.source}; {outcome_text(metrics)}", file=sys.stderr)
    for line in flight.estimates:
        print(f"estimated: {line}", file=sys.stderr)
    for line in flight.notes:
        print(f"note: {line}", file=sys.stderr)
    wrote = [f"{out_dir}/metrics.json"] + (["plots"] if plots else [])
    if scene is not None:
        wrote.append(f"{scene} (the flight with its 3D scene, for Foxglove or Lichtblick)")
    print("wrote " + ", ".join(wrote), file=sys.stderr)
    return 0

"""Fly a scenario on a backend and write everything a user looks at afterwards.

Writes, in the output folder: `scenario.json` (the resolved scenario, every value used),
`metrics.json` (world.metrics plus run facts, among them the world's `arrived` and `outcome`, and
`stuck`: world.stuck's agents, each {agent, stuck_s, longest_s, at_m}),
`trajectories.npz` (world.recording's format), `flight.mcap` (deploy.record_mcap: the same run
for Foxglove and `skyflock replay`; `mcap=False` skips it) and the PNG plots of deploy.plots.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from agent.fence import fit_mission
from deploy.inproc import run_inproc
from deploy.progress import progress_bar
from protocol.clock import Pacing
from protocol.errors import ConfigError
from protocol.geofence import Geofence
from protocol.scenario import Scenario
from protocol.scenario_file import scenario_to_dict
from world.metrics import compute_metrics
from world.stuck import stuck_agents
from world.world import RunResult

__all__ = [
    "fence_text",
    "fly",
    "fly_and_report",
    "outcome_text",
    "refuse_for_inproc",
    "scenario_metrics",
]


def fly(
    scenario: Scenario,
    *,
    backend: str = "inproc",
    quiet: bool = True,
    out_dir: Path | None = None,
    clock: str = "lockstep",
    vehicles: str = "bus",
    mavlink_key: Path | None = None,
    secure: Path | None = None,
) -> RunResult:
    """Fly `scenario` on `backend` and return the run (recording, obstacles, outcome).

    The mission is first fitted to the fence (`agent.fence.fit_mission`): the run's scenario is
    the fitted one and `RunResult.fence_fit` says how. `processes` needs `out_dir` (logs, the
    resolved scenario, the world's recording); `secure`, a credentials directory
    (`skyflock keys init`), secures its bus (TLS, certificates, access control)."""
    fit = fit_mission(scenario)  # the route and formation every agent and the world use
    scenario = fit.apply(scenario)
    frames = scenario.frames
    label = f"{scenario.name} ({scenario.agents.count} agents, {backend})"
    if backend == "inproc":
        refuse_for_inproc(clock=clock, vehicles=vehicles, secure=secure)
        with progress_bar(frames, label, quiet) as bar:
            run = run_inproc(scenario, progress=bar)
    elif backend != "processes":
        raise ConfigError("--backend", "processes or inproc", backend)
    elif out_dir is None:
        raise ConfigError("--out", "an output folder for the processes backend", None)
    else:
        run = _fly_processes(
            scenario, out_dir, label, frames, quiet, clock, vehicles, mavlink_key, secure
        )
    run.fence_fit = fit.summary()
    return run


def refuse_for_inproc(*, clock: str, vehicles: str, secure: Path | None = None) -> None:
    """Raise a ConfigError for what the in-process runner cannot honour: it steps in lockstep
    (simulated time), flies the world's own vehicles and has no bus to secure."""
    if clock not in set(Pacing):
        raise ConfigError("--clock", " or ".join(Pacing), clock)
    if clock != Pacing.LOCKSTEP:
        raise ConfigError(
            "--clock",
            "lockstep with --backend inproc (it always steps in lockstep; "
            "realtime needs --backend processes)",
            clock,
        )
    if vehicles != "bus":
        raise ConfigError(
            "--vehicles", "bus with --backend inproc (mavlink needs processes)", vehicles
        )
    if secure is not None:
        raise ConfigError(
            "--secure",
            "no credentials with --backend inproc (it has no bus to secure; "
            "--secure needs --backend processes)",
            str(secure),
        )


def _fly_processes(
    scenario: Scenario,
    out_dir: Path,
    label: str,
    frames: int,
    quiet: bool,
    clock: str,
    vehicles: str = "bus",
    mavlink_key: Path | None = None,
    secure: Path | None = None,
) -> RunResult:
    from deploy.launcher import Launcher
    from world.recording import Recording

    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / "scenario.json"
    path.write_text(json.dumps(scenario_to_dict(scenario), indent=2))
    for stale in ("trajectories.npz", "world_result.json", "progress.json"):
        (out_dir / stale).unlink(missing_ok=True)
    timeout = max(300.0, 20.0 * scenario.run.max_duration_s)
    with (
        progress_bar(frames, label, quiet) as bar,
        Launcher(
            path,
            scenario.agents.count,
            out_dir,
            clock=clock,
            vehicles=vehicles,
            mavlink_key=mavlink_key,
            secure=secure,
        ) as launcher,
    ):
        launcher.wait_world(timeout, progress=bar)
    rec = Recording.load(out_dir / "trajectories.npz")
    summary = json.loads((out_dir / "world_result.json").read_text())
    return RunResult.from_summary(scenario, rec, summary)


def scenario_metrics(run: RunResult) -> dict[str, Any]:
    """world.metrics for a finished run, with the scenario's own settings beside them.

    `arrived` and `outcome` are the world's verdict (`RunResult`); world.metrics reads the same
    arrival rule from the recording's last frame, and the tests hold the two equal."""
    s = run.scenario
    end = np.asarray(s.route.end_m)
    m = compute_metrics(
        run.recording,
        run.field,
        formation_tolerance_m=s.algorithm.formation_tolerance_m,
        obstacle_radius_m=s.algorithm.obstacle_radius_m,
        collision_distance_m=s.metrics.collision_distance_m,
        destination_m=end,
        arrive_radius_m=s.route.arrive_radius_m,
        geofence=Geofence.from_config(s.fence, s.ground),
    )
    m["fence"]["fit"] = run.fence_fit or fit_mission(s).summary()
    m["arrived"] = run.arrived
    m["outcome"] = run.outcome.value
    m["stuck"] = [
        a.as_dict() for a in stuck_agents(run.recording, s.algorithm.formation_tolerance_m)
    ]
    m["formation"] = s.formation.shape.value
    m["scenario"] = s.name
    m["seed"] = s.seed
    m["backend"] = run.recording.meta.get("backend", "inproc")
    m["settings"] = {
        "control_rate_hz": s.run.control_rate_hz,
        "spacing_m": s.formation.spacing_m,
        "v_max_m_s": s.algorithm.v_max_m_s,
        "structure_speed_m_s": s.algorithm.structure_speed_m_s,
        "max_accel_m_s2": s.vehicle.max_accel_m_s2,
        "broadcast_radius_m": s.comms.broadcast_radius_m,
    }
    return m


def outcome_text(metrics: dict[str, Any], *, most: int = 5) -> str:
    """One line on how the run ended, from its metrics.json: `arrived` or, for a run that did not
    arrive, its outcome and the agents stuck longest (at most `most`), e.g.
    `did not arrive (timed_out): agent 7 stuck for 200 s at (155, 20, 25)`."""
    if metrics["arrived"]:
        return "arrived"
    head = f"did not arrive ({metrics['outcome']})"
    stuck = sorted(metrics.get("stuck", []), key=lambda a: (-a["longest_s"], a["agent"]))
    if not stuck:
        err = metrics.get("final_formation_error_m")
        tail = "" if err is None else f", final formation error {err:.1f} m"
        return f"{head}: no agent stuck{tail}"
    parts = [
        f"agent {a['agent']} stuck for {a['longest_s']:.0f} s at "
        f"({', '.join(f'{v:.0f}' for v in a['at_m'])})"
        for a in stuck[:most]
    ]
    more = f" and {len(stuck) - most} more" if len(stuck) > most else ""
    return f"{head}: {', '.join(parts)}{more}"


def fence_text(metrics: dict[str, Any]) -> str:
    """One line on the ground and the fence, from a run's metrics.json, e.g.
    `ground: lowest 6.6 m above it, 0 impacts; fence: off` or
    `... fence: 2 breaches (agent 3: 1.2 s); formation reshaped: spacing 6 -> 4.10 m (keep-in)`."""
    h = metrics.get("min_height_above_ground_m")
    f = metrics["fence"]
    low = "no agent" if h is None else f"lowest {h:.1f} m above it"
    text = f"ground: {low}, {metrics['collisions']['ground_impacts']} impacts; fence: "
    if not f["enabled"]:
        text += "off"
    else:
        worst = sorted(f["breach_s"].items(), key=lambda kv: (-kv[1], int(kv[0])))[:3]
        detail = ", ".join(f"agent {a}: {s:.1f} s" for a, s in worst)
        text += f"{f['breaches']} breaches" + (f" ({detail})" if detail else "")
    fit = f.get("fit", {})
    if fit.get("status", "fits") != "fits":
        text += f"; formation {fit['status'].replace('_', ' ')}: {fit['reason']}"
    return text


def fly_and_report(
    scenario: Scenario,
    out_dir: Path,
    *,
    backend: str,
    plots: bool,
    quiet: bool,
    clock: str = "lockstep",
    vehicles: str = "bus",
    mavlink_key: Path | None = None,
    mcap: bool = True,
    secure: Path | None = None,
) -> dict[str, Any]:
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "scenario.json").write_text(json.dumps(scenario_to_dict(scenario), indent=2))
    run = fly(
        scenario,
        backend=backend,
        quiet=quiet,
        out_dir=out_dir,
        clock=clock,
        vehicles=vehicles,
        mavlink_key=mavlink_key,
        secure=secure,
    )
    # The scenario flown: the mission fitted to the fence (the same when it fits).
    (out_dir / "scenario.json").write_text(json.dumps(scenario_to_dict(run.scenario), indent=2))
    metrics = scenario_metrics(run)
    (out_dir / "metrics.json").write_text(json.dumps(metrics, indent=2))
    run.recording.save(out_dir / "trajectories.npz")
    if mcap:
        from deploy.record_mcap import write_run_mcap

        write_run_mcap(out_dir / "flight.mcap", run, metrics)
    else:
        (out_dir / "flight.mcap").unlink(missing_ok=True)  # not a stale file of an earlier run
    if plots:
        from deploy.plots import write_run_plots

        write_run_plots(
            run.recording,
            run.field,
            out_dir,
            title=f"{scenario.name}: {scenario.agents.count} agents, {scenario.formation.shape}",
            collision_distance_m=scenario.metrics.collision_distance_m,
            formation_tolerance_m=scenario.algorithm.formation_tolerance_m,
        )
    return metrics

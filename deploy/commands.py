"""The typed functions behind `skyflock scenarios`, `run`, `paper` and `sweep`.

deploy.cli parses the command line and calls these; they import the runners (and numpy, scipy,
matplotlib with them) only when called, so that parsing stays light for every agent process.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path

from protocol.errors import ConfigError

__all__ = [
    "SUMMARY_KEYS",
    "impairment_flag",
    "rounded",
    "run_paper",
    "run_run",
    "run_sweep_command",
    "run_scenarios",
]


def run_scenarios() -> int:
    from protocol.scenario_file import describe_scenarios

    rows = describe_scenarios()
    width = max(len(name) for name, _ in rows)
    for name, description in rows:
        print(f"{name:<{width}}  {description}")
    return 0


def impairment_flag(field: str) -> str:
    """The `skyflock run` flag that sets `[comms]` field `field`: `latency_ms` -> `--latency-ms`."""
    return "--" + field.replace("_", "-")


def rounded(value: object, digits: int = 3) -> object:
    """`value` with every float rounded to `digits` decimals, for printing (not for files)."""
    if isinstance(value, float):
        return round(value, digits)
    if isinstance(value, dict):
        return {k: rounded(v, digits) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [rounded(v, digits) for v in value]
    return value


SUMMARY_KEYS = (
    "agents",
    "formation",
    "frames",
    "formation_frames",
    "recovery_frames",
    "min_separation_m",
    "min_obstacle_clearance_m",
    "min_height_above_ground_m",
    "outcome",
    "arrived",
    "final_formation_error_m",
)


def run_run(
    scenario_ref: str,
    *,
    backend: str,
    agents: int | None,
    formation: str | None,
    seed: int | None,
    out: Path | None,
    plots: bool,
    quiet: bool,
    clock: str = "lockstep",
    impairment: Mapping[str, float] | None = None,
    vehicles: str = "bus",
    secure: Path | None = None,
    algorithm_preset: str | None = None,
    mavlink_key: Path | None = None,
    mcap: bool = True,
) -> int:
    from dataclasses import replace

    from deploy.outputs import fence_text, fly_and_report, outcome_text, refuse_for_inproc
    from protocol.scenario_file import load_scenario, validate_scenario, with_overrides

    impairment = dict(impairment or {})
    scenario = with_overrides(
        load_scenario(scenario_ref),
        agents=agents,
        shape=formation,
        seed=seed,
        algorithm_preset=algorithm_preset,
    )
    if impairment:
        comms = replace(scenario.comms, **impairment)  # type: ignore[arg-type]
        scenario = validate_scenario(replace(scenario, comms=comms))
    if backend == "inproc":  # fly() refuses these too; here before anything is written
        refuse_for_inproc(clock=clock, vehicles=vehicles, secure=secure)
    if mavlink_key is not None:
        from protocol.mavlink_signing import load_key

        if vehicles != "mavlink":
            raise ConfigError("--mavlink-key", "a key for --vehicles mavlink", vehicles)
        load_key(mavlink_key)  # a bad key file: an error before anything flies
    if secure is not None:
        from protocol.security import Manifest

        # A clear error now rather than a process that does not start.
        missing = sorted(set(range(scenario.agents.count)) - set(Manifest.load(secure).agents))
        if missing:
            raise ConfigError(
                "--secure",
                f"credentials for agents 0..{scenario.agents.count - 1}",
                f"{secure} without agent {missing[0]} (skyflock keys add-agent)",
            )
    out_dir = out if out is not None else Path("out") / scenario.name
    metrics = fly_and_report(
        scenario,
        out_dir,
        backend=backend,
        plots=plots,
        quiet=quiet,
        clock=clock,
        vehicles=vehicles,
        mavlink_key=mavlink_key,
        mcap=mcap,
        secure=secure,
    )
    summary = {k: metrics[k] for k in SUMMARY_KEYS}
    summary["collisions"] = metrics["collisions"]["total"]
    print(json.dumps(rounded(summary), indent=2))
    print(outcome_text(metrics), file=sys.stderr)
    print(fence_text(metrics), file=sys.stderr)
    written = "metrics.json, trajectories.npz" + (", flight.mcap" if mcap else "")
    written += " and plots" if plots else ""
    print(f"wrote {out_dir}/{written}", file=sys.stderr)
    return 0


def run_paper(
    experiment: str,
    *,
    out: Path,
    seeds: int | None,
    quiet: bool,
    algorithm_preset: str | None = None,
    jobs: int | None = None,
    max_duration_s: float | None = None,
    agents: Sequence[int] | None = None,
) -> int:
    from deploy.paper import run_experiments

    if jobs is not None and jobs < 1:
        raise ConfigError("paper.jobs", "a number of worker processes >= 1", jobs)
    run_experiments(
        experiment,
        out,
        seeds=seeds,
        quiet=quiet,
        algorithm_preset=algorithm_preset,
        jobs=jobs,
        max_duration_s=max_duration_s,
        agents=agents,
    )
    return 0


def run_sweep_command(
    scenario_ref: str,
    *,
    axes: Mapping[str, str],
    seeds: int,
    jobs: int | None,
    max_duration_s: float | None,
    out: Path | None,
    plots: bool,
    quiet: bool,
) -> int:
    """`skyflock sweep`: `axes` maps an axis name (deploy.sweep.AXES) to its flag's text."""
    from deploy.sweep import parse_axis, run_sweep

    parsed = {name: parse_axis(name, text) for name, text in axes.items()}
    out_dir = out if out is not None else Path("out") / "sweep" / Path(scenario_ref).stem
    table = run_sweep(
        scenario_ref,
        out_dir,
        axes=parsed or None,
        seeds=seeds,
        jobs=jobs,
        max_duration_s=max_duration_s,
        plots=plots,
        quiet=quiet,
    )
    for row in table:
        print(json.dumps(rounded(row)))
    print(
        f"wrote {out_dir}/sweep.csv, sweep.json" + (" and plots" if plots else ""), file=sys.stderr
    )
    return 0

"""The typed functions behind `skyflock scenarios`, `skyflock run` and `skyflock paper`.

deploy.cli parses the command line and calls these; they import the runners (and numpy, scipy,
matplotlib with them) only when called, so that parsing stays light for every agent process.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Mapping
from pathlib import Path

from protocol.errors import ConfigError
from protocol.scenario import Scenario

__all__ = [
    "SUMMARY_KEYS",
    "check_inproc_options",
    "impairment_flag",
    "rounded",
    "run_paper",
    "run_run",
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


def check_inproc_options(scenario: Scenario, *, flags: Mapping[str, float]) -> None:
    """Refuse an impaired run in-process (it would fly clean), naming the flag that asked for
    it, or the scenario's field. `scenario` has the `flags` applied already."""
    from deploy.inproc import refuse_impairment  # scipy and the algorithm: not at CLI import

    try:
        refuse_impairment(scenario)
    except ConfigError as exc:
        field = exc.path.removeprefix("scenario.comms.")
        if field in flags:
            raise ConfigError(impairment_flag(field), exc.expected, exc.got) from None
        raise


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
    algorithm_preset: str | None = None,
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
        refuse_for_inproc(clock=clock, vehicles=vehicles)
        check_inproc_options(scenario, flags=impairment)  # naming the flag, not the field
    out_dir = out if out is not None else Path("out") / scenario.name
    metrics = fly_and_report(
        scenario, out_dir, backend=backend, plots=plots, quiet=quiet, clock=clock, vehicles=vehicles
    )
    summary = {k: metrics[k] for k in SUMMARY_KEYS}
    summary["collisions"] = metrics["collisions"]["total"]
    print(json.dumps(rounded(summary), indent=2))
    print(outcome_text(metrics), file=sys.stderr)
    print(fence_text(metrics), file=sys.stderr)
    written = "metrics.json, trajectories.npz" + (" and plots" if plots else "")
    print(f"wrote {out_dir}/{written}", file=sys.stderr)
    return 0


def run_paper(
    experiment: str,
    *,
    out: Path,
    seeds: int | None,
    quiet: bool,
    algorithm_preset: str | None = None,
) -> int:
    from deploy.paper import run_experiments

    run_experiments(experiment, out, seeds=seeds, quiet=quiet, algorithm_preset=algorithm_preset)
    return 0

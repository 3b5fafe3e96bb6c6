"""The `skyflock` command: parsing here, typed `run_*` functions do the work.

Exit codes: 0 ok, 2 bad usage or configuration, 1 runtime failure. Only this module configures
logging handlers.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from collections.abc import Sequence
from pathlib import Path

from protocol.errors import ConfigError, SkyflockError
from protocol.scenario import Shape

__all__ = ["main"]

log = logging.getLogger("skyflock")


def _add_run(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "run",
        help="fly a scenario and write metrics, trajectories and plots",
        description="Fly SCENARIO (a shipped name, see `skyflock scenarios`, or a .toml path) "
        "and write DIR/metrics.json, DIR/trajectories.npz, DIR/scenario.json and PNG plots.",
    )
    p.add_argument("scenario", nargs="?", default="demo", help="name or path (default: demo)")
    p.add_argument("--backend", choices=["inproc"], default="inproc", help="where agents run")
    p.add_argument("--agents", type=int, help="number of agents (overrides the scenario)")
    p.add_argument("--formation", choices=[s.value for s in Shape], help="formation shape")
    p.add_argument("--seed", type=int, help="random seed (overrides the scenario)")
    p.add_argument("--out", type=Path, help="output folder (default: out/SCENARIO)")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def _add_paper(sub: argparse._SubParsersAction) -> None:
    from deploy.paper import EXPERIMENTS

    p = sub.add_parser(
        "paper",
        help="reproduce the paper's experiments",
        description="Run one of the paper's experiments (or all) and print the result table "
        "beside the paper's stated results. Writes DIR/EXPERIMENT.json and plots.",
    )
    p.add_argument("experiment", choices=[*EXPERIMENTS, "all"])
    p.add_argument("--out", type=Path, default=Path("out/paper"), help="output folder")
    p.add_argument("--seeds", type=int, help="seeds per configuration (default: the paper's 10)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="skyflock",
        description="Leaderless UAV swarms: formation, obstacle avoidance and recovery.",
    )
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    _add_run(sub)
    sub.add_parser("scenarios", help="list the shipped scenarios")
    _add_paper(sub)
    return parser


def run_scenarios() -> int:
    from protocol.scenario_file import describe_scenarios

    rows = describe_scenarios()
    width = max(len(name) for name, _ in rows)
    for name, description in rows:
        print(f"{name:<{width}}  {description}")
    return 0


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
) -> int:
    from deploy.outputs import fly_and_report
    from protocol.scenario_file import load_scenario, with_overrides

    scenario = with_overrides(
        load_scenario(scenario_ref), agents=agents, shape=formation, seed=seed
    )
    out_dir = out if out is not None else Path("out") / scenario.name
    metrics = fly_and_report(scenario, out_dir, backend=backend, plots=plots, quiet=quiet)
    summary = {
        k: metrics[k]
        for k in (
            "agents",
            "formation",
            "frames",
            "formation_frames",
            "recovery_frames",
            "min_separation_m",
            "min_obstacle_clearance_m",
            "arrived",
            "final_formation_error_m",
        )
    }
    summary["collisions"] = metrics["collisions"]["total"]
    print(json.dumps(summary, indent=2))
    print(f"wrote {out_dir}/metrics.json, trajectories.npz and plots", file=sys.stderr)
    return 0


def run_paper(experiment: str, *, out: Path, seeds: int | None, quiet: bool) -> int:
    from deploy.paper import run_experiments

    run_experiments(experiment, out, seeds=seeds, quiet=quiet)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    level = logging.WARNING - 10 * min(args.verbose, 2)
    logging.basicConfig(level=level, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        if args.command == "scenarios":
            return run_scenarios()
        if args.command == "run":
            return run_run(
                args.scenario,
                backend=args.backend,
                agents=args.agents,
                formation=args.formation,
                seed=args.seed,
                out=args.out,
                plots=not args.no_plots,
                quiet=args.quiet,
            )
        if args.command == "paper":
            return run_paper(args.experiment, out=args.out, seeds=args.seeds, quiet=args.quiet)
    except ConfigError as exc:
        print(f"skyflock: {exc}", file=sys.stderr)
        return 2
    except SkyflockError as exc:
        print(f"skyflock: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("skyflock: interrupted", file=sys.stderr)
        return 130
    parser.error(f"unknown command {args.command!r}")
    return 2


if __name__ == "__main__":
    raise SystemExit(main())

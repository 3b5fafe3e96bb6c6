"""The `skyflock` command: parsing here; typed `run_*` functions do the work (deploy.commands for
`scenarios`, `run` and `paper`; deploy.nodes and deploy.monitor for the swarm's processes).

Exit codes: 0 ok, 2 bad usage or configuration, 1 runtime failure, 128 + N when a run was
stopped by signal N. Only this module configures logging handlers.
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
from collections.abc import Sequence
from pathlib import Path

from deploy.keys_cli import add_keys_parser, run_keys
from protocol.clock import Pacing
from protocol.errors import ConfigError, SkyflockError
from protocol.impairment import IMPAIRMENT_FIELDS
from protocol.scenario import Shape

__all__ = ["main"]

log = logging.getLogger("skyflock")

# The paper's experiments by name, kept here so that parsing the command line never imports
# the experiment code (and scipy with it) into every agent process; a test checks it against
# deploy.paper.EXPERIMENTS.
EXPERIMENT_NAMES = (
    "formation",
    "figure-eight",
    "obstacles",
    "recovery",
    "wind",
    "form-up",
    "recovery-shapes",
    "braking",
)


def _add_run(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "run",
        help="fly a scenario and write metrics, trajectories and plots",
        description="Fly SCENARIO (a shipped name, see `skyflock scenarios`, or a .toml path) "
        "and write DIR/metrics.json, DIR/trajectories.npz, DIR/scenario.json, DIR/flight.mcap "
        "and PNG plots.",
    )
    p.add_argument("scenario", nargs="?", default="demo", help="name or path (default: demo)")
    p.add_argument(
        "--backend",
        choices=["processes", "inproc"],
        default="processes",
        help="processes: a router, the world and one process per agent over Zenoh (default); "
        "inproc: the whole swarm in this process",
    )
    p.add_argument(
        "--clock",
        choices=list(Pacing),
        default="lockstep",
        help="processes backend: lockstep (reproducible, faster than real time) or "
        "realtime (wall clock at the control rate)",
    )
    p.add_argument(
        "--vehicles",
        choices=["bus", "mavlink"],
        default="bus",
        help="processes backend: bus (the world's vehicles over Zenoh, default) or mavlink "
        "(the world poses as ArduPilot/PX4 autopilots on UDP and each agent flies its own "
        "over MAVLink, as on a companion computer)",
    )
    p.add_argument(
        "--mavlink-key",
        type=Path,
        metavar="FILE",
        help="with --vehicles mavlink: the autopilots require MAVLink 2 signing with the key "
        "in FILE and every agent signs with it",
    )
    p.add_argument("--latency-ms", type=float, help="added one-way latency per message")
    p.add_argument("--jitter-ms", type=float, help="uniform extra delay in [0, J] ms")
    p.add_argument("--dropout", type=float, help="long-run message loss fraction in [0, 1)")
    p.add_argument(
        "--burst", type=float, help="mean loss burst length in messages (0: independent)"
    )
    p.add_argument("--agents", type=int, help="number of agents (overrides the scenario)")
    p.add_argument("--formation", choices=[s.value for s in Shape], help="formation shape")
    p.add_argument("--seed", type=int, help="random seed (overrides the scenario)")
    _add_preset(p)
    p.add_argument("--out", type=Path, help="output folder (default: out/SCENARIO)")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    p.add_argument(
        "--no-mcap",
        action="store_true",
        help="skip DIR/flight.mcap (the run for Foxglove/Lichtblick and `skyflock replay`)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument(
        "--secure",
        type=Path,
        metavar="DIR",
        help="processes backend: a credentials directory (skyflock keys init); every process "
        "on TLS with its own certificate, the router with the swarm's access control",
    )


def _add_preset(p: argparse.ArgumentParser) -> None:
    from protocol.scenario import AlgorithmPreset

    p.add_argument(
        "--algorithm-preset",
        choices=[x.value for x in AlgorithmPreset],
        help="set the [algorithm] fields this preset names over the scenario's (printed: the "
        "paper's algorithm as printed, docs/algorithm.md)",
    )


def _add_paper(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "paper",
        help="reproduce the paper's experiments",
        description="Run one of the paper's experiments (or all) and print the result table "
        "beside the paper's stated results. Writes DIR/EXPERIMENT.json and plots.",
    )
    p.add_argument("experiment", choices=[*EXPERIMENT_NAMES, "leader-follower", "all"])
    p.add_argument("--out", type=Path, default=Path("out/paper"), help="output folder")
    p.add_argument("--seeds", type=int, help="seeds per configuration (default: the paper's 10)")
    _add_preset(p)
    p.add_argument("--jobs", type=int, help="worker processes (default: one per core)")
    p.add_argument(
        "--max-duration-s",
        type=float,
        help="cap every run's simulated time (a run not formed or recovered by then counts as not)",
    )
    p.add_argument(
        "--agents", type=int, nargs="+", metavar="N", help="only these N of a sweep over N"
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def _add_sweep(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "sweep",
        help="robustness curves: fly a grid of network and swarm settings in-process",
        description="Fly SCENARIO in-process (the same link impairment as the agent processes) "
        "over the product of the axis values given and seeds 0..K-1, on every core, and write "
        "DIR/sweep.csv, DIR/sweep.json (one row per grid point, over the seeds) and "
        "DIR/sweep-AXIS.png (success rate, collisions, formation and recovery frames and "
        "minimum separation against each axis that varies). Each run is kept in "
        "DIR/runs/*.json as it ends: run the same command again to resume. With no axis "
        "given the default grid is --latency-ms 0,200,1000 --dropout 0,0.3,0.8 --burst 0,5 "
        "over 2 seeds: 36 runs of demo; the same grid over 3 seeds (54 runs) took 721 s on "
        "one worker of a loaded 2-core host (13 s a run), so the default grid takes about 8 "
        "minutes on one worker (under 30). An axis not given keeps the scenario's value.",
    )
    p.add_argument("scenario", nargs="?", default="demo", help="name or path (default: demo)")
    for flag, what in (
        ("--latency-ms", "one-way latencies, ms"),
        ("--jitter-ms", "jitters (uniform extra delay in [0, J] ms)"),
        ("--dropout", "long-run loss fractions in [0, 1)"),
        ("--burst", "mean loss burst lengths, messages (0: independent)"),
        ("--radius-m", "broadcast radii, m"),
        ("--agents", "agent counts"),
    ):
        p.add_argument(flag, metavar="V,V,...", help=f"{what}, comma-separated")
    p.add_argument(
        "--formation", metavar="S,S,...", help="shapes, comma-separated (line, circle, ...)"
    )
    p.add_argument("--seeds", type=int, default=2, help="seeds per grid point (default 2)")
    p.add_argument("--jobs", type=int, help="worker processes (default: one per core)")
    p.add_argument("--max-duration-s", type=float, help="cap every run's simulated time")
    p.add_argument("--out", type=Path, help="output folder (default out/sweep/SCENARIO)")
    p.add_argument("--no-plots", action="store_true", help="only the table")
    p.add_argument("--quiet", action="store_true", help="no progress line")


def _add_drill(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "drill",
        help="a network fault drill: a swarm on a field of network namespaces (root)",
        description="Build a field of Linux network namespaces (a radio bridge, ground stations "
        "and one companion per agent, 10.77.0.0/24 inside them only), fly the agents, the "
        "world and the routers there in real time, cut a link, partition the radio or kill "
        "the primary router 6 s into the flight, then check the expected outcome. Writes "
        "DIR/drill.json and every process's log; deletes every namespace it made. Exit 0 if "
        "the outcome is the expected one, 1 if not, 2 where namespaces are not available.",
    )
    p.add_argument("kind", choices=["netns"], help="netns: network namespaces on this host")
    p.add_argument("--layout", choices=["ground", "mesh"], default="ground")
    p.add_argument("--fault", choices=["link-cut", "partition", "router-kill"], default="link-cut")
    p.add_argument("--agents", type=int, default=4, help="agents, 3..20 (default 4)")
    p.add_argument("--out", type=Path, help="output folder (default out/drill/LAYOUT-FAULT)")


def _add_net(p: argparse.ArgumentParser) -> None:
    from protocol.zenoh_bus import DEFAULT_ENDPOINT

    p.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        help=f"Zenoh router to connect to (default {DEFAULT_ENDPOINT})",
    )
    p.add_argument("--swarm", default="default", help="swarm name (key prefix skyflock/SWARM)")
    p.add_argument(
        "--zenoh-config",
        type=Path,
        metavar="FILE",
        help="a Zenoh JSON5 config (e.g. deploy/companion/zenoh-client.json5); its endpoints "
        "are used unless --connect is given; multicast and gossip scouting stay off",
    )
    p.add_argument(
        "--secure",
        type=Path,
        metavar="DIR",
        help="a credentials directory (skyflock keys init): TLS with this node's certificate, "
        "the router checks it and applies the swarm's access control",
    )


def _add_processes(sub: argparse._SubParsersAction) -> None:
    from deploy.record_cli import add_foxglove_args, add_parsers

    add_parsers(sub, _add_net)
    p = sub.add_parser("router", help="a Zenoh router (Python, router mode, no multicast)")
    p.add_argument(
        "--listen",
        action="append",
        metavar="ENDPOINT",
        help="endpoint to listen on (default tcp/127.0.0.1:7447)",
    )
    p.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        help="another router to join (a router-to-router mesh; retried while it is away); "
        "clients then list several routers with --connect",
    )
    p.add_argument(
        "--zenoh-config",
        type=Path,
        metavar="FILE",
        help="a Zenoh JSON5 config for the rest (e.g. deploy/companion/zenoh-router.json5: "
        "the lease that tells a lost radio link); multicast and gossip scouting stay off",
    )
    p.add_argument(
        "--secure",
        type=Path,
        metavar="DIR",
        help="a credentials directory (skyflock keys init): serve TLS (default "
        "tls/127.0.0.1:7447), require client certificates from the swarm's authority and "
        "apply its access control",
    )
    p.add_argument(
        "--name",
        default="router-0",
        help="with --secure: this router's certificate (router-0 default; router-K from "
        "skyflock keys add-router)",
    )
    p = sub.add_parser("world", help="the simulated vehicles, obstacles and wind, on the bus")
    p.add_argument("scenario", help="name or path")
    _add_net(p)
    p.add_argument("--clock", choices=list(Pacing), default="lockstep")
    p.add_argument("--out", type=Path, default=Path("out/world"), help="where to write")
    p.add_argument("--quiet", action="store_true")
    p.add_argument(
        "--mavlink",
        type=int,
        metavar="BASE_PORT",
        help="also answer as MAVLink autopilots: vehicle i (system id i + 1) sends to a "
        "companion listening on 127.0.0.1:BASE_PORT+i (PX4 SITL's convention)",
    )
    _add_mavlink_key(
        p,
        "the autopilots require signing: unsigned or wrongly signed frames are refused and counted",
    )
    p = sub.add_parser(
        "autopilots",
        help="the scenario's vehicles as MAVLink autopilots only, for any MAVLink client",
        description="Pose as ArduPilot/PX4 autopilots (the scenario's flavours) in real time, "
        "with no bus and no agents: vehicle i (system id i + 1) sends to 127.0.0.1:BASE_PORT+i, "
        "where a client (MAVSDK, QGroundControl, pymavlink) listens. Ctrl-C stops.",
    )
    p.add_argument("scenario", nargs="?", default="demo", help="name or path (default: demo)")
    p.add_argument("--mavlink", type=int, default=14540, metavar="BASE_PORT", help="default 14540")
    p.add_argument(
        "--host", default="127.0.0.1", help="where the clients listen (default loopback)"
    )
    p.add_argument("--duration", type=float, help="stop after this many seconds")
    _add_mavlink_key(p, "the autopilots require signing")
    p = sub.add_parser("agent", help="one UAV: its own tables, kernel and vehicle")
    p.add_argument("--id", type=int, required=True, help="agent id (0-based, unique)")
    p.add_argument("scenario", help="name or path")
    _add_net(p)
    p.add_argument("--clock", choices=list(Pacing), default="lockstep")
    p.add_argument(
        "--vehicle",
        default="bus",
        metavar="bus|mavlink:URL",
        help="bus: the world's simulated vehicle (default); mavlink:URL: an autopilot over "
        "MAVLink, URL as pymavlink takes it (udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT, "
        "/dev/ttyACM0,57600)",
    )
    p.add_argument("--system", type=int, help="the autopilot's MAVLink system id (default: id + 1)")
    p.add_argument(
        "--takeoff-alt",
        type=float,
        metavar="METRES",
        help="MAVLink: world altitude (z, m) to climb to before the flight (default: the "
        "scenario's start centre; stagger it across a swarm)",
    )
    _add_mavlink_key(p, "sign every frame to the autopilot, take only signed frames from it")
    p = sub.add_parser(
        "mavlink-key",
        help="write a new MAVLink 2 signing key file (mode 0600)",
        description="Write a MAVLink 2 signing key to FILE: 32 random bytes as 64 hex "
        "characters, readable by its owner only. With --passphrase, the key Mission Planner "
        "and MAVProxy derive from a passphrase (SHA-256), read from standard input.",
    )
    p.add_argument("file", type=Path, help="the key file to write (not overwritten)")
    p.add_argument(
        "--passphrase", action="store_true", help="derive the key from a passphrase on stdin"
    )
    p.add_argument("--force", action="store_true", help="overwrite FILE if it exists")
    p = sub.add_parser("monitor", help="a live table of every agent of a flying swarm")
    _add_net(p)
    p.add_argument("--interval", type=float, default=1.0, help="seconds between redraws")
    p.add_argument("--duration", type=float, help="stop after this many seconds")
    add_foxglove_args(p)
    p = sub.add_parser("mission", help="change shape, spacing or destination of a flying swarm")
    _add_net(p)
    p.add_argument("--formation", choices=[x.value for x in Shape])
    p.add_argument("--spacing", type=float, metavar="D", help="spacing in metres")
    p.add_argument("--destination", metavar="X,Y,Z", help="new destination in metres, ENU")
    state = p.add_mutually_exclusive_group()
    state.add_argument(
        "--start", action="store_true", help="start the flight (MAVLink agents wait airborne)"
    )
    state.add_argument("--hold", action="store_true", help="stop; the autopilots hold position")
    state.add_argument("--resume", action="store_true", help="fly on after --hold")
    state.add_argument("--land", action="store_true", help="land every vehicle and end")


def _add_mavlink_key(p: argparse.ArgumentParser, what: str) -> None:
    p.add_argument(
        "--mavlink-key",
        type=Path,
        metavar="FILE",
        help=f"MAVLink 2 signing with the key in FILE (64 hex characters, mode 0600): {what}",
    )


def _run_mavlink_key(args: argparse.Namespace) -> int:
    from protocol.mavlink_signing import key_from_passphrase, write_key

    key = None
    if args.passphrase:
        if sys.stdin.isatty():
            import getpass

            key = key_from_passphrase(getpass.getpass("passphrase: "))
        else:
            key = key_from_passphrase(sys.stdin.readline().rstrip("\r\n"))
    written = write_key(args.file, key, force=args.force)
    print(f"wrote MAVLink signing key {written.fingerprint()} to {args.file} (mode 0600)")
    return 0


def _destination(text: str | None) -> tuple[float, float, float] | None:
    if text is None:
        return None
    try:
        x, y, z = (float(v) for v in text.split(","))
    except ValueError as exc:
        raise ConfigError("--destination", "three numbers X,Y,Z", text) from exc
    if not all(math.isfinite(v) for v in (x, y, z)):
        raise ConfigError("--destination", "three finite numbers X,Y,Z", text)
    return (x, y, z)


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
    _add_sweep(sub)
    _add_drill(sub)
    _add_processes(sub)
    add_keys_parser(sub)
    return parser


def _client_endpoints(args: argparse.Namespace) -> list[str]:
    """A client's routers: --connect, else none when --zenoh-config names them, else the local
    router (its TLS endpoint with --secure); a missing config file is a ConfigError."""
    from protocol.security import DEFAULT_SECURE_ENDPOINT
    from protocol.zenoh_bus import DEFAULT_ENDPOINT

    if args.zenoh_config is not None and not args.zenoh_config.is_file():
        raise ConfigError("--zenoh-config", "a Zenoh JSON5 config file", str(args.zenoh_config))
    default = DEFAULT_SECURE_ENDPOINT if args.secure is not None else DEFAULT_ENDPOINT
    return list(args.connect or ([] if args.zenoh_config else [default]))


def _run_process(args: argparse.Namespace) -> int:
    from deploy import nodes
    from protocol.security import (
        DEFAULT_SECURE_ENDPOINT,
        agent_name,
        client_profile,
        router_profile,
    )
    from protocol.zenoh_bus import DEFAULT_ENDPOINT

    if args.command == "router":
        if args.zenoh_config is not None and not args.zenoh_config.is_file():
            raise ConfigError("--zenoh-config", "a Zenoh JSON5 config file", str(args.zenoh_config))
        profile = None if args.secure is None else router_profile(args.secure, args.name)
        # A config file names its own endpoints unless --listen is given.
        default = DEFAULT_ENDPOINT if profile is None else DEFAULT_SECURE_ENDPOINT
        listen = args.listen or ([] if args.zenoh_config else [default])
        return nodes.run_router(
            listen, args.connect or [], zenoh_config=args.zenoh_config, secure=profile
        )
    if args.command == "autopilots":
        return nodes.run_autopilots(
            args.scenario,
            base_port=args.mavlink,
            host=args.host,
            duration_s=args.duration,
            mavlink_key=args.mavlink_key,
        )
    connect = _client_endpoints(args)
    identity = {"world": "world", "monitor": "monitor", "mission": "operator"}
    name = agent_name(args.id) if args.command == "agent" else identity[args.command]
    secure = client_profile(args.secure, name) if args.secure is not None else None
    if args.command == "world":
        return nodes.run_world(
            args.scenario,
            connect=connect,
            swarm=args.swarm,
            clock=args.clock,
            out=args.out,
            quiet=args.quiet,
            mavlink_base_port=args.mavlink,
            zenoh_config=args.zenoh_config,
            mavlink_key=args.mavlink_key,
            secure=secure,
        )
    if args.command == "agent":
        return nodes.run_agent(
            args.id,
            args.scenario,
            connect=connect,
            swarm=args.swarm,
            clock=args.clock,
            vehicle=args.vehicle,
            system=args.system,
            zenoh_config=args.zenoh_config,
            secure=secure,
            takeoff_alt_m=args.takeoff_alt,
            mavlink_key=args.mavlink_key,
        )
    if args.command == "monitor" and args.foxglove:
        from deploy.record_cli import run_live

        return run_live(args, connect)
    if args.command == "monitor":
        from deploy.monitor import run_monitor

        if not (math.isfinite(args.interval) and args.interval > 0):
            raise ConfigError("--interval", "a number of seconds > 0", args.interval)
        return run_monitor(
            connect=connect,
            swarm=args.swarm,
            interval_s=args.interval,
            duration_s=args.duration,
            zenoh_config=args.zenoh_config,
            secure=secure,
        )
    if args.spacing is not None and not (math.isfinite(args.spacing) and args.spacing > 0):
        raise ConfigError("--spacing", "a number > 0", args.spacing)
    run_state = next((s for s in ("start", "hold", "resume", "land") if getattr(args, s)), None)
    return nodes.run_mission(
        connect=connect,
        swarm=args.swarm,
        formation=args.formation,
        spacing_m=args.spacing,
        destination_m=_destination(args.destination),
        run_state={"start": "running", "resume": "running"}.get(run_state or "", run_state),
        zenoh_config=args.zenoh_config,
        secure=secure,
    )


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    level = logging.WARNING - 10 * min(args.verbose, 2)
    logging.basicConfig(level=level, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        from deploy import commands

        if args.command == "scenarios":
            return commands.run_scenarios()
        if args.command == "mavlink-key":
            return _run_mavlink_key(args)
        if args.command == "run":
            imp = {k: getattr(args, k) for k in IMPAIRMENT_FIELDS if getattr(args, k) is not None}
            return commands.run_run(
                args.scenario,
                backend=args.backend,
                agents=args.agents,
                formation=args.formation,
                seed=args.seed,
                algorithm_preset=args.algorithm_preset,
                out=args.out,
                plots=not args.no_plots,
                quiet=args.quiet,
                clock=args.clock,
                impairment=imp,
                vehicles=args.vehicles,
                mavlink_key=args.mavlink_key,
                mcap=not args.no_mcap,
                secure=args.secure,
            )
        if args.command == "keys":
            return run_keys(args)
        if args.command in ("router", "world", "agent", "mission", "monitor", "autopilots"):
            return _run_process(args)
        if args.command in ("record", "replay"):
            from deploy.record_cli import dispatch

            return dispatch(args, None if args.command == "replay" else _client_endpoints(args))
        if args.command == "paper":
            return commands.run_paper(
                args.experiment,
                out=args.out,
                seeds=args.seeds,
                quiet=args.quiet,
                algorithm_preset=args.algorithm_preset,
                jobs=args.jobs,
                max_duration_s=args.max_duration_s,
                agents=args.agents,
            )
        if args.command == "drill":
            from deploy.drill import drill_command

            out = args.out or Path("out/drill") / f"{args.layout}-{args.fault}"
            return drill_command(args.layout, args.fault, out, args.agents)
        if args.command == "sweep":
            axes = {
                name: getattr(args, name)
                for name in ("latency_ms", "jitter_ms", "dropout", "burst", "radius_m", "agents")
            }
            axes["shape"] = args.formation
            return commands.run_sweep_command(
                args.scenario,
                axes={k: v for k, v in axes.items() if v is not None},
                seeds=args.seeds,
                jobs=args.jobs,
                max_duration_s=args.max_duration_s,
                out=args.out,
                plots=not args.no_plots,
                quiet=args.quiet,
            )
    except ConfigError as exc:
        print(f"skyflock: {exc}", file=sys.stderr)
        return 2
    except SkyflockError as exc:
        signum = getattr(exc, "signum", None)  # deploy.launcher.StopSignalError
        print(f"skyflock: {exc}", file=sys.stderr)
        return 128 + signum if isinstance(signum, int) else 1
    except KeyboardInterrupt:
        print("skyflock: interrupted", file=sys.stderr)
        return 130
    parser.error(f"unknown command {args.command!r}")
    return 2


if __name__ == "__main__":
    raise SystemExit(main())

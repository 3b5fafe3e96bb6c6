"""The command line of `skyflock record`, `skyflock replay` and `skyflock monitor --foxglove`.

deploy.cli builds its parser with `add_parsers` and `add_foxglove_args` and hands these commands
to `dispatch`; the work is in deploy.record_bus, deploy.replay and deploy.foxglove_live.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

from protocol.errors import ConfigError

if TYPE_CHECKING:
    from protocol.security import SecureProfile

__all__ = ["COMMANDS", "add_foxglove_args", "add_parsers", "dispatch", "run_live"]

COMMANDS = ("record", "replay")


def add_parsers(
    sub: argparse._SubParsersAction, add_net: Callable[[argparse.ArgumentParser], None]
) -> None:
    """Add `record` and `replay` to `sub`; `add_net(p)` adds --connect, --swarm, --zenoh-config."""
    p = sub.add_parser(
        "record",
        help="record a flying swarm from the bus into an MCAP file",
        description="Tap swarm SWARM over Zenoh (a client of ENDPOINT) and write every "
        "broadcast, vehicle state, command, status, mission, run control and membership change "
        "to FILE.mcap with its receive time and the sender's stamp, until Ctrl-C, SIGTERM, "
        "--duration or (--until-done) the world's end of run. Open it in Foxglove or "
        "Lichtblick, or score it with `skyflock replay`.",
    )
    add_net(p)
    p.add_argument("--out", type=Path, required=True, metavar="FILE.mcap", help="where to write")
    p.add_argument("--duration", type=float, help="stop after this many seconds")
    p.add_argument(
        "--until-done", action="store_true", help="stop one second after the world's run ends"
    )
    p.add_argument(
        "--scenario",
        help="the scenario the swarm flies (name or .toml), kept in the file for replay",
    )
    p = sub.add_parser(
        "replay",
        help="score a recording (flight.mcap or skyflock record's) like a run",
        description="Recompute metrics.json and the plots from FILE.mcap (a run's flight.mcap "
        "or a `skyflock record` file) with the same metrics as `skyflock run`, and say which "
        "of them rest on the agents' own estimates.",
    )
    p.add_argument("file", type=Path, metavar="FILE.mcap")
    p.add_argument("--out", type=Path, help="output folder (default: FILE's folder/replay)")
    p.add_argument("--scenario", help="the scenario flown (overrides the file's)")
    p.add_argument("--no-plots", action="store_true", help="no plots")
    p.add_argument(
        "--no-mcap",
        action="store_true",
        help="a bus recording: skip OUT/flight.mcap (the flight in a run's format, with its 3D "
        "scene for Foxglove or Lichtblick)",
    )


def add_foxglove_args(p: argparse.ArgumentParser) -> None:
    """`monitor --foxglove` and its options."""
    p.add_argument(
        "--foxglove",
        action="store_true",
        help="serve the swarm live over the Foxglove WebSocket protocol (open "
        "ws://HOST:PORT in Foxglove or Lichtblick) instead of printing the table",
    )
    p.add_argument("--port", type=int, default=8765, help="--foxglove: port (default 8765)")
    p.add_argument("--host", default="127.0.0.1", help="--foxglove: address (default 127.0.0.1)")
    p.add_argument("--rate", type=float, default=10.0, help="--foxglove: scene updates per second")
    p.add_argument("--scenario", help="--foxglove: the scenario flown (its obstacles and radius R)")


def _positive(flag: str, value: float | None) -> None:
    if value is not None and not (math.isfinite(value) and value > 0):
        raise ConfigError(flag, "a number > 0", value)


def run_live(args: argparse.Namespace, connect: list[str]) -> int:
    """`monitor --foxglove`."""
    from deploy.foxglove_live import run_foxglove_monitor

    _positive("--rate", args.rate)
    _positive("--duration", args.duration)
    if not 0 <= args.port <= 65535:
        raise ConfigError("--port", "a TCP port 0..65535", args.port)
    return run_foxglove_monitor(
        connect=connect,
        swarm=args.swarm,
        host=args.host,
        port=args.port,
        rate_hz=args.rate,
        duration_s=args.duration,
        scenario_ref=args.scenario,
        zenoh_config=args.zenoh_config,
        secure=_monitor_profile(args),
    )


def _monitor_profile(args: argparse.Namespace) -> SecureProfile | None:
    """With --secure DIR, the swarm's read-only `monitor` identity: it receives, never sends."""
    if args.secure is None:
        return None
    from protocol.security import client_profile

    return client_profile(args.secure, "monitor")


def dispatch(args: argparse.Namespace, connect: list[str] | None) -> int:
    """`replay`, or `record` from the routers at `connect` (deploy.cli resolves them)."""
    if args.command == "replay":
        from deploy.replay import run_replay

        return run_replay(
            args.file,
            out=args.out,
            plots=not args.no_plots,
            scenario_ref=args.scenario,
            mcap=not args.no_mcap,
        )
    from deploy.record_bus import run_record

    assert connect is not None
    _positive("--duration", args.duration)
    return run_record(
        connect=connect,
        swarm=args.swarm,
        out=args.out,
        duration_s=args.duration,
        until_done=args.until_done,
        scenario_ref=args.scenario,
        zenoh_config=args.zenoh_config,
        secure=_monitor_profile(args),
    )

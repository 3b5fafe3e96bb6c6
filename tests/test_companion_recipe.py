"""The companion-computer recipe in deploy/companion stays in step with the code."""

from __future__ import annotations

import json
import re
import shlex
from pathlib import Path

from deploy.cli import build_parser
from protocol.zenoh_bus import zenoh_config

HERE = Path(__file__).resolve().parent.parent / "deploy" / "companion"


def test_client_config_connects_to_a_router_with_scouting_off() -> None:
    conf = zenoh_config("client", config_file=HERE / "zenoh-client.json5")
    assert conf.get_json("mode") == '"client"'
    assert conf.get_json("scouting/multicast/enabled") == "false"
    assert conf.get_json("scouting/gossip/enabled") == "false"
    assert conf.get_json("connect/endpoints").startswith('["tcp/')


def test_client_config_lists_two_routers_and_retries_a_lost_one_soon() -> None:
    conf = zenoh_config("client", config_file=HERE / "zenoh-client.json5")
    assert len(json.loads(conf.get_json("connect/endpoints"))) == 2
    assert conf.get_json("connect/exit_on_failure") == "false"
    assert json.loads(conf.get_json("connect/retry"))["period_max_ms"] <= 1000


def test_systemd_unit_runs_an_agent_command_the_cli_accepts() -> None:
    unit = (HERE / "skyflock-agent@.service").read_text()
    env = dict(
        line.split("=", 1)
        for line in (HERE / "agent.env").read_text().splitlines()
        if line and not line.startswith("#")
    )
    start = re.search(r"^ExecStart=(.*?)(?<!\\)$", unit, re.M | re.S)
    assert start is not None
    command = start.group(1).replace("\\\n", " ").replace("%i", "3")
    command = re.sub(r"\$\{(\w+)\}", lambda m: env[m.group(1)], command)
    argv = shlex.split(command)
    assert argv[0].endswith("/skyflock")
    args = build_parser().parse_args(argv[1:])
    assert args.command == "agent" and args.id == 3
    assert args.vehicle.startswith("mavlink:/dev/") and args.clock == "realtime"
    assert args.zenoh_config == Path("/etc/skyflock/zenoh-client.json5")
    assert args.mavlink_key == Path("/etc/skyflock/mavlink.key")  # the autopilot link signed

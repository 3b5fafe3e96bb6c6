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


def test_mesh_router_config_listens_on_loopback_and_the_radio_and_joins_the_others() -> None:
    conf = zenoh_config("router", config_file=HERE / "zenoh-router.json5")
    assert conf.get_json("mode") == '"router"'
    assert conf.get_json("scouting/multicast/enabled") == "false"
    assert conf.get_json("scouting/gossip/enabled") == "false"
    listen = json.loads(conf.get_json("listen/endpoints"))
    assert listen[0] == "tcp/127.0.0.1:7447" and len(listen) == 2  # the file's, not loopback:0
    connect = json.loads(conf.get_json("connect/endpoints"))
    assert len(connect) >= 1 and not set(connect) & set(listen)
    assert conf.get_json("connect/exit_on_failure") == "false"
    assert int(conf.get_json("transport/link/tx/lease")) <= 2000


def test_mesh_client_config_tries_its_own_router_first() -> None:
    conf = zenoh_config("client", config_file=HERE / "zenoh-client-mesh.json5")
    endpoints = json.loads(conf.get_json("connect/endpoints"))
    assert endpoints[0] == "tcp/127.0.0.1:7447" and len(endpoints) >= 2
    assert conf.get_json("scouting/multicast/enabled") == "false"
    assert int(conf.get_json("transport/link/tx/lease")) <= 2000


def test_router_unit_runs_a_router_command_the_cli_accepts() -> None:
    unit = (HERE / "skyflock-router.service").read_text()
    start = re.search(r"^ExecStart=(.*?)(?<!\\)$", unit, re.M | re.S)
    assert start is not None
    argv = shlex.split(start.group(1).replace("\\\n", " "))
    args = build_parser().parse_args(argv[1:])
    assert args.command == "router" and args.listen is None  # the file says where
    assert args.zenoh_config == Path("/etc/skyflock/zenoh-router.json5")

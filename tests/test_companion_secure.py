"""The secured companion-computer recipe (deploy/companion/*secure*) stays in step with the code:
its unit runs an agent command the CLI accepts, and its config with a credentials directory
gives TLS endpoints, this aircraft's certificate and client certificates on."""

from __future__ import annotations

import json
import re
import shlex
from pathlib import Path

import pytest

from deploy.cli import build_parser
from deploy.keys import init_keys
from protocol.errors import ConfigError
from protocol.security import client_profile
from protocol.zenoh_bus import zenoh_config

HERE = Path(__file__).resolve().parent.parent / "deploy" / "companion"


def test_secure_unit_runs_an_agent_with_its_credentials() -> None:
    unit = (HERE / "skyflock-agent-secure@.service").read_text()
    env = dict(
        line.split("=", 1)
        for line in (HERE / "agent.env").read_text().splitlines()
        if line and not line.startswith("#")
    )
    start = re.search(r"^ExecStart=(.*?)(?<!\\)$", unit, re.M | re.S)
    assert start is not None
    command = start.group(1).replace("\\\n", " ").replace("%i", "3")
    command = re.sub(r"\$\{(\w+)\}", lambda m: env[m.group(1)], command)
    args = build_parser().parse_args(shlex.split(command)[1:])
    assert args.command == "agent" and args.id == 3 and args.clock == "realtime"
    assert args.secure == Path("/etc/skyflock/credentials")
    assert args.zenoh_config == Path("/etc/skyflock/zenoh-client-secure.json5")
    assert "ca-key.pem" in unit and "agent-i/cert.pem" in unit  # the layout it documents


def test_secure_client_config_has_tls_endpoints_and_the_aircraft_certificate(
    tmp_path: Path,
) -> None:
    init_keys(tmp_path / "c", 4)
    profile = client_profile(tmp_path / "c", "agent-3")
    conf = zenoh_config("client", config_file=HERE / "zenoh-client-secure.json5", secure=profile)
    endpoints = json.loads(conf.get_json("connect/endpoints"))
    assert len(endpoints) == 2 and all(e.startswith("tls/") for e in endpoints)
    tls = json.loads(conf.get_json("transport/link/tls"))
    assert tls["enable_mtls"] is True
    assert tls["connect_certificate"].endswith("agent-3/cert.pem")
    assert conf.get_json("scouting/multicast/enabled") == "false"


def test_a_plain_config_file_is_refused_with_secure(tmp_path: Path) -> None:
    init_keys(tmp_path / "c", 1)
    profile = client_profile(tmp_path / "c", "agent-0")
    with pytest.raises(ConfigError, match="zenoh-client.json5"):
        zenoh_config("client", config_file=HERE / "zenoh-client.json5", secure=profile)

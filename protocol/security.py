"""A swarm's credentials directory read as Zenoh TLS settings and access-control rules.

Plain data and file checks only: this module does not import zenoh (`protocol.zenoh_bus` puts
what it returns into a Zenoh config) nor any cryptography (`deploy.keys` writes the directory).
Layout of a credentials directory DIR (`skyflock keys init`):

    ca.pem                  the swarm's certificate authority (every node trusts it, and only it)
    ca-key.pem              the authority's private key: stays on the ground, never on an aircraft
    swarm.json              the manifest: agent ids, revoked ids, routers and their addresses
    NAME/cert.pem           one identity's certificate, common name NAME:
    NAME/key.pem              agent-ID, world, operator, monitor, router-K (mode 0600)

A node needs `ca.pem` and its own NAME/ only; a router needs `swarm.json` too, from which it
builds its access control. The rules (one subject per identity, matched on the certificate's
common name; Zenoh's default is deny):

- every swarm member may subscribe to the swarm's keys and have them delivered (egress `put`,
  egress `declare_subscriber` so that a publisher hears of its subscribers, liveliness);
- agent ID may publish, ingress only, its own keys: `peer/*/*/*/ID` (its broadcast in any
  cell), `vehicle/ID/cmd`, `monitor/ID` and its liveliness token `alive/ID`;
- the world publishes `vehicle/*/state` and `control/world`;
- the operator publishes `mission` and `control/operator`;
- a monitor publishes nothing;
- routers (`router-K`) forward everything between each other.

Rules are split by direction: a rule allowing `put` both ways on an agent's keys would also let
it forge them from another connection's side, so publishing rules are ingress only. Every key
rule is written for any swarm name (`skyflock/*/...`): the authority, not the name, makes a swarm.
"""

from __future__ import annotations

import json
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

from protocol.errors import ConfigError

__all__ = [
    "CA_CERT",
    "CA_KEY",
    "CERT",
    "DEFAULT_SECURE_ENDPOINT",
    "KEY",
    "MANIFEST",
    "ROLES",
    "Manifest",
    "SecureProfile",
    "access_control",
    "agent_name",
    "client_profile",
    "router_profile",
]

CA_CERT: Final = "ca.pem"
CA_KEY: Final = "ca-key.pem"
MANIFEST: Final = "swarm.json"
CERT: Final = "cert.pem"
KEY: Final = "key.pem"
DEFAULT_SECURE_ENDPOINT: Final = "tls/127.0.0.1:7447"
ROLES: Final = ("world", "operator", "monitor")
_ROUTER = re.compile(r"router-[0-9]{1,6}")

# What a swarm member may receive and subscribe to (egress: from the router to the member).
_DELIVERY = ["put", "delete", "declare_subscriber", "liveliness_token", "reply"]
# What a swarm member may ask for (ingress): subscriptions and liveliness watches.
_SUBSCRIBING = ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"]
_ALL = [
    "put",
    "delete",
    "declare_subscriber",
    "query",
    "reply",
    "declare_queryable",
    "liveliness_token",
    "liveliness_query",
    "declare_liveliness_subscriber",
]


def agent_name(agent_id: int) -> str:
    """The common name of agent `agent_id`'s certificate and the name of its folder."""
    return f"agent-{agent_id}"


@dataclass(frozen=True)
class Manifest:
    """`swarm.json`: who belongs to the swarm. Revoked ids stay revoked (their old certificates
    carry the same common name), so an id is never issued twice."""

    agents: tuple[int, ...]
    revoked: tuple[int, ...] = ()
    routers: dict[str, list[str]] = field(default_factory=dict)

    def to_json(self) -> str:
        body = {
            "version": 1,
            "agents": list(self.agents),
            "revoked": list(self.revoked),
            "routers": self.routers,
        }
        return json.dumps(body, indent=2) + "\n"

    @classmethod
    def load(cls, directory: Path) -> Manifest:
        path = directory / MANIFEST
        try:
            raw = json.loads(path.read_text(encoding="utf-8"))
            agents = tuple(int(i) for i in raw["agents"])
            revoked = tuple(int(i) for i in raw.get("revoked", []))
            routers = {str(k): [str(a) for a in v] for k, v in raw.get("routers", {}).items()}
        except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
            raise ConfigError(
                "--secure", f"a credentials directory with {MANIFEST}", f"{path} ({exc})"
            ) from None
        return cls(agents, revoked, routers)


@dataclass(frozen=True)
class SecureProfile:
    """What one node puts in its Zenoh config: `transport/link/tls` and, on a router,
    `access_control` (None on a client)."""

    name: str
    tls: dict[str, Any]
    acl: dict[str, Any] | None = None


def _need(path: Path, what: str) -> str:
    if not path.is_file():
        raise ConfigError("--secure", what, str(path))
    return str(path.resolve())


def _identity(directory: Path, name: str) -> tuple[str, str, str]:
    ca = _need(directory / CA_CERT, f"the swarm's authority certificate {CA_CERT}")
    cert = _need(directory / name / CERT, f"the certificate of {name} ({name}/{CERT})")
    key = _need(directory / name / KEY, f"the private key of {name} ({name}/{KEY})")
    return ca, cert, key


def client_profile(directory: Path, name: str) -> SecureProfile:
    """TLS with a client certificate (mTLS) for identity `name` (agent-ID, world, operator,
    monitor), trusting the router only if the swarm's authority signed it for its address."""
    ca, cert, key = _identity(directory, name)
    tls = {
        "root_ca_certificate": ca,
        "enable_mtls": True,
        "connect_certificate": cert,
        "connect_private_key": key,
        "verify_name_on_connect": True,
    }
    return SecureProfile(name, tls)


def router_profile(directory: Path, name: str = "router-0") -> SecureProfile:
    """A router's TLS (its certificate both to serve and to join other routers, clients'
    certificates required and checked against the swarm's authority) and its access control."""
    if not _ROUTER.fullmatch(name):
        raise ConfigError("--name", "router-K (K a number)", name)
    ca, cert, key = _identity(directory, name)
    tls = {
        "root_ca_certificate": ca,
        "enable_mtls": True,
        "listen_certificate": cert,
        "listen_private_key": key,
        "connect_certificate": cert,
        "connect_private_key": key,
        "verify_name_on_connect": True,
    }
    return SecureProfile(name, tls, access_control(Manifest.load(directory)))


def _rule(rid: str, messages: Sequence[str], flows: Sequence[str], keys: Sequence[str]) -> dict:
    return {
        "id": rid,
        "permission": "allow",
        "flows": list(flows),
        "messages": list(messages),
        "key_exprs": list(keys),
    }


def access_control(manifest: Manifest) -> dict[str, Any]:
    """Zenoh's `access_control` section for this swarm (see the module docstring)."""
    swarm = "skyflock/*"
    rules = [
        _rule("deliver", _DELIVERY, ["egress"], [f"{swarm}/**"]),
        _rule("subscribe", _SUBSCRIBING, ["ingress"], [f"{swarm}/**"]),
        _rule("world-publish", ["put"], ["ingress"], [f"{swarm}/vehicle/*/state"]),
        _rule("world-publish-control", ["put"], ["ingress"], [f"{swarm}/control/world"]),
        _rule("operator-publish", ["put"], ["ingress"], [f"{swarm}/mission"]),
        _rule("operator-publish-control", ["put"], ["ingress"], [f"{swarm}/control/operator"]),
        _rule("router-forward", _ALL, ["ingress", "egress"], ["**"]),
    ]
    subjects: list[dict[str, Any]] = [{"id": r, "cert_common_names": [r]} for r in ROLES]
    members = list(ROLES)
    policies: list[dict[str, Any]] = [
        {"rules": ["world-publish", "world-publish-control"], "subjects": ["world"]},
        {"rules": ["operator-publish", "operator-publish-control"], "subjects": ["operator"]},
    ]
    revoked = set(manifest.revoked)
    for i in sorted(set(manifest.agents) - revoked):
        name = agent_name(i)
        subjects.append({"id": name, "cert_common_names": [name]})
        members.append(name)
        own = [f"{swarm}/peer/*/*/*/{i}", f"{swarm}/vehicle/{i}/cmd", f"{swarm}/monitor/{i}"]
        rules.append(_rule(f"{name}-publish", ["put"], ["ingress"], own))
        rules.append(
            _rule(f"{name}-alive", ["liveliness_token"], ["ingress"], [f"{swarm}/alive/{i}"])
        )
        policies.append({"rules": [f"{name}-publish", f"{name}-alive"], "subjects": [name]})
    routers = sorted(manifest.routers)
    if routers:
        subjects.append({"id": "routers", "cert_common_names": routers})
        policies.append({"rules": ["router-forward"], "subjects": ["routers"]})
    policies.append({"rules": ["deliver", "subscribe"], "subjects": members})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }

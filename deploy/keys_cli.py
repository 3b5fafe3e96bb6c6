"""`skyflock keys ...` on the command line: its parser and its dispatch to deploy.keys (imported
only when a keys command runs, so that the other commands never load the cryptography package)."""

from __future__ import annotations

import argparse
from pathlib import Path

__all__ = ["add_keys_parser", "run_keys"]


def add_keys_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "keys",
        help="make a swarm's credentials (certificates for skyflock ... --secure DIR)",
        description="A swarm's certificate authority and certificates: one per router, agent, "
        "the world, the operator and the monitors. Private keys are written with mode 0600.",
    )
    ks = p.add_subparsers(dest="keys_command", required=True, metavar="ACTION")
    q = ks.add_parser(
        "init", help="a new swarm: authority, router-0, N agents, world, operator, monitor"
    )
    q.add_argument("dir", type=Path, metavar="DIR")
    q.add_argument("--agents", type=int, required=True, metavar="N", help="agents 0..N-1")
    q.add_argument(
        "--router-address",
        action="append",
        metavar="ADDR",
        help="an address (IP or host name) clients reach router-0 at, written in its "
        "certificate; repeat for several (default 127.0.0.1 and localhost)",
    )
    q.add_argument("--force", action="store_true", help="replace an existing credentials DIR")
    q = ks.add_parser("add-agent", help="credentials for one more agent (a new aircraft)")
    q.add_argument("dir", type=Path, metavar="DIR")
    q.add_argument("id", type=int, metavar="ID")
    q = ks.add_parser(
        "revoke", help="take an agent out of the swarm for good (restart the routers after)"
    )
    q.add_argument("dir", type=Path, metavar="DIR")
    q.add_argument("id", type=int, metavar="ID")
    q = ks.add_parser("add-router", help="a certificate for one more router (router-K)")
    q.add_argument("dir", type=Path, metavar="DIR")
    q.add_argument("--router-address", action="append", required=True, metavar="ADDR")


def run_keys(args: argparse.Namespace) -> int:
    from deploy import keys

    d: Path = args.dir
    if args.keys_command == "init":
        addresses = args.router_address or list(keys.DEFAULT_ROUTER_ADDRESSES)
        m = keys.init_keys(d, args.agents, addresses, force=args.force)
        print(f"wrote the credentials of a swarm of {len(m.agents)} agents to {d}")
        print(f"  router-0 for {', '.join(addresses)}; keep {d}/ca-key.pem off the aircraft")
    elif args.keys_command == "add-agent":
        print(f"wrote {keys.add_agent(d, args.id)}; restart the routers to admit it")
    elif args.keys_command == "revoke":
        keys.revoke_agent(d, args.id)
        print(f"revoked agent {args.id} in {d}; restart the routers to shut it out")
    else:
        name = keys.add_router(d, args.router_address)
        print(f"wrote {d}/{name}; start it with skyflock router --secure {d} --name {name}")
    return 0

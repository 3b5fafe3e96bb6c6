"""The transport's floor: what N agent-like processes cost with no algorithm at all.

Run: python bench/transport_floor.py [--agents 10 30 60 100] [--seconds 20]
It starts a router (`skyflock router`, as `skyflock run` does), a stub world and N processes
placed as bench/processes_scale.py places its agents (the same square, so about the same peers
within the broadcast radius R). Each process does at 20 Hz (on the wall clock's grid, as an
agent ticks; each at its own phase with `FLOOR_OWN_PHASE=1`; monotonic clock) what
an agent process does on the bus: it drains its vehicle state and the 27 spatial cells around
its own, decodes every message (the real `AgentBroadcast` and `VehicleState`), drops what is
beyond R, and publishes one broadcast on its cell's declared publisher and one `VelocityCommand`
to the world. The stub world publishes every vehicle's state at 20 Hz and drains the commands.
What is left out: the kernel and the tables, the liveliness token, mission and control
subscriptions and the 1 Hz status. So whatever this costs, an agent costs more.
It prints the peers received per tick, ticks achieved (over 20 Hz x the flight), message age
p50/p99 (sender's stamp to the tick that reads it, as processes_scale.py measures it), in-radius
loss, CPU per process (all its threads) and the router's CPU; then, per tick of a process, the
CPU and the wake-ups (voluntary context switches) of each kind of thread: the Python thread and
each of Zenoh's pools (from /proc/self/task). Nothing here is a test.
`FLOOR_AGENT_ZENOH` / `FLOOR_ROUTER_ZENOH` name a Zenoh JSON5 config for the processes / the
router (an experiment with a Zenoh setting).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
from processes_scale import cpu_s, side_m

from deploy.launcher import AGENT_RUNTIME, HUB_RUNTIME, free_port, wait_listening
from protocol.cells import cell_of, cell_size_for, neighbour_cells
from protocol.keys import Keys
from protocol.messages import AgentBroadcast, VehicleState, VelocityCommand, decode, encode

RADIUS_M = 60.0


def position(i: int, n: int) -> tuple[float, float, float]:
    rng = np.random.default_rng(i)
    x, y = rng.uniform(-side_m(n) / 2, side_m(n) / 2, 2)
    return (float(x), float(y), float(20.0 + rng.uniform(-5.0, 5.0)))


def ticks(start_at: float, end_at: float, rate: float) -> Iterator[int]:
    """Wait for wall time `start_at`, then yield tick numbers at `rate` (on the monotonic clock,
    late ticks skipped, not bunched) until wall time `end_at`."""
    while time.time() < start_at:
        time.sleep(0.01)
    dt, next_tick, k = 1.0 / rate, time.monotonic(), 0
    if not os.environ.get("FLOOR_OWN_PHASE"):  # on the wall clock's grid, as agents tick
        next_tick += dt - time.time() % dt
    while time.time() < end_at:
        now = time.monotonic()
        if now < next_tick:
            time.sleep(next_tick - now)
        next_tick = max(next_tick + dt, time.monotonic())
        k += 1
        yield k


def threads() -> dict[str, tuple[float, int]]:
    """This process's threads by kind ("python", or Zenoh's pool: "rx", "tx", "app", "net",
    "acc"): (CPU seconds, voluntary context switches, i.e. sleeps that ended in a wake-up)."""
    out: dict[str, tuple[float, int]] = {}
    for task in Path("/proc/self/task").iterdir():
        try:
            comm = (task / "comm").read_text().strip()
            cpu = int((task / "schedstat").read_text().split()[0]) / 1e9
            status = (task / "status").read_text().splitlines()
        except OSError:  # a thread that ended meanwhile
            continue
        wakes = next(int(x.split()[1]) for x in status if x.startswith("voluntary_ctxt"))
        kind = comm.split("-")[0] if "-" in comm else "python"
        c, w = out.get(kind, (0.0, 0))
        out[kind] = (c + cpu, w + wakes)
    return out


def world(args: argparse.Namespace) -> None:
    """Every vehicle's state at 20 Hz; the commands drained (and decoded) as the world does."""
    from protocol.zenoh_bus import ZenohBus

    bus = ZenohBus([args.connect])
    keys = Keys(args.swarm)
    pubs = [bus.publisher(keys.vehicle_state(i)) for i in range(args.n)]
    cmds = bus.subscribe(keys.vehicle_cmd_all(), capacity=65536)
    pos = [position(i, args.n) for i in range(args.n)]
    got = 0
    for tick in ticks(args.start_at, args.start_at + args.seconds + 1.0, args.rate):
        for _, data in cmds.drain():
            decode(data, VelocityCommand)
            got += 1
        for i, pub in enumerate(pubs):
            state = VehicleState(
                vehicle=i,
                seq=tick,
                tick=tick,
                stamp_s=time.time(),
                pos_m=pos[i],
                vel_m_s=(0.0, 0.0, 0.0),
            )
            pub.put(encode(state))
    print(json.dumps({"commands": got}), flush=True)
    bus.close()


def child(args: argparse.Namespace) -> None:
    from protocol.zenoh_bus import ZenohBus

    pos = position(args.id, args.n)
    conf = os.environ.get("FLOOR_AGENT_ZENOH")  # an experiment's Zenoh config for the processes
    bus = ZenohBus([args.connect], config_file=Path(conf) if conf else None)
    keys = Keys(args.swarm)
    cell = cell_of(pos, cell_size_for(RADIUS_M))
    subs = [bus.subscribe(keys.peer_cell_sub(c)) for c in neighbour_cells(cell)]
    pub = bus.publisher(keys.peer(cell, args.id))
    state_sub = bus.subscribe(keys.vehicle_state(args.id), capacity=64)
    cmd_pub = bus.publisher(keys.vehicle_cmd(args.id))
    done, got, gaps, beyond = 0, 0, 0, 0
    last: dict[int, int] = {}
    ages: list[float] = []
    c0, t0 = time.process_time(), threads()
    for done in ticks(args.start_at, args.start_at + args.seconds, args.rate):
        wall = time.time()
        if done == 1:
            c0, t0 = time.process_time(), threads()
        for _, data in state_sub.drain():
            decode(data, VehicleState)
        for sub in subs:
            for _, data in sub.drain():
                msg = decode(data, AgentBroadcast)
                if msg.sender == args.id:
                    continue
                if math.dist(msg.pos_m, pos) > RADIUS_M:
                    beyond += 1
                    continue
                prev = last.get(msg.sender)
                if prev is not None and msg.seq > prev + 1:
                    gaps += msg.seq - prev - 1
                last[msg.sender] = max(msg.seq, prev or 0)
                got += 1
                ages.append(wall - msg.stamp_s)
        stamp = time.time()
        out = AgentBroadcast(
            sender=args.id,
            seq=done,
            tick=done,
            stamp_s=stamp,
            pos_m=pos,
            vel_m_s=(0.0, 0.0, 0.0),
            error_m=(0.5, -0.25, 0.0),
            centre_m=(0.0, 0.0, 20.0),
            heading_rad=0.0,
            mode=1,
            structure_ok=True,
            formed=True,
            status="ok",
        )
        pub.put(encode(out))
        cmd = VelocityCommand(
            vehicle=args.id,
            seq=done,
            tick=done,
            stamp_s=stamp,
            vel_m_s=(0.0, 0.0, 0.0),
            mode=1,
            ideal_m=pos,
            centre_m=(0.0, 0.0, 20.0),
            heading_rad=0.0,
        )
        cmd_pub.put(encode(cmd))
    cpu, t1 = time.process_time() - c0, threads()
    per = {k: (t1[k][0] - c[0], t1[k][1] - c[1]) for k, c in t0.items() if k in t1}
    print(
        json.dumps(
            {
                "ticks": done,
                "got": got,
                "gaps": gaps,
                "beyond": beyond,
                "cpu": cpu / args.seconds,
                "threads": {k: (c / max(done, 1), w / max(done, 1)) for k, (c, w) in per.items()},
                "p50": float(np.percentile(ages, 50)) if ages else None,
                "p99": float(np.percentile(ages, 99)) if ages else None,
            }
        ),
        flush=True,
    )
    bus.close()


def stop(p: subprocess.Popen[bytes]) -> None:
    """Stop one process we started, by its PID: SIGTERM, then SIGKILL after 10 s."""
    if p.poll() is None:
        p.terminate()
        try:
            p.wait(timeout=10)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def run(n: int, seconds: float, rate: float, settle_s: float = 3.0) -> dict[str, Any]:
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    # What the launcher gives the router, the world and each agent (ZENOH_RUNTIME, if set,
    # replaces the agents' for an experiment).
    env = {**os.environ, "ZENOH_RUNTIME": HUB_RUNTIME}
    agent_env = {**os.environ, "ZENOH_RUNTIME": os.environ.get("ZENOH_RUNTIME", AGENT_RUNTIME)}
    procs: list[subprocess.Popen[bytes]] = []
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)

        def spawn(name: str, argv: list[str], env: dict[str, str]) -> subprocess.Popen[bytes]:
            with open(tmp / f"{name}.out", "wb") as out, open(tmp / f"{name}.err", "wb") as err:
                p = subprocess.Popen(argv, stdout=out, stderr=err, env=env)
            procs.append(p)
            return p

        try:
            conf = os.environ.get("FLOOR_ROUTER_ZENOH")  # an experiment's config for the router
            more = ["--zenoh-config", conf] if conf else []
            argv = [sys.executable, "-m", "deploy.cli", "router", "--listen", endpoint, *more]
            router = spawn("router", argv, env)
            wait_listening(router, port)
            start_at = time.time() + settle_s + 0.12 * n  # every process connected by then
            common = ["--connect", endpoint, "--swarm", f"floor{os.getpid()}", "--n", str(n),
                      "--start-at", str(start_at), "--seconds", str(seconds),
                      "--rate", str(rate)]  # fmt: skip
            me = [sys.executable, str(Path(__file__).resolve())]
            spawn("world", [*me, "--world", *common], env)
            for i in range(n):
                spawn(f"{i}", [*me, "--child", "--id", str(i), *common], agent_env)
            while time.time() < start_at + 1.0:
                time.sleep(0.1)
            r0 = cpu_s(router.pid)
            time.sleep(seconds * 0.8)
            router_cpu = (cpu_s(router.pid) - r0) / (seconds * 0.8)
            for p in procs[1:]:
                p.wait(timeout=seconds * 10 + 60)
            rows = []
            for i, p in enumerate(procs[2:]):
                if p.returncode != 0:
                    err = (tmp / f"{i}.err").read_text()[-2000:]
                    raise SystemExit(f"process {i} exited with code {p.returncode}:\n{err}")
                rows.append(json.loads((tmp / f"{i}.out").read_text()))
        finally:
            for p in reversed(procs):
                stop(p)
    got = sum(r["got"] for r in rows)
    gaps = sum(r["gaps"] for r in rows)
    p99 = [r["p99"] for r in rows if r["p99"] is not None]
    p50 = [r["p50"] for r in rows if r["p50"] is not None]
    kinds = sorted({k for r in rows for k in r["threads"]})
    per_tick = {
        k: tuple(float(np.mean([r["threads"].get(k, (0.0, 0.0))[j] for r in rows])) for j in (0, 1))
        for k in kinds
    }
    return {
        "threads": per_tick,
        "ticks": float(np.mean([r["ticks"] for r in rows])) / (seconds * rate),
        "peers": got / n / (seconds * rate),
        "p50_ms": 1e3 * float(np.median(p50)) if p50 else math.nan,
        "p99_ms": 1e3 * float(np.max(p99)) if p99 else math.nan,
        "loss": gaps / max(got + gaps, 1),
        "cpu": float(np.mean([r["cpu"] for r in rows])),
        "router_cpu": router_cpu,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--agents", type=int, nargs="+", default=[10, 30, 60, 100])
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--rate", type=float, default=20.0)
    ap.add_argument(
        "--settle", type=float, default=3.0, help="seconds (plus 0.12 s a process) to start up"
    )
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--world", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--n", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--id", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--connect", help=argparse.SUPPRESS)
    ap.add_argument("--swarm", help=argparse.SUPPRESS)
    ap.add_argument("--start-at", type=float, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        child(args)
        return
    if args.world:
        world(args)
        return
    print(
        f"machine: {platform.machine()}, {os.cpu_count()} cores, python "
        f"{platform.python_version()}; {args.rate:.0f} Hz, {args.seconds:.0f} s, R {RADIUS_M} m"
    )
    print(
        f"{'procs':>5} {'peers':>5} {'ticks':>6} {'age p50 ms':>10} {'age p99 ms':>10} "
        f"{'in-R loss':>9} {'CPU/proc':>8} {'router CPU':>10}"
    )
    for n in args.agents:
        r = run(n, args.seconds, args.rate, args.settle)
        print(
            f"{n:>5} {r['peers']:>5.1f} {r['ticks']:>6.3f} {r['p50_ms']:>10.1f} "
            f"{r['p99_ms']:>10.1f} {r['loss']:>9.4f} {r['cpu']:>8.1%} {r['router_cpu']:>10.1%}",
            flush=True,
        )
        print(
            "      per tick, CPU ms (wake-ups): "
            + ", ".join(
                f"{k} {1e3 * c:.3f} ({w:.1f})" for k, (c, w) in sorted(r["threads"].items())
            )
            + f"; all {1e3 * sum(c for c, _ in r['threads'].values()):.3f}",
            flush=True,
        )


if __name__ == "__main__":
    main()

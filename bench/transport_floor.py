"""The transport's floor: what N agent-like processes cost with no algorithm at all.

Run: python bench/transport_floor.py [--agents 10 30 60 100] [--peers 10] [--seconds 20]
Each process opens a Zenoh client session to one router (the embedded router, as in `skyflock
run`), sits still at a random point of a square sized so that about `--peers` others are within
the broadcast radius R, subscribes to the 27 spatial cells around its own, and at 20 Hz (its own
phase, on the monotonic clock) drains and decodes what arrived, drops what is beyond R, and
publishes one `AgentBroadcast` (the real message, the real keys) on its cell's declared
publisher. There is no world, no kernel and no tables: whatever this costs, an agent costs more.
It prints ticks achieved, message age p50/p99 (sender's stamp to the tick that reads it, as in
processes_scale.py), in-radius loss, CPU per process and the router's CPU. Nothing here is a test.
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
from pathlib import Path

import numpy as np

from deploy.launcher import AGENT_RUNTIME, HUB_RUNTIME, free_port
from protocol.cells import cell_of, cell_size_for, neighbour_cells
from protocol.keys import Keys
from protocol.messages import AgentBroadcast, decode, encode

TICK_S = os.sysconf("SC_CLK_TCK")
RADIUS_M = 60.0


def child(args: argparse.Namespace) -> None:
    from protocol.zenoh_bus import ZenohBus

    rng = np.random.default_rng(args.id)
    pos = (*map(float, rng.uniform(-args.side / 2, args.side / 2, 2)), 20.0)
    bus = ZenohBus([args.connect])
    keys = Keys(args.swarm)
    cell = cell_of(pos, cell_size_for(RADIUS_M))
    subs = [bus.subscribe(keys.peer_cell_sub(c)) for c in neighbour_cells(cell)]
    pub = bus.publisher(keys.peer(cell, args.id))
    start = float(args.start_at)
    while time.time() < start:
        time.sleep(0.01)
    dt = 1.0 / args.rate
    end = start + args.seconds
    ticks, got, gaps, beyond = 0, 0, 0, 0
    last: dict[int, int] = {}
    ages: list[float] = []
    c0 = time.process_time()
    next_tick = time.monotonic()
    while time.time() < end:
        now = time.monotonic()
        if now < next_tick:
            time.sleep(next_tick - now)
        next_tick = max(next_tick + dt, time.monotonic())
        wall = time.time()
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
        ticks += 1
        out = AgentBroadcast(
            sender=args.id,
            seq=ticks,
            tick=ticks,
            stamp_s=time.time(),
            pos_m=pos,  # type: ignore[arg-type]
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
    cpu = time.process_time() - c0
    print(
        json.dumps(
            {
                "ticks": ticks,
                "got": got,
                "gaps": gaps,
                "beyond": beyond,
                "cpu": cpu / args.seconds,
                "p50": float(np.percentile(ages, 50)) if ages else None,
                "p99": float(np.percentile(ages, 99)) if ages else None,
            }
        ),
        flush=True,
    )
    bus.close()


def cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / TICK_S


def run(n: int, peers: float, seconds: float, rate: float) -> dict[str, float]:
    side = math.sqrt(n * math.pi * RADIUS_M**2 / max(peers, 1e-9))
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    # What the launcher gives the router and each agent (ZENOH_RUNTIME overrides the agents').
    env = {**os.environ, "ZENOH_RUNTIME": HUB_RUNTIME}
    agent_env = {**os.environ, "ZENOH_RUNTIME": os.environ.get("ZENOH_RUNTIME", AGENT_RUNTIME)}
    procs: list[subprocess.Popen[str]] = []
    with tempfile.TemporaryDirectory() as tmp:
        router = subprocess.Popen(
            [sys.executable, "-m", "deploy.cli", "router", "--listen", endpoint],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            env=env,
        )
        try:
            time.sleep(1.5)
            start_at = time.time() + 3.0 + 0.12 * n  # every process connected by then
            for i in range(n):
                procs.append(
                    subprocess.Popen(
                        [
                            sys.executable,
                            __file__,
                            "--child",
                            "--id",
                            str(i),
                            "--connect",
                            endpoint,
                            "--swarm",
                            f"floor{os.getpid()}",
                            "--side",
                            str(side),
                            "--start-at",
                            str(start_at),
                            "--seconds",
                            str(seconds),
                            "--rate",
                            str(rate),
                        ],  # fmt: skip
                        stdout=open(Path(tmp) / f"{i}.json", "w"),  # noqa: SIM115
                        stderr=subprocess.DEVNULL,
                        env=agent_env,
                    )
                )
            while time.time() < start_at + 1.0:
                time.sleep(0.1)
            r0 = cpu_s(router.pid)
            time.sleep(seconds * 0.8)
            router_cpu = (cpu_s(router.pid) - r0) / (seconds * 0.8)
            for p in procs:
                p.wait(timeout=seconds * 10 + 60)
            rows = [json.loads((Path(tmp) / f"{i}.json").read_text()) for i in range(n)]
        finally:
            for p in procs:
                if p.poll() is None:
                    p.kill()
                    p.wait()
            router.terminate()
            router.wait(timeout=10)
    got = sum(r["got"] for r in rows)
    gaps = sum(r["gaps"] for r in rows)
    p99 = [r["p99"] for r in rows if r["p99"] is not None]
    p50 = [r["p50"] for r in rows if r["p50"] is not None]
    return {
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
    ap.add_argument("--peers", type=float, default=10.0, help="mean peers within R (sets spread)")
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--rate", type=float, default=20.0)
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--id", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--connect", help=argparse.SUPPRESS)
    ap.add_argument("--swarm", help=argparse.SUPPRESS)
    ap.add_argument("--side", type=float, help=argparse.SUPPRESS)
    ap.add_argument("--start-at", type=float, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        child(args)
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
        r = run(n, min(args.peers, n - 1), args.seconds, args.rate)
        print(
            f"{n:>5} {r['peers']:>5.1f} {r['ticks']:>6.3f} {r['p50_ms']:>10.1f} "
            f"{r['p99_ms']:>10.1f} {r['loss']:>9.4f} {r['cpu']:>8.1%} {r['router_cpu']:>10.1%}",
            flush=True,
        )


if __name__ == "__main__":
    main()

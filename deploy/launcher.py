"""The one-host launcher: a Zenoh router, the world and N agents, each its own OS process.

Every process it starts it stops, by its PID: on completion, on Ctrl-C and on failure (SIGTERM,
then SIGKILL after a grace period). The router listens on a free loopback port; every process
logs to `OUT/logs/NAME.log`. The run's scenario is the resolved `OUT/scenario.json`, so that the
world and every agent fly exactly the same settings.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from contextlib import suppress
from dataclasses import dataclass, field
from pathlib import Path

from protocol.errors import SkyflockError

__all__ = ["Launcher", "LaunchError", "free_port", "free_udp_ports"]

log = logging.getLogger(__name__)


class LaunchError(SkyflockError):
    """A process of the swarm failed to start or died unexpectedly."""


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def free_udp_ports(count: int, tries: int = 50) -> int:
    """A base port B such that UDP ports B .. B + count - 1 on 127.0.0.1 are free now."""
    for _ in range(tries):
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.bind(("127.0.0.1", 0))
            base = int(s.getsockname()[1])
        if base + count >= 65536:
            continue
        socks = []
        try:
            for p in range(base, base + count):
                t = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(t)
                t.bind(("127.0.0.1", p))
            return base
        except OSError:
            continue
        finally:
            for t in socks:
                t.close()
    raise LaunchError(f"no {count} consecutive free UDP ports on 127.0.0.1")


# Zenoh's thread pools per process. An agent moves a few kilobytes per tick, so one worker per
# pool is enough: 6 threads a process instead of 8. Measured with bench/transport_floor.py (100
# processes, three runs each way), neither CPU nor message age changed. The router and the world
# carry every agent's traffic and keep two application workers.
AGENT_RUNTIME = (
    "(app: (worker_threads: 1), net: (worker_threads: 1), rx: (worker_threads: 1), "
    "tx: (worker_threads: 1), acc: (worker_threads: 1))"
)
HUB_RUNTIME = "(app: (worker_threads: 2))"


def wait_listening(
    router: subprocess.Popen[bytes], port: int, timeout_s: float = 20.0, log: Path | None = None
) -> None:
    """Return once the router process `router` accepts TCP connections on 127.0.0.1:`port`."""
    see = f"; see {log}" if log else ""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if router.poll() is not None:
            raise LaunchError(f"the router exited with code {router.returncode}{see}")
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.05)
    raise LaunchError(f"the router did not listen on 127.0.0.1:{port} within {timeout_s} s{see}")


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "deploy.cli", "-v", *args]  # -v: INFO in the logs


@dataclass
class Launcher:
    """Start and stop a swarm on this host; `run()` waits for the world to finish."""

    scenario_path: Path
    agents: int
    out_dir: Path
    swarm: str = field(default_factory=lambda: f"run{os.getpid()}x{os.urandom(3).hex()}")
    clock: str = "lockstep"
    vehicles: str = "bus"  # or "mavlink": the world poses as autopilots, agents fly MAVLink
    mavlink_base_port: int = 0
    # Agents run this much nicer than the router and the world, so that on a loaded host the
    # simulated physics and the transport keep time and the agents share what is left.
    agent_nice: int = 0
    port: int = 0
    grace_s: float = 5.0
    procs: dict[str, subprocess.Popen[bytes]] = field(default_factory=dict)
    killed: set[str] = field(default_factory=set)

    @property
    def endpoint(self) -> str:
        return f"tcp/127.0.0.1:{self.port}"

    def _spawn(
        self, name: str, argv: list[str], nice: int = 0, runtime: str = HUB_RUNTIME
    ) -> subprocess.Popen[bytes]:
        logs = self.out_dir / "logs"
        logs.mkdir(parents=True, exist_ok=True)
        with open(logs / f"{name}.log", "wb") as out:
            env = {
                **os.environ,
                "PYTHONUNBUFFERED": "1",
                "ZENOH_RUNTIME": runtime,
            }
            p = subprocess.Popen(
                argv,
                stdout=out,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
                env=env,
                preexec_fn=(lambda: os.nice(nice)) if nice else None,
            )
        self.procs[name] = p
        log.debug("started %s pid %d", name, p.pid)
        return p

    def start(self) -> None:
        """Start router, world and agents; if any start fails, stop what was started."""
        try:
            self._start()
        except BaseException:
            self.stop()
            raise

    def _wait_router(self, timeout_s: float = 20.0) -> None:
        wait_listening(self.procs["router"], self.port, timeout_s, self.out_dir / "logs/router.log")

    def _start(self) -> None:
        if not self.port:
            self.port = free_port()
        self._spawn("router", _cli("router", "--listen", self.endpoint))
        self._wait_router()
        common = ["--connect", self.endpoint, "--swarm", self.swarm, "--clock", self.clock]
        world = ["--out", str(self.out_dir), "--quiet"]
        if self.vehicles == "mavlink":
            if not self.mavlink_base_port:
                self.mavlink_base_port = free_udp_ports(self.agents)
            world += ["--mavlink", str(self.mavlink_base_port)]
        self._spawn("world", _cli("world", str(self.scenario_path), *common, *world))
        takeoff = None
        if self.vehicles == "mavlink":
            from protocol.scenario_file import load_scenario
            from world.autopilot import takeoff_altitudes

            takeoff = takeoff_altitudes(load_scenario(str(self.scenario_path)))
        for i in range(self.agents):
            vehicle = []
            if takeoff is not None:
                vehicle = [
                    "--vehicle",
                    f"mavlink:udpin:127.0.0.1:{self.mavlink_base_port + i}",
                    "--takeoff-alt",
                    f"{takeoff[i]:.6f}",
                ]
            self._spawn(
                f"agent-{i}",
                _cli("agent", "--id", str(i), str(self.scenario_path), *common, *vehicle),
                nice=self.agent_nice,
                runtime=AGENT_RUNTIME,
            )

    def kill(self, name: str) -> None:
        """SIGKILL one process (the robustness test's crash)."""
        p = self.procs[name]
        self.killed.add(name)
        with suppress(ProcessLookupError):
            os.kill(p.pid, signal.SIGKILL)
        p.wait()

    def wait_world(
        self, timeout_s: float, progress: Callable[[int, int], None] | None = None
    ) -> int:
        world = self.procs["world"]
        deadline = time.monotonic() + timeout_s
        status = self.out_dir / "progress.json"
        while world.poll() is None:
            if time.monotonic() > deadline:
                raise LaunchError(f"the world did not finish within {timeout_s:.0f} s")
            dead = [
                n
                for n, p in self.procs.items()
                if n != "world"
                and p.poll() is not None
                and (n == "router" or p.returncode != 0)
                and n not in self.killed
            ]
            if dead:
                raise LaunchError(f"{dead[0]} exited early; see {self.out_dir}/logs/{dead[0]}.log")
            if progress is not None and status.exists():
                with suppress(ValueError, OSError):
                    p = json.loads(status.read_text())
                    progress(int(p["frame"]), int(p["frames"]))
            time.sleep(0.2)
        if world.returncode != 0:
            raise LaunchError(
                f"the world exited with {world.returncode}; see {self.out_dir}/logs/world.log"
            )
        return world.returncode

    def stop(self) -> None:
        """Stop every process this launcher started: agents first get the grace period to leave
        on their own (the world's "done"), then SIGTERM, then SIGKILL; the router last."""
        deadline = time.monotonic() + self.grace_s
        for name, p in self.procs.items():
            if name not in ("router", "world"):
                with suppress(subprocess.TimeoutExpired):
                    p.wait(max(0.0, deadline - time.monotonic()))
        for name, p in self.procs.items():
            if p.poll() is None and name != "router":
                with suppress(ProcessLookupError):
                    p.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + self.grace_s
        for name, p in self.procs.items():
            if name == "router":
                continue
            with suppress(subprocess.TimeoutExpired):
                p.wait(max(0.0, deadline - time.monotonic()))
        router = self.procs.get("router")
        if router is not None and router.poll() is None:
            router.send_signal(signal.SIGTERM)
            with suppress(subprocess.TimeoutExpired):
                router.wait(self.grace_s)
        for p in self.procs.values():
            if p.poll() is None:
                with suppress(ProcessLookupError):
                    p.kill()
                p.wait()

    def alive(self) -> list[str]:
        return [n for n, p in self.procs.items() if p.poll() is None]

    def __enter__(self) -> Launcher:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

"""The one-host launcher: a Zenoh router, the world and N agents, each its own OS process.

Every process it starts it stops, by its PID: on completion (agents get a grace period to leave
on the world's "done"), on failure, and when the launcher is told to stop by SIGTERM, SIGINT or
SIGHUP: then every process gets SIGTERM at once, SIGKILL after the grace period, and
`StopSignalError` names the signal. On Linux each child also gets SIGTERM from the kernel if the
launcher dies without cleaning up (SIGKILL; PR_SET_PDEATHSIG). The router listens on a free
loopback port outside the kernel's ephemeral range (deploy.ports) and is started again on another
one if it cannot listen. With `routers=2` a second router ("router-b", on another free port)
joins the first one (a router-to-router mesh) and every client lists both: killing either one
leaves the swarm on the other. Every process logs to `OUT/logs/NAME.log`. The run's scenario is the
resolved `OUT/scenario.json`, so that the world and every agent fly exactly the same settings.
"""

from __future__ import annotations

import ctypes
import json
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import ExitStack, contextmanager, suppress
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType
from typing import Any

from deploy.ports import free_port, free_udp_ports
from protocol.errors import SkyflockError

__all__ = [
    "STOP_SIGNALS",
    "StopSignalError",
    "LaunchError",
    "Launcher",
    "RouterExitedError",
    "free_port",
    "free_udp_ports",
]

log = logging.getLogger(__name__)

STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT, signal.SIGHUP)
ROUTER_STARTS = 3  # a router whose port was taken meanwhile is started again on another one


class LaunchError(SkyflockError):
    """A process of the swarm failed to start or died unexpectedly."""


class RouterExitedError(LaunchError):
    """The router process exited before it listened (its port may have been taken meanwhile)."""


class StopSignalError(SkyflockError):
    """The launcher was told to stop by signal `signum` and stopped everything it started."""

    def __init__(self, signum: int) -> None:
        self.signum = signum
        name = signal.Signals(signum).name
        super().__init__(f"stopped by {name}: every process of the run was stopped")


def _child_setup(nice: int, parent: int) -> Callable[[], None]:
    """What a child runs before exec: its niceness, and SIGTERM when its parent dies. (The kernel
    sends that when the thread that started the child ends: a launcher must start its swarm from
    a thread that outlives the run, as the main thread does.)"""
    prctl: Any = None
    with suppress(OSError, AttributeError):
        prctl = ctypes.CDLL(None, use_errno=True).prctl  # Linux (glibc, musl)

    def setup() -> None:
        if nice:
            os.nice(nice)
        if prctl is not None:
            prctl(1, int(signal.SIGTERM))  # PR_SET_PDEATHSIG
            if os.getppid() != parent:  # the parent died before that took effect
                os._exit(1)

    return setup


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
    router: subprocess.Popen[bytes],
    port: int,
    timeout_s: float = 20.0,
    log: Path | None = None,
    cancelled: Callable[[], bool] = lambda: False,
) -> None:
    """Return once the router process `router` accepts TCP connections on 127.0.0.1:`port`, or
    as soon as `cancelled()` is true."""
    see = f"; see {log}" if log else ""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cancelled():
            return
        if router.poll() is not None:
            raise RouterExitedError(f"the router exited with code {router.returncode}{see}")
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.05)
    raise LaunchError(f"the router did not listen on 127.0.0.1:{port} within {timeout_s} s{see}")


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "deploy.cli", "-v", *args]  # -v: INFO in the logs


@dataclass
class Launcher:
    """Start and stop a swarm on this host. As a context manager it also takes over SIGTERM,
    SIGINT and SIGHUP while the swarm runs (from the main thread): the first one makes
    `wait_world` raise `StopSignalError` and the exit stop everything at once."""

    scenario_path: Path
    agents: int
    out_dir: Path
    swarm: str = field(default_factory=lambda: f"run{os.getpid()}x{os.urandom(3).hex()}")
    clock: str = "lockstep"
    vehicles: str = "bus"  # or "mavlink": the world poses as autopilots, agents fly MAVLink
    mavlink_base_port: int = 0
    mavlink_key: Path | None = None  # "mavlink": the autopilots require signing with this key
    # Agents run this much nicer than the router and the world, so that on a loaded host the
    # simulated physics and the transport keep time and the agents share what is left.
    agent_nice: int = 0
    port: int = 0
    routers: int = 1  # 2: a second router meshed with the first; clients list both
    port_b: int = 0
    # A credentials directory (`skyflock keys init`): every process on TLS with its certificate,
    # the routers with access control (router-0, and router-1 as the second router).
    secure: Path | None = None
    grace_s: float = 5.0
    procs: dict[str, subprocess.Popen[bytes]] = field(default_factory=dict)
    started: dict[str, tuple[list[str], int, str]] = field(default_factory=dict)  # for restart
    killed: set[str] = field(default_factory=set)
    signalled: int | None = None  # the first stop signal received, if any
    _signals: ExitStack = field(default_factory=ExitStack, repr=False)

    @property
    def _scheme(self) -> str:
        return "tls" if self.secure is not None else "tcp"

    def _secure_args(self, name: str = "") -> list[str]:
        if self.secure is None:
            return []
        return ["--secure", str(self.secure), *(["--name", name] if name else [])]

    @property
    def endpoint(self) -> str:
        return f"{self._scheme}/127.0.0.1:{self.port}"

    @property
    def endpoints(self) -> list[str]:
        """Every router's endpoint, the primary first (what the clients connect to)."""
        second = [f"{self._scheme}/127.0.0.1:{self.port_b}"] if self.routers > 1 else []
        return [self.endpoint, *second]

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
                preexec_fn=_child_setup(nice, os.getpid()),
            )
        self.procs[name] = p
        self.started[name] = (argv, nice, runtime)
        log.debug("started %s pid %d", name, p.pid)
        return p

    def _on_signal(self, signum: int, frame: FrameType | None) -> None:
        if self.signalled is None:
            self.signalled = signum
            log.warning("%s: stopping every process of the run", signal.Signals(signum).name)

    def _check_signal(self) -> None:
        if self.signalled is not None:
            raise StopSignalError(self.signalled)

    @contextmanager
    def signals(self) -> Iterator[None]:
        """Within: SIGTERM, SIGINT and SIGHUP only record themselves in `signalled` (the
        launcher's loops act on it); the previous handlers come back afterwards."""
        if threading.current_thread() is not threading.main_thread():
            yield
            return
        old = {sig: signal.signal(sig, self._on_signal) for sig in STOP_SIGNALS}
        try:
            yield
        finally:
            for sig, handler in old.items():
                signal.signal(sig, handler)

    def start(self) -> None:
        """Start router, world and agents; if any start fails, stop what was started."""
        try:
            self._start()
        except BaseException:
            self.stop(at_once=True)
            raise

    def _start_router(self) -> None:
        chosen = bool(self.port)
        for attempt in range(1, ROUTER_STARTS + 1):
            if not chosen:
                self.port = free_port()
            router = self._spawn(
                "router", _cli("router", "--listen", self.endpoint, *self._secure_args())
            )
            try:
                wait_listening(
                    router,
                    self.port,
                    20.0,
                    self.out_dir / "logs/router.log",
                    cancelled=lambda: self.signalled is not None,
                )
                return
            except RouterExitedError:
                if chosen or attempt == ROUTER_STARTS:
                    raise
                log.warning("the router could not listen on port %d; another port", self.port)

    def _start_second_router(self) -> None:
        if not self.port_b:
            self.port_b = free_port()
        argv = ["router", "--listen", self.endpoints[1], "--connect", self.endpoint]
        argv += self._secure_args("router-1")
        router = self._spawn("router-b", _cli(*argv))
        wait_listening(router, self.port_b, 20.0, self.out_dir / "logs/router-b.log")

    def _start(self) -> None:
        if self.routers not in (1, 2):
            raise LaunchError(f"routers: expected 1 or 2, got {self.routers}")
        self._start_router()
        if self.routers == 2:
            self._start_second_router()
        self._check_signal()
        common = [a for e in self.endpoints for a in ("--connect", e)]
        common += ["--swarm", self.swarm, "--clock", self.clock, *self._secure_args()]
        world = ["--out", str(self.out_dir), "--quiet"]
        if self.vehicles == "mavlink":
            if not self.mavlink_base_port:
                self.mavlink_base_port = free_udp_ports(self.agents)
            world += ["--mavlink", str(self.mavlink_base_port)]
        key = [] if self.mavlink_key is None else ["--mavlink-key", str(self.mavlink_key)]
        world += key
        self._spawn("world", _cli("world", str(self.scenario_path), *common, *world))
        takeoff = None
        if self.vehicles == "mavlink":
            from protocol.scenario_file import load_scenario
            from world.autopilot import takeoff_altitudes

            takeoff = takeoff_altitudes(load_scenario(str(self.scenario_path)))
        for i in range(self.agents):
            self._check_signal()
            vehicle = []
            if takeoff is not None:
                vehicle = [
                    "--vehicle",
                    f"mavlink:udpin:127.0.0.1:{self.mavlink_base_port + i}",
                    "--takeoff-alt",
                    f"{takeoff[i]:.6f}",
                    *key,
                ]
            self._spawn(
                f"agent-{i}",
                _cli("agent", "--id", str(i), str(self.scenario_path), *common, *vehicle),
                nice=self.agent_nice,
                runtime=AGENT_RUNTIME,
            )
        self._check_signal()

    def kill(self, name: str) -> None:
        """SIGKILL one process (the robustness test's crash)."""
        p = self.procs[name]
        self.killed.add(name)
        with suppress(ProcessLookupError):
            os.kill(p.pid, signal.SIGKILL)
        p.wait()

    def restart(self, name: str) -> subprocess.Popen[bytes]:
        """Start the process `name` again, exactly as it was started (after `kill(name)`: an
        agent restarted with the same id); its first log is kept as NAME-PID.log."""
        old = self.procs[name]
        if old.poll() is None:
            raise LaunchError(f"{name} is still running; kill it first")
        logs = self.out_dir / "logs"
        with suppress(OSError):
            (logs / f"{name}.log").replace(logs / f"{name}-{old.pid}.log")
        argv, nice, runtime = self.started[name]
        self.killed.discard(name)
        return self._spawn(name, argv, nice, runtime)

    def restart_router(self) -> None:
        """Start the router again on the same endpoint (after `kill("router")`: the router-loss
        drill); the clients find it on their own (`protocol.zenoh_bus`)."""
        old = self.procs["router"]
        if old.poll() is None:
            raise LaunchError("the router is still running; kill it first")
        logs = self.out_dir / "logs"
        with suppress(OSError):  # keep the first router's log
            (logs / "router.log").replace(logs / f"router-{old.pid}.log")
        router = self._spawn(
            "router", _cli("router", "--listen", self.endpoint, *self._secure_args())
        )
        self.killed.discard("router")
        wait_listening(router, self.port, 20.0, self.out_dir / "logs/router.log")

    def wait_world(
        self, timeout_s: float, progress: Callable[[int, int], None] | None = None
    ) -> int:
        """Wait for the world to finish; `StopSignalError` as soon as a stop signal came."""
        world = self.procs["world"]
        deadline = time.monotonic() + timeout_s
        status = self.out_dir / "progress.json"
        while world.poll() is None:
            self._check_signal()
            if time.monotonic() > deadline:
                raise LaunchError(f"the world did not finish within {timeout_s:.0f} s")
            dead = [
                n
                for n, p in self.procs.items()
                if n != "world"
                and p.poll() is not None
                and (n.startswith("router") or p.returncode != 0)
                and n not in self.killed
            ]
            if dead:
                raise LaunchError(f"{dead[0]} exited early; see {self.out_dir}/logs/{dead[0]}.log")
            if progress is not None and status.exists():
                with suppress(ValueError, OSError):
                    p = json.loads(status.read_text())
                    progress(int(p["frame"]), int(p["frames"]))
            time.sleep(0.2)
        self._check_signal()
        if world.returncode != 0:
            raise LaunchError(
                f"the world exited with {world.returncode}; see {self.out_dir}/logs/world.log"
            )
        return world.returncode

    def _wait(self, names: list[str], deadline: float, *, until_signal: bool = False) -> None:
        """Wait for the processes `names` to exit, until `deadline` (monotonic seconds) or, with
        `until_signal`, until a stop signal comes."""
        for name in names:
            p = self.procs[name]
            while p.poll() is None and time.monotonic() < deadline:
                if until_signal and self.signalled is not None:
                    return
                with suppress(subprocess.TimeoutExpired):
                    p.wait(min(0.05, max(0.0, deadline - time.monotonic())))

    def stop(self, at_once: bool = False) -> None:
        """Stop every process this launcher started. After a normal run the agents first get
        the grace period to leave on their own (the world's "done"); `at_once` (or a stop signal)
        skips that. Then SIGTERM, and SIGKILL after the grace period; the router last."""
        routers = [n for n in self.procs if n.startswith("router")]
        others = [n for n in self.procs if n not in routers and n != "world"]
        if not at_once and self.signalled is None:
            self._wait(others, time.monotonic() + self.grace_s, until_signal=True)
        for name, p in self.procs.items():
            if p.poll() is None and name not in routers:
                with suppress(ProcessLookupError):
                    p.send_signal(signal.SIGTERM)
        self._wait([n for n in self.procs if n not in routers], time.monotonic() + self.grace_s)
        for name in routers:
            if self.procs[name].poll() is None:
                with suppress(ProcessLookupError):
                    self.procs[name].send_signal(signal.SIGTERM)
        self._wait(routers, time.monotonic() + self.grace_s)
        for p in self.procs.values():
            if p.poll() is None:
                with suppress(ProcessLookupError):
                    p.kill()
                p.wait()

    def alive(self) -> list[str]:
        return [n for n, p in self.procs.items() if p.poll() is None]

    def __enter__(self) -> Launcher:
        self._signals = ExitStack()
        self._signals.enter_context(self.signals())
        try:
            self.start()
        except BaseException:
            self._signals.close()
            raise
        return self

    def __exit__(self, exc_type: type[BaseException] | None, *exc: object) -> None:
        try:
            self.stop(at_once=exc_type is not None)
        finally:
            self._signals.close()
        if exc_type is None:
            self._check_signal()  # a signal during the normal stop: still not a clean run

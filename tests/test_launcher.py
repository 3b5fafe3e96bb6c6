"""The launcher stops everything it started, also when it is signalled, and picks ports that
are free and stay free."""

from __future__ import annotations

import os
import random
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest

from deploy import launcher as launcher_module
from deploy.launcher import Launcher, RouterExitedError
from deploy.ports import (
    PortError,
    default_span,
    ephemeral_ports,
    free_port,
    free_ports,
    free_udp_ports,
)

ROOT = Path(__file__).resolve().parent.parent


def _gone(pid: int) -> bool:
    """Whether `pid` no longer runs (exited and reaped, or a zombie)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except FileNotFoundError:
        return True
    return stat.rsplit(")", 1)[1].split()[0] in ("Z", "X")


def _children(pid: int) -> set[int]:
    out: set[int] = set()
    for task in Path(f"/proc/{pid}/task").iterdir():
        with_children = task / "children"
        if with_children.exists():
            out |= {int(c) for c in with_children.read_text().split()}
    return out


@pytest.fixture
def sleepers() -> Iterator[dict[str, subprocess.Popen[bytes]]]:
    """Stand-ins for a run's processes that ignore nothing and would run for a minute."""
    procs = {
        name: subprocess.Popen(["sleep", "60"])
        for name in ("router", "world", "agent-0", "agent-1")
    }
    try:
        yield procs
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
            p.wait()


def test_stop_at_once_skips_the_agents_grace(
    tmp_path: Path, sleepers: dict[str, subprocess.Popen[bytes]]
) -> None:
    run = Launcher(tmp_path / "s.json", 2, tmp_path, grace_s=30.0, procs=dict(sleepers))
    t0 = time.monotonic()
    run.stop(at_once=True)
    assert time.monotonic() - t0 < 10.0  # SIGTERM at once, not after the 30 s grace
    assert all(p.poll() is not None for p in sleepers.values())


@contextmanager
def demo_run(tmp_path: Path) -> Iterator[tuple[subprocess.Popen[bytes], set[int]]]:
    """`skyflock run demo` (3 agents, realtime) as a real process, handed over once its
    progress file exists or it has started five children (router, world, three agents) or two
    minutes passed; the parent and the children seen. Whatever still runs at the end is killed."""
    out = tmp_path / "run"
    argv = [sys.executable, "-m", "deploy.cli", "run", "demo", "--agents", "3"]
    argv += ["--clock", "realtime", "--quiet", "--no-plots", "--out", str(out)]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    parent = subprocess.Popen(argv, cwd=tmp_path, env=env, stderr=subprocess.PIPE)
    children: set[int] = set()
    try:
        deadline = time.monotonic() + 120.0
        while time.monotonic() < deadline and parent.poll() is None:
            children |= _children(parent.pid)
            if len(children) >= 5 and (out / "progress.json").exists():
                break
            time.sleep(0.2)
        yield parent, children
    finally:
        if parent.poll() is None:
            parent.kill()
            parent.wait()
        for pid in children:
            if not _gone(pid):
                os.kill(pid, signal.SIGKILL)


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT, signal.SIGHUP], ids=str)
def test_a_signalled_run_stops_every_process_it_started(
    sig: signal.Signals, tmp_path: Path
) -> None:
    """`skyflock run` as a real process; the signal goes to it alone, not to its group."""
    with demo_run(tmp_path) as (parent, children):
        assert parent.poll() is None, "the run ended before it was signalled"
        assert len(children) == 5, children  # router, world, three agents
        time.sleep(1.0)  # in flight
        parent.send_signal(sig)
        _, err = parent.communicate(timeout=30.0)
        assert parent.returncode == 128 + sig
        assert f"skyflock: stopped by {signal.Signals(sig).name}" in err.decode()
        assert [pid for pid in children if not _gone(pid)] == []


# --- ports -------------------------------------------------------------------------------------


@pytest.mark.parametrize("kind", [socket.SOCK_DGRAM, socket.SOCK_STREAM], ids=["udp", "tcp"])
def test_the_chooser_skips_a_port_in_use(kind: socket.SocketKind) -> None:
    with socket.socket(socket.AF_INET, kind) as taken:
        taken.bind(("127.0.0.1", 0))
        port = taken.getsockname()[1]
        for seed in range(8):  # every start point in the span
            base = free_ports(3, kind, span=(port - 2, port + 3), rng=random.Random(seed))
            assert port not in range(base, base + 3)
            assert base == port + 1  # the only block of three in the span without it


class _StartAt(random.Random):
    def __init__(self, offset: int) -> None:
        super().__init__(0)
        self.offset = offset

    def randrange(self, *args: object, **kwargs: object) -> int:
        return self.offset


def test_a_port_taken_in_the_default_range_is_skipped() -> None:
    """A MAVLink block whose second port is in use: the launcher's chooser moves past it."""
    lo, _ = default_span(4)
    base = free_udp_ports(4)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as taken:
        taken.bind(("127.0.0.1", base + 1))
        got = free_ports(4, rng=_StartAt(base - lo))
        assert got >= base + 2  # the first block that leaves the taken port out
        assert base + 1 not in range(got, got + 4)


def test_the_chooser_says_when_nothing_is_free() -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as taken:
        taken.bind(("127.0.0.1", 0))
        port = taken.getsockname()[1]
        with pytest.raises(PortError, match="no 2 consecutive free ports"):
            free_ports(2, span=(port - 1, port + 1))


def test_ports_are_chosen_outside_the_ephemeral_range() -> None:
    """The kernel gives ephemeral ports to any socket of any process of the run (the world's
    outgoing MAVLink sockets among them); a port chosen there could be taken before its use."""
    lo, hi = ephemeral_ports()
    for _ in range(20):
        base = free_udp_ports(10)
        assert not (lo <= base <= hi or lo <= base + 9 <= hi)
        assert not lo <= free_port() <= hi
    span = default_span(10)
    assert span[1] < lo or span[0] > hi


def test_a_router_whose_port_was_taken_starts_on_another(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as taken:
        taken.bind(("127.0.0.1", free_port()))  # bound, not listening: the router cannot bind
        busy = taken.getsockname()[1]
        free = free_port()
        ports = iter([busy, free])
        monkeypatch.setattr(launcher_module, "free_port", lambda: next(ports))
        run = Launcher(tmp_path / "s.json", 0, tmp_path)
        try:
            run._start_router()
            assert run.port == free and run.alive() == ["router"]
        finally:
            run.stop()
        assert run.alive() == []


def test_a_router_on_a_port_the_user_chose_is_not_moved(tmp_path: Path) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as taken:
        taken.bind(("127.0.0.1", free_port()))
        run = Launcher(tmp_path / "s.json", 0, tmp_path, port=taken.getsockname()[1])
        try:
            with pytest.raises(RouterExitedError):
                run._start_router()
        finally:
            run.stop()

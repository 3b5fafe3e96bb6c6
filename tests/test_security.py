"""A secured swarm's bus: `skyflock keys` writes the credentials, a real `skyflock router --secure`
process serves TLS with client certificates and access control, and real Zenoh sessions on
127.0.0.1 try what each identity may and may not do. A denied put is silent on the sender (Zenoh
drops it at the router), so every denial is tested as nothing reaching a subscriber, next to an
allowed message on the same session that does reach it."""

from __future__ import annotations

import json
import os
import stat
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from deploy.cli import main
from deploy.keys import add_agent, add_router, init_keys, revoke_agent
from deploy.launcher import wait_listening
from deploy.ports import free_port
from protocol.errors import ConfigError
from protocol.keys import Keys
from protocol.security import Manifest, access_control, client_profile, router_profile
from protocol.zenoh_bus import ZenohBus, zenoh_config

KEYS = Keys("sec")
SETTLE_S = 0.6  # declarations reaching the router and back, on a loaded host
WAIT_S = 10.0


@pytest.fixture(scope="module")
def creds(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("creds") / "swarm"
    init_keys(d, 5)
    return d


@pytest.fixture(scope="module")
def stranger(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("other") / "swarm"
    init_keys(d, 5)  # same names, another authority
    return d


def _router(creds: Path, out: Path, *extra: str) -> tuple[subprocess.Popen[bytes], str]:
    port = free_port()
    endpoint = f"tls/127.0.0.1:{port}"
    log = out / f"router-{port}.log"
    with open(log, "wb") as f:
        proc = subprocess.Popen(
            [sys.executable, "-m", "deploy.cli", "router", "--secure", str(creds)]
            + ["--listen", endpoint, *extra],
            stdout=f,
            stderr=subprocess.STDOUT,
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
        )
    try:
        wait_listening(proc, port, 30.0, log)
    except BaseException:
        proc.kill()
        proc.wait()
        raise
    return proc, endpoint


def _stop(proc: subprocess.Popen[bytes]) -> None:
    proc.terminate()
    try:
        proc.wait(10)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


@pytest.fixture(scope="module")
def router(creds: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    proc, endpoint = _router(creds, tmp_path_factory.mktemp("router"))
    yield endpoint
    _stop(proc)


def _bus(creds: Path, name: str, endpoint: str) -> ZenohBus:
    return ZenohBus([endpoint], secure=client_profile(creds, name))


def _open_quickly(conf: zenoh.Config) -> zenoh.Session:
    conf.insert_json5("connect/timeout_ms", "2000")
    return zenoh.open(conf)


def _received(sub, want: set[tuple[str, bytes]], timeout_s: float = WAIT_S) -> set:
    """What `sub` got, once everything in `want` is there (or the timeout), and a bit more."""
    got: set[tuple[str, bytes]] = set()
    deadline = time.monotonic() + timeout_s
    while not want <= got and time.monotonic() < deadline:
        got |= set(sub.drain())
        time.sleep(0.05)
    time.sleep(0.3)
    return got | set(sub.drain())


# --- credentials ---------------------------------------------------------------------------


def test_keys_init_writes_private_keys_0600_and_the_layout(tmp_path: Path) -> None:
    d = tmp_path / "swarm"
    m = init_keys(d, 3, ["10.0.0.1", "gcs.local"])
    assert m.agents == (0, 1, 2) and m.routers == {"router-0": ["10.0.0.1", "gcs.local"]}
    names = {"router-0", "world", "operator", "monitor", "agent-0", "agent-1", "agent-2"}
    assert {p.name for p in d.iterdir() if p.is_dir()} == names
    keys = [d / "ca-key.pem", *(d / n / "key.pem" for n in names)]
    assert all(stat.S_IMODE(k.stat().st_mode) == 0o600 for k in keys)
    assert stat.S_IMODE(d.stat().st_mode) == 0o700
    from cryptography import x509

    router_cert = x509.load_pem_x509_certificate((d / "router-0/cert.pem").read_bytes())
    san = router_cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert [str(a) for a in san.get_values_for_type(x509.IPAddress)] == ["10.0.0.1"]
    assert san.get_values_for_type(x509.DNSName) == ["gcs.local"]
    agent = x509.load_pem_x509_certificate((d / "agent-2/cert.pem").read_bytes())
    cn = agent.subject.get_attributes_for_oid(x509.oid.NameOID.COMMON_NAME)[0].value
    assert cn == "agent-2"


def test_keys_init_refuses_bad_input_with_the_field_named(tmp_path: Path) -> None:
    for n in (0, -1, True, 10**6):
        with pytest.raises(ConfigError, match="--agents"):
            init_keys(tmp_path / "a", n)  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="--router-address"):
        init_keys(tmp_path / "a", 2, ["not a host!"])
    init_keys(tmp_path / "a", 2)
    with pytest.raises(ConfigError, match="--force"):
        init_keys(tmp_path / "a", 2)
    old = (tmp_path / "a/ca.pem").read_bytes()
    init_keys(tmp_path / "a", 3, force=True)
    assert (tmp_path / "a/ca.pem").read_bytes() != old and (tmp_path / "a/agent-2").is_dir()
    other = tmp_path / "b"
    other.mkdir()
    (other / "notes.txt").write_text("mine")
    with pytest.raises(ConfigError, match="--force"):
        init_keys(other, 2, force=True)  # not a credentials directory: never deleted
    assert (other / "notes.txt").read_text() == "mine"


def test_the_cli_never_prints_a_private_key(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["keys", "init", str(tmp_path / "k"), "--agents", "2"]) == 0
    assert main(["keys", "add-agent", str(tmp_path / "k"), "2"]) == 0
    assert main(["keys", "init", str(tmp_path / "k"), "--agents", "0"]) == 2
    out = capsys.readouterr()
    assert "PRIVATE KEY" not in out.out + out.err
    assert "--agents: expected an int in 1..10000, got 0" in out.err


def test_add_agent_revoke_and_add_router_update_the_manifest(tmp_path: Path) -> None:
    d = tmp_path / "s"
    init_keys(d, 2)
    add_agent(d, 7)
    assert Manifest.load(d).agents == (0, 1, 7) and (d / "agent-7/key.pem").is_file()
    with pytest.raises(ConfigError, match="ID"):
        add_agent(d, 1)
    revoke_agent(d, 1)
    m = Manifest.load(d)
    assert (m.agents, m.revoked) == ((0, 7), (1,)) and not (d / "agent-1").exists()
    with pytest.raises(ConfigError, match="revoked"):
        add_agent(d, 1)
    assert add_router(d, ["127.0.0.1"]) == "router-1"
    assert set(Manifest.load(d).routers) == {"router-0", "router-1"}
    with pytest.raises(ConfigError, match="--secure"):
        client_profile(d, "agent-1")


def test_access_control_splits_publishing_ingress_from_delivery_egress() -> None:
    acl = access_control(Manifest(agents=(0, 3), revoked=(1,), routers={"router-0": []}))
    assert acl["default_permission"] == "deny" and acl["enabled"] is True
    rules = {r["id"]: r for r in acl["rules"]}
    for rid, rule in rules.items():
        if "put" in rule["messages"] and rid != "router-forward":
            assert rule["flows"] == (["egress"] if rid == "deliver" else ["ingress"]), rid
    assert rules["agent-3-publish"]["key_exprs"] == [
        "skyflock/*/peer/*/*/*/3",
        "skyflock/*/vehicle/3/cmd",
        "skyflock/*/monitor/3",
    ]
    assert "declare_subscriber" in rules["deliver"]["messages"]
    subjects = {s["id"] for s in acl["subjects"]}
    assert "agent-1" not in subjects and {"agent-0", "agent-3", "monitor"} <= subjects
    monitor_rules = {r for p in acl["policies"] if "monitor" in p["subjects"] for r in p["rules"]}
    assert monitor_rules == {"deliver", "subscribe"}


def test_a_secure_config_refuses_plain_endpoints(creds: Path) -> None:
    with pytest.raises(ConfigError, match="--connect"):
        zenoh_config(
            "client", connect=["tcp/127.0.0.1:7447"], secure=client_profile(creds, "world")
        )
    with pytest.raises(ConfigError, match="--listen"):
        zenoh_config("router", listen=["tcp/127.0.0.1:7447"], secure=router_profile(creds))


def test_run_refuses_secure_with_the_inproc_backend(
    creds: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["run", "demo", "--backend", "inproc", "--secure", str(creds)]) == 2
    assert "--secure" in capsys.readouterr().err


# --- a real secured router ------------------------------------------------------------------


def test_a_client_without_a_certificate_cannot_connect(creds: Path, router: str) -> None:
    conf = zenoh_config("client", connect=[router])
    conf.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(creds / "ca.pem")))
    with pytest.raises(Exception, match="connect"):
        _open_quickly(conf).close()  # TLS, trusting the router, but no client certificate
    plain = router.replace("tls/", "tcp/")
    with pytest.raises(Exception, match="connect"):
        _open_quickly(zenoh_config("client", connect=[plain])).close()


def test_a_certificate_from_another_authority_cannot_connect(stranger: Path, router: str) -> None:
    conf = zenoh_config("client", connect=[router], secure=client_profile(stranger, "agent-3"))
    with pytest.raises(Exception, match="connect"):
        _open_quickly(conf).close()


def test_agent_3_publishes_its_own_keys_only(creds: Path, router: str) -> None:
    world = _bus(creds, "world", router)
    agent = _bus(creds, "agent-3", router)
    try:
        sub = world.subscribe("skyflock/sec/**")
        watch = world.watch(KEYS.alive_all())
        time.sleep(SETTLE_S)
        forged = [
            (KEYS.peer((1, 2, 0), 4), b"forged broadcast"),
            (KEYS.vehicle_cmd(4), b"forged command"),
            (KEYS.monitor_agent(4), b"forged status"),
            (KEYS.vehicle_state(3), b"forged state"),
            (KEYS.mission(), b"a mission"),
            (KEYS.world_control(), b"stop the world"),
            (KEYS.operator_control(), b"land"),
        ]
        forged_token = agent.token(KEYS.alive(4))
        pub = agent.publisher(KEYS.peer((1, 2, 0), 4))  # a declared publisher, too
        for key, payload in forged:
            agent.put(key, payload)
        pub.put(b"forged through a publisher")
        own = {
            (KEYS.peer((-1, 0, 2), 3), b"mine"),
            (KEYS.vehicle_cmd(3), b"my command"),
            (KEYS.monitor_agent(3), b"my status"),
        }
        token = agent.token(KEYS.alive(3))
        for key, payload in sorted(own):
            agent.put(key, payload)
        got = _received(sub, own)
        assert got == own
        deadline = time.monotonic() + WAIT_S
        alive: list[tuple[str, bool]] = []
        while (KEYS.alive(3), True) not in alive and time.monotonic() < deadline:
            alive += watch.drain()
            time.sleep(0.05)
        time.sleep(0.3)
        alive += watch.drain()
        assert alive == [(KEYS.alive(3), True)]  # agent 4's token never shows
        token.close()
        forged_token.close()
        pub.close()
    finally:
        agent.close()
        world.close()


def test_only_the_operator_commands_and_only_the_world_controls(creds: Path, router: str) -> None:
    listener = _bus(creds, "agent-0", router)
    senders = {n: _bus(creds, n, router) for n in ("world", "operator", "monitor", "agent-3")}
    try:
        sub = listener.subscribe("skyflock/sec/**")
        time.sleep(SETTLE_S)
        for name, bus in senders.items():
            for key in (KEYS.mission(), KEYS.world_control(), KEYS.operator_control()):
                bus.put(key, name.encode())
        want = {
            (KEYS.world_control(), b"world"),
            (KEYS.mission(), b"operator"),
            (KEYS.operator_control(), b"operator"),
        }
        assert _received(sub, want) == want
    finally:
        for bus in senders.values():
            bus.close()
        listener.close()


def test_a_monitor_cannot_publish_at_all(creds: Path, router: str) -> None:
    listener = _bus(creds, "world", router)
    monitor = _bus(creds, "monitor", router)
    operator = _bus(creds, "operator", router)
    try:
        sub = listener.subscribe("skyflock/sec/**")
        watch = listener.watch("skyflock/sec/**")
        time.sleep(SETTLE_S)
        keys = [KEYS.peer((0, 0, 0), 1), KEYS.vehicle_cmd(1), KEYS.vehicle_state(1)]
        keys += [KEYS.monitor_agent(1), KEYS.mission(), KEYS.world_control(), "skyflock/x"]
        for key in keys:
            monitor.put(key, b"from a monitor")
        token = monitor.token(KEYS.alive(1))
        operator.put(KEYS.mission(), b"marker")
        assert _received(sub, {(KEYS.mission(), b"marker")}) == {(KEYS.mission(), b"marker")}
        assert watch.drain() == []
        token.close()
    finally:
        for bus in (monitor, operator, listener):
            bus.close()


def test_a_revoked_agent_connects_but_may_do_nothing(tmp_path: Path) -> None:
    d = tmp_path / "swarm"
    init_keys(d, 3)
    kept = tmp_path / "agent-2"
    kept.mkdir()
    for f in ("cert.pem", "key.pem"):  # what the lost aircraft still carries
        (kept / f).write_bytes((d / "agent-2" / f).read_bytes())
    revoke_agent(d, 2)
    (d / "agent-2").mkdir()
    for f in ("cert.pem", "key.pem"):
        (d / "agent-2" / f).write_bytes((kept / f).read_bytes())
    proc, endpoint = _router(d, tmp_path)
    try:
        listener = _bus(d, "world", endpoint)
        lost = _bus(d, "agent-2", endpoint)
        good = _bus(d, "agent-1", endpoint)
        try:
            sub = listener.subscribe("skyflock/sec/**")
            time.sleep(SETTLE_S)
            lost.put(KEYS.peer((0, 0, 0), 2), b"revoked")
            good.put(KEYS.peer((0, 0, 0), 1), b"kept")
            want = {(KEYS.peer((0, 0, 0), 1), b"kept")}
            assert _received(sub, want) == want
        finally:
            for bus in (lost, good, listener):
                bus.close()
    finally:
        _stop(proc)


def test_routers_each_with_their_certificate_mesh_and_a_foreign_router_cannot(
    tmp_path: Path, stranger: Path
) -> None:
    d = tmp_path / "swarm"
    init_keys(d, 2)
    assert add_router(d, ["127.0.0.1"]) == "router-1"
    first, a = _router(d, tmp_path)
    procs = [first]
    try:
        second, b = _router(d, tmp_path, "--name", "router-1", "--connect", a)
        procs.append(second)
        foreign, c = _router(stranger, tmp_path, "--connect", a)  # its own swarm's router-0
        procs.append(foreign)
        world = _bus(d, "world", a)
        agent = _bus(d, "agent-1", b)
        outsider = _bus(stranger, "agent-1", c)
        try:
            sub = world.subscribe("skyflock/sec/**")
            deadline = time.monotonic() + WAIT_S
            want = {(KEYS.peer((0, 0, 0), 1), b"through two routers")}
            got: set[tuple[str, bytes]] = set()
            while not want <= got and time.monotonic() < deadline:
                outsider.put(KEYS.peer((0, 0, 0), 1), b"from another swarm")
                agent.put(KEYS.peer((0, 0, 0), 1), b"through two routers")
                time.sleep(0.2)
                got |= set(sub.drain())
            assert got == want
        finally:
            for bus in (outsider, agent, world):
                bus.close()
    finally:
        for proc in procs:
            _stop(proc)


def test_a_client_trusts_a_router_only_at_the_addresses_its_certificate_names(
    tmp_path: Path,
) -> None:
    d = tmp_path / "swarm"
    init_keys(d, 1, ["10.0.0.9"])  # the router's certificate is not for 127.0.0.1
    proc, endpoint = _router(d, tmp_path)
    try:
        conf = zenoh_config("client", connect=[endpoint], secure=client_profile(d, "world"))
        with pytest.raises(Exception, match="connect"):
            _open_quickly(conf).close()
    finally:
        _stop(proc)


def test_skyflock_mission_secure_speaks_as_the_operator(creds: Path, router: str) -> None:
    listener = _bus(creds, "agent-0", router)
    try:
        sub = listener.subscribe(KEYS.control_all())
        time.sleep(SETTLE_S)
        net = ["--secure", str(creds), "--connect", router, "--swarm", "sec"]
        assert main(["mission", *net, "--land"]) == 0
        got = _received(sub, set(), timeout_s=0.0)
        assert [key for key, _ in got] == [KEYS.operator_control()]
        assert main(["monitor", *net, "--interval", "0.2", "--duration", "0.5"]) == 0
    finally:
        listener.close()

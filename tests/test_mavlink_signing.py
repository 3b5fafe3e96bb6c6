"""MAVLink 2 signing: key files, timestamps, and autopilots that refuse what is not signed.

The refusal tests put real MAVLink bytes on UDP on 127.0.0.1: the simulated autopilots (a
`Fleet` that requires signing, pumped by hand, its signing time on a `FakeClock`) against an
independent pymavlink ground station, signed with pymavlink's own code or not at all, and raw
datagrams for the replays. The flights: a `MavlinkVehicle` with the key flies the served
autopilots, and one with another key never hears its autopilot.
"""

from __future__ import annotations

import os
import socket
import stat
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402  (the test's own, independent ground station)

from agent.mavlink_vehicle import MavlinkVehicle, Phase  # noqa: E402
from agent.vehicle import VehicleError  # noqa: E402
from deploy.cli import main  # noqa: E402
from deploy.launcher import free_udp_ports  # noqa: E402
from protocol.clock import FakeClock, Pacing, SystemClock  # noqa: E402
from protocol.errors import ConfigError  # noqa: E402
from protocol.frames import GeodeticOrigin  # noqa: E402
from protocol.mavlink import COPTER_MODES, M, memory_pair, sign  # noqa: E402
from protocol.mavlink_signing import (  # noqa: E402
    EPOCH_2015_S,
    NEW_STREAM_WINDOW,
    MavlinkKey,
    key_from_passphrase,
    load_key,
    signing_timestamp,
    write_key,
)
from protocol.scenario import Scenario, VehicleConfig  # noqa: E402
from world.autopilot import Fleet, serve  # noqa: E402
from world.kinematics import VehicleLimits  # noqa: E402

ORIGIN = GeodeticOrigin(47.397742, 8.545594, 488.0)
KEY = MavlinkKey(bytes(range(32)))
OTHER = MavlinkKey(bytes(range(1, 33)))
GUIDED = COPTER_MODES["GUIDED"]
AP = M.MAV_COMP_ID_AUTOPILOT1


# The key file --------------------------------------------------------------------------------


def test_a_written_key_is_private_and_reads_back(tmp_path: Path) -> None:
    path = tmp_path / "mavlink.key"
    key = write_key(path)
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    text = path.read_text()
    assert len(text.strip()) == 64 and text.endswith("\n")
    assert load_key(path) == key
    with pytest.raises(ConfigError, match="a file that exists"):
        write_key(path)  # never overwritten by accident
    assert write_key(path, OTHER, force=True) == OTHER and load_key(path) == OTHER


def test_the_key_is_never_shown(tmp_path: Path) -> None:
    path = write_key(tmp_path / "k", KEY).source
    key = load_key(path)
    for text in (repr(key), str(key), f"{key}"):
        assert KEY.secret.hex() not in text and KEY.secret.hex()[:16] not in text
    assert key.fingerprint() in repr(key) and len(key.fingerprint()) == 8


@pytest.mark.parametrize(
    ("content", "mode", "complaint"),
    [
        ("ab" * 31 + "\n", 0o600, "got .62 characters"),
        ("ab" * 33, 0o600, "got .66 characters"),
        ("zz" + "ab" * 31, 0o600, "non-hex character 'z'"),
        ("ab" * 32, 0o644, "mode 0644"),
        ("ab" * 32, 0o640, "chmod 600"),
    ],
)
def test_a_bad_key_file_is_an_error_naming_the_file_and_the_fault(
    tmp_path: Path, content: str, mode: int, complaint: str
) -> None:
    path = tmp_path / "bad.key"
    path.write_text(content)
    path.chmod(mode)
    with pytest.raises(ConfigError, match=complaint) as err:
        load_key(path)
    assert "--mavlink-key" in str(err.value) and str(path) in str(err.value)


def test_a_missing_key_file_is_an_error_naming_it(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="No such file") as err:
        load_key(tmp_path / "absent.key")
    assert "absent.key" in str(err.value)


def test_the_passphrase_key_is_the_ground_stations_sha256() -> None:
    import hashlib

    key = key_from_passphrase("correct horse")
    assert key.secret == hashlib.sha256(b"correct horse").digest()


def test_skyflock_mavlink_key_writes_a_private_key(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "agent3.key"
    assert main(["mavlink-key", str(path)]) == 0
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    key = load_key(path)
    out = capsys.readouterr().out
    assert key.fingerprint() in out and key.secret.hex() not in out
    assert main(["mavlink-key", str(path)]) == 2  # exists: kept
    assert load_key(path) == key


def test_an_agent_with_a_bad_key_file_stops_before_flying(tmp_path: Path) -> None:
    path = tmp_path / "open.key"
    path.write_text("ab" * 32)
    path.chmod(0o644)
    argv = ["agent", "--id", "0", "demo", "--vehicle", "mavlink:udpin:127.0.0.1:1"]
    assert main([*argv, "--mavlink-key", str(path)]) == 2


# Timestamps ----------------------------------------------------------------------------------


def test_timestamps_count_10_us_since_2015_and_never_go_back() -> None:
    assert signing_timestamp(EPOCH_2015_S) == 0
    assert signing_timestamp(EPOCH_2015_S + 1.5) == 150_000
    clock = FakeClock(Pacing.REALTIME)
    a, b = memory_pair((1, AP), (1, M.MAV_COMP_ID_ONBOARD_COMPUTER))
    sa = sign(a, KEY, clock)
    sign(b, KEY, clock)
    frames: list[bytes] = []
    a.mav.set_send_callback(lambda m: frames.append(bytes(m.get_msgbuf())))

    def stamp(frame: bytes) -> int:
        return int.from_bytes(frame[-12:-6], "little")

    sent_at = []
    for _ in range(3):
        sent_at.append(signing_timestamp(clock.wall()))
        a.mav.heartbeat_send(2, 3, 0, 0, 4)
        clock.advance(0.5)
    # Each frame is stamped with the clock's time (so a restarted sender, whose clock has moved
    # on, starts above its old stamps); two frames at one instant differ by one.
    assert [stamp(f) for f in frames] == sent_at
    a.mav.heartbeat_send(2, 3, 0, 0, 4)
    a.mav.heartbeat_send(2, 3, 0, 0, 4)
    assert stamp(frames[-1]) == stamp(frames[-2]) + 1
    assert [m.get_type() for m in b.drain()] == ["HEARTBEAT"] * 5
    sa.clock = FakeClock(Pacing.REALTIME, start_s=0.0, wall_offset_s=clock.wall() - 100.0)
    a.mav.heartbeat_send(2, 3, 0, 0, 4)  # a clock set back: still newer than the last
    assert stamp(frames[-1]) == stamp(frames[-2]) + 1
    assert [m.get_type() for m in b.drain()] == ["HEARTBEAT"]


# The autopilots refuse what is not signed ------------------------------------------------------


class Station:
    """A pymavlink ground station on UDP, signing with pymavlink's own code (or not)."""

    def __init__(self, port: int, key: MavlinkKey | None, *, system: int = 245) -> None:
        self.conn = mavutil.mavlink_connection(
            f"udpin:127.0.0.1:{port}", source_system=system, source_component=190
        )
        self.frames: list[bytes] = []  # every frame sent, as it went on the wire
        if key is not None:
            self.conn.setup_signing(key.secret, sign_outgoing=True, link_id=7)
        self.conn.mav.set_send_callback(lambda m: self.frames.append(bytes(m.get_msgbuf())))
        self.seen: list[Any] = []

    def pump(self) -> None:
        while (m := self.conn.recv_msg()) is not None:
            if m.get_type() != "BAD_DATA":
                self.seen.append(m)

    def acks(self) -> list[tuple[int, int]]:
        return [(m.command, m.result) for m in self.seen if m.get_type() == "COMMAND_ACK"]

    def close(self) -> None:
        self.conn.close()


class Rig:
    """One ArduPilot-like autopilot requiring signing, on UDP, pumped by hand."""

    def __init__(self, flavour: str = "ardupilot") -> None:
        self.port = free_udp_ports(1)
        # The signing time: today's (the station signs with pymavlink's, from the host clock,
        # and takes no stream over a minute behind it), then on the fake clock.
        self.clock = FakeClock(Pacing.REALTIME, start_s=0.0, wall_offset_s=time.time())
        self.fleet = Fleet.udp(
            [flavour],
            [self.port],
            ORIGIN,
            np.zeros((1, 3)),
            sensor_range_m=15.0,
            key=KEY,
            clock=self.clock,
        )
        self.ap = self.fleet.autopilots[0]
        self.pos = np.zeros((1, 3))
        self.t = 0.0
        self.stations: list[Station] = []

    def station(self, key: MavlinkKey | None) -> Station:
        st = Station(self.port, key)
        self.stations.append(st)
        return st

    @property
    def address(self) -> tuple[str, int]:
        """Where the autopilot's socket receives (its own port)."""
        link: Any = self.fleet.links[0]
        return ("127.0.0.1", int(link.conn.port.getsockname()[1]))

    def step(self, settle_s: float = 0.05) -> None:
        """Let datagrams land, then one pump and one telemetry pass, and collect the replies."""
        time.sleep(settle_s)
        self.t += 0.05
        self.clock.advance(0.05)
        self.fleet.pump(self.t, self.pos)
        n, o = len(self.fleet), self.pos.shape[0]
        self.fleet.telemetry(
            self.t,
            self.pos,
            np.zeros_like(self.pos),
            np.zeros((n, 0, 3)),
            np.zeros((n, 0), dtype=np.bool_),
            lambda i: np.full(72, np.inf),
        )
        assert o == n
        time.sleep(settle_s)
        for st in self.stations:
            st.pump()

    def close(self) -> None:
        for st in self.stations:
            st.close()
        self.fleet.close()


@pytest.fixture
def rig() -> Iterator[Rig]:
    r = Rig()
    try:
        yield r
    finally:
        r.close()


def _orders(st: Station) -> None:
    """What a stranger would send to fly the vehicle: mode, arm, takeoff, setpoint, a
    parameter, a fence upload, SET_MODE."""
    mav = st.conn.mav
    mav.command_long_send(1, AP, M.MAV_CMD_DO_SET_MODE, 0, 1, GUIDED, 0, 0, 0, 0, 0)
    mav.command_long_send(1, AP, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
    mav.command_long_send(1, AP, M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0, 10)
    mav.set_position_target_local_ned_send(
        0, 1, AP, M.MAV_FRAME_LOCAL_NED, 3527, 0, 0, 0, 5, 0, -2, 0, 0, 0, 0, 0
    )
    mav.param_set_send(1, AP, b"FENCE_ENABLE", 0, M.MAV_PARAM_TYPE_REAL32)
    mav.mission_count_send(1, AP, 1, M.MAV_MISSION_TYPE_FENCE)
    mav.set_mode_send(1, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, GUIDED)


def test_unsigned_commands_are_refused_and_counted(rig: Rig) -> None:
    st = rig.station(None)
    rig.step()  # the autopilot's heartbeat reaches the station: it knows the station's port
    hb = next(m for m in st.seen if m.get_type() == "HEARTBEAT")
    assert hb.get_signed() is False  # the station has no key; it reads, it cannot check
    assert hb._header.incompat_flags & M.MAVLINK_IFLAG_SIGNED  # but it went out signed
    mode = rig.ap.custom_mode
    _orders(st)
    for _ in range(3):
        rig.step()
    assert st.acks() == []  # no answer at all, as ArduPilot and PX4 do
    assert not rig.ap.armed and rig.ap.custom_mode == mode and rig.ap.setpoint_enu is None
    assert rig.ap.counts["refused_unsigned"] == 7
    assert rig.ap.counts.get("setpoints", 0) == 0


def test_commands_signed_with_another_key_are_refused(rig: Rig) -> None:
    st = rig.station(OTHER)
    rig.step()
    _orders(st)
    for _ in range(3):
        rig.step()
    assert st.acks() == [] and not rig.ap.armed
    assert rig.ap.counts["refused_bad_signature"] == 7
    assert "refused_unsigned" not in rig.ap.counts


def test_signed_commands_are_obeyed_and_answered_signed(rig: Rig) -> None:
    st = rig.station(KEY)
    rig.step()
    mav = st.conn.mav
    mav.command_long_send(1, AP, M.MAV_CMD_DO_SET_MODE, 0, 1, GUIDED, 0, 0, 0, 0, 0)
    rig.step()
    mav.command_long_send(1, AP, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
    rig.step()
    assert st.acks() == [
        (M.MAV_CMD_DO_SET_MODE, M.MAV_RESULT_ACCEPTED),
        (M.MAV_CMD_COMPONENT_ARM_DISARM, M.MAV_RESULT_ACCEPTED),
    ]
    assert rig.ap.armed and rig.ap.custom_mode == GUIDED
    # pymavlink's own check verified the autopilot's signatures.
    assert all(m.get_signed() for m in st.seen)
    assert st.conn.mav.signing.goodsig_count == len(st.seen) > 0
    assert not any(k.startswith("refused") for k in rig.ap.counts)


def test_a_replayed_signed_command_is_refused(rig: Rig) -> None:
    """A captured, correctly signed ARM replayed after a DISARM: its timestamp is not newer
    than the stream's last, so it is refused; the vehicle stays disarmed."""
    st = rig.station(KEY)
    rig.step()
    mav = st.conn.mav
    mav.command_long_send(1, AP, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
    arm = st.frames[-1]
    rig.step()
    assert rig.ap.armed
    mav.command_long_send(1, AP, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 0, 0, 0, 0, 0, 0)
    rig.step()
    assert not rig.ap.armed
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as raw:
        raw.sendto(arm, rig.address)
        rig.step()
    assert not rig.ap.armed
    assert rig.ap.counts["refused_replay"] == 1
    assert len(st.acks()) == 2


def test_an_old_signed_command_on_a_new_stream_is_refused() -> None:
    """A signed command captured more than a minute ago, sent to an autopilot that has not
    heard that stream since (here: a fresh one): refused as stale; a fresh one is taken."""
    first = Rig()
    try:
        st = first.station(KEY)
        first.step()
        st.conn.mav.command_long_send(1, AP, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
        arm = st.frames[-1]
        first.step()
        assert first.ap.armed
    finally:
        first.close()
    later = Rig()
    try:
        # The new autopilot's signing clock is 61 s past the captured frame's stamp.
        stamp = int.from_bytes(arm[-12:-6], "little")
        later.clock.advance((stamp + NEW_STREAM_WINDOW) / 1e5 + EPOCH_2015_S - later.clock.wall())
        later.clock.advance(1.0)
        later.step()  # its first telemetry: its socket is bound
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as raw:
            raw.sendto(arm, later.address)
            later.step()
        assert not later.ap.armed and later.ap.counts["refused_stale"] == 1
    finally:
        later.close()


def test_a_forged_frame_stamped_far_ahead_does_not_lock_the_stream_out(rig: Rig) -> None:
    """A frame with the station's stream ids and the largest timestamp, but the wrong key:
    refused, and the station's next signed command is still taken (the signature is checked
    before the stream moves on)."""
    st = rig.station(KEY)
    rig.step()
    forger = M.MAVLink(None, srcSystem=245, srcComponent=190)
    forger.signing.secret_key = OTHER.secret
    forger.signing.link_id = 7
    forger.signing.sign_outgoing = True
    forger.signing.timestamp = (1 << 48) - 2
    msg = forger.command_long_encode(1, AP, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as raw:
        raw.sendto(msg.pack(forger), rig.address)
        rig.step()
    assert not rig.ap.armed and rig.ap.counts["refused_bad_signature"] == 1
    st.conn.mav.command_long_send(1, AP, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
    rig.step()
    assert rig.ap.armed


@pytest.mark.parametrize(("flavour", "refused"), [("ardupilot", 2), ("px4", 1)])
def test_what_each_autopilot_takes_unsigned(flavour: str, refused: int) -> None:
    """Radio status, from radios that cannot sign, both take; PX4 (v1.18) takes heartbeats
    too; neither takes an unsigned command."""
    rig = Rig(flavour)
    try:
        st = rig.station(None)
        rig.step()
        st.conn.mav.radio_status_send(200, 190, 100, 10, 10, 0, 0)
        st.conn.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        st.conn.mav.command_long_send(1, AP, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
        rig.step()
        assert rig.ap.counts["refused_unsigned"] == refused and not rig.ap.armed
    finally:
        rig.close()


# Flights ---------------------------------------------------------------------------------------


def _scenario() -> Scenario:
    from dataclasses import replace

    s = Scenario()
    m = replace(s.mavlink, origin_lat_deg=47.397742, origin_lon_deg=8.545594, origin_alt_m=488.0)
    return replace(s, agents=replace(s.agents, start_centre_m=(0.0, 0.0, 6.0)), mavlink=m)


@contextmanager
def served(flavours: list[str]) -> Iterator[tuple[Fleet, list[int]]]:
    base = free_udp_ports(len(flavours))
    ports = [base + i for i in range(len(flavours))]
    homes = np.array([[10.0 * i, 0.0, 0.0] for i in range(len(flavours))])
    clock = SystemClock(Pacing.REALTIME)
    fleet = Fleet.udp(flavours, ports, ORIGIN, homes, sensor_range_m=15.0, key=KEY, clock=clock)
    stop = threading.Event()
    limits = VehicleLimits.from_config(VehicleConfig())
    th = threading.Thread(
        target=serve, args=(fleet, limits, 0.02, stop), kwargs={"clock": clock}, daemon=True
    )
    th.start()
    try:
        yield fleet, ports
    finally:
        stop.set()
        th.join(5.0)
        fleet.close()


def _prepare(v: MavlinkVehicle) -> Callable[[], None]:
    return lambda: v.prepare(lambda: None, lambda: True)


def test_a_signed_agent_flies_autopilots_that_require_signing() -> None:
    """Signing on both sides: both flavours' preflight (telemetry set-up, fence read, arm,
    take-off) and velocity setpoints, with nothing refused on either side."""
    clock = SystemClock(Pacing.REALTIME)
    with served(["ardupilot", "px4"]) as (fleet, ports):
        vs = [
            MavlinkVehicle(f"udpin:127.0.0.1:{ports[i]}", i, _scenario(), clock=clock, key=KEY)
            for i in range(2)
        ]
        try:
            threads = [threading.Thread(target=_prepare(v)) for v in vs]
            for t in threads:
                t.start()
            for t in threads:
                t.join(40.0)
            for i, v in enumerate(vs):
                assert v.phase is Phase.FLYING and v.status == "ok", v.phase
                ap = fleet.autopilots[i]
                assert ap.armed and not ap.landed
                assert not any(k.startswith("refused") for k in ap.counts), ap.counts
                assert v.signing_refused == {}
                assert v.link.signing is not None and v.link.signing.accepted > 0
        finally:
            for v in vs:
                v.close()


def test_an_agent_with_another_key_never_hears_its_autopilot() -> None:
    """The autopilot's signed telemetry fails the agent's check, and the agent's frames (its
    heartbeats: it sends nothing else before it hears its autopilot) fail the autopilot's: no
    heartbeat is ever taken, the error says why, the vehicle never arms."""
    clock = SystemClock(Pacing.REALTIME)
    with served(["ardupilot"]) as (fleet, ports):
        v = MavlinkVehicle(
            f"udpin:127.0.0.1:{ports[0]}",
            0,
            _scenario(),
            clock=clock,
            key=OTHER,
            heartbeat_timeout_s=1.5,
        )
        try:
            with pytest.raises(VehicleError, match="no heartbeat.*refused by signing.*bad_sig"):
                v.prepare(lambda: None, lambda: True)
            assert v.signing_refused.get("bad_signature", 0) > 0
            time.sleep(0.1)
            assert fleet.autopilots[0].counts.get("refused_bad_signature", 0) > 0
            assert fleet.autopilots[0].custom_mode == COPTER_MODES["STABILIZE"]
            assert not fleet.autopilots[0].armed
        finally:
            v.close()

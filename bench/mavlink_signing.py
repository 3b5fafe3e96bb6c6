"""What MAVLink 2 signing costs per message: packing (and signing) and parsing (and verifying).

Run: python bench/mavlink_signing.py [--packets 1000] [--repeats 100]
For the messages an agent and its autopilot exchange every tick (the agent's velocity setpoint,
SET_POSITION_TARGET_LOCAL_NED; the autopilot's LOCAL_POSITION_NED; a HEARTBEAT), it times
batches of `--packets` packs through pymavlink with and without `protocol.mavlink_signing`
attached, and as many parses of those frames (each with a newer timestamp, as a live link has),
with and without the check, and prints the CPU time (this thread's, so a busy host's other work
is not counted) per packet, in microseconds, of the best of `--repeats` batches, and the size
with the signature's 13 bytes. One core, this process, nothing on the network: the CPU cost
alone. Nothing here is a test.
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from collections.abc import Callable
from typing import Any

from protocol.clock import SystemClock
from protocol.mavlink import VELOCITY_TYPE_MASK, M
from protocol.mavlink_signing import LinkSigning, MavlinkKey

KEY = MavlinkKey(os.urandom(32), "bench")


class _Sink:
    def write(self, data: bytes) -> None:
        pass


def _mav(signed: bool, system: int = 1) -> Any:
    mav = M.MAVLink(_Sink(), srcSystem=system, srcComponent=191)
    mav.robust_parsing = True
    if signed:
        LinkSigning.attach([mav], KEY, SystemClock())
    return mav


MESSAGES: dict[str, Callable[[Any], Any]] = {
    "SET_POSITION_TARGET_LOCAL_NED": lambda m: m.set_position_target_local_ned_encode(
        123456,
        1,
        1,
        M.MAV_FRAME_LOCAL_NED,
        VELOCITY_TYPE_MASK,
        0,
        0,
        0,
        1.5,
        -0.5,
        0.2,
        0,
        0,
        0,
        0,
        0,
    ),
    "LOCAL_POSITION_NED": lambda m: m.local_position_ned_encode(
        123456, 10.0, 5.0, -8.0, 1.0, 0.5, 0.0
    ),
    "HEARTBEAT": lambda m: m.heartbeat_encode(2, 3, 0, 0, 4),
}


def _best(run: Callable[[], None], n: int, repeats: int) -> float:
    best = float("inf")
    for _ in range(repeats):
        t0 = time.thread_time()
        run()
        best = min(best, time.thread_time() - t0)
    return best / n * 1e6


def bench(name: str, n: int, repeats: int) -> dict[str, float]:
    out: dict[str, float] = {}
    for signed in (False, True):
        tx = _mav(signed)
        msg = MESSAGES[name](tx)

        def pack(tx: Any = tx, msg: Any = msg) -> None:
            for _ in range(n):
                tx.send(msg)

        out["pack_signed" if signed else "pack"] = _best(pack, n, repeats)
        frames = [bytes(msg.pack(tx)) for _ in range(n)]

        def parse(frames: list[bytes] = frames, signed: bool = signed) -> None:
            rx = _mav(signed, system=2)  # a fresh receiver: every stream new, then newer
            for f in frames:
                m = rx.parse_char(f)
                assert m is not None and m.get_type() != "BAD_DATA", m

        out["parse_verified" if signed else "parse"] = _best(parse, n, repeats)
        out["bytes_signed" if signed else "bytes"] = float(len(frames[0]))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--packets", type=int, default=1000)
    ap.add_argument("--repeats", type=int, default=100)
    args = ap.parse_args()
    print(f"{platform.python_implementation()} {platform.python_version()}, {platform.machine()}")
    print(f"batches of {args.packets} packets, best of {args.repeats}; CPU microseconds per packet")
    head = f"{'message':<32} {'pack':>6} {'+sign':>6} {'parse':>6} {'+verify':>8} {'bytes':>9}"
    print(head)
    for name in MESSAGES:
        r = bench(name, args.packets, args.repeats)
        print(
            f"{name:<32} {r['pack']:6.1f} {r['pack_signed'] - r['pack']:+6.1f} "
            f"{r['parse']:6.1f} {r['parse_verified'] - r['parse']:+8.1f} "
            f"{r['bytes']:4.0f}->{r['bytes_signed']:.0f}"
        )


if __name__ == "__main__":
    main()

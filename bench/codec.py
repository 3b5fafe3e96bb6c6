"""Decode and encode time of one AgentBroadcast, microseconds per message.

Run: python bench/codec.py [--number 20000] [--repeat 5]
Prints the best of `repeat` runs of `number` calls each (the machine's other load only adds).
"""

from __future__ import annotations

import argparse
import timeit

from protocol.messages import AgentBroadcast, decode, encode

BROADCAST = AgentBroadcast(
    sender=3,
    seq=41,
    tick=7,
    stamp_s=1.25,
    pos_m=(1.0, -2.5, 10.0),
    vel_m_s=(0.5, 0.0, -0.25),
    error_m=(0.125, 0.0, 0.0),
    centre_m=(4.0, 5.0, 10.0),
    heading_rad=0.75,
    mode=1,
    structure_ok=True,
    formed=False,
    status="ok",
    obstacles=((2, 3.0, 4.0, 5.0),),
)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--number", type=int, default=20000)
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    data = encode(BROADCAST)
    n = args.number
    dec = min(timeit.repeat(lambda: decode(data, AgentBroadcast), number=n, repeat=args.repeat))
    enc = min(timeit.repeat(lambda: encode(BROADCAST), number=n, repeat=args.repeat))
    print(f"decode {dec / n * 1e6:.2f} us/message, encode {enc / n * 1e6:.2f} us/message")
    print(f"({len(data)} bytes a message)")


if __name__ == "__main__":
    main()

"""Link impairment over arrays of (sender, receiver) pairs: the decisions of
`protocol.impairment.LinkImpairment`, exactly, for a whole broadcast at once.

The in-process runner delivers one broadcast per agent per tick, every agent's with the same
sequence number, to every receiver within the radius. This module makes, with numpy over the
pairs, the same decisions the receive path makes one message at a time: the same splitmix64
hashes of (seed, sender, receiver, seq) (`protocol.impairment` documents them), the same loss
rule, the same jitter. Pure: numpy and the standard library; no clock, no transport.

Bursty loss (Gilbert-Elliott) has state per directed link. Here it is an (N, N) array of the
chain's state for every link among the N ids, stepped once per sequence number (anchors
included), so a pair that comes into the radius late gets the same answer as a receiver that
heard every message of the link. Sequence numbers must not go backwards (`decide` refuses).
"""

from __future__ import annotations

import numpy as np

from protocol import impairment as single
from protocol.scenario import CommsConfig

__all__ = ["BatchImpairment", "hash_uniform_array", "link_keys", "splitmix64_array"]

_GOLDEN_GAMMA = np.uint64(0x9E3779B97F4A7C15)
_MUL1 = np.uint64(0xBF58476D1CE4E5B9)
_MUL2 = np.uint64(0x94D049BB133111EB)
_TO_UNIT = 2.0**-53


def _u64(x: np.ndarray | int) -> np.ndarray:
    """`x` as uint64, negative ints wrapped modulo 2**64 (as `& (2**64 - 1)` does)."""
    a = np.asarray(x)
    if a.dtype == np.uint64:
        return a
    if a.dtype.kind in "iu":
        return a.astype(np.int64).astype(np.uint64)
    return np.asarray(np.asarray(x, dtype=object) & ((1 << 64) - 1), dtype=np.uint64)


def splitmix64_array(x: np.ndarray) -> np.ndarray:
    """`protocol.impairment.splitmix64` element-wise on uint64 arrays."""
    with np.errstate(over="ignore"):
        z = _u64(x) + _GOLDEN_GAMMA
        z = (z ^ (z >> np.uint64(30))) * _MUL1
        z = (z ^ (z >> np.uint64(27))) * _MUL2
        return z ^ (z >> np.uint64(31))


def link_keys(seed: int, senders: np.ndarray, receivers: np.ndarray) -> np.ndarray:
    """`protocol.impairment.link_key` for each (sender, receiver), broadcasting."""
    s = np.array([single.splitmix64(seed)], dtype=np.uint64)
    return splitmix64_array(splitmix64_array(s ^ _u64(senders)) ^ _u64(receivers))


def hash_uniform_array(keys: np.ndarray, seq: np.ndarray | int, stream: int) -> np.ndarray:
    """`protocol.impairment.hash_uniform` element-wise: uniforms in [0, 1)."""
    h = splitmix64_array(splitmix64_array(_u64(keys) ^ _u64(seq)) ^ np.uint64(stream))
    return (h >> np.uint64(11)).astype(np.float64) * _TO_UNIT


class BatchImpairment:
    """The impairment of `cfg` among agents `ids` (sender and receiver ids are these)."""

    def __init__(self, cfg: CommsConfig, seed: int, ids: np.ndarray) -> None:
        self._one = single.LinkImpairment.from_config(cfg, seed)  # validates like the receive path
        self._latency_s = cfg.latency_ms / 1000.0
        self._jitter_s = cfg.jitter_ms / 1000.0
        self._dropout = float(cfg.dropout)
        self._bursty = self._one.bursty
        self._r = 1.0 / cfg.burst if self._bursty else 1.0
        self._p = self._dropout * self._r / (1.0 - self._dropout) if self._bursty else 0.0
        ids = np.asarray(ids, dtype=np.int64)
        self._keys = link_keys(seed, ids[:, None], ids[None, :])  # [sender row, receiver row]
        self._bad = np.zeros(self._keys.shape, dtype=np.bool_)
        self._seq: int | None = None  # the seq the chain state `_bad` belongs to

    @property
    def enabled(self) -> bool:
        return self._one.enabled

    def decide(self, receivers: np.ndarray, senders: np.ndarray, seq: int) -> np.ndarray:
        """Delay in seconds of message `seq` from each of `senders` (rows of `ids`) to each of
        `receivers` (rows), NaN where it is lost; as `LinkImpairment.decide` would answer."""
        receivers = np.asarray(receivers, dtype=np.int64)
        senders = np.asarray(senders, dtype=np.int64)
        n = int(seq)
        delay = np.full(receivers.shape, self._latency_s, dtype=np.float64)
        if not self.enabled:
            return np.zeros(receivers.shape, dtype=np.float64)
        keys = self._keys[senders, receivers]
        if self._dropout > 0:
            if self._bursty:
                self._step_to(n)
                lost = self._bad[senders, receivers]
            else:
                lost = hash_uniform_array(keys, n, single._LOSS) < self._dropout
        else:
            lost = np.zeros(receivers.shape, dtype=np.bool_)
        if self._jitter_s > 0:
            delay = self._latency_s + self._jitter_s * hash_uniform_array(keys, n, single._JITTER)
        return np.where(lost, np.nan, delay)

    def _step_to(self, seq: int) -> None:
        """Advance every link's chain to `seq` (from its anchor if it is far ahead)."""
        if self._seq is not None and seq < self._seq:
            raise ValueError(f"sequence numbers go backwards: {seq} after {self._seq}")
        if self._seq is None or seq - self._seq > single.ANCHOR_EVERY:
            first = seq - seq % single.ANCHOR_EVERY
        else:
            first = self._seq + 1
        d, p, stay_bad = self._dropout, self._p, 1.0 - self._r
        for k in range(first, seq + 1):
            if k % single.ANCHOR_EVERY == 0:
                self._bad = hash_uniform_array(self._keys, k, single._STATE) < d
            else:
                u = hash_uniform_array(self._keys, k, single._CHAIN)
                self._bad = np.where(self._bad, u < stay_bad, u < p)
        self._seq = seq

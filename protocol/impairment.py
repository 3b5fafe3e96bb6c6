"""Link impairment in each agent's receive path: fixed latency, jitter, independent or bursty loss.

This module owns the rules that decide whether a received message is dropped and how long it is
held back, and the delay heap that releases it when due. It is pure: stdlib only, no transport, no
clock (every call takes `now_s`, seconds on the caller's clock), no logging. It must not import
zenoh, `agent`, `world` or `deploy`. Zenoh has no loss or delay injection and netem is unavailable,
so the same code runs on the simulated and on the real links (docs/architecture.md, "Impairment").

Reproducibility: every decision is a pure function of (seed, sender, receiver, seq), whatever the
arrival order, gaps or duplicates. Uniforms in [0, 1) come from splitmix64 (Steele, Lea, Flood
2014), computed on Python ints masked to 64 bits (negative ids wrap modulo 2**64):

    link = sm(sm(sm(seed) ^ sender) ^ receiver)      # once per directed link, cached
    u(seq, stream) = (sm(sm(link ^ seq) ^ stream) >> 11) * 2**-53

with `sm(x)` the splitmix64 output for state `x` (add the golden gamma, then the finaliser) and
`stream` a small constant per use (loss, jitter, chain state). No numpy Generator per message.

Delay: `latency_ms + jitter_ms * u`, i.e. jitter is uniform in [0, jitter_ms] and never negative;
two messages can swap order when the jitter exceeds their spacing, as on a real network.

Loss, `dropout` d, `burst` B (messages):
- B <= 1: independent, each message lost with probability d.
- B > 1: Gilbert-Elliott per directed link: the bad state loses every message, the good state
  none; P(bad -> good) r = 1 / B (mean burst B), P(good -> bad) p = d r / (1 - d), so the
  long-run loss fraction is p / (p + r) = d. p <= 1 requires d <= B / (1 + B)
  (`protocol.limits.max_bursty_dropout`, checked by the scenario schema).
  The chain is stepped once per sequence number in order, skipped numbers included, so the
  outcome for seq n does not depend on which other messages arrived. To bound the work for a link
  first seen at a large seq, the chain restarts from its stationary law (bad with probability d)
  at every multiple of `ANCHOR_EVERY`: the loss fraction stays exact, a burst is cut there with
  probability about B / ANCHOR_EVERY. A late message within the last `_WINDOW` seqs of a link is
  answered from a cache, an older one by recomputing from its anchor (at most `ANCHOR_EVERY`
  steps); both give the same answer as in-order arrival.
"""

from __future__ import annotations

import heapq
import itertools
from typing import Generic, TypeVar

from protocol.scenario import CommsConfig
from protocol.scenario_check import check_section

__all__ = [
    "ANCHOR_EVERY",
    "IMPAIRMENT_FIELDS",
    "DelayLine",
    "ImpairedInbox",
    "LinkImpairment",
    "hash_uniform",
    "impairing_fields",
    "link_key",
    "splitmix64",
]

# The `[comms]` fields of link impairment (each `skyflock run` flag is the name with dashes).
IMPAIRMENT_FIELDS = ("latency_ms", "jitter_ms", "dropout", "burst")

T = TypeVar("T")

_M64 = (1 << 64) - 1
_GOLDEN_GAMMA = 0x9E3779B97F4A7C15
_TO_UNIT = 2.0**-53

# Streams: one constant per use of a message's hash, so loss and jitter are independent.
_LOSS = 1
_JITTER = 2
_CHAIN = 3
_STATE = 4

ANCHOR_EVERY = 1024  # seqs; the Gilbert-Elliott chain restarts from its stationary law here
_WINDOW = 256  # seqs of chain state kept per link for late messages
_WINDOW_MASK = (1 << _WINDOW) - 1

_PATH = "scenario.comms"


def splitmix64(x: int) -> int:
    """The splitmix64 output for state `x` (any int, taken modulo 2**64): an int in [0, 2**64)."""
    z = (x + _GOLDEN_GAMMA) & _M64
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & _M64
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & _M64
    return z ^ (z >> 31)


def link_key(seed: int, sender: int, receiver: int) -> int:
    """The 64-bit key of the directed link sender -> receiver under `seed`."""
    return splitmix64(splitmix64(splitmix64(seed & _M64) ^ (sender & _M64)) ^ (receiver & _M64))


def hash_uniform(key: int, seq: int, stream: int) -> float:
    """A uniform in [0, 1) (53 bits) for message `seq` on the link `key`, one per `stream`."""
    return (splitmix64(splitmix64(key ^ (seq & _M64)) ^ stream) >> 11) * _TO_UNIT


class _Link:
    """Gilbert-Elliott state of one directed link: bit i of `history` is 1 if seq `last - i` was
    in the bad state (bit 0 is `last` itself); the lowest `depth` bits are known."""

    __slots__ = ("depth", "history", "key", "last")

    def __init__(self, key: int) -> None:
        self.key = key
        self.last = 0
        self.history = 0
        self.depth = 0


class LinkImpairment:
    """Decides, per received message, drop or delay; see the module docstring for the rules.

    One instance may serve any number of receivers; it keeps a little state per directed link
    (a cache: the decisions do not depend on it).
    """

    def __init__(
        self,
        seed: int,
        latency_ms: float = 0.0,
        jitter_ms: float = 0.0,
        dropout: float = 0.0,
        burst: float = 0.0,
    ) -> None:
        cfg = CommsConfig(latency_ms=latency_ms, jitter_ms=jitter_ms, dropout=dropout, burst=burst)
        check_section(cfg, _PATH)  # the schema's rules (and its Gilbert-Elliott bound)
        self._seed = int(seed)
        self._latency_s = latency_ms / 1000.0
        self._jitter_s = jitter_ms / 1000.0
        self._dropout = float(dropout)
        self._bursty = burst > 1 and dropout > 0
        self._r = 1.0 / burst if self._bursty else 1.0
        self._p = dropout * self._r / (1.0 - dropout) if self._bursty else 0.0
        self._enabled = bool(impairing_fields(cfg))
        self._keys: dict[tuple[int, int], int] = {}
        self._links: dict[tuple[int, int], _Link] = {}

    @classmethod
    def from_config(cls, cfg: CommsConfig, seed: int) -> LinkImpairment:
        """The impairment a scenario's `comms` table asks for; `seed` is usually the scenario's."""
        return cls(seed, cfg.latency_ms, cfg.jitter_ms, cfg.dropout, cfg.burst)

    @property
    def enabled(self) -> bool:
        """False when nothing is impaired: `decide` then returns 0.0 for every message."""
        return self._enabled

    @property
    def bursty(self) -> bool:
        """True when loss follows the Gilbert-Elliott chain (burst > 1 and dropout > 0)."""
        return self._bursty

    def decide(self, sender: int, receiver: int, seq: int) -> float | None:
        """None if message `seq` from `sender` to `receiver` is lost, else its delay in seconds."""
        if not self._enabled:
            return 0.0
        link = (int(sender), int(receiver))
        n = int(seq)
        if self._dropout > 0:
            lost = self._lost_bursty(link, n) if self._bursty else self._lost_independent(link, n)
            if lost:
                return None
        if self._jitter_s > 0:
            return self._latency_s + self._jitter_s * hash_uniform(self._key(link), n, _JITTER)
        return self._latency_s

    def _key(self, link: tuple[int, int]) -> int:
        key = self._keys.get(link)
        if key is None:
            key = self._keys[link] = link_key(self._seed, *link)
        return key

    def _lost_independent(self, link: tuple[int, int], seq: int) -> bool:
        return hash_uniform(self._key(link), seq, _LOSS) < self._dropout

    def _lost_bursty(self, link: tuple[int, int], seq: int) -> bool:
        state = self._links.get(link)
        if state is None:
            state = self._links[link] = _Link(self._key(link))
            self._restart(state, seq)
            return bool(state.history & 1)
        ahead = seq - state.last
        if ahead > ANCHOR_EVERY:
            self._restart(state, seq)  # cheaper than stepping through the gap; same answer
        elif ahead > 0:
            state.history = self._walk(state.key, state.last + 1, seq, state.history)
            state.last = seq
            state.depth = min(state.depth + ahead, _WINDOW)
        elif -ahead < state.depth:
            return bool((state.history >> -ahead) & 1)
        else:  # older than the cache: recompute, leave the link's state alone
            return bool(self._walk(state.key, _anchor(seq), seq, 0) & 1)
        return bool(state.history & 1)

    def _restart(self, state: _Link, seq: int) -> None:
        first = _anchor(seq)
        state.history = self._walk(state.key, first, seq, 0)
        state.last = seq
        state.depth = min(seq - first + 1, _WINDOW)

    def _walk(self, key: int, first: int, last: int, history: int) -> int:
        """Step the chain through seqs first..last (inclusive) from the state in bit 0 of
        `history`; returns the history shifted by one bit per step."""
        bad = bool(history & 1)
        d, p, stay_bad = self._dropout, self._p, 1.0 - self._r
        for n in range(first, last + 1):
            if n % ANCHOR_EVERY == 0:
                bad = hash_uniform(key, n, _STATE) < d
            else:
                u = hash_uniform(key, n, _CHAIN)
                bad = u < stay_bad if bad else u < p
            history = ((history << 1) | bad) & _WINDOW_MASK
        return history


def _anchor(seq: int) -> int:
    return seq - seq % ANCHOR_EVERY


class DelayLine(Generic[T]):
    """Items held until due: a heap on (due time, push order). Times in seconds, caller's clock."""

    def __init__(self) -> None:
        self._heap: list[tuple[float, int, T]] = []
        self._order = itertools.count()

    def push(self, item: T, now_s: float, delay_s: float) -> None:
        """Hold `item` until `now_s + delay_s`."""
        heapq.heappush(self._heap, (now_s + delay_s, next(self._order), item))

    def pop_due(self, now_s: float) -> list[T]:
        """Every item due at or before `now_s`, by due time, ties in push order."""
        heap, due = self._heap, []
        while heap and heap[0][0] <= now_s:
            due.append(heapq.heappop(heap)[2])
        return due

    def next_due_s(self) -> float | None:
        """When the next item is due, or None if nothing is held."""
        return self._heap[0][0] if self._heap else None

    def __len__(self) -> int:
        return len(self._heap)


class ImpairedInbox(Generic[T]):
    """The receive path of one receiver: each offered message is dropped or delayed by
    `impairment`, and `drain` returns those that are due. `offered == dropped + delivered +
    pending` at all times."""

    def __init__(self, impairment: LinkImpairment, receiver: int) -> None:
        self._impairment = impairment
        self._receiver = int(receiver)
        self._line: DelayLine[T] = DelayLine()
        self._passed: list[T] = []  # the pass-through path when nothing is impaired
        self.offered = 0
        self.dropped = 0
        self.delivered = 0

    @property
    def receiver(self) -> int:
        return self._receiver

    @property
    def pending(self) -> int:
        """Messages accepted and not yet drained."""
        return len(self._line) + len(self._passed)

    def offer(self, sender: int, seq: int, item: T, now_s: float) -> bool:
        """A message `seq` from `sender` arrived at `now_s`; False if the impairment dropped it."""
        self.offered += 1
        if not self._impairment.enabled:
            self._passed.append(item)
            return True
        delay_s = self._impairment.decide(sender, self._receiver, seq)
        if delay_s is None:
            self.dropped += 1
            return False
        self._line.push(item, now_s, delay_s)
        return True

    def drain(self, now_s: float) -> list[T]:
        """The messages due at `now_s`, in release order (arrival order when unimpaired)."""
        if self._passed:
            out, self._passed = self._passed, []
        else:
            out = []
        if self._line:
            out.extend(self._line.pop_due(now_s))
        self.delivered += len(out)
        return out


def impairing_fields(cfg: CommsConfig) -> list[str]:
    """The `[comms]` fields of `cfg` that impair delivery; empty when every message arrives on
    time. `burst` only shapes the loss that `dropout` asks for: it impairs nothing alone."""
    return [name for name in ("latency_ms", "jitter_ms", "dropout") if getattr(cfg, name) > 0]

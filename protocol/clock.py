"""The clock seam: every node reads time and sleeps through a `Clock`, never through `time`.

Two questions live here, kept apart:
- *How the run is paced* (`Pacing`): `lockstep` (the world advances when every live agent has
  answered the tick, or a timeout passes; faster than real time, reproducible) or `realtime` (the
  control rate on the wall clock, what real aircraft get). Code that behaves differently under
  the two asks `clock.pacing`, an enum, never a string.
- *Where time comes from*: `SystemClock` reads the host's clocks and really sleeps; `FakeClock`
  is a manual clock for tests: `sleep` advances it at once (and runs the callbacks registered with
  `on_sleep`, so a test can step a simulated peer while the code under test waits), so realtime
  and MAVLink logic are tested deterministically, without waiting.

`monotonic()` is for scheduling and timeouts on one host; `wall()` is for stamps and ages that
cross hosts (companion computers keep their wall clocks in step with chrony, GPS or the ground
station; monotonic clocks of two hosts share no origin). Both in seconds.

This module imports the standard library only; it is the one place outside `deploy` that may call
`time.sleep`, `time.monotonic` and `time.time`.
"""

from __future__ import annotations

import enum
import threading
import time
from collections.abc import Callable
from typing import Protocol, runtime_checkable

__all__ = ["Clock", "FakeClock", "Pacing", "SystemClock", "system_clock"]


class Pacing(enum.StrEnum):
    """How a run is paced: the world waits for every agent, or the wall clock sets the rate."""

    LOCKSTEP = "lockstep"
    REALTIME = "realtime"


@runtime_checkable
class Clock(Protocol):
    """Time for one node: a pacing, a monotonic and a wall reading, and a sleep."""

    @property
    def pacing(self) -> Pacing: ...

    def monotonic(self) -> float:
        """Seconds on a clock that never goes back; for scheduling and timeouts."""
        ...

    def wall(self) -> float:
        """Seconds since the Unix epoch; for stamps and ages shared between hosts."""
        ...

    def sleep(self, seconds: float) -> None:
        """Wait `seconds` (nothing for a value <= 0)."""
        ...

    def wait(self, event: threading.Event, seconds: float) -> bool:
        """Wait up to `seconds` for `event` (set by another thread, e.g. a bus subscription's
        `wake`); whether it is set. One wake-up instead of a polling loop's many."""
        ...


class SystemClock:
    """The host's clocks; `sleep` really sleeps."""

    def __init__(self, pacing: Pacing | str = Pacing.LOCKSTEP) -> None:
        self._pacing = Pacing(pacing)

    @property
    def pacing(self) -> Pacing:
        return self._pacing

    def monotonic(self) -> float:
        return time.monotonic()

    def wall(self) -> float:
        return time.time()

    def sleep(self, seconds: float) -> None:
        if seconds > 0.0:
            time.sleep(seconds)

    def wait(self, event: threading.Event, seconds: float) -> bool:
        return event.wait(max(seconds, 0.0))

    def __repr__(self) -> str:
        return f"SystemClock({self._pacing.value!r})"


def system_clock(pacing: Pacing | str = Pacing.LOCKSTEP) -> SystemClock:
    """The host's clock with `pacing` (a `Pacing` or its name)."""
    return SystemClock(pacing)


class FakeClock:
    """A manual clock for tests: time moves only through `sleep` and `advance`.

    `sleep(s)` advances both readings by `s` and then calls every `on_sleep` callback with the new
    monotonic time, so a simulated autopilot or world can act while the code under test waits.
    A sleep of zero or less still runs the callbacks (a busy-wait loop then makes progress), and
    advances time by `min_step_s` so that no loop can spin forever at a frozen instant.
    """

    WAIT_STEP_S = 2e-4  # how late after its event is set a fake `wait` returns, at most

    def __init__(
        self,
        pacing: Pacing | str = Pacing.REALTIME,
        *,
        start_s: float = 1000.0,
        wall_offset_s: float = 1.7e9,
        min_step_s: float = 1e-4,
    ) -> None:
        if min_step_s <= 0.0:
            raise ValueError(f"min_step_s: expected > 0, got {min_step_s!r}")
        self._pacing = Pacing(pacing)
        self._now_s = float(start_s)
        self._wall_offset_s = float(wall_offset_s)
        self._min_step_s = float(min_step_s)
        self._callbacks: list[Callable[[float], None]] = []
        self.sleeps = 0  # how many times the code under test slept

    @property
    def pacing(self) -> Pacing:
        return self._pacing

    def monotonic(self) -> float:
        return self._now_s

    def wall(self) -> float:
        return self._now_s + self._wall_offset_s

    def step_wall(self, seconds: float) -> None:
        """Step the wall clock alone by `seconds` (either way), as a time daemon's step does;
        the monotonic clock goes on."""
        self._wall_offset_s += float(seconds)

    def advance(self, seconds: float) -> None:
        """Move time forward by `seconds` without running the callbacks."""
        if seconds < 0.0:
            raise ValueError(f"seconds: expected >= 0, got {seconds!r}")
        self._now_s += seconds

    def sleep(self, seconds: float) -> None:
        self.sleeps += 1
        self._now_s += max(seconds, self._min_step_s)
        for callback in list(self._callbacks):
            callback(self._now_s)

    def wait(self, event: threading.Event, seconds: float) -> bool:
        """At once if `event` is set; otherwise time moves in steps of `WAIT_STEP_S` (running
        the callbacks after each) until a callback sets it, as a real wait wakes when it is
        set, or `seconds` have passed. Like `sleep`, a wait for an unset event always moves
        time (by at least `min_step_s`), so that no loop can spin at a frozen instant."""
        end = self._now_s + max(seconds, 0.0)
        while not event.is_set():
            self.sleep(min(self.WAIT_STEP_S, end - self._now_s))
            if self._now_s >= end:
                return event.is_set()
        return True

    def on_sleep(self, callback: Callable[[float], None]) -> None:
        """Call `callback(monotonic_s)` after every sleep."""
        self._callbacks.append(callback)

    def __repr__(self) -> str:
        return f"FakeClock({self._pacing.value!r}, now={self._now_s:.4f})"

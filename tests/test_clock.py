"""The clock seam: one contract for the system clock and the fake one."""

from __future__ import annotations

import threading

import pytest

from protocol.clock import Clock, FakeClock, Pacing, SystemClock, system_clock


@pytest.mark.parametrize("make", [lambda: SystemClock("realtime"), lambda: FakeClock("realtime")])
def test_contract(make) -> None:  # type: ignore[no-untyped-def]
    clock = make()
    assert isinstance(clock, Clock)
    assert clock.pacing is Pacing.REALTIME
    t0, w0 = clock.monotonic(), clock.wall()
    clock.sleep(0.001)
    assert clock.monotonic() > t0
    assert clock.wall() > w0
    clock.sleep(-1.0)  # nothing, and no error
    assert clock.monotonic() >= t0


def test_pacing_from_name() -> None:
    assert system_clock("lockstep").pacing is Pacing.LOCKSTEP
    with pytest.raises(ValueError):
        SystemClock("sometimes")


def test_fake_clock_moves_only_when_told() -> None:
    clock = FakeClock(start_s=10.0, wall_offset_s=100.0)
    assert clock.monotonic() == 10.0 and clock.wall() == 110.0
    clock.advance(2.5)
    assert clock.monotonic() == 12.5 and clock.wall() == 112.5
    seen: list[float] = []
    clock.on_sleep(seen.append)
    clock.sleep(0.5)
    assert seen == [13.0] and clock.sleeps == 1


def test_fake_clock_never_freezes() -> None:
    clock = FakeClock(min_step_s=0.01)
    t0 = clock.monotonic()
    clock.sleep(0.0)
    assert clock.monotonic() == pytest.approx(t0 + 0.01)
    with pytest.raises(ValueError, match="seconds"):
        clock.advance(-1.0)


def test_system_clock_wait_wakes_when_the_event_is_set_and_times_out_otherwise() -> None:
    clock = SystemClock("lockstep")
    event = threading.Event()
    timer = threading.Timer(0.05, event.set)
    t0 = clock.monotonic()
    timer.start()
    try:
        assert clock.wait(event, 5.0)
    finally:
        timer.cancel()
    assert clock.monotonic() - t0 < 4.0  # woken by the event, long before the timeout
    event.clear()
    t1 = clock.monotonic()
    assert not clock.wait(event, 0.02)
    assert clock.monotonic() - t1 >= 0.015


def test_fake_clock_wait_returns_at_once_if_set_else_sleeps_and_runs_the_callbacks() -> None:
    clock = FakeClock(start_s=0.0)
    event = threading.Event()
    event.set()
    assert clock.wait(event, 1.0)
    assert clock.monotonic() == 0.0 and clock.sleeps == 0
    event.clear()
    clock.on_sleep(lambda now_s: event.set() if now_s >= 0.15 else None)  # a peer acting
    assert not clock.wait(event, 0.1)
    assert clock.monotonic() == pytest.approx(0.1)
    assert clock.wait(event, 0.1)  # woken when the callback sets it, not at the timeout
    assert 0.15 <= clock.monotonic() <= 0.15 + FakeClock.WAIT_STEP_S + 1e-9


def test_fake_clock_wait_for_an_unset_event_always_moves_time() -> None:
    """A wait of zero (a deadline reached exactly) still steps, or a loop waiting for an
    answer that never comes would spin at a frozen instant."""
    clock = FakeClock(start_s=0.0, min_step_s=1e-4)
    event = threading.Event()
    seen: list[float] = []
    clock.on_sleep(seen.append)
    assert not clock.wait(event, 0.0)
    assert not clock.wait(event, -1.0)
    assert clock.monotonic() == pytest.approx(2e-4) and len(seen) == 2

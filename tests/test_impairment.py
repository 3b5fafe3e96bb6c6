"""protocol.impairment: reproducible loss and delay per (seed, sender, receiver, seq), the delay
heap, the inbox counters, and the scenario rules for `comms.burst` and `comms.dropout`."""

from __future__ import annotations

import random

import pytest

from protocol.errors import ConfigError
from protocol.impairment import (
    ANCHOR_EVERY,
    DelayLine,
    ImpairedInbox,
    LinkImpairment,
    hash_uniform,
    link_key,
    splitmix64,
)
from protocol.scenario import CommsConfig
from protocol.scenario_file import parse_scenario

N = 20_000


def decisions(imp: LinkImpairment, seqs: list[int], sender: int = 1, receiver: int = 2) -> dict:
    return {n: imp.decide(sender, receiver, n) for n in seqs}


def bursts(lost: list[bool]) -> list[int]:
    """Lengths of the runs of consecutive losses."""
    runs, run = [], 0
    for x in lost:
        if x:
            run += 1
        elif run:
            runs.append(run)
            run = 0
    if run:
        runs.append(run)
    return runs


# --- the hash ----------------------------------------------------------------------------------


def test_splitmix64_reference_values() -> None:
    # The first outputs of the reference generator seeded with 0 (state advances by the gamma).
    gamma = 0x9E3779B97F4A7C15
    assert splitmix64(0) == 0xE220A8397B1DCDAF
    assert splitmix64(gamma) == 0x6E789E6AA1B965F4
    assert splitmix64(-1) == splitmix64((1 << 64) - 1)


def test_uniforms_in_unit_interval_and_spread() -> None:
    key = link_key(0, 1, 2)
    u = [hash_uniform(key, n, 1) for n in range(N)]
    assert all(0.0 <= x < 1.0 for x in u)
    assert abs(sum(u) / N - 0.5) < 0.01
    assert link_key(0, 1, 2) != link_key(0, 2, 1)  # links are directed


# --- determinism -------------------------------------------------------------------------------


@pytest.mark.parametrize("burst", [0.0, 4.0])
def test_same_seed_same_decisions_other_seed_differs(burst: float) -> None:
    cfg = CommsConfig(latency_ms=20, jitter_ms=10, dropout=0.3, burst=burst)
    seqs = list(range(2000))
    a = decisions(LinkImpairment.from_config(cfg, seed=7), seqs)
    assert a == decisions(LinkImpairment.from_config(cfg, seed=7), seqs)
    assert a != decisions(LinkImpairment.from_config(cfg, seed=8), seqs)
    assert a != decisions(LinkImpairment.from_config(cfg, seed=7), seqs, sender=3)


# --- loss --------------------------------------------------------------------------------------


def test_independent_loss_rate() -> None:
    imp = LinkImpairment.from_config(CommsConfig(dropout=0.2, burst=1.0), seed=3)
    assert not imp.bursty
    lost = [imp.decide(0, 1, n) is None for n in range(N)]
    assert abs(sum(lost) / N - 0.2) < 0.015  # sd 0.0028
    assert sum(bursts(lost)) / len(bursts(lost)) < 1.5  # geometric, mean 1 / (1 - d) = 1.25


def test_bursty_loss_rate_and_burst_length() -> None:
    imp = LinkImpairment.from_config(CommsConfig(dropout=0.2, burst=5.0), seed=3)
    assert imp.bursty
    lost = [imp.decide(0, 1, n) is None for n in range(N)]
    runs = bursts(lost)
    assert abs(sum(lost) / N - 0.2) < 0.035  # sd about 0.0075 (correlated samples)
    assert abs(sum(runs) / len(runs) - 5.0) < 0.8  # about 800 bursts, sd of the mean 0.16


def test_no_loss_when_dropout_zero_even_if_bursty() -> None:
    imp = LinkImpairment.from_config(CommsConfig(latency_ms=5, burst=5.0), seed=0)
    assert not imp.bursty
    assert all(imp.decide(0, 1, n) is not None for n in range(1000))


@pytest.mark.parametrize("burst", [0.0, 5.0])
def test_outcome_independent_of_gaps(burst: float) -> None:
    cfg = CommsConfig(jitter_ms=10, dropout=0.3, burst=burst)
    everything = decisions(LinkImpairment.from_config(cfg, seed=1), list(range(1000)))
    some = [n for n in range(1000) if n % 3 != 2]
    assert decisions(LinkImpairment.from_config(cfg, seed=1), some) == {
        n: everything[n] for n in some
    }


def test_outcome_independent_of_order_late_jumps_and_duplicates() -> None:
    cfg = CommsConfig(dropout=0.25, burst=6.0, latency_ms=1)
    n_seqs = 3 * ANCHOR_EVERY + 100
    in_order = decisions(LinkImpairment.from_config(cfg, seed=5), list(range(n_seqs)))
    # Shuffled in chunks (late messages answered from the cache), with seqs far back (recomputed
    # from their anchor), a jump far ahead (restart) and duplicates.
    seqs = list(range(ANCHOR_EVERY + 100))
    rng = random.Random(0)
    for i in range(0, len(seqs), 50):
        chunk = seqs[i : i + 50]
        rng.shuffle(chunk)
        seqs[i : i + 50] = chunk
    seqs += [7, 7, 600, ANCHOR_EVERY - 1, n_seqs - 1, n_seqs - 2, ANCHOR_EVERY + 5, 5, 5]
    imp = LinkImpairment.from_config(cfg, seed=5)
    assert [imp.decide(1, 2, n) for n in seqs] == [in_order[n] for n in seqs]
    # A link first seen far from seq 0, then walked backwards, agrees too.
    late = LinkImpairment.from_config(cfg, seed=5)
    back = list(range(n_seqs - 1, n_seqs - 300, -1))
    assert [late.decide(1, 2, n) for n in back] == [in_order[n] for n in back]


@pytest.mark.parametrize("trial", range(4))
def test_random_arrival_orders_agree_with_in_order(trial: int) -> None:
    rng = random.Random(trial)
    cfg = CommsConfig(dropout=rng.uniform(0.05, 0.4), burst=rng.uniform(1.5, 10.0))
    top = 2 * ANCHOR_EVERY + 50
    in_order = decisions(LinkImpairment.from_config(cfg, seed=trial), list(range(top)))
    seqs = [rng.randrange(top) for _ in range(300)]  # any order, gaps, far back, duplicates
    imp = LinkImpairment.from_config(cfg, seed=trial)
    assert [imp.decide(1, 2, n) for n in seqs] == [in_order[n] for n in seqs]


# --- delay -------------------------------------------------------------------------------------


def test_latency_exact_without_jitter() -> None:
    imp = LinkImpairment.from_config(CommsConfig(latency_ms=40), seed=0)
    assert imp.enabled
    assert {imp.decide(1, 2, n) for n in range(500)} == {0.04}


def test_jitter_bounds_and_spread() -> None:
    imp = LinkImpairment.from_config(CommsConfig(latency_ms=10, jitter_ms=30), seed=0)
    delays = [imp.decide(1, 2, n) for n in range(N)]
    assert all(d is not None and 0.010 <= d <= 0.040 for d in delays)
    values = [d for d in delays if d is not None]
    assert min(values) < 0.0105 and max(values) > 0.0395
    assert abs(sum(values) / N - 0.025) < 0.0005


def test_disabled_config_passes_everything_at_once() -> None:
    imp = LinkImpairment.from_config(CommsConfig(burst=5.0), seed=9)
    assert not imp.enabled
    assert all(imp.decide(s, 0, n) == 0.0 for s in range(5) for n in range(100))
    inbox: ImpairedInbox[int] = ImpairedInbox(imp, receiver=0)
    assert all(inbox.offer(1, n, n, now_s=1.0) for n in range(10))
    assert inbox.drain(1.0) == list(range(10))
    assert (inbox.offered, inbox.dropped, inbox.delivered, inbox.pending) == (10, 0, 10, 0)


@pytest.mark.parametrize(
    ("changes", "path"),
    [
        ({"dropout": 1.0}, "scenario.comms.dropout"),
        ({"latency_ms": -1.0}, "scenario.comms.latency_ms"),
        ({"burst": -1.0}, "scenario.comms.burst"),
        ({"dropout": 0.7, "burst": 2.0}, "scenario.comms.dropout"),  # p = 1.17 > 1
    ],
)
def test_impossible_configs_rejected(changes: dict, path: str) -> None:
    with pytest.raises(ConfigError) as info:
        LinkImpairment.from_config(CommsConfig(**changes), seed=0)
    assert info.value.path == path


# --- DelayLine ---------------------------------------------------------------------------------


def test_delay_line_releases_by_due_time_ties_in_push_order() -> None:
    line: DelayLine[str] = DelayLine()
    line.push("late", 0.0, 0.3)
    line.push("a", 0.0, 0.1)
    line.push("b", 0.05, 0.05)  # due 0.1 too, pushed after "a"
    line.push("now", 0.0, 0.0)
    assert len(line) == 4
    assert line.next_due_s() == 0.0
    assert line.pop_due(0.0) == ["now"]
    assert line.pop_due(0.09) == []
    assert line.pop_due(0.2) == ["a", "b"]
    assert len(line) == 1
    assert line.pop_due(1.0) == ["late"]
    assert len(line) == 0 and line.next_due_s() is None


# --- ImpairedInbox -----------------------------------------------------------------------------


def test_inbox_counters_and_release() -> None:
    cfg = CommsConfig(latency_ms=100, jitter_ms=50, dropout=0.3)
    imp = LinkImpairment.from_config(cfg, seed=2)
    inbox: ImpairedInbox[tuple[int, int]] = ImpairedInbox(imp, receiver=9)
    accepted = [inbox.offer(1, n, (1, n), now_s=0.0) for n in range(1000)]
    assert inbox.offered == 1000
    assert inbox.dropped == accepted.count(False) > 0
    assert inbox.drain(0.099) == [] and inbox.delivered == 0
    out = inbox.drain(0.15)
    assert inbox.delivered == len(out) == inbox.offered - inbox.dropped
    assert inbox.pending == 0
    kept = [(1, n) for n, ok in enumerate(accepted) if ok]
    assert sorted(out) == kept
    delays = [d for n, _ in out if (d := imp.decide(1, 9, n)) is not None]
    assert len(delays) == len(out)
    assert delays == sorted(delays)  # release order is due order


# --- scenario file rules -----------------------------------------------------------------------


def test_scenario_burst_is_a_mean_length() -> None:
    assert parse_scenario("[comms]\nburst = 5\ndropout = 0.1\n").comms.burst == 5.0
    with pytest.raises(ConfigError) as info:
        parse_scenario("[comms]\nburst = -1\n")
    assert info.value.path == "scenario.comms.burst"
    assert "number >= 0" in str(info.value)


def test_scenario_dropout_one_rejected() -> None:
    assert parse_scenario("[comms]\ndropout = 0.99\n").comms.dropout == 0.99
    with pytest.raises(ConfigError) as info:
        parse_scenario("[comms]\ndropout = 1.0\n")
    assert info.value.path == "scenario.comms.dropout"
    assert "[0, 1)" in str(info.value)

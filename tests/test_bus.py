"""protocol.bus: the in-memory bus delivers what Zenoh would, route cache or not."""

from __future__ import annotations

import threading

from hypothesis import given, settings
from hypothesis import strategies as st

from protocol import bus as bus_module
from protocol.bus import MemoryHub, Subscription, key_matches

KEYS = ["a/b/c", "a/b/d", "a/x/c", "a/b", "z/b/c"]
PATTERNS = ["a/b/c", "a/*/c", "a/b/*", "a/**", "**", "a/b/**", "*/b/c", "z/**"]

op = st.one_of(
    st.tuples(st.just("subscribe"), st.sampled_from(PATTERNS)),
    st.tuples(st.just("close"), st.integers(0, 20)),
    st.tuples(st.just("put"), st.sampled_from(KEYS)),
)


@settings(max_examples=200, deadline=None)
@given(st.lists(op, max_size=40))
def test_every_open_subscription_gets_exactly_the_keys_it_matches(ops: list[tuple]) -> None:
    hub = MemoryHub()
    client = hub.client()
    subs: list[tuple[str, Subscription]] = []
    open_: list[bool] = []
    expected: list[list[str]] = []
    for kind, arg in ops:
        if kind == "subscribe":
            subs.append((arg, client.subscribe(arg)))
            open_.append(True)
            expected.append([])
        elif kind == "close" and subs:
            i = arg % len(subs)
            subs[i][1].close()  # closing twice is allowed and changes nothing
            open_[i] = False
        elif kind == "put":
            client.put(arg, arg.encode())
            for i, (pattern, _) in enumerate(subs):
                if open_[i] and key_matches(pattern, arg):
                    expected[i].append(arg)
    for (_, sub), want in zip(subs, expected, strict=True):
        assert [k for k, _ in sub.drain()] == want


def test_the_route_table_is_bounded_and_stays_right_after_it_is_cleared(monkeypatch) -> None:
    monkeypatch.setattr(bus_module, "ROUTES_MAX", 8)
    hub = MemoryHub()
    client = hub.client()
    early = client.subscribe("p/**")
    for i in range(20):
        client.put(f"p/{i}", b"x")
    assert len(hub.routes) <= 8
    late = client.subscribe("p/3")
    client.put("p/3", b"y")
    client.put("p/19", b"z")
    assert [k for k, _ in early.drain()] == [f"p/{i}" for i in range(20)] + ["p/3", "p/19"]
    assert late.drain() == [("p/3", b"y")]


def test_open_handles_lists_what_a_client_has_not_closed() -> None:
    hub = MemoryHub()
    bus, other = hub.client(), hub.client()
    pub, sub = bus.publisher("a/b"), bus.subscribe("a/*")
    tok, watch = bus.token("alive/1"), bus.watch("alive/*")
    other.subscribe("a/**")
    assert bus.open_handles() == [
        ("publisher", "a/b"),
        ("subscription", "a/*"),
        ("token", "alive/1"),
        ("watch", "alive/*"),
    ]
    for handle in (pub, sub, tok, watch):
        handle.close()
        handle.close()  # closing twice is harmless
    assert bus.open_handles() == []
    assert other.open_handles() == [("subscription", "a/**")]


def test_a_wake_event_is_set_by_every_sample_its_subscription_gets_and_no_other() -> None:
    hub = MemoryHub()
    bus = hub.client()
    event, other = threading.Event(), threading.Event()
    sub = bus.subscribe("swarm/vehicle/1/state", wake=event)
    bus.subscribe("swarm/vehicle/2/state", wake=other)
    bus.put("swarm/vehicle/1/state", b"a")
    assert event.is_set() and not other.is_set()
    event.clear()
    assert sub.drain() == [("swarm/vehicle/1/state", b"a")]
    bus.put("swarm/vehicle/3/state", b"b")
    assert not event.is_set()

"""The network fault drill on real IP links between network namespaces (`deploy.drill`): a
companion's link cut for 5 s, the radio partitioned for 10 s with a router on every companion,
the primary ground router killed. Each flies the smallest swarm that shows it, in real time, with
every process started and stopped by PID and every namespace deleted afterwards. Skipped where
namespaces cannot be made (not root, no `ip netns`)."""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest

from deploy.drill import run_drill
from deploy.drill_net import Field, FieldError, netns_unavailable

WHY = netns_unavailable()
pytestmark = pytest.mark.skipif(WHY is not None, reason=WHY or "")


def _namespaces() -> set[str]:
    out = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True, check=True)
    return {line.split()[0] for line in out.stdout.splitlines() if line.strip()}


def test_the_field_cuts_partitions_heals_and_leaves_nothing_behind() -> None:
    before = _namespaces()
    with Field(["g0", "c0", "c1", "c2"], wires=[("sim", "c0", "10.77.100.1", "10.77.100.2")]) as f:
        made = _namespaces() - before
        assert made == {f.ns(h) for h in ("g0", "c0", "c1", "c2", "sim", "radio")}
        assert f.reachable("c0", "g0") and f.reachable("c2", "c1")
        f.cut("c0")
        assert not f.reachable("c0", "g0") and f.reachable("c1", "g0")
        f.restore("c0")
        assert f.reachable("c0", "g0")
        f.partition(["c1", "c2"])
        assert f.reachable("c1", "c2") and f.reachable("c0", "g0")
        assert not f.reachable("c1", "g0") and not f.reachable("c0", "c2")
        f.heal()
        assert f.reachable("c1", "g0")
    assert _namespaces() == before


def test_a_failure_while_building_deletes_what_was_made() -> None:
    before = _namespaces()
    # The second wire's far address is not one: `ip addr add` fails midway.
    wires = [("sim", "c0", "10.77.100.1", "10.77.100.2"), ("sim", "c1", "10.77.100.1", "x")]
    with pytest.raises(FieldError, match="addr"), Field(["c0", "c1"], wires=wires):
        pass
    assert _namespaces() == before
    with pytest.raises(FieldError, match="hosts"), Field(["c0", "c0"]):
        pass


@pytest.mark.slow
def test_a_cut_companion_holds_its_peers_re_form_and_it_rejoins(tmp_path: Path) -> None:
    before = _namespaces()
    r = run_drill("ground", "link-cut", tmp_path, agents=3)
    assert _namespaces() == before
    assert r.check() == []
    assert r.lost() == [2] and r.resumed() == [2]  # the cut one held, then flew on
    assert r.members(0) == [[0, 1, 2], [0, 1], [0, 1, 2]]  # dropped it, took it back
    assert r.dropped_by_world() == [2]
    # It was back in its slot: in one formation with the others after the link came back.
    assert r.one_formation_after(r.fault_frames[1])
    assert r.min_separation_m() > r.collision_distance_m


@pytest.mark.slow
def test_a_partitioned_mesh_keeps_flying_in_both_halves_and_heals(tmp_path: Path) -> None:
    r = run_drill("mesh", "partition", tmp_path, agents=4)
    assert r.check() == []
    assert r.lost() == []  # each half had its routers: no agent was without a bus
    assert r.victims == [2, 3]
    assert r.min_separation_m() > r.collision_distance_m
    assert r.one_formation_after(r.fault_frames[1])


@pytest.mark.slow
def test_the_flight_goes_on_through_the_second_ground_router(tmp_path: Path) -> None:
    r = run_drill("ground", "router-kill", tmp_path, agents=3)
    assert r.check() == []
    assert r.lost() == [] and r.dropped_by_world() == []
    assert r.recording.frames > r.fault_frames[0] + 100  # it flew on, 2 s and more

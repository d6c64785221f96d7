"""The namespace mesh and its fault, as data (no process, no namespace): the exact ``ip`` commands of
``deploy.netns.NetnsMesh`` and ``MeshInjector``, and the checkers of the mesh tests on made-up histories."""

from __future__ import annotations

import pytest

from deploy import faults as F
from deploy.netns import NetnsMesh

pytestmark = pytest.mark.faults

HOSTS = {"plant": "mtdplant", "sensors": "mtdsensors", "fusion": "mtdfusion"}


def _mesh(log: list[F.Action]) -> NetnsMesh:
    return NetnsMesh(HOSTS, executor=log.append)


def test_one_link_per_pair_of_hosts_with_its_own_subnet() -> None:
    """Three hosts give three /30 links in file order; each host has one address per link and reaches
    another at that one's address on their link."""
    mesh = _mesh([])
    assert [(ln.label, ln.ip_a, ln.ip_b) for ln in mesh.links] == [
        ("plant-sensors", "10.232.0.1", "10.232.0.2"), ("plant-fusion", "10.232.1.1", "10.232.1.2"),
        ("sensors-fusion", "10.232.2.1", "10.232.2.2")]
    assert mesh.addresses("fusion") == ["10.232.1.2", "10.232.2.2"]
    assert mesh.address("fusion", seen_from="sensors") == "10.232.2.2"
    assert mesh.address("sensors", seen_from="fusion") == "10.232.2.1"
    with pytest.raises(KeyError, match="no link between 'plant' and 'nope'"):
        mesh.link("plant", "nope")


def test_setup_creates_veths_straight_into_the_namespaces() -> None:
    """Nothing is created in the root namespace: each veth pair is born with its ends in the two
    namespaces, addressed and brought up there; teardown deletes the namespaces."""
    log: list[F.Action] = []
    mesh = _mesh(log)
    for action in mesh.setup_actions():
        mesh.executor(action)
    cmds = [a.args[0] for a in log]
    assert cmds[:2] == [["ip", "netns", "add", "mtdplant"], ["ip", "-n", "mtdplant", "link", "set", "lo", "up"]]
    assert ["ip", "link", "add", "v-sensors", "netns", "mtdplant", "type", "veth", "peer", "name", "v-plant",
            "netns", "mtdsensors"] in cmds
    assert ["ip", "-n", "mtdfusion", "addr", "add", "10.232.2.2/30", "dev", "v-sensors"] in cmds
    assert all(c[:3] != ["ip", "addr", "add"] and c[:4] != ["ip", "link", "set", "dev"] for c in cmds)
    assert [a.args[0] for a in mesh.teardown_actions()] == [["ip", "netns", "del", ns] for ns in HOSTS.values()]


def test_mesh_fault_takes_both_ends_of_one_link_down_and_up() -> None:
    """Fault("mesh", "sensors:fusion"): both ends of that veth pair down, then up; no other link."""
    log: list[F.Action] = []
    inj = F.MeshInjector(_mesh(log))
    fault = F.Fault("mesh", "sensors:fusion", at_s=0.0, duration_s=1.0)
    down = [a.args[0] for a in inj.apply(fault)]
    up = [a.args[0] for a in inj.heal(fault)]
    assert down == [["ip", "-n", "mtdsensors", "link", "set", "v-fusion", "down"],
                    ["ip", "-n", "mtdfusion", "link", "set", "v-sensors", "down"]]
    assert up == [[*c[:-1], "up"] for c in down]
    assert [a.args[0] for a in log] == down + up
    with pytest.raises(ValueError, match="'hostA:hostB'"):
        inj.apply(F.Fault("mesh", "sensors"))


def test_bad_mesh_layouts_are_refused() -> None:
    """Fewer than two hosts, a host name too long for its veth, two hosts on one namespace."""
    with pytest.raises(ValueError, match="at least two hosts"):
        NetnsMesh({"a": "nsa"})
    with pytest.raises(ValueError, match="at most 13 characters"):
        NetnsMesh({"a": "nsa", "averyverylonghost": "nsb"})
    with pytest.raises(ValueError, match="its own namespace"):
        NetnsMesh({"a": "ns", "b": "ns"})


def _history(records: list[tuple[float, list[int]]]) -> F.History:
    """Plant step k at t = k * 0.04; fusion's record of step k at the same time using ``used``."""
    h = F.History(attacked=(5, 6, 7, 8, 9), epoch_length=30)
    for k, (t, used) in enumerate(records):
        h.plant.append({"k": k, "t": t, "x": [0.0], "mode": 0})
        if used is not None:
            h.fusion.append({"k": k, "t": t, "used": used, "missing": [s for s in range(5) if s not in used],
                             "quarantined": [5, 6, 7, 8, 9], "events": [], "degraded": False, "mode": 0})
    return h


FULL = [0, 1, 2, 3, 4]


def test_rerouted_needs_full_strength_before_the_heal_and_until_it() -> None:
    """Short for 1 s after the link went down, then full until the heal: rerouted after 1.0 s (also when
    fusion records the steps late). Short until the heal: not rerouted. Never short: rerouted at once."""
    steps = [(k * 0.04, FULL if not 25 <= k < 50 else [0]) for k in range(150)]
    check = F.check_rerouted(_history(steps), t_from=0.99, t_to=4.0)
    assert check.ok and check.figures == {"reroute_s": 1.01, "steps_short": 25}
    never = [(k * 0.04, FULL if k < 25 else []) for k in range(150)]
    assert not F.check_rerouted(_history(never), t_from=0.99, t_to=4.0).ok
    calm = [(k * 0.04, FULL) for k in range(150)]
    assert F.check_rerouted(_history(calm), t_from=0.99, t_to=4.0).figures == {"reroute_s": 0.0, "steps_short": 0}
    late = _history(steps)
    for r in late.fusion:
        r["t"] += 1.5  # fusion 1.5 s behind the plant: judged on the plant's steps all the same
    assert F.check_rerouted(late, t_from=0.99, t_to=4.0).figures == {"reroute_s": 1.01, "steps_short": 25}


def test_fused_again_measures_in_plant_time_from_the_heal() -> None:
    """The first plant step at or after the heal that was fused with a sensor; records without a sensor
    do not count; the limit is inclusive; a fusion that recorded it late is still a path back, with its
    lag as a figure; nothing fused at all fails."""
    steps = [(k * 0.04, [] if 50 <= k < 60 else FULL) for k in range(100)]
    h = _history(steps)
    check = F.check_fused_again(h, t_back=2.0, within_s=0.4)
    assert check.ok and check.figures == {"fused_again_s": 0.4, "fused_again_steps": 10, "fusion_lag_s": 0.0}
    assert not F.check_fused_again(h, t_back=2.0, within_s=0.39).ok
    for r in h.fusion:
        r["t"] += 2.5  # fusion 2.5 s behind the plant: same path, a lag
    late = F.check_fused_again(h, t_back=2.0, within_s=0.4)
    assert late.ok and late.figures["fusion_lag_s"] == 2.5
    assert not F.check_fused_again(_history([(k * 0.04, []) for k in range(100)]), t_back=2.0, within_s=9).ok


def test_recovery_in_plant_time_ignores_how_late_fusion_records_it() -> None:
    """plant_time=True: full strength is judged on the first plant step after the heal fused with every
    honest sensor, even when fusion recorded it 2 s late (then the default, fresh-record check fails)."""
    steps = [(k * 0.04, [0] if 50 <= k < 55 else FULL) for k in range(120)]
    h = _history(steps)
    for r in h.fusion:
        if r["k"] >= 50:
            r["t"] += 2.0
    check = F.check_recovery(h, t_back=2.0, plant_time=True)
    assert check.ok and check.figures == {"recovery_s": 0.2, "recovery_steps": 5, "fusion_lag_s": 2.0}
    assert not F.check_recovery(h, t_back=2.0).ok
    assert not F.check_recovery(h, t_back=2.0, within_steps=4, plant_time=True).ok

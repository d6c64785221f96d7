"""Judge one simulated run after the fact, from its recorded history (Jepsen-style checker).

The reference is an in-process run fed the same delivered data (DESIGN section 3): the plant's
published readings and its truth (the inputs it applied), each sensor's actions as its genuine
estimates say (updated at k, or skipped; ``since``: its filter restarted from the prior), and for
fusion, per step, which estimates it had (its record's ``missing``) and whether it had the input.
Everything the reference reads off the wire it opens with keys derived from the root secret, so a
forged copy cannot enter it. Invariants:

- ``no_raise``: no node raised (a fault or its own numbers never end a process);
- ``sensor_equals_reference``: every estimate a sensor published equals the reference filter's;
- ``fused_equals_reference``: every fused estimate equals the reference defender's, to 1e-9
  relative, up to the first step whose record was lost with a torn crash. Not judged when a sensor
  published two different estimates for one step (restarted without checkpoint before it
  re-synchronises, it skips from step 0 again; the reference keeps one history per sensor);
- ``no_honest_quarantine``: nobody outside the attacked set is ever quarantined;
- ``audit_once``: each decision (quarantine, readmission, centralized alarm: step, sensor, action,
  reason) is made once and is in the audit log;
- ``finished``: fusion processed every step (from the step it joined, for a fusion that lost its disk);
- ``recovered``: from ``RECOVERY_S`` after the last fault healed, every step is complete (every
  sensor not resynced delivered in time, the input there; a crash loop heals when its host runs
  again, and the sensors of a host the supervisor gave up on are not expected);
- ``supervised``: the virtual supervisor did what the launcher's policy says, re-derived from the
  bus's own record of every start and exit: each exit the policy restarts is restarted at the first
  poll ``backoff_s`` after it (unless started by hand before), each other exit is reported once at
  the next poll (mode "no": silently) and never started again, and nothing else happened;
- ``crash_loop_reported``: a host in a crash loop for good is restarted exactly ``max_restarts``
  times, then reported and left down; one whose loop ended before that runs again, unreported.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mtd.defender import Defender
from mtd.filters import ReducedFilter, ReducedModel
from mtd.keys import default_nodes, node_keys
from mtd.nodes.protocol import Keychain, parse_skipped, transducer_id
from mtd.seal import SealKey, open_sealed
from mtd.wire.estimates import HostLayout, parse_estimates

from .bus import Bus
from .deployment import ATTACKER, FUSION, PLANT, World
from .faults import Crash, CrashLoop, Fault
from .supervisor import SupervisorEvent, VirtualSupervisor, poll_after

__all__ = ["Verdict", "check", "RECOVERY_S", "TOLERANCE"]

#: Recovery bound: from this long after the last fault healed, every step must be complete.
RECOVERY_S = 0.6
#: Relative tolerance of "equal" (the same code on the same numbers: in practice 0).
TOLERANCE = 1e-9


@dataclass
class Verdict:
    ok: bool
    violations: list[str] = field(default_factory=list)
    compared_steps: int = 0
    max_error: float = 0.0
    recovery_s: float | None = None
    recovery_checked: int = 0        # steps judged complete-or-not after the recovery bound
    reference: str = "compared"       # or why the reference comparison was skipped
    reported: int = 0                # hosts the supervisor gave up on and reported (crash loops)

    def fail(self, what: str) -> None:
        self.ok = False
        if len(self.violations) < 20:
            self.violations.append(what)


_Readings = dict[tuple[int, int], float]              # (sensor, step) -> y
_Estimates = dict[tuple[int, int], Mapping[str, Any]]  # (sensor, step) -> estimate body


@functools.lru_cache(maxsize=16)
def _reference_keys(root: bytes, sensor_names: tuple[str, ...], attacked: tuple[int, ...],
                    hosts: tuple[tuple[str, tuple[int, ...]], ...]
                    ) -> tuple[Keychain, dict[int, dict[str, SealKey]]]:
    """The reference's own keys, derived from the root secret (once per process: the same for every
    seed): fusion's, to open estimates, and each sensor's transducer keys (from its host's key file),
    to open its readings."""
    m, layout = len(sensor_names), dict(hosts)
    nodes = default_nodes(m, attacker=bool(attacked), hosts=layout)
    chains = {h: Keychain(node_keys(root, f"sensor-{h}", nodes, attacked=attacked, hosts=layout)) for h in layout}
    chain_of = {s: chains[h] for h, ids in layout.items() for s in ids}
    reading_keys = {s: ({transducer_id(sensor_names[s]): chain_of[s].key(f"transducer/{s}")} if s in attacked
                        else chain_of[s].ring(f"transducer/{s}", "plant")) for s in range(m)}
    return Keychain(node_keys(root, "fusion", nodes, attacked=attacked, hosts=layout)), reading_keys


def _open_all(bus: Bus, world: World, attacked: tuple[int, ...],
              reduced: list[ReducedModel]) -> tuple[_Readings, _Estimates, set[int]]:
    """Genuine readings ``{(s, k): y}`` (what each sensor's transducer gave it: the plant's reading,
    or the attacker's tampered one for an attacked sensor) and estimates ``{(s, k): body}`` off the
    wire trace, each opened with the keys its receiver holds; and the sensors that published two
    different estimates for one step (restarted from nothing before they re-synchronise, they skip
    from step 0 again and so rewrite their history)."""
    model = world.model
    hosts = world.key_hosts()
    fusion_keys, reading_keys = _reference_keys(world.root, model.sensor_names, attacked,
                                                tuple(sorted(hosts.items())))
    names = {f"dst/plant/reading/{name}": s for s, name in enumerate(model.sensor_names)}
    tampered = {f"dst/tampered/{name}": s for s, name in enumerate(model.sensor_names)}
    est_hosts = {f"dst/sensor/{h}/estimates": h for h in hosts}
    layouts = {h: HostLayout(ids, tuple(reduced[i].dim for i in ids)) for h, ids in hosts.items()}
    shapes = {h: layout.shapes() for h, layout in layouts.items()}     # fusion's checks, as fusion opens them
    readings: dict[tuple[int, int], float] = {}
    estimates: _Estimates = {}
    rewritten: set[int] = set()
    for _, src, key, payload in bus.trace:
        short = key.split("/", 1)[1] if key.startswith("mtd/") else key
        if src == PLANT and short in names and names[short] not in attacked:
            s = names[short]
            env = open_sealed(payload, reading_keys[s], expect_type="reading")
            readings[(s, env.step)] = env.body["y"]
        elif src == ATTACKER and short in tampered:
            s = tampered[short]
            env = open_sealed(payload, reading_keys[s], expect_type="tampered")
            readings[(s, env.step)] = env.body["y"]
        elif short in est_hosts:
            h = est_hosts[short]
            env = open_sealed(payload, fusion_keys.ring(f"estimates/{h}", f"sensor-{h}"), expect_type="estimate",
                              shapes=shapes[h])
            entries, _ = parse_estimates(env.body, env.step, layouts[h])
            for e in entries:
                body = {"zeta": e.zeta, "z": e.z, "y": e.y, "updated": e.updated, "since": e.since,
                        "skipped": [list(r) for r in e.skipped]}
                first = estimates.setdefault((e.sensor, env.step), body)
                if first is not body and not _same(first, body):
                    rewritten.add(e.sensor)
    return readings, estimates, rewritten


def _same(a: Mapping[str, Any], b: Mapping[str, Any]) -> bool:
    return a["updated"] == b["updated"] and np.array_equal(np.asarray(a["zeta"]), np.asarray(b["zeta"]))


def _sensor_actions(model_m: int, steps: int, estimates: _Estimates) -> tuple[np.ndarray, dict[int, set[int]]]:
    """(steps, m) bool: sensor s updated at k (as its estimates and skip reports say), and the steps
    at which each sensor's filter restarted from the prior (its ``since``)."""
    updated = np.ones((steps, model_m), dtype=bool)
    since: dict[int, set[int]] = {}
    for (s, k), body in estimates.items():
        if k < steps:
            updated[k, s] &= bool(body["updated"])
        for a, b in parse_skipped(body.get("skipped", [])):
            updated[a:min(b, steps - 1) + 1, s] = False
        if body.get("since", 0) > 0:
            since.setdefault(s, set()).add(int(body["since"]))
    return updated, since


def _reference_sensors(world: World, reduced: list[ReducedModel], modes: np.ndarray, u_prev: list[Any],
                       readings: _Readings, updated: np.ndarray, since: dict[int, set[int]], attacked: tuple[int, ...],
                       estimates: _Estimates, verdict: Verdict) -> None:
    for s in range(world.model.m):
        f = ReducedFilter(reduced[s])
        for k in range(world.steps):
            if k in since.get(s, ()):
                f = ReducedFilter(reduced[s])   # the sensor restarted from the prior here
            mode, prev = int(modes[k]), (int(modes[k - 1]) if k else None)
            if updated[k, s] and (s, k) in readings:
                zeta = f.step(readings[(s, k)], mode, prev, u_prev[k]).zeta
            else:
                zeta = f.skip(mode, prev, u_prev[k])
            body = estimates.get((s, k))
            if body is not None:
                err = float(np.max(np.abs(np.asarray(body["zeta"]) - zeta)) / (1.0 + np.max(np.abs(zeta))))
                if err > TOLERANCE:
                    verdict.fail(f"sensor_equals_reference: sensor {s} step {k} off by {err:.3g}")
                    return


def _records(bus: Bus, verdict: Verdict) -> dict[int, dict[str, Any]]:
    """Fusion's record of each step. A step recorded twice is a violation, except one that a fusion which
    lost its disk fused again with no data and decided nothing on, before it found the run under way
    and joined it (the first record stands)."""
    steps = [r for r in bus.hosts[FUSION].records if "k" in r]
    last_join = max((r["k"] for r in steps if r.get("joined")), default=-1)
    recs: dict[int, dict[str, Any]] = {}
    for r in steps:
        if r["k"] in recs:
            if r["k"] < last_join and not r["used"] and not r["events"] and not r["central_alarm"]:
                continue
            verdict.fail(f"audit_once: step {r['k']} fused twice")
        recs[r["k"]] = r
    return recs


def check(bus: Bus, world: World, faults: tuple[Fault, ...], reduced: list[ReducedModel],
          supervisor: VirtualSupervisor | None = None) -> Verdict:
    """The verdict on one finished run of ``world`` under ``faults`` on ``bus`` (and its supervisor)."""
    v = Verdict(ok=True)
    given_up: set[str] = set()
    if supervisor is not None:
        given_up = _check_supervisor(bus, supervisor, v)
        v.reported = sum(e.kind == "skip" for e in supervisor.events)
        _check_crash_loops(bus, supervisor, faults, v)
    for host in bus.hosts.values():
        for crash in host.crashes:
            v.fail(f"no_raise: {host.name} raised at {crash.splitlines()[0]}: {crash.strip().splitlines()[-1]}")
    attacked = tuple(world.attack.sensors) if world.attack is not None else ()
    recs = _records(bus, v)
    torn = any(isinstance(f, Crash) and f.host == FUSION and f.torn is not None for f in faults)
    # A fusion that lost its disk and joined the run under way fuses every step from the one it joined.
    joins = [k for k, r in recs.items() if r.get("joined")]
    first = max(joins, default=0)
    if bus.hosts[FUSION].finished is None or (not torn and any(k not in recs for k in range(first, world.steps))):
        v.fail(f"finished: fusion recorded {len(recs)} of {world.steps} steps")
    _check_decisions(bus, recs, attacked, v)
    truth = {r["k"]: r for r in bus.hosts[PLANT].records if "k" in r and "x" in r}
    if len(truth) < world.steps:
        return v
    modes = world.modes()
    u_prev = [None] + [truth[k]["u"] for k in range(world.steps - 1)]
    readings, estimates, rewritten = _open_all(bus, world, attacked, reduced)
    if rewritten:
        v.reference = f"skipped: sensors {sorted(rewritten)} published two histories"
        return v
    updated, since = _sensor_actions(world.model.m, world.steps, estimates)
    _reference_sensors(world, reduced, modes, u_prev, readings, updated, since, attacked, estimates, v)
    _reference_fusion(world, reduced, modes, u_prev, recs, estimates, updated, v)
    _check_recovery(world, faults, recs, truth, since, v, bus, given_up)
    return v


def _check_supervisor(bus: Bus, sup: VirtualSupervisor, v: Verdict) -> set[str]:
    """Re-derive the supervisor's history from the policy and the bus's starts and exits, compare it
    with what the supervisor recorded; the hosts it gave up on."""
    expected: list[SupervisorEvent] = []
    given_up: set[str] = set()
    for name, policy in sup.policies.items():
        host = bus.hosts[name]
        count = 0
        for t, code, why in host.exits:
            if name in given_up:
                break             # no longer supervised: its exits are not the supervisor's business
            if not policy.should_restart(code, count):
                given_up.add(name)
                if policy.mode != "no":
                    expected.append(SupervisorEvent(poll_after(t, sup.poll_s), name, "skip", count,
                                                    f"not restarted: {policy.max_restarts} restarts used"))
                continue
            at = poll_after(t + policy.backoff_s, sup.poll_s)
            if any(t < s < at for s in host.starts):
                continue      # started by hand before the backoff ended: the supervisor leaves it
            count += 1
            expected.append(SupervisorEvent(at, name, "restart", count))
            if not any(abs(s - at) < 1e-9 for s in host.starts):
                v.fail(f"supervised: {name} exited at {t:.3f} ({why}) and was not started at {at:.3f}")
        if policy.max_restarts is not None and count > policy.max_restarts:
            v.fail(f"supervised: {name} restarted {count} times, more than {policy.max_restarts}")
    got = sorted(sup.events, key=lambda e: (e.host, e.t))
    want = sorted(expected, key=lambda e: (e.host, e.t))
    if [(e.host, e.kind, e.count, e.detail) for e in got] != [(e.host, e.kind, e.count, e.detail) for e in want] \
            or any(abs(a.t - b.t) > 1e-9 for a, b in zip(got, want, strict=True)):
        v.fail(f"supervised: the supervisor did {_brief(got)}, the policy says {_brief(want)}")
    return given_up


def _brief(events: list[SupervisorEvent]) -> str:
    return "[" + ", ".join(f"{e.host} {e.kind} #{e.count} at {e.t:.2f}" for e in events) + "]"


def _check_crash_loops(bus: Bus, sup: VirtualSupervisor, faults: tuple[Fault, ...], v: Verdict) -> None:
    for f in faults:
        if not isinstance(f, CrashLoop) or f.host not in sup.policies:
            continue
        policy, host = sup.policies[f.host], bus.hosts[f.host]
        reports = sup.reported(f.host)
        if f.end == float("inf"):
            if policy.mode == "no" or policy.max_restarts is None:
                continue          # never reported (mode "no"), or restarted forever by the file's choice
            if host.alive or len(reports) != 1 or sup.restarts[f.host] != policy.max_restarts:
                v.fail(f"crash_loop_reported: {f.host} in a crash loop from {f.start:.3f}: alive={host.alive}, "
                       f"{len(reports)} reports after {sup.restarts[f.host]} restarts "
                       f"(policy: {policy.max_restarts})")
                continue
            by_hand = {g.end for g in faults if isinstance(g, Crash) and g.host == f.host}
            later = [s for s in host.starts if s > reports[0].t and s not in by_hand]
            if later:
                v.fail(f"crash_loop_reported: {f.host} reported at {reports[0].t:.3f} but started at {later[0]:.3f}")
        elif policy.mode != "no" and (reports or not host.alive):
            v.fail(f"crash_loop_reported: {f.host}'s crash loop ended at {f.end:.3f} but the host is "
                   f"{'reported' if reports else 'down'} at the end")


def _check_decisions(bus: Bus, recs: dict[int, dict[str, Any]], attacked: tuple[int, ...], v: Verdict) -> None:
    audit = bus.hosts[FUSION].audit
    seen: set[tuple[Any, ...]] = set()
    for k, r in sorted(recs.items()):
        honest = sorted(set(r["quarantined"]) - set(attacked))
        if honest:
            v.fail(f"no_honest_quarantine: step {k} quarantined {honest}")
        decided = [tuple(e) for e in r["events"]] + ([(k, None, "alarm", "central")] if r["central_alarm"] else [])
        for key in decided:
            if key in seen:
                v.fail(f"audit_once: {key} decided twice")
            seen.add(key)
            if key not in audit:
                v.fail(f"audit_once: {key} not in the audit log")


def _reference_fusion(world: World, reduced: list[ReducedModel], modes: np.ndarray, u_prev: list[Any],
                      recs: dict[int, dict[str, Any]], estimates: _Estimates, updated: np.ndarray,
                      v: Verdict) -> None:
    m = world.model.m
    ref = Defender(world.model, world.defender, reduced)
    last_u = None
    joins = sorted(k for k, r in recs.items() if r.get("joined"))
    lost = False
    for k in range(world.steps):
        r = recs.get(k)
        if r is None or (lost and not r.get("joined")):
            # A record lost (a torn crash, or fusion down): what fusion had from here on is unknown until
            # it joins the run again (a fusion that lost its disk), if it does; judged again from there.
            if not any(j > k for j in joins):
                return
            lost = True
            continue
        lost = False
        if r.get("joined"):
            # fusion joined at k without a checkpoint: a new defender, its ledger rebuilt over the warm-up
            ref, last_u = _joined_reference(world, reduced, modes, updated, *r["joined"]), None
        mode, prev = int(modes[k]), (int(modes[k - 1]) if k else None)
        est, y = {}, np.full(m, np.nan)
        for s in range(m):
            body = estimates.get((s, k))
            if s in r["missing"] or body is None or not body["updated"] or s in r["unsynced"]:
                continue
            est[s] = (np.asarray(body["zeta"]), body["z"])
            y[s] = body["y"]
        u = last_u if r["input_missing"] else u_prev[k]
        for s in r.get("resets", []):      # fusion reset a re-synchronizing sensor's ledger blocks here
            ref.reset_sensor(int(s))
        res = ref.step(k, mode, prev, u, est, y, updated=updated[k])
        last_u = res.u
        err = float(np.max(np.abs(np.asarray(r["x_fused"]) - res.x_fused)) / (1.0 + np.max(np.abs(res.x_fused))))
        v.max_error = max(v.max_error, err)
        v.compared_steps = k + 1
        if not err <= TOLERANCE:
            v.fail(f"fused_equals_reference: step {k} off by {err:.3g} (used {r['used']}, missing {r['missing']})")
            return


def _joined_reference(world: World, reduced: list[ReducedModel], modes: np.ndarray, updated: np.ndarray,
                      first: int, k0: int) -> Defender:
    """The reference defender of a fusion that joined at ``k0``: fresh, its ledger run from the prior
    over steps ``first .. k0 - 1`` with the sensors' actual update masks (the skips they report, which
    fusion replays), the rest as at step 0 (Defender.rejoin)."""
    ref = Defender(world.model, world.defender, reduced)
    for j in range(first, k0):
        ref.ledger.step(int(modes[j]), int(modes[j - 1]) if j > first else None, updated[j])
    ref.rejoin()
    return ref


def _healed_at(f: Fault, bus: Bus) -> float:
    """When a fault stops acting: its end; a crash loop's when its host runs again (a loop for good:
    its start, from when the rest goes on without that host)."""
    if not isinstance(f, CrashLoop):
        return f.end
    host = bus.hosts[f.host]
    back = [s for s in host.starts if s >= f.end]
    return back[-1] if back and host.alive else f.start


def _check_recovery(world: World, faults: tuple[Fault, ...], recs: dict[int, dict[str, Any]],
                    truth: dict[int, dict[str, Any]], since: dict[int, set[int]], v: Verdict,
                    bus: Bus, given_up: set[str]) -> None:
    healed = max((_healed_at(f, bus) for f in faults), default=0.0)
    wiped = {f.host for f in faults if isinstance(f, Crash) and f.wipe}
    gone = {s for name, ids in world.sensor_hosts() if name in given_up for s in ids}
    bad = [k for k, r in sorted(recs.items())
           if truth[k]["t"] >= healed and (set(r["missing"]) - gone or r["input_missing"])]
    last_bad = max(bad, default=None)
    v.recovery_checked = sum(1 for k in recs if truth[k]["t"] >= healed + RECOVERY_S)
    v.recovery_s = 0.0 if last_bad is None else max(0.0, truth[last_bad]["t"] - healed)
    if last_bad is not None and v.recovery_s > RECOVERY_S:
        v.fail(f"recovered: step {last_bad} incomplete {v.recovery_s:.2f} s after the last fault healed "
               f"(missing {recs[last_bad]['missing']})")
    resynced = set(since)
    if resynced and not wiped:
        v.fail(f"recovered: sensors {sorted(resynced)} restarted from the prior with no disk lost")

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
- ``finished``: fusion processed every step;
- ``recovered``: from ``RECOVERY_S`` after the last fault healed, every step is complete (every
  sensor not resynced delivered in time, the input there).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mtd.defender import Defender
from mtd.filters import ReducedFilter, ReducedModel
from mtd.keys import default_nodes, node_keys
from mtd.nodes.protocol import Keychain, parse_skipped, transducer_id
from mtd.seal import open_sealed
from mtd.wire.estimates import HostLayout, parse_estimates

from .bus import Bus
from .deployment import ATTACKER, FUSION, PLANT, World
from .faults import Crash, Fault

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

    def fail(self, what: str) -> None:
        self.ok = False
        if len(self.violations) < 20:
            self.violations.append(what)


def _open_all(bus: Bus, world: World, attacked: tuple[int, ...],
              reduced: list[ReducedModel]) -> tuple[dict, dict, set[int]]:
    """Genuine readings ``{(s, k): y}`` (what each sensor's transducer gave it: the plant's reading,
    or the attacker's tampered one for an attacked sensor) and estimates ``{(s, k): body}`` off the
    wire trace, each opened with the keys its receiver holds; and the sensors that published two
    different estimates for one step (restarted from nothing before they re-synchronise, they skip
    from step 0 again and so rewrite their history)."""
    model = world.model
    hosts = world.key_hosts()
    nodes = default_nodes(model.m, attacker=bool(attacked), hosts=hosts)
    fusion_keys = Keychain(node_keys(world.root, "fusion", nodes, attacked=attacked, hosts=hosts))
    names = {f"dst/plant/reading/{name}": s for s, name in enumerate(model.sensor_names)}
    tampered = {f"dst/tampered/{name}": s for s, name in enumerate(model.sensor_names)}
    est_hosts = {f"dst/sensor/{h}/estimates": h for h in hosts}
    layouts = {h: HostLayout(ids, tuple(reduced[i].dim for i in ids)) for h, ids in hosts.items()}
    chains = {h: Keychain(node_keys(world.root, f"sensor-{h}", nodes, attacked=attacked, hosts=hosts)) for h in hosts}
    chain_of = {s: chains[h] for h, ids in hosts.items() for s in ids}
    reading_keys = {s: ({transducer_id(model.sensor_names[s]): chain_of[s].key(f"transducer/{s}")} if s in attacked
                        else chain_of[s].ring(f"transducer/{s}", "plant")) for s in range(model.m)}
    readings: dict[tuple[int, int], float] = {}
    estimates: dict[tuple[int, int], dict[str, Any]] = {}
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
            env = open_sealed(payload, fusion_keys.ring(f"estimates/{h}", f"sensor-{h}"), expect_type="estimate")
            entries, _ = parse_estimates(env.body, env.step, layouts[h])
            for e in entries:
                body = {"zeta": e.zeta, "z": e.z, "y": e.y, "updated": e.updated, "since": e.since,
                        "skipped": [list(r) for r in e.skipped]}
                first = estimates.setdefault((e.sensor, env.step), body)
                if first is not body and not _same(first, body):
                    rewritten.add(e.sensor)
    return readings, estimates, rewritten


def _same(a: dict[str, Any], b: dict[str, Any]) -> bool:
    return a["updated"] == b["updated"] and np.array_equal(np.asarray(a["zeta"]), np.asarray(b["zeta"]))


def _sensor_actions(model_m: int, steps: int, estimates: dict) -> tuple[np.ndarray, dict[int, set[int]]]:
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


def _reference_sensors(world: World, reduced: list[ReducedModel], modes: np.ndarray, u_prev: list,
                       readings: dict, updated: np.ndarray, since: dict[int, set[int]], attacked: tuple[int, ...],
                       estimates: dict, verdict: Verdict) -> None:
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
    recs: dict[int, dict[str, Any]] = {}
    for r in bus.hosts[FUSION].records:
        if "k" not in r:
            continue
        if r["k"] in recs:
            verdict.fail(f"audit_once: step {r['k']} fused twice")
        recs[r["k"]] = r
    return recs


def check(bus: Bus, world: World, faults: tuple[Fault, ...], reduced: list[ReducedModel]) -> Verdict:
    """The verdict on one finished run of ``world`` under ``faults`` on ``bus``."""
    v = Verdict(ok=True)
    for host in bus.hosts.values():
        for crash in host.crashes:
            v.fail(f"no_raise: {host.name} raised at {crash.splitlines()[0]}: {crash.strip().splitlines()[-1]}")
    attacked = tuple(world.attack.sensors) if world.attack is not None else ()
    recs = _records(bus, v)
    torn = any(isinstance(f, Crash) and f.host == FUSION and f.torn is not None for f in faults)
    if bus.hosts[FUSION].finished is None or (len(recs) < world.steps and not torn):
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
    _check_recovery(world, faults, recs, truth, since, v)
    return v


def _check_decisions(bus: Bus, recs: dict[int, dict[str, Any]], attacked: tuple[int, ...], v: Verdict) -> None:
    audit = bus.hosts[FUSION].audit
    seen: set[tuple] = set()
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


def _reference_fusion(world: World, reduced: list[ReducedModel], modes: np.ndarray, u_prev: list,
                      recs: dict[int, dict[str, Any]], estimates: dict, updated: np.ndarray,
                      v: Verdict) -> None:
    m = world.model.m
    ref = Defender(world.model, world.defender, reduced)
    last_u = None
    for k in range(world.steps):
        r = recs.get(k)
        if r is None:
            return   # a record lost with a torn crash: what fusion had at k is unknown from here on
        mode, prev = int(modes[k]), (int(modes[k - 1]) if k else None)
        est, y = {}, np.full(m, np.nan)
        for s in range(m):
            body = estimates.get((s, k))
            if s in r["missing"] or body is None or not body["updated"] or s in r["unsynced"]:
                continue
            est[s] = (np.asarray(body["zeta"]), body["z"])
            y[s] = body["y"]
        u = last_u if r["input_missing"] else u_prev[k]
        res = ref.step(k, mode, prev, u, est, y, updated=updated[k])
        last_u = res.u
        err = float(np.max(np.abs(np.asarray(r["x_fused"]) - res.x_fused)) / (1.0 + np.max(np.abs(res.x_fused))))
        v.max_error = max(v.max_error, err)
        v.compared_steps = k + 1
        if not err <= TOLERANCE:
            v.fail(f"fused_equals_reference: step {k} off by {err:.3g} (used {r['used']}, missing {r['missing']})")
            return


def _check_recovery(world: World, faults: tuple[Fault, ...], recs: dict[int, dict[str, Any]],
                    truth: dict[int, dict[str, Any]], since: dict[int, set[int]], v: Verdict) -> None:
    healed = max((f.end for f in faults), default=0.0)
    wiped = {f.host for f in faults if isinstance(f, Crash) and f.wipe}
    bad = [k for k, r in sorted(recs.items())
           if truth[k]["t"] >= healed and (r["missing"] or r["input_missing"])]
    last_bad = max(bad, default=None)
    v.recovery_checked = sum(1 for k in recs if truth[k]["t"] >= healed + RECOVERY_S)
    v.recovery_s = 0.0 if last_bad is None else max(0.0, truth[last_bad]["t"] - healed)
    if v.recovery_s > RECOVERY_S:
        v.fail(f"recovered: step {last_bad} incomplete {v.recovery_s:.2f} s after the last fault healed "
               f"(missing {recs[last_bad]['missing']})")
    resynced = set(since)
    if resynced and not wiped:
        v.fail(f"recovered: sensors {sorted(resynced)} restarted from the prior with no disk lost")

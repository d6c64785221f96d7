"""A whole deployment on the in-memory bus: scheduler, fusion, sensor hosts, attacker and plant nodes.

:func:`build` adds to a :class:`mtd.dst.bus.Bus` the same nodes the services run, with keys derived
in memory from one root secret (``mtd.keys.node_keys``, as ``mtd keys init`` would write them) and
the random streams of ``mtd.sim.simulate``: the plant's noise from ``SeedSequence(seed).spawn(2)[0]``
and the attacker's from ``[1]``. A lockstep run with no faults then reproduces ``simulate`` (a test).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from functools import partial

import numpy as np

from mtd.attacks import Attacker, make_policy
from mtd.control import lqr_gains
from mtd.defender import DefenderConfig
from mtd.filters import ReducedModel, reduce_all
from mtd.keys import NodeKeys, default_nodes, node_keys, schedule_secret
from mtd.model import Model
from mtd.nodes.attacker import AttackerNode, AttackerSettings
from mtd.nodes.fusion import RESYNC_AFTER, RESYNC_WARMUP, FusionNode, FusionSettings
from mtd.nodes.plant import PlantNode, PlantSettings
from mtd.nodes.protocol import Keychain, Topics
from mtd.nodes.scheduler import SchedulerNode, SchedulerSettings
from mtd.nodes.sensor import SensorHost, SensorSettings
from mtd.plant import Plant
from mtd.schedule import Schedule
from mtd.sim import AttackSpec

from .bus import Bus

__all__ = ["World", "build", "host_name", "FUSION", "PLANT", "SCHEDULER", "ATTACKER"]

FUSION, PLANT, SCHEDULER, ATTACKER = "fusion", "plant", "scheduler", "attacker"


@dataclass(frozen=True, kw_only=True)
class World:
    """What one simulated deployment runs: model, secrets, seeds, processes and their options."""

    model: Model
    root: bytes
    seed: int
    steps: int
    #: sensor hosts: name -> hosted sensor ids (default: two hosts splitting the sensors)
    hosts: tuple[tuple[str, tuple[int, ...]], ...] = ()
    attack: AttackSpec | None = None
    defender: DefenderConfig = field(default_factory=lambda: DefenderConfig(feedback=True))
    lockstep: bool = True
    rate: float = 20.0
    deadline_s: float = 0.02
    skip_grace_s: float = 0.01
    checkpoint_sensors: bool = True
    checkpoint_fusion: bool = True
    lead: int = 2
    #: fusion's hold-out of a re-synchronizing sensor and its join warm-up (FusionSettings.resync_warmup)
    resync_warmup: int = RESYNC_WARMUP
    #: how far behind the plant a fusion without checkpoint joins the run (FusionSettings.resync_after)
    resync_after: int = RESYNC_AFTER
    #: realtime: planned inputs sent with each control (FusionSettings.plan_steps)
    plan_steps: int = 10

    def sensor_hosts(self) -> tuple[tuple[str, tuple[int, ...]], ...]:
        if self.hosts:
            return self.hosts
        m = self.model.m
        half = (m + 1) // 2
        return (("sensors_a", tuple(range(half))), ("sensors_b", tuple(range(half, m))))

    def key_hosts(self) -> dict[str, tuple[int, ...]]:
        """The sensor hosts as the keys know them: :func:`host_name` of each process -> its sensors."""
        return {host_name(name): ids for name, ids in self.sensor_hosts()}

    def schedule(self) -> Schedule:
        return Schedule(schedule_secret(self.root), self.model.n_modes, self.model.epoch_length, self.model.n)

    def modes(self) -> np.ndarray:
        return self.schedule().modes(self.steps)


def host_name(process: str) -> str:
    """The key-file host name of a sensor process on the bus (``sensors_a`` -> ``sensors-a``, node
    ``sensor-sensors-a``): a host name is dash-separated lowercase chunks."""
    return process.replace("_", "-").lower()


@functools.lru_cache(maxsize=16)
def _node_keys(root: bytes, m: int, attacked: tuple[int, ...],
               hosts: tuple[tuple[str, tuple[int, ...]], ...]) -> dict[str, NodeKeys]:
    """Every node's keys (HKDF from ``root``): the same for every seed of one deployment, so derived
    once per process. NodeKeys are frozen; callers must not change the dict."""
    layout = dict(hosts)
    nodes = default_nodes(m, attacker=bool(attacked), hosts=layout)
    return {name: node_keys(root, name, nodes, attacked=attacked, hosts=layout) for name in nodes}


def build(bus: Bus, world: World, reduced: list[ReducedModel] | None = None) -> None:
    """Add every process of ``world`` to ``bus`` (started in dependency order, the plant last)."""
    model = world.model
    reduced = reduced if reduced is not None else reduce_all(model)
    attacked = tuple(world.attack.sensors) if world.attack is not None else ()
    keys = _node_keys(world.root, model.m, attacked, tuple(sorted(world.key_hosts().items())))
    topics = Topics("dst")
    schedule = world.schedule()
    N = model.epoch_length

    bus.add(SCHEDULER, lambda seq: SchedulerNode(schedule.mode_of_epoch, N, Keychain(keys["scheduler"]), topics,
                                                 SchedulerSettings(lead=world.lead), seq))
    fusion_settings = FusionSettings(defender=world.defender, lockstep=world.lockstep, deadline_s=world.deadline_s,
                                     steps=world.steps, lead=world.lead, checkpoint=world.checkpoint_fusion,
                                     resync_warmup=world.resync_warmup, resync_after=world.resync_after,
                                     plan_steps=0 if world.lockstep else world.plan_steps)
    bus.add(FUSION, lambda seq: FusionNode(model, reduced, Keychain(keys["fusion"]), topics, fusion_settings, seq))
    for name, ids in world.sensor_hosts():
        settings = SensorSettings(ids=ids, host=host_name(name), tampered=tuple(i for i in ids if i in attacked),
                                  lead=world.lead, realtime=not world.lockstep, skip_grace_s=world.skip_grace_s,
                                  checkpoint=world.checkpoint_sensors)
        chain = Keychain(keys[f"sensor-{host_name(name)}"])
        bus.add(name, partial(SensorHost, model, reduced, chain, topics, settings))  # (next_seq) -> node
    plant_ss, attack_ss = np.random.SeedSequence(world.seed).spawn(2)
    if world.attack is not None:
        spec = world.attack
        gains = lqr_gains(model) if world.defender.feedback and model.B is not None else None

        def make_attacker(leaked):  # type: ignore[no-untyped-def]
            return Attacker(make_policy(spec.policy, model, attacked, kappa=spec.kappa, start=spec.start,
                                        rng=np.random.default_rng(attack_ss), leaked_schedule=leaked,
                                        feedback_gains=gains, threshold=spec.threshold,
                                        input_model=spec.input_model, belief=spec.belief))

        bus.add(ATTACKER, lambda seq: AttackerNode(model, Keychain(keys["attacker"]), topics,
                                                   AttackerSettings(sensors=attacked, start=spec.start), make_attacker,
                                                   seq, leaked_schedule=schedule.mode_of_epoch))
    plant_settings = PlantSettings(steps=world.steps, lockstep=world.lockstep, rate=world.rate, lead=world.lead)
    bus.add(PLANT, lambda seq: PlantNode(model, Plant(model, np.random.default_rng(plant_ss)), Keychain(keys["plant"]),
                                         topics, plant_settings, seq))

"""Every deploy file users run (paper, clean, oracle, secure), simulated under the fault schedules.

The deploy file's own service commands are parsed with each service's own argument parser and
config (``services.<role>.__main__``), so the simulated deployment has the file's hosts, tampered
sensors, checkpoints, deadline, detectors, rate and attack; a process is crashed only if the file
gives it a restart policy, and restarts with its checkpoint only if the file gives it one (none of
the four checkpoints its sensors: a restarted sensor host starts from nothing, and before step 50
it skips from step 0 again, a second history of the same steps that mtd.dst.check then does not
compare with its reference; the other invariants are judged). The virtual supervisor applies each
process's restart policy as the launcher parses it from the file (``deploy.launcher.spec``), and a
crash loop of a restartable sensor host must end reported after the file's number of restarts.
"""

from __future__ import annotations

import dataclasses
import tomllib
from pathlib import Path

import pytest

from deploy.launcher.spec import load_spec
from mtd.dst.deployment import FUSION, World
from mtd.dst.faults import CrashLoop, draw
from mtd.dst.run import ROOT, run_world
from mtd.model import paper_model
from mtd.sim import AttackSpec
from services.attacker.__main__ import AttackerConfig
from services.attacker.__main__ import build_parser as attacker_parser
from services.fusion.__main__ import FusionConfig
from services.fusion.__main__ import build_parser as fusion_parser
from services.plant.__main__ import PlantConfig
from services.plant.__main__ import build_parser as plant_parser
from services.sensor.__main__ import SensorConfig
from services.sensor.__main__ import build_parser as sensor_parser

DEPLOY = Path(__file__).resolve().parents[2] / "deploy"
STEPS = 24
SEEDS = (0, 1)
PLACES = {"{python}": "python", "{run_dir}": "/nonexistent", "{router}": "tcp/127.0.0.1:1", "{deployment}": "dst"}


def _argv(service: dict) -> list[str]:
    cmd = [PLACES.get(x, x) for x in service["command"]]
    return [arg.replace("{run_dir}", "/nonexistent") for arg in cmd[3:]]   # after python -m services.<role>


def world_of(path: Path, seed: int) -> tuple[World, set[str], set[str]]:
    """The simulated deployment of one deploy file; and which hosts may crash, and which checkpoint."""
    spec = tomllib.loads(path.read_text())["services"]
    role = {name: s["command"][2].split(".")[-1] for name, s in spec.items()}
    fusion = FusionConfig.from_args(fusion_parser().parse_args(_argv(spec["fusion"])))
    plant = PlantConfig.from_args(plant_parser().parse_args(_argv(spec["plant"])))
    sensors = {name: SensorConfig.from_args(sensor_parser().parse_args(_argv(s)))
               for name, s in spec.items() if role[name] == "sensor"}
    attack = None
    if "attacker" in spec:
        a = AttackerConfig.from_args(attacker_parser().parse_args(_argv(spec["attacker"])))
        attack = AttackSpec(a.policy, a.sensors, a.kappa, a.start, threshold=a.threshold, input_model=a.input_model)
    restartable = {name for name, s in spec.items() if s.get("restart") and role[name] in ("sensor", "fusion")}
    checkpointed = {name for name, c in sensors.items() if c.checkpoint is not None}
    if fusion.checkpoint is not None:
        checkpointed.add(FUSION)
    world = World(model=_paper(), root=ROOT, seed=seed, steps=STEPS, attack=attack, defender=fusion.defender,
                  lockstep=fusion.mode == "lockstep", rate=plant.rate, deadline_s=fusion.deadline_ms / 1000.0,
                  hosts=tuple((name, c.ids) for name, c in sensors.items()),
                  checkpoint_sensors=bool(checkpointed - {FUSION}), checkpoint_fusion=FUSION in checkpointed)
    return world, restartable, checkpointed


_MODEL = []


def _paper():
    if not _MODEL:
        _MODEL.append(paper_model(0))
    return _MODEL[0]


def policies_of(path: Path, world: World) -> dict:
    """The launcher's own RestartPolicy of every simulated process, parsed from the deploy file."""
    hosts = {"scheduler", FUSION, "plant", "attacker", *(h for h, _ in world.sensor_hosts())}
    return {inst.name: inst.restart for inst in load_spec(path).instances() if inst.name in hosts}


@pytest.mark.parametrize("name", ["paper", "clean", "oracle", "secure"])
def test_deploy_file_under_fault_schedules(name):
    """Seeds of loss, duplication, delay, partition, slow node, forgery and (where the file restarts
    the process) crashes leave every invariant intact for the deploy file's own deployment."""
    for seed in SEEDS:
        world, restartable, _checkpointed = world_of(DEPLOY / f"{name}.toml", seed)
        hosts = ["scheduler", FUSION, "plant", *(h for h, _ in world.sensor_hosts())]
        victims = [h for h in restartable if h != FUSION]
        faults = draw(seed, hosts=hosts, sensor_hosts=victims or ["(none)"], horizon=STEPS / world.rate,
                      crash_fusion=FUSION in restartable)
        faults = tuple(f for f in faults if getattr(f, "host", "") != "(none)")
        bus, verdict = run_world(dataclasses.replace(world), faults, seed, policies_of(DEPLOY / f"{name}.toml", world))
        assert verdict.ok, (name, seed, faults, verdict.violations)
        assert bus.hosts[FUSION].finished == 0


@pytest.mark.parametrize("name", ["paper", "clean", "oracle", "secure"])
def test_deploy_file_crash_loop_is_reported_after_its_restarts(name):
    """A restartable sensor host of the file that dies on every start from 0.2 s: the launcher's
    policy from the file restarts it max_restarts times, then reports it; fusion (which these files
    do not restart) goes on to the last step without its sensors."""
    world, restartable, _ = world_of(DEPLOY / f"{name}.toml", 0)
    policies = policies_of(DEPLOY / f"{name}.toml", world)
    victim = min(h for h in restartable if h != FUSION)
    bus, verdict = run_world(world, (CrashLoop(victim, 0.2),), 0, policies)
    assert verdict.ok, (name, victim, verdict.violations)
    assert not bus.hosts[victim].alive
    assert len(bus.hosts[victim].starts) == 1 + policies[victim].max_restarts
    assert bus.hosts[FUSION].finished == 0

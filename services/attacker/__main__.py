"""Attacker: sits on the transducer wires of the compromised sensors and tampers with their readings.

    python -m services.attacker --model model.npz --keys keys/ --policy guess --sensors 5,6,7,8,9 \\
        --kappa 2 --start 0 --seed 0 [--leaked-keys keys/scheduler.key]

Threat model (DESIGN section 6): the attacker owns the transducers of the compromised sensors and
nothing else. It holds ``attacker.key``, which grants exactly the transducer keys of those sensors
(``mtd keys init --attacker 5-9``): it opens their true readings on ``plant/reading/<s>`` and writes
what they report on ``tampered/<s>`` (type ``tampered``, source ``transducer-<s>``), which the
compromised sensor reads instead. It cannot open any other stream (inputs, estimates, the schedule).
The paper's additive policies never look at the readings (``mtd.attacks.Attacker``); ``--policy
adaptive`` (docs/adaptive.md) learns the mode from them with a bank of one filter per mode.

Per step k it waits until it has the readings of *all* compromised sensors, calls
``Attacker(policy).tamper(k, readings)`` once for them together, and publishes them. Its generator is
``default_rng(SeedSequence(seed).spawn(2)[1])``, as in ``mtd.sim.simulate``. ``--policy oracle``
needs ``--leaked-keys``, the leaked-secret case: the scheduler's key file (it computes the schedule
from the secret), or any file that opens the ``switch`` stream, a sensor's say (it decrypts every
switching command it overhears on ``sched/switch`` and waits, before a step, until it knows that
step's mode; commands come ``lead`` epochs ahead, so in lockstep it never waits).
"""

from __future__ import annotations

import argparse
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import zenoh

from mtd.attacks import INPUT_MODELS, POLICIES, Attacker, make_policy
from mtd.control import lqr_gains
from mtd.keys import KeyFileError, MissingKey, load_node_keys
from mtd.model import Model, load_metadata, load_model
from mtd.nodes.attacker import AttackerNode, AttackerSettings
from mtd.schedule import Schedule
from mtd.seal import SealKey
from services.common import Shutdown, add_common_args, config_from_args, log_event, run_service, setup_logging
from services.protocol import Keychain, SeqSource, Topics, parse_ids
from services.runtime import Runtime


@dataclass(frozen=True)
class AttackerConfig:
    model: Path
    keys: Path
    policy: str
    sensors: tuple[int, ...]
    kappa: float
    start: int
    seed: int
    leaked_keys: Path | None
    threshold: float
    input_model: str
    feedback: bool
    belief: str | None
    node_id: str
    deployment: str
    log_level: str

    @classmethod
    def from_args(cls, a: argparse.Namespace) -> AttackerConfig:
        sensors = parse_ids(a.sensors)
        if not sensors:
            raise SystemExit("--sensors: at least one sensor index")
        if a.policy == "oracle" and not a.leaked_keys:
            raise SystemExit("--policy oracle needs --leaked-keys (a leaked key file that opens the schedule)")
        return cls(Path(a.model), Path(a.keys), a.policy, sensors, a.kappa, a.start, a.seed,
                   Path(a.leaked_keys) if a.leaked_keys else None, a.threshold, a.input_model, a.feedback,
                   a.belief, a.id, a.deployment, a.log_level)


def _leaked(cfg: AttackerConfig, model: Model) -> tuple[Callable[[int], int] | None, Mapping[str, SealKey] | None]:
    """What a leaked key file gives: the schedule itself (the scheduler's secret), or the key to
    overhear the switching commands (any file that opens the switch stream, a sensor's say)."""
    if cfg.leaked_keys is None:
        return None, None
    leaked_file = load_node_keys(cfg.leaked_keys)
    grant = leaked_file.streams.get("switch")
    if leaked_file.schedule_secret is not None:
        return Schedule(leaked_file.schedule_secret, model.n_modes, model.epoch_length, model.n).mode_of_epoch, None
    if grant is not None and grant.aead is not None:
        return None, {"scheduler": SealKey(grant.mac, grant.aead)}
    raise SystemExit(f"{cfg.leaked_keys} holds neither the schedule secret nor a key of the switch stream")


def build_node(cfg: AttackerConfig) -> AttackerNode:
    """The attacker node; its generator is ``SeedSequence(seed).spawn(2)[1]``, as in ``mtd.sim``."""
    model = load_model(cfg.model)
    for s in cfg.sensors:
        if not 0 <= s < model.m:
            raise SystemExit(f"sensor index {s} out of range 0..{model.m - 1}")
    _, attack_ss = np.random.SeedSequence(cfg.seed).spawn(2)
    leaked_schedule, switch_key = _leaked(cfg, model)
    # The public feedback design (the adaptive policy's bank models the closed loop with it).
    gains = lqr_gains(model) if cfg.feedback and model.B is not None else None
    belief = _belief(cfg.belief, cfg.model) if cfg.policy == "fdi" else None

    def make_attacker(leaked: Callable[[int], int] | None) -> Attacker:
        return Attacker(make_policy(cfg.policy, model, cfg.sensors, kappa=cfg.kappa, start=cfg.start,
                                    rng=np.random.default_rng(attack_ss), leaked_schedule=leaked,
                                    feedback_gains=gains, threshold=cfg.threshold, input_model=cfg.input_model,
                                    belief=belief))
    try:
        keys = Keychain(load_node_keys(cfg.keys / "attacker.key"))
        return AttackerNode(model, keys, Topics(cfg.deployment), AttackerSettings(sensors=cfg.sensors, start=cfg.start),
                            make_attacker, SeqSource().next, leaked_schedule=leaked_schedule, switch_key=switch_key)
    except (MissingKey, KeyFileError) as err:
        raise SystemExit(f"{err}; the attacker's key file is made with: mtd keys init {cfg.keys} --attacker "
                         f"{','.join(map(str, cfg.sensors))}") from err


def _belief(text: str | None, model_path: Path) -> str | int | np.ndarray | None:
    """--belief of the fdi policy: None (mode 0), a mode index, "guess", or "nominal" (the static H the
    attacker learned before the D-FACTS moved: meta_grid_H_nominal of a grid model file)."""
    if text is None or text == "guess":
        return text
    if text == "nominal":
        meta = load_metadata(model_path)
        if "grid_H_nominal" not in meta:
            raise SystemExit(f"--belief nominal: {model_path} records no nominal H (meta_grid_H_nominal; a grid "
                             "model from mtd model grid has one)")
        return np.asarray(meta["grid_H_nominal"], float)
    try:
        return int(text)
    except ValueError:
        raise SystemExit(f"--belief must be a mode index, guess or nominal, found {text!r}") from None


def run(cfg: AttackerConfig, zconf: zenoh.Config, shutdown: Shutdown) -> int:
    logger = setup_logging("attacker", cfg.node_id, cfg.log_level)
    node = build_node(cfg)
    with zenoh.open(zconf) as session:
        rt = Runtime(node, session, logger=logger, deployment=cfg.deployment, node_id=cfg.node_id, shutdown=shutdown)
        log_event(logger, "attacker.up", policy=cfg.policy, sensors=",".join(map(str, cfg.sensors)),
                  kappa=cfg.kappa, start=cfg.start, leaked=cfg.leaked_keys is not None)
        return rt.run()


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m services.attacker",
        description="Tamper with the transducer streams of compromised sensors: reads plant/reading/<s>, "
                    "publishes tampered/<s>. Holds only the transducer keys of those sensors (attacker.key); "
                    "--leaked-keys models a leaked scheduler key.",
    )
    p.add_argument("--model", required=True, help="model file (.npz): public knowledge Gamma")
    p.add_argument("--keys", required=True,
                   help="key directory; only attacker.key is read (the compromised sensors' transducer keys)")
    p.add_argument("--policy", choices=POLICIES, default="guess", help="attack policy (default guess)")
    p.add_argument("--sensors", required=True, help="compromised sensor indices, e.g. 5,6,7,8,9 or 5-9")
    p.add_argument("--kappa", type=float, default=2.0, help="attack size in innovation std devs (default 2)")
    p.add_argument("--start", type=int, default=0, help="first attacked step (default 0)")
    p.add_argument("--seed", type=int, default=0, help="run seed, as mtd.sim.simulate(seed=...) (default 0)")
    p.add_argument("--leaked-keys", help="a leaked key file for --policy oracle: the scheduler's (schedule "
                                         "secret) or any that opens the switch stream, e.g. a sensor's")
    p.add_argument("--threshold", type=float, default=0.0,
                   help="adaptive: inject in an epoch only once the posterior of its best mode reaches this (default 0)")
    p.add_argument("--input-model", choices=INPUT_MODELS, default="closed_loop",
                   help="adaptive: how its mode bank treats the secret input (default closed_loop: the public "
                        "feedback law)")
    p.add_argument("--feedback", action=argparse.BooleanOptionalAction, default=True,
                   help="whether the deployment runs the (public) feedback design (default on)")
    p.add_argument("--belief", default=None,
                   help="fdi: the mode the stealthy injection a = H(j') c is built for: a mode index (default 0), "
                        "guess (a new guess each epoch) or nominal (the grid model's pre-D-FACTS H)")
    p.add_argument("--id", default="attacker", help="liveliness id (default attacker)")
    add_common_args(p)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    cfg = AttackerConfig.from_args(args)
    shutdown = Shutdown()
    try:
        return run(cfg, config_from_args(args), shutdown)
    finally:
        shutdown.restore()


if __name__ == "__main__":
    run_service(main)

"""Plant: the simulated physical world, and the clock of the deployment.

    python -m services.plant --model model.npz --keys keys/ --seed 0 --steps 300 \\
        --mode lockstep|realtime [--rate 20] [--record truth.jsonl]

Node id ``plant``. Per step k:

1. obtains mode_k from the scheduler's switching commands (``ModeBook``, query fallback);
2. publishes ``plant/input`` for step k: the input u_{k-1} it applied to reach x_k (``has_u`` False
   when none was applied: step 0, or no feedback), then one ``plant/reading/<sensor>`` per sensor
   (body ``{"y": float}``; the readings draw v_k);
Every body is sealed with its stream's key (``mtd.seal``): the readings with each sensor's
transducer key, the input with the input key; the plant reads only ``fusion/control``.

3. lockstep: waits for ``fusion/control`` of step k and advances with its ``u`` (``None`` if fusion
   sends none); realtime: at the next tick advances with the latest fused input it has received
   (for step k if it arrived, else the newest older one, else none) and says so in the next
   ``plant/input``;
4. records ground truth (k, mode, x_k, u_k applied, wall time t) to ``--record``: truth never goes on
   the network.

Real time uses congestion control DROP (a frozen consumer never delays the clock); the published
inputs stay available on the queryable ``plant/history/input/<first>/<last>`` for a sensor or fusion
that lost one (the query must carry its sealed ``query`` envelope).
When no switching command is known for the next step (the scheduler is down longer than its lead),
the plant halts, records ``schedule_exhausted`` and, once a command arrives, ``schedule_restored``.

Random draws: ``Plant(model, default_rng(SeedSequence(seed).spawn(2)[0]))``, exactly as
``mtd.sim.simulate``, so a lockstep run reproduces it. Exit 0 after ``--steps`` (0 = until signalled).
"""

from __future__ import annotations

import argparse
import logging
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import zenoh

from mtd.keys import load_node_keys
from mtd.model import load_model
from mtd.nodes.plant import PlantNode, PlantSettings
from mtd.plant import Plant
from services.common import Shutdown, add_common_args, config_from_args, log_event, run_service, setup_logging
from services.protocol import SWITCH_INTERVAL_S, Keychain, SeqSource, Topics
from services.runtime import Runtime, Sinks

NODE = "plant"
MATCH_WAIT_S = 3.0  # at start, wait at most this long for every stream to have a subscriber


@dataclass(frozen=True)
class PlantConfig:
    model: Path
    keys: Path
    seed: int
    steps: int
    mode: str
    rate: float
    record: Path | None
    lead: int
    wait_fusion_s: float
    node_id: str
    deployment: str
    log_level: str

    @classmethod
    def from_args(cls, a: argparse.Namespace) -> PlantConfig:
        if a.steps < 0 or a.rate <= 0:
            raise SystemExit("--steps must be >= 0 and --rate > 0")
        return cls(Path(a.model), Path(a.keys), a.seed, a.steps, a.mode, a.rate,
                   Path(a.record) if a.record else None, a.lead, a.wait_fusion_s, a.id, a.deployment, a.log_level)


def build_node(cfg: PlantConfig) -> PlantNode:
    """The plant node of this configuration; its noise is ``SeedSequence(seed).spawn(2)[0]``, as in
    ``mtd.sim.simulate``."""
    model = load_model(cfg.model)
    plant_ss, _ = np.random.SeedSequence(cfg.seed).spawn(2)
    settings = PlantSettings(steps=cfg.steps, lockstep=cfg.mode == "lockstep", rate=cfg.rate, lead=cfg.lead,
                             wait_fusion_s=cfg.wait_fusion_s)
    return PlantNode(model, Plant(model, np.random.default_rng(plant_ss)),
                     Keychain(load_node_keys(cfg.keys / f"{NODE}.key")), Topics(cfg.deployment), settings,
                     SeqSource().next)


def run(cfg: PlantConfig, zconf: zenoh.Config, shutdown: Shutdown) -> int:
    logger = setup_logging("plant", cfg.node_id, cfg.log_level)
    node = build_node(cfg)

    def subscribers_first(rt: Runtime) -> None:
        # Step 0 must not be lost (seen: a lockstep run whose attacker never got step 0 stalled).
        if unmatched := rt.wait_matched(node.publish_keys(), block=cfg.mode == "lockstep", timeout=MATCH_WAIT_S):
            log_event(logger, "plant.unmatched", level=logging.WARNING, waited_s=MATCH_WAIT_S, keys=unmatched)

    with zenoh.open(zconf) as session:
        rt = Runtime(node, session, logger=logger, deployment=cfg.deployment, node_id=cfg.node_id,
                     shutdown=shutdown, sinks=Sinks(record=cfg.record))
        log_event(logger, "plant.up", mode=cfg.mode, steps=cfg.steps, seed=cfg.seed, n=node.model.n, m=node.model.m)
        return rt.run(before_ready=subscribers_first)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m services.plant",
        description="Simulated plant: applies the scheduled mode and the fused input, publishes readings "
                    "(plant/reading/<sensor>) and the applied input (plant/input); records ground truth.",
    )
    p.add_argument("--model", required=True, help="model file (.npz)")
    p.add_argument("--keys", required=True, help="key directory; only plant.key is read")
    p.add_argument("--seed", type=int, default=0, help="run seed, as mtd.sim.simulate(seed=...) (default 0)")
    p.add_argument("--steps", type=int, default=0, help="steps to run, 0 = until signalled (default 0)")
    p.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep",
                   help="lockstep: wait for fusion's estimate of each step; realtime: fixed rate (default lockstep)")
    p.add_argument("--rate", type=float, default=20.0, help="steps per second in realtime mode (default 20)")
    p.add_argument("--record", help="ground-truth JSONL file (k, mode, x, u)")
    p.add_argument("--lead", type=int, default=2, help="scheduler lead in epochs, for the replay window (default 2)")
    p.add_argument("--wait-fusion-s", type=float, default=0.0,
                   help="lockstep: give up (exit 3) if fusion is silent this long; 0 = wait forever (default)")
    p.add_argument("--id", default="plant", help="liveliness id (default plant)")
    add_common_args(p)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    sys.setswitchinterval(SWITCH_INTERVAL_S)  # see services.protocol.SWITCH_INTERVAL_S
    cfg = PlantConfig.from_args(args)
    shutdown = Shutdown()
    try:
        return run(cfg, config_from_args(args), shutdown)
    finally:
        shutdown.restore()


if __name__ == "__main__":
    run_service(main)

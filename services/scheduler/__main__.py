"""Scheduler: publishes each epoch's sealed switching command ahead of time and answers queries.

    python -m services.scheduler --model model.npz --keys keys/ --lead 2 [--id scheduler-b]

Node id ``scheduler`` (a standby uses the same key file; ``--id`` only changes its liveliness id). The
mode of epoch e is ``Schedule(schedule_secret, ...).mode_of_epoch(e)`` and the command is
``mtd.seal.seal_switch(...)``: sealed, deterministic bytes, so receivers drop a standby's copies as
duplicates.

- publishes ``sched/switch`` for epochs 0..lead at start, then up to ``current + lead`` where
  ``current`` is the epoch of the highest step on a ``plant/input`` message whose header verifies
  with the input stream's MAC key (this node cannot open the input itself), and republishes epochs
  ``current .. current + lead`` every ``--republish-s`` seconds for late joiners;
- a queryable ``sched/epoch/*`` answers the command of any epoch ``0 <= e <= current + lead`` to a
  query that carries a fresh ``query`` envelope for epoch e sealed with the asking node's query key
  (plant, sensors, fusion); anything else is refused and counted. The plant's queries also move
  ``current`` to ``e``: a plant halted because the commands ran out sends no inputs, only queries,
  and a restarted scheduler must learn where the run is from them.

So only the plant can move the scheduler's clock: forged headers and queries are rejected and
counted (``scheduler.stopping`` logs the counts), and commands are never announced more than
``lead`` epochs ahead of the plant.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

import zenoh

from mtd.keys import load_node_keys
from mtd.model import load_model
from mtd.nodes.scheduler import SchedulerNode, SchedulerSettings
from mtd.schedule import Schedule
from services.common import Shutdown, add_common_args, config_from_args, log_event, run_service, setup_logging
from services.protocol import Keychain, SeqSource, Topics
from services.runtime import Runtime

NODE = "scheduler"


@dataclass(frozen=True)
class SchedulerConfig:
    model: Path
    keys: Path
    lead: int
    republish_s: float
    startup_listen_s: float
    node_id: str
    deployment: str
    log_level: str

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> SchedulerConfig:
        if args.lead < 1:
            raise SystemExit("--lead must be >= 1")
        return cls(Path(args.model), Path(args.keys), args.lead, args.republish_s, args.startup_listen_s, args.id,
                   args.deployment, args.log_level)


def build_node(cfg: SchedulerConfig) -> SchedulerNode:
    """The scheduler node: the schedule from ``scheduler.key``'s secret (it alone holds it)."""
    model = load_model(cfg.model)
    keys = load_node_keys(cfg.keys / f"{NODE}.key")
    if keys.schedule_secret is None:
        raise SystemExit(f"{cfg.keys / (NODE + '.key')} holds no schedule secret")
    schedule = Schedule(keys.schedule_secret, model.n_modes, model.epoch_length, model.n)
    settings = SchedulerSettings(lead=cfg.lead, republish_s=cfg.republish_s, startup_listen_s=cfg.startup_listen_s)
    return SchedulerNode(schedule.mode_of_epoch, model.epoch_length, Keychain(keys), Topics(cfg.deployment), settings,
                         SeqSource().next)


def run(cfg: SchedulerConfig, zconf: zenoh.Config, shutdown: Shutdown) -> int:
    logger = setup_logging("scheduler", cfg.node_id, cfg.log_level)
    node = build_node(cfg)
    with zenoh.open(zconf) as session:
        rt = Runtime(node, session, logger=logger, deployment=cfg.deployment, node_id=cfg.node_id, shutdown=shutdown)
        log_event(logger, "scheduler.up", epoch_length=node.N, lead=cfg.lead)
        return rt.run()


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m services.scheduler",
        description="Publish sealed switching commands (sched/switch) 'lead' epochs ahead and answer "
                    "sched/epoch/<e> queries. Node id 'scheduler'; a standby with the same key file is safe.",
    )
    p.add_argument("--model", required=True, help="model file (.npz)")
    p.add_argument("--keys", required=True, help="key directory; only scheduler.key is read")
    p.add_argument("--lead", type=int, default=2, help="epochs announced ahead of the current one (default 2)")
    p.add_argument("--republish-s", type=float, default=0.5,
                   help="period of republishing epochs current..current+lead for late joiners (default 0.5)")
    p.add_argument("--startup-listen-s", type=float, default=0.3,
                   help="at start, listen this long for plant/input to resume at the current epoch (default 0.3)")
    p.add_argument("--id", default="scheduler", help="liveliness id (default scheduler; e.g. scheduler-b)")
    add_common_args(p)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    cfg = SchedulerConfig.from_args(args)
    shutdown = Shutdown()
    try:
        return run(cfg, config_from_args(args), shutdown)
    finally:
        shutdown.restore()


if __name__ == "__main__":
    run_service(main)

"""Sensor: one process hosting one or more sensors, each running its reduced-order Kalman filter.

    python -m services.sensor --model model.npz --keys keys/ --ids 0,1,2 [--tampered 5,6]

For each hosted sensor i (node id ``sensor-<i>``, key file ``keys/sensor-<i>.key``):

- subscribes ``plant/reading/<name_i>`` (sealed by the plant with sensor i's transducer key), or
  ``tampered/<name_i>`` when i is listed in ``--tampered`` (source ``transducer-<name_i>``, the same
  transducer key: the wire the attacker owns), plus ``plant/input`` and ``sched/switch``;
- buffers by step (any arrival order) and, when reading k and input k are both present and steps
  0..k-1 are done, runs ``ReducedFilter.step(y, mode_k, mode_{k-1}, u_{k-1})``;
- publishes ``sensor/<name_i>/estimate`` sealed with its estimate key (body ``zeta``, ``z``, ``y``,
  ``updated``, ``skipped``; header step k, epoch k // N; the gain is not sent: fusion computes it) with congestion control BLOCK (lockstep needs every
  estimate) or DROP with ``--realtime`` (a frozen fusion must not stall the sensor).

A reading that will never come (a later one arrived on the same key, or a later input has been here
for ``--skip-grace-ms``) is skipped: ``ReducedFilter.skip`` (predict only) and an estimate with
``updated: false``; every estimate carries the ranges of steps skipped recently (``skipped``), so
fusion's ledger learns them even when a message is lost. A lost input is fetched from the plant's
input history. With ``--checkpoint`` the filters are checkpointed before each publication and a
restarted process resumes from there, skipping the steps it missed (docs/services.md).
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path

import zenoh

from mtd.filters import reduce_all
from mtd.keys import load_node_keys, storage_key
from mtd.model import load_model
from mtd.nodes.sensor import RESYNC_AFTER, SKIP_REPORT_HORIZON, SensorHost, SensorSettings
from services.common import Shutdown, add_common_args, config_from_args, log_event, run_service, setup_logging
from services.protocol import SWITCH_INTERVAL_S, Keychain, SeqSource, Topics, parse_ids
from services.runtime import Runtime, Sinks

__all__ = ["SensorConfig", "build_node", "run", "main", "RESYNC_AFTER", "SKIP_REPORT_HORIZON"]


@dataclass(frozen=True)
class SensorConfig:
    model: Path
    keys: Path
    ids: tuple[int, ...]
    tampered: tuple[int, ...]
    lead: int
    realtime: bool
    skip_grace_ms: float
    checkpoint: Path | None
    node_id: str
    deployment: str
    log_level: str

    @classmethod
    def from_args(cls, a: argparse.Namespace) -> SensorConfig:
        ids = parse_ids(a.ids)
        tampered = parse_ids(a.tampered or "")
        if not ids:
            raise SystemExit("--ids: at least one sensor index")
        if not set(tampered) <= set(ids):
            raise SystemExit(f"--tampered {tampered} must be a subset of --ids {ids}")
        node_id = a.id or "sensors-" + "-".join(str(i) for i in ids)
        return cls(Path(a.model), Path(a.keys), ids, tampered, a.lead, a.realtime, a.skip_grace_ms,
                   Path(a.checkpoint) if a.checkpoint else None, node_id, a.deployment, a.log_level)


def build_node(cfg: SensorConfig) -> SensorHost:
    """The sensor-host node of this configuration (model and each hosted ``sensor-<i>.key`` loaded)."""
    model = load_model(cfg.model)
    for i in cfg.ids:
        if not 0 <= i < model.m:
            raise SystemExit(f"sensor index {i} out of range 0..{model.m - 1}")
    keys = Keychain(*(load_node_keys(cfg.keys / f"sensor-{i}.key") for i in cfg.ids))
    settings = SensorSettings(ids=cfg.ids, tampered=cfg.tampered, lead=cfg.lead, realtime=cfg.realtime,
                              skip_grace_s=cfg.skip_grace_ms / 1000.0, checkpoint=cfg.checkpoint is not None)
    return SensorHost(model, reduce_all(model), keys, Topics(cfg.deployment), settings, SeqSource().next)


def run(cfg: SensorConfig, zconf: zenoh.Config, shutdown: Shutdown) -> int:
    logger = setup_logging("sensor", cfg.node_id, cfg.log_level)
    node = build_node(cfg)
    with zenoh.open(zconf) as session:
        rt = Runtime(node, session, logger=logger, deployment=cfg.deployment, node_id=cfg.node_id,
                     shutdown=shutdown, sinks=Sinks(checkpoint=cfg.checkpoint, key=storage_key(*node.keys.nodes)))
        rt.resume()
        log_event(logger, "sensor.up", ids=",".join(map(str, cfg.ids)), tampered=",".join(map(str, cfg.tampered)) or "-",
                  dims=",".join(str(node.reduced[i].dim) for i in cfg.ids),
                  resumed=",".join(f"{i}@{k}" for i, k in node.resumed_from.items()) or "-")
        return rt.run()


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m services.sensor",
        description="Host one or more sensors: per sensor, a reduced-order Kalman filter fed by its transducer "
                    "reading, publishing sensor/<name>/estimate for each step.",
    )
    p.add_argument("--model", required=True, help="model file (.npz)")
    p.add_argument("--keys", required=True, help="key directory; reads sensor-<i>.key for each hosted id")
    p.add_argument("--ids", required=True, help="sensor indices hosted here, e.g. 0,1,2 or 0-4")
    p.add_argument("--tampered", default="",
                   help="hosted indices whose transducer stream passes through the attacker (tampered/<name>)")
    p.add_argument("--lead", type=int, default=2, help="scheduler lead in epochs, for the replay window (default 2)")
    p.add_argument("--realtime", action="store_true",
                   help="publish estimates with congestion control DROP, so a frozen fusion never stalls the "
                        "sensor (default BLOCK, as lockstep needs)")
    p.add_argument("--skip-grace-ms", type=float, default=50.0,
                   help="skip step k (predict only) when its reading is missing this long after the input of a "
                        "later step arrived (default 50)")
    p.add_argument("--checkpoint", help="checkpoint file: written every step (sealed with a MAC, fsynced), resumed from at start "
                        "if its MAC verifies (else refused: a fresh start, logged)")
    p.add_argument("--id", default=None, help="liveliness id (default sensors-<ids>)")
    add_common_args(p)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    sys.setswitchinterval(SWITCH_INTERVAL_S)  # see services.protocol.SWITCH_INTERVAL_S
    cfg = SensorConfig.from_args(args)
    shutdown = Shutdown()
    try:
        return run(cfg, config_from_args(args), shutdown)
    finally:
        shutdown.restore()


if __name__ == "__main__":
    run_service(main)

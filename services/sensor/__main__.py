"""Sensor host: one process hosting one or more sensors, each running its reduced-order Kalman filter.

    python -m services.sensor --model model.npz --keys keys/ --host c1 [--ids 0-4] [--tampered 5,6]
    python -m services.sensor --model model.npz --keys keys/ --ids 3        # host "3": sensor 3 alone

The process is the trust unit (DESIGN section 4, amended): host ``h`` is node ``sensor-<h>`` and reads
one key file, ``keys/sensor-<h>.key`` (``mtd keys init --host c1=0-4 ...``), which says which sensors
it owns; ``--ids`` may repeat them as a check. For each hosted sensor i:

- subscribes ``plant/reading/<name_i>`` (sealed by the plant with sensor i's transducer key), or
  ``tampered/<name_i>`` when i is listed in ``--tampered`` (source ``transducer-<name_i>``, the same
  transducer key: the wire the attacker owns), plus ``plant/input`` and ``sched/switch``;
- buffers by step (any arrival order) and, when reading k and input k are both present and steps
  0..k-1 are done, runs ``ReducedFilter.step(y, mode_k, mode_{k-1}, u_{k-1})``.

Per step k the host publishes **one** message on ``sensor/<h>/estimates``, once every hosted sensor
has done step k (with ``--realtime`` at most ``--batch-wait-ms`` after the first; a late sensor then
follows in a further step-k message), sealed with its estimates key (source ``sensor-<h>``, header step k, epoch k // N): an entry per hosted sensor with its
``zeta``, ``z``, ``y``, ``updated``, ``since`` and skip report, in a body whose size is fixed by the
host (``mtd.wire.estimates``; the gain is not sent: fusion computes it), with congestion control
BLOCK (lockstep needs every estimate) or DROP with ``--realtime`` (a frozen fusion must not stall
the sensor).

A reading that will never come (a later one arrived on the same key, or a later input has been here
for ``--skip-grace-ms``) is skipped: ``ReducedFilter.skip`` (predict only) and an entry with
``updated: false``; every entry carries the steps skipped recently, so fusion's ledger learns them
even when a message is lost. A lost input is fetched from the plant's input history. With
``--checkpoint`` the filters are checkpointed before each publication and a restarted process
resumes from there, skipping the steps it missed (docs/services.md).
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path

import zenoh

from mtd.filters import reduce_all
from mtd.keys import KeyFileError, MissingKey, load_node_keys, role, storage_key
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
    host: str
    ids: tuple[int, ...]
    tampered: tuple[int, ...]
    lead: int
    realtime: bool
    skip_grace_ms: float
    batch_wait_ms: float
    checkpoint: Path | None
    node_id: str
    deployment: str
    log_level: str

    @classmethod
    def from_args(cls, a: argparse.Namespace) -> SensorConfig:
        ids = parse_ids(a.ids or "")
        tampered = parse_ids(a.tampered or "")
        if a.host is None:
            if len(ids) != 1:
                raise SystemExit("--host NAME: a process that hosts several sensors is one host with one key file, "
                                 "sensor-NAME.key (made by mtd keys init --host NAME=0-4 ...); without --host, "
                                 "--ids names the one sensor hosted")
            host = str(ids[0])
        else:
            host = a.host
        try:
            role(f"sensor-{host}")
        except ValueError:
            raise SystemExit(f"--host {host!r}: a host name is lowercase letters and digits in dash-separated chunks, "
                             "e.g. c1 or rtu-7") from None
        if not ids:
            try:
                ids = load_node_keys(Path(a.keys) / f"sensor-{host}.key").grant(f"estimates/{host}", "write").sensors
            except (KeyFileError, MissingKey) as err:
                raise SystemExit(str(err)) from None
        if not 0 <= a.batch_wait_ms <= 1000:
            raise SystemExit(f"--batch-wait-ms must be in [0, 1000], got {a.batch_wait_ms}")
        if not set(tampered) <= set(ids):
            raise SystemExit(f"--tampered {tampered} must be a subset of the hosted sensors {ids}")
        node_id = a.id or f"sensor-{host}"
        return cls(Path(a.model), Path(a.keys), host, ids, tampered, a.lead, a.realtime, a.skip_grace_ms,
                   a.batch_wait_ms, Path(a.checkpoint) if a.checkpoint else None, node_id, a.deployment, a.log_level)


def build_node(cfg: SensorConfig) -> SensorHost:
    """The sensor-host node of this configuration (model and the host's one ``sensor-<host>.key`` loaded)."""
    model = load_model(cfg.model)
    for i in cfg.ids:
        if not 0 <= i < model.m:
            raise SystemExit(f"sensor index {i} out of range 0..{model.m - 1}")
    keys = Keychain(load_node_keys(cfg.keys / f"sensor-{cfg.host}.key"))
    settings = SensorSettings(ids=cfg.ids, host=cfg.host, tampered=cfg.tampered, lead=cfg.lead,
                              realtime=cfg.realtime, skip_grace_s=cfg.skip_grace_ms / 1000.0,
                              batch_wait_s=cfg.batch_wait_ms / 1000.0,
                              checkpoint=cfg.checkpoint is not None)
    try:
        return SensorHost(model, reduce_all(model), keys, Topics(cfg.deployment), settings, SeqSource().next)
    except ValueError as err:
        raise SystemExit(f"{cfg.keys / f'sensor-{cfg.host}.key'}: {err}") from None


def run(cfg: SensorConfig, zconf: zenoh.Config, shutdown: Shutdown) -> int:
    logger = setup_logging("sensor", cfg.node_id, cfg.log_level)
    node = build_node(cfg)
    with zenoh.open(zconf) as session:
        rt = Runtime(node, session, logger=logger, deployment=cfg.deployment, node_id=cfg.node_id,
                     shutdown=shutdown, sinks=Sinks(checkpoint=cfg.checkpoint, key=storage_key(*node.keys.nodes)))
        rt.resume()
        log_event(logger, "sensor.up", host=cfg.host, ids=",".join(map(str, cfg.ids)), tampered=",".join(map(str, cfg.tampered)) or "-",
                  dims=",".join(str(node.reduced[i].dim) for i in cfg.ids),
                  resumed=",".join(f"{i}@{k}" for i, k in node.resumed_from.items()) or "-")
        return rt.run()


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m services.sensor",
        description="Host one or more sensors (one trust unit, one key file): per sensor, a reduced-order Kalman "
                    "filter fed by its transducer reading; per step one message sensor/<host>/estimates with "
                    "every hosted sensor's estimate.",
    )
    p.add_argument("--model", required=True, help="model file (.npz)")
    p.add_argument("--keys", required=True, help="key directory; reads sensor-<host>.key only")
    p.add_argument("--host", default=None,
                   help="host name: key file sensor-HOST.key, stream sensor/HOST/estimates (mtd keys init --host "
                        "HOST=0-4); default: the one sensor of --ids, its own host")
    p.add_argument("--ids", default=None,
                   help="sensor indices hosted here, e.g. 0,1,2 or 0-4; must be those the host's key file owns "
                        "(default: read from it)")
    p.add_argument("--tampered", default="",
                   help="hosted indices whose transducer stream passes through the attacker (tampered/<name>)")
    p.add_argument("--lead", type=int, default=2, help="scheduler lead in epochs, for the replay window (default 2)")
    p.add_argument("--realtime", action="store_true",
                   help="publish estimates with congestion control DROP, so a frozen fusion never stalls the "
                        "sensor (default BLOCK, as lockstep needs)")
    p.add_argument("--skip-grace-ms", type=float, default=50.0,
                   help="skip step k (predict only) when its reading is missing this long after the input of a "
                        "later step arrived (default 50)")
    p.add_argument("--batch-wait-ms", type=float, default=2.0,
                   help="with --realtime: how long a step's estimates wait for the host's other sensors before "
                        "the step's message goes out without them (they follow in a second message; default 2). "
                        "In lockstep the message waits for all of them")
    p.add_argument("--checkpoint", help="checkpoint file: written every step (sealed with a MAC, fsynced), resumed from "
                        "at start if its MAC verifies (else refused: a fresh start, logged)")
    p.add_argument("--id", default=None, help="liveliness id (default sensor-<host>)")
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

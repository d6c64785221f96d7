"""Fusion: collects the sensors' local estimates of each step, detects, quarantines, fuses, controls.

    python -m services.fusion --model model.npz --keys keys/ --mode lockstep|realtime \\
        [--deadline-ms 200] [--feedback|--no-feedback] [--window 5 --alpha 6.9e-8 ...] \\
        [--record fused.jsonl] [--audit audit.sqlite]

Node id ``fusion``. For step k it collects ``sensor/<s>/estimate`` from all m sensors and
``plant/input`` of step k (u_{k-1} as applied), until all arrived (lockstep) or ``--deadline-ms``
after the first message of step k (realtime; a deadline miss is counted and the missing sensors are
passed to the defender as absent, which keeps the covariance bookkeeping equal to an in-process run fed
the same delivered data). Then ``Defender.step`` and:

- ``fusion/control`` (type ``control``, read by the plant only): ``has_u``/``u``, u_k when feedback
  is on. Lockstep BLOCK (the plant waits for it), realtime DROP (the plant holds its previous input);
- ``fusion/estimate`` (type ``fused``, read by observers): x, P (``P_finite`` False and zeros where it
  is undefined), x_kf, used, quarantined, degraded, stats, thresholds, central_alarm; same
  congestion control;
- ``fusion/event`` (type ``event``) per quarantine/readmission event and per centralized alarm, with
  statistic and threshold, BLOCK (rare and must arrive); the same rows go to the SQLite audit log;
- one JSONL record per step (``--record``), and at exit one record ``{"final": true, ...}`` with the
  totals (deadline misses, late messages, rejections by reason).

``admin/readmit`` with an envelope of type ``admin`` signed by ``operator`` (body ``{"sensor": i}``)
readmits sensor i before the next step (``Defender.readmit``) and is audited; anything else on
``admin/**`` is rejected and counted.

Faults (docs/services.md): ``Defender.step`` gets the ``updated`` mask (from each estimate's
``updated`` flag and ``skipped`` ranges; a missing sensor is assumed updated), and a rolling ledger
journal (``journal.py``) replays the ledger when a sensor later reports a skip fusion did not assume.
With ``--checkpoint`` the whole defender state is checkpointed after every step, before its events
are audited; a restarted fusion resumes from it, and the audit log keeps each event exactly once.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path

import zenoh

from mtd.defender import DefenderConfig
from mtd.exclusion import ExclusionConfig
from mtd.filters import reduce_all
from mtd.keys import load_node_keys, storage_key
from mtd.grid import unit_candidates, units_of
from mtd.model import load_metadata, load_model
from mtd.nodes.fusion import RESYNC_WARMUP, FusionNode, FusionSettings, NodeConfigError
from mtd.nodes.protocol import MAX_PLAN
from mtd.resilient import ResilientConfig
from services.common import Shutdown, add_common_args, config_from_args, log_event, run_service, setup_logging
from services.protocol import SWITCH_INTERVAL_S, Keychain, SeqSource, Topics
from services.runtime import Runtime, Sinks

NODE = "fusion"


@dataclass(frozen=True)
class FusionConfig:
    model: Path
    keys: Path
    mode: str
    deadline_ms: float
    defender: DefenderConfig
    record: Path | None
    audit: Path | None
    steps: int
    lead: int
    checkpoint: Path | None
    journal_horizon: int
    resync_warmup: int
    exclusion_units: bool
    plan_steps: int
    node_id: str
    deployment: str
    log_level: str

    @classmethod
    def from_args(cls, a: argparse.Namespace) -> FusionConfig:
        if a.deadline_ms <= 0:
            raise SystemExit("--deadline-ms must be > 0")
        if a.resync_warmup < 1:
            raise SystemExit("--resync-warmup must be >= 1")
        if not 0 <= a.input_plan <= MAX_PLAN:
            raise SystemExit(f"--input-plan must be between 0 and {MAX_PLAN}")
        try:
            excl = (ExclusionConfig(q=a.exclusion_q, alpha=a.exclusion_alpha, glr_window=a.glr_window)
                    if a.exclusion else None)
            resilient = (None if a.resilient == "off" else
                         ResilientConfig(method=a.resilient, safe_policy=a.safe_policy, safe_radius=a.safe_radius))
            dcfg = DefenderConfig(window=a.window, alpha=a.alpha, central_window=a.central_window,
                                  central_alpha=a.central_alpha, strikes=a.strikes,
                                  readmit_after=a.readmit_after, feedback=a.feedback, exclusion=excl,
                                  resilient=resilient)
        except ValueError as exc:
            raise SystemExit(f"detector options: {exc}") from exc
        return cls(Path(a.model), Path(a.keys), a.mode, a.deadline_ms, dcfg,
                   Path(a.record) if a.record else None, Path(a.audit) if a.audit else None, a.steps, a.lead,
                   Path(a.checkpoint) if a.checkpoint else None, a.journal_horizon, a.resync_warmup, a.exclusion_units,
                   a.input_plan if a.mode == "realtime" and a.feedback else 0, a.id,
                   a.deployment, a.log_level)


def build_node(cfg: FusionConfig) -> FusionNode:
    """The fusion node of this configuration (model and ``fusion.key`` loaded)."""
    model = load_model(cfg.model)
    keys = Keychain(load_node_keys(cfg.keys / f"{NODE}.key"))
    candidates = None
    if cfg.exclusion_units:   # grid models: candidates are unions of <= q trust units (docs/grid.md)
        meta = load_metadata(cfg.model)
        if "sensor_unit" not in meta or cfg.defender.exclusion is None:
            raise SystemExit("--exclusion-units needs --exclusion and a model file with trust units (meta_sensor_unit, "
                             "written by mtd model grid)")
        candidates = tuple(unit_candidates(units_of(meta, model.m), cfg.defender.exclusion.q))
    settings = FusionSettings(defender=cfg.defender, lockstep=cfg.mode == "lockstep",
                              deadline_s=cfg.deadline_ms / 1000.0, steps=cfg.steps, lead=cfg.lead,
                              journal_horizon=cfg.journal_horizon, checkpoint=cfg.checkpoint is not None,
                              candidates=candidates, resync_warmup=cfg.resync_warmup, plan_steps=cfg.plan_steps)
    try:
        return FusionNode(model, reduce_all(model), keys, Topics(cfg.deployment), settings, SeqSource().next)
    except NodeConfigError as exc:
        raise SystemExit(str(exc)) from exc


def run(cfg: FusionConfig, zconf: zenoh.Config, shutdown: Shutdown) -> int:
    logger = setup_logging("fusion", cfg.node_id, cfg.log_level)
    node = build_node(cfg)
    with zenoh.open(zconf) as session:
        rt = Runtime(node, session, logger=logger, deployment=cfg.deployment, node_id=cfg.node_id,
                     shutdown=shutdown, sinks=Sinks(record=cfg.record, audit=cfg.audit, checkpoint=cfg.checkpoint,
                                             key=storage_key(*node.keys.nodes)))
        rt.resume()
        log_event(logger, "fusion.up", mode=cfg.mode, deadline_ms=cfg.deadline_ms, feedback=cfg.defender.feedback,
                  sensors=node.model.m, resumed_at=node.next_k if node.resumed else "-")
        return rt.run()


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m services.fusion",
        description="Fuse the sensors' local estimates (MVUB), run the per-sensor and centralized chi-square "
                    "detectors, quarantine, publish fusion/estimate and fusion/event, audit to SQLite.",
    )
    p.add_argument("--model", required=True, help="model file (.npz)")
    p.add_argument("--keys", required=True, help="key directory; only fusion.key is read")
    p.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep",
                   help="lockstep: wait for every sensor; realtime: deadline after the first arrival (default lockstep)")
    p.add_argument("--deadline-ms", type=float, default=200.0,
                   help="realtime: how long after the first message of a step to wait for the rest (default 200)")
    p.add_argument("--feedback", action=argparse.BooleanOptionalAction, default=True,
                   help="compute the stabilizing input u_k = -L x_hat_k for the plant (default on)")
    p.add_argument("--input-plan", type=int, default=20, metavar="H",
                   help="realtime with feedback: send with each control the inputs planned for the next H steps "
                        "(the nominal loop run on the prediction, as far as the schedule is known), which the plant "
                        "applies while no newer control reaches it instead of holding the last input; 0: none "
                        f"(default 20, at most {MAX_PLAN}; lockstep sends none: its plant waits for every control)")
    g = p.add_argument_group("detectors (thresholds are false-alarm probabilities)")
    g.add_argument("--window", type=int, default=5, help="per-sensor chi-square window T* (default 5)")
    g.add_argument("--alpha", type=float, default=6.9e-8, help="per-sensor false-alarm probability (default 6.9e-8)")
    g.add_argument("--central-window", type=int, default=3, help="centralized chi-square window (default 3)")
    g.add_argument("--central-alpha", type=float, default=4.2e-4,
                   help="centralized false-alarm probability (default 4.2e-4)")
    g.add_argument("--strikes", type=int, default=1, help="alarms in a row before quarantine (default 1)")
    g.add_argument("--readmit-after", type=int, default=None,
                   help="automatic readmission after this many clean steps (default off: operator only)")
    g = p.add_argument_group("identification by exclusion (docs/identification.md)")
    g.add_argument("--exclusion", action="store_true",
                   help="also identify by exclusion: candidate attacked sets |K'| <= q tested on their retained sensors")
    g.add_argument("--exclusion-q", type=int, default=5, help="bound on the number of compromised sensors (default 5)")
    g.add_argument("--exclusion-alpha", type=float, default=1e-6,
                   help="per-step false-rejection budget = system-wide false-flag bound per step (default 1e-6)")
    g.add_argument("--glr-window", type=int, default=30,
                   help="window of the sequential GLR test beside the windowed chi-square (0: off; default 30)")
    g.add_argument("--exclusion-units", action="store_true",
                   help="candidates are unions of at most --exclusion-q trust units (meta_sensor_unit of a grid "
                        "model: a bus's meters), not of single sensors")
    g.add_argument("--resilient", choices=("likely", "centre", "lasso", "median", "off"), default="likely",
                   help="with --exclusion: the estimate published and fed back between alarm and identification "
                        "(default likely; docs/identification.md)")
    g.add_argument("--safe-policy", choices=("none", "limit", "zero", "agreed"), default="none",
                   help="control when the accepted explanations disagree by more than --safe-radius (default none)")
    g.add_argument("--safe-radius", type=float, default=None,
                   help="radius of that disagreement, state units (default 3 sqrt(tr P) of the fused estimate)")
    p.add_argument("--record", help="per-step JSONL record")
    p.add_argument("--audit", help="SQLite audit log (WAL, append-only, each row tagged with a chained MAC, "
                                    "committed before each publication)")
    p.add_argument("--steps", type=int, default=0, help="stop after this many steps, 0 = until signalled (default 0)")
    p.add_argument("--lead", type=int, default=2, help="scheduler lead in epochs, for the replay window (default 2)")
    p.add_argument("--checkpoint", help="checkpoint file: written after every step (sealed with a MAC, fsynced), resumed from "
                        "at start if its MAC verifies (else refused: a fresh start, logged)")
    p.add_argument("--journal-horizon", type=int, default=1024,
                   help="steps of update masks kept to replay the ledger when a sensor reports a skip (default 1024)")
    p.add_argument("--resync-warmup", type=int, default=RESYNC_WARMUP,
                   help="a sensor that restarted from its prior is fused again this many steps after fusion reset "
                        "its ledger blocks; fusion started without a checkpoint in a run under way rebuilds its "
                        f"ledger over this many steps (default {RESYNC_WARMUP})")
    p.add_argument("--id", default="fusion", help="liveliness id (default fusion)")
    add_common_args(p)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    sys.setswitchinterval(SWITCH_INTERVAL_S)  # see services.protocol.SWITCH_INTERVAL_S
    cfg = FusionConfig.from_args(args)
    shutdown = Shutdown()
    try:
        return run(cfg, config_from_args(args), shutdown)
    finally:
        shutdown.restore()


if __name__ == "__main__":
    run_service(main)

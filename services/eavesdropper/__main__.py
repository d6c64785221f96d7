"""Eavesdropper: a keyless observer of the whole deployment that tries to learn the secret mode.

    python -m services.eavesdropper --model model.npz [--truth runs/demo/plant.jsonl] \\
        [--summary eavesdropper.json] [--leaked-keys keys/sensor-c2.key] [--deployment demo]

Threat model (DESIGN section 6): the attacker reads every message on the network. This process
subscribes to ``mtd/<deployment>/**`` and records, for every message, what anyone can see without a
key (``mtd.eavesdrop.observe``: key expression, arrival time, size, header, and the body if it is not
sealed). At exit (SIGINT/SIGTERM) it runs every inference of ``mtd.eavesdrop`` on what it recorded:

- ``plaintext``: the mode from readable estimates and inputs (u = -L(j) x with the public feedback
  gains ``mtd.control.lqr_gains``): the attack that read 100 % of the modes before sealing;
- ``traffic`` and ``traffic_epoch``: a naive-Bayes classifier on per-step body sizes, counts and
  arrival delays of every stream, trained *with the true modes* (more than a real attacker has),
  cross-validated over groups of epochs; scored per step from each step's traffic alone, and per
  epoch from all of its steps;
- ``leaked_key`` (only with ``--leaked-keys``, the oracle case): the modes decrypted from the
  switching commands with a leaked file that opens the ``switch`` stream.

Each is scored per step against the plant's ground truth (``--truth``, the plant's local recording,
read only for scoring) and chance 1/l: accuracy, standard error, and whether it is within
``1/l + 3 standard errors``. The result is logged (``eavesdropper.result``), printed on one line per
inference and written to ``--summary``.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from mtd import eavesdrop, wire
from mtd.control import lqr_gains
from mtd.keys import load_node_keys
from mtd.model import load_model
from mtd.seal import SealKey, open_sealed, switch_mode
from services.common import (
    Shutdown,
    add_common_args,
    announce_ready,
    config_from_args,
    liveliness_key,
    log_event,
    run_service,
    setup_logging,
)
from services.protocol import Inbox, Topics
from services.recording import read_jsonl

MAX_OBSERVATIONS = 5_000_000   # about 100 minutes of the demo; beyond that it stops recording (and says so)


@dataclass(frozen=True)
class EavesdropperConfig:
    model: Path
    truth: Path | None
    summary: Path | None
    dump: Path | None
    leaked_keys: Path | None
    folds: int
    node_id: str
    deployment: str
    log_level: str

    @classmethod
    def from_args(cls, a: argparse.Namespace) -> EavesdropperConfig:
        if not 2 <= a.folds <= 50:
            raise SystemExit("--folds must be in [2, 50]")
        return cls(Path(a.model), Path(a.truth) if a.truth else None, Path(a.summary) if a.summary else None,
                   Path(a.dump) if a.dump else None, Path(a.leaked_keys) if a.leaked_keys else None, a.folds, a.id, a.deployment,
                   a.log_level)


def _leaked_switch_key(path: Path) -> dict[str, SealKey]:
    keys = load_node_keys(path)
    grant = keys.streams.get("switch")
    if grant is None or grant.aead is None:
        raise SystemExit(f"{path} cannot open the switch stream (no switch key): it leaks no mode")
    return {"scheduler": SealKey(grant.mac, grant.aead)}


def analyse(model: Any, obs: list[eavesdrop.Observation], truth: dict[int, int],
            leaked_modes: dict[int, int] | None, folds: int) -> dict[str, Any]:
    """Every inference on the recorded traffic, scored against ``truth`` (step -> mode)."""
    l, N = model.n_modes, model.epoch_length
    out: dict[str, Any] = {}
    if model.B is not None:
        out["plaintext"] = eavesdrop.score(eavesdrop.plaintext_modes(obs, lqr_gains(model)), truth, l)
    steps, X = eavesdrop.metadata_features(obs)
    scored, loglik = eavesdrop.supervised_loglik(steps, X, truth, l, N, folds=folds)
    out["traffic"] = eavesdrop.score(eavesdrop.per_step_modes(scored, loglik), truth, l)
    epoch_truth = {k // N: mode for k, mode in truth.items()}
    out["traffic_epoch"] = eavesdrop.score(eavesdrop.per_epoch_modes(scored, loglik, N), epoch_truth, l)
    out["traffic_epoch"]["unit"] = "epoch"
    # The same classifier against whole epochs' modes shuffled among them: a p-value that keeps every
    # correlation of the traffic over time (the 3-sigma bounds above assume independent samples).
    permutation = eavesdrop.permutation_pvalue(steps, X, truth, l, N, folds=folds) if truth else None
    if leaked_modes is not None:
        predicted = {k: leaked_modes[k // N] for k in truth if k // N in leaked_modes}
        out["leaked_key"] = eavesdrop.score(predicted, truth, l)
    if permutation is not None:  # the verdict on traffic: the permutation test (the 3-sigma one is kept)
        for name, p in (("traffic", permutation["p_step"]), ("traffic_epoch", permutation["p_epoch"])):
            out[name].update(p_value=p, permutations=permutation["permutations"], alpha=eavesdrop.ALPHA,
                             at_chance_iid=out[name]["at_chance"], at_chance=p > eavesdrop.ALPHA)
    return out


def run(cfg: EavesdropperConfig, zconf: zenoh.Config, shutdown: Shutdown) -> int:
    logger = setup_logging("eavesdropper", cfg.node_id, cfg.log_level)
    model = load_model(cfg.model)
    switch_key = _leaked_switch_key(cfg.leaked_keys) if cfg.leaked_keys is not None else None
    topics = Topics(cfg.deployment)
    inbox = Inbox()
    obs: list[eavesdrop.Observation] = []
    sealed = plain = unparsed = 0
    leaked_modes: dict[int, int] = {}
    with zenoh.open(zconf) as session:
        sub = inbox.subscribe(session, f"{topics.prefix}/**", "all")
        token = session.liveliness().declare_token(liveliness_key(cfg.deployment, "eavesdropper", cfg.node_id))
        log_event(logger, "eavesdropper.up", leaked=cfg.leaked_keys is not None, truth=str(cfg.truth or "-"))
        announce_ready()
        while not shutdown.is_set():
            item = inbox.get(0.05)
            while item is not None:
                _, key, payload = item
                o = eavesdrop.observe(payload, key, time.monotonic())
                if o is None:
                    unparsed += 1
                elif len(obs) < MAX_OBSERVATIONS:
                    obs.append(o)
                    sealed, plain = sealed + (o.body is None), plain + (o.body is not None)
                if switch_key is not None and o is not None and o.kind == "switch":
                    try:
                        leaked_modes.setdefault(o.epoch, switch_mode(open_sealed(payload, switch_key))[0])
                    except wire.WireError:
                        pass  # forged or noise
                item = inbox.get_nowait()
        token.undeclare()
        sub.undeclare()
    truth: dict[int, int] = {}
    if cfg.truth is not None and cfg.truth.exists():
        truth = {int(r["k"]): int(r["mode"]) for r in read_jsonl(cfg.truth) if "k" in r and "mode" in r}
    result = analyse(model, obs, truth, leaked_modes if switch_key is not None else None, cfg.folds)
    if cfg.dump is not None:  # the traffic features and the truth, to test the verdict offline
        steps, X = eavesdrop.metadata_features(obs)
        np.savez(cfg.dump, steps=steps, X=X, kinds=np.array(eavesdrop.KINDS),
                 truth_steps=np.array(sorted(truth), dtype=int), truth_modes=np.array([truth[k] for k in sorted(truth)]))
    summary = {"messages": len(obs), "sealed": sealed, "plaintext": plain, "unparsed": unparsed,
               "truncated": len(obs) >= MAX_OBSERVATIONS, "modes": model.n_modes, "truth_steps": len(truth),
               "bytes_by_kind": _bytes_by_kind(obs), "inference": result}
    for name, r in result.items():
        if not r["steps"]:
            print(f"eavesdropper: {name}: nothing to infer from (0 steps)", flush=True)
            continue
        log_event(logger, "eavesdropper.result", inference=name, steps=r["steps"], accuracy=r["accuracy"],
                  chance=r["chance"], bound=r["bound"], at_chance=r["at_chance"])
        unit = r.get("unit", "step")
        print(f"eavesdropper: {name}: mode right at {r['accuracy']:.1%} of {r['steps']} {unit}s "
              f"(chance {r['chance']:.1%}, 3-sigma bound {r['bound']:.1%}"
              + (f", permutation p = {r['p_value']:.3f} of {r['permutations']} epoch shuffles, verdict at "
                 f"p <= {r['alpha']}" if "p_value" in r else "") + "): "
              f"{'at chance' if r['at_chance'] else 'ABOVE CHANCE: the schedule leaks'}", flush=True)
    if cfg.summary is not None:
        tmp = cfg.summary.with_name(cfg.summary.name + ".tmp")
        tmp.write_text(json.dumps(summary, indent=2, sort_keys=True))
        os.replace(tmp, cfg.summary)
    return 0


def _bytes_by_kind(obs: list[eavesdrop.Observation]) -> dict[str, dict[str, Any]]:
    """Per stream kind: message count, the distinct message sizes, and per key expression the distinct
    body (ciphertext) sizes seen: a mode-dependent size would show as more than one per key."""
    out: dict[str, dict[str, Any]] = {}
    for o in obs:
        d = out.setdefault(o.kind, {"messages": 0, "sizes": set(), "body_sizes": {}})
        d["messages"] += 1
        if len(d["sizes"]) < 64:
            d["sizes"].add(o.size)
        per_key = d["body_sizes"].setdefault(o.key.split("/", 2)[-1], set())
        if len(per_key) < 64:
            per_key.add(o.body_size)
    return {k: {"messages": v["messages"], "sizes": sorted(v["sizes"]),
                "body_sizes": {key: sorted(b) for key, b in sorted(v["body_sizes"].items())}}
            for k, v in sorted(out.items())}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m services.eavesdropper",
        description="Record all traffic on mtd/<deployment>/** without a key and, at exit, try every inference "
                    "of the secret mode a keyless observer can make (plaintext fields, sizes and timing); "
                    "score each per step against the plant's ground truth and chance.",
    )
    p.add_argument("--model", required=True, help="model file (.npz): public knowledge Gamma and the feedback design")
    p.add_argument("--truth", help="the plant's ground-truth recording (JSONL with k, mode), read at exit for scoring")
    p.add_argument("--summary", help="write the observations' statistics and the scores to this JSON file at exit")
    p.add_argument("--leaked-keys", help="a leaked node key file that opens the switch stream (the oracle case)")
    p.add_argument("--dump", help="write the per-step traffic features and the truth to this .npz at exit")
    p.add_argument("--folds", type=int, default=5,
                   help="cross-validation folds (groups of epochs) of the traffic classifier, which trains on the "
                        "other folds with the true modes (default 5)")
    p.add_argument("--id", default="eavesdropper", help="liveliness id (default eavesdropper)")
    add_common_args(p)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    cfg = EavesdropperConfig.from_args(args)
    shutdown = Shutdown()
    try:
        return run(cfg, config_from_args(args), shutdown)
    finally:
        shutdown.restore()


if __name__ == "__main__":
    run_service(main)

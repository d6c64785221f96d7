"""What one estimates message per sensor host saves, in one process (issue 11, decision 3).

    python -m bench.hostmsg [--steps 300] [--repeat 5]

The paper model (10 sensors), two layouts of the same sensors in one run: one host per sensor (10
messages per step, the message count of the per-sensor contract) and the paper deployment's two
hosts of five (2 messages per step). Per step it times, best of ``--repeat``:

- the hosts' side: building the bodies and sealing them (``estimates_body`` + ``seal``);
- fusion's side: accepting them (``FusionNode.on_message``: tag, decryption, replay window, body
  checks, ownership, collection), without ``Defender.step``, which is the same for both layouts.

The estimates are random numbers of the right shapes (the cost does not depend on their values);
every step's messages are sealed before fusion's timing starts. Printed: microseconds per step and
the ratio two hosts / ten hosts. Timings are noisy; the ratio is measured in the same run.
"""

from __future__ import annotations

import argparse
import itertools
import time

import numpy as np

from mtd import wire
from mtd.defender import DefenderConfig
from mtd.filters import reduce_all
from mtd.keys import default_nodes, node_keys
from mtd.model import paper_model
from mtd.nodes.actions import Message
from mtd.nodes.fusion import FusionNode, FusionSettings
from mtd.nodes.protocol import Keychain, Topics
from mtd.seal import seal
from mtd.wire.estimates import HostLayout, estimates_body

ROOT = bytes(range(32))
TOPICS = Topics("bench")


def _entries(rng: np.random.Generator, reduced, ids) -> dict[int, dict]:
    """Every sensor updated, no skips (the usual step; a skip report would make fusion correct its ledger)."""
    return {i: {"zeta": rng.normal(size=reduced[i].dim), "z": float(rng.normal()), "y": float(rng.normal()),
                "updated": True, "since": 0, "skipped": []} for i in ids}


def measure(hosts: dict[str, tuple[int, ...]], steps: int, repeat: int) -> dict[str, float]:
    """Best-of-``repeat`` microseconds per step of sealing and of fusion's acceptance, for ``hosts``."""
    model = paper_model(0)
    reduced = reduce_all(model)
    nodes = default_nodes(model.m, hosts=hosts)
    keys = {n: Keychain(node_keys(ROOT, n, nodes, hosts=hosts)) for n in nodes}
    layouts = {h: HostLayout(ids, tuple(reduced[i].dim for i in ids)) for h, ids in hosts.items()}
    write = {h: keys[f"sensor-{h}"].key(f"estimates/{h}", "write") for h in hosts}
    rng = np.random.default_rng(0)
    entries = [{h: _entries(rng, reduced, ids) for h, ids in hosts.items()} for _ in range(steps)]
    best_seal = best_accept = float("inf")
    for _ in range(repeat):
        seq = itertools.count(1)
        t0 = time.perf_counter()
        msgs = [[Message("estimate", TOPICS.estimates_of(h),
                         seal(wire.Envelope("estimate", f"sensor-{h}", next(seq), k, k // model.epoch_length,
                                            estimates_body(layouts[h], k, entries[k][h])), write[h]))
                 for h in hosts] for k in range(steps)]
        best_seal = min(best_seal, (time.perf_counter() - t0) / steps)
        node = FusionNode(model, reduced, keys["fusion"], TOPICS,
                          FusionSettings(defender=DefenderConfig(feedback=True)), itertools.count(1).__next__)
        t0 = time.perf_counter()
        for k, step in enumerate(msgs):
            for msg in step:
                node.on_message(msg, 0.0)
            node.estimates.pop(k)        # what _step takes; the defender is not timed
            node.first_seen.pop(k, None)
            node.next_k = k + 1
        best_accept = min(best_accept, (time.perf_counter() - t0) / steps)
        assert node.receiver.rejects.total == 0, node.receiver.rejects.as_dict()
    return {"messages_per_step": len(hosts), "seal_us": 1e6 * best_seal, "accept_us": 1e6 * best_accept}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.hostmsg", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--steps", type=int, default=300, help="steps per repetition (default 300)")
    p.add_argument("--repeat", type=int, default=5, help="repetitions, the best is kept (default 5)")
    args = p.parse_args(argv)
    if args.steps < 1 or args.repeat < 1:
        raise SystemExit("--steps and --repeat must be >= 1")
    per_sensor = measure({str(i): (i,) for i in range(10)}, args.steps, args.repeat)
    per_host = measure({"c1": (0, 1, 2, 3, 4), "c2": (5, 6, 7, 8, 9)}, args.steps, args.repeat)
    print(f"paper model, 10 sensors, {args.steps} steps, best of {args.repeat}")
    print(f"{'layout':<28} {'msgs/step':>9} {'seal us/step':>13} {'fusion accept us/step':>22}")
    for name, r in (("one host per sensor", per_sensor), ("two hosts of five", per_host)):
        print(f"{name:<28} {r['messages_per_step']:>9d} {r['seal_us']:>13.1f} {r['accept_us']:>22.1f}")
    print(f"{'ratio two hosts / ten':<28} {per_host['messages_per_step'] / per_sensor['messages_per_step']:>9.2f} "
          f"{per_host['seal_us'] / per_sensor['seal_us']:>13.2f} {per_host['accept_us'] / per_sensor['accept_us']:>22.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

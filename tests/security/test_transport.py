"""Transport security on loopback: mTLS with certificates from ``mtd keys certs`` and the router's ACL.

- a short lockstep run with every service on ``tls/127.0.0.1`` (mTLS) behind the deployment ACL gives
  the simulation's estimates and quarantines the attacked sensors;
- during it, a session with the attacker's certificate publishing on ``sched/switch`` and
  ``sensor/<host>/estimates``, and one with a sensor process's certificate publishing another host's
  stream, are dropped by the router: nothing reaches fusion or the sensors (no rejection counted), while
  a forged command the operator's certificate *may* publish is delivered and counted (``tag``);
- a client without a certificate, with one from another CA, or over plain TCP cannot connect.
"""

from __future__ import annotations

import subprocess
import time

import numpy as np
import pytest
import zenoh

from mtd import wire
from mtd.certs import make_bundle, save_certs
from mtd.seal import seal, seal_switch
from services.common import tls_entries, zenoh_config
from services.protocol import Topics
from services.recording import read_jsonl
from tests.integration.conftest import PYTHON, REPO_ROOT, wait_for
from tests.integration.test_services import ATTACKED, SEED, Deployment, compare, random_key, reference

STEPS = 120
SENSORS_A, SENSORS_B = "0-4", "5-9"


@pytest.fixture
def certs(world):
    out = world["dir"] / "certs"
    subprocess.run([PYTHON, "-m", "cli", "keys", "certs", str(out)], check=True, cwd=REPO_ROOT,
                   capture_output=True, timeout=60)
    return out


def _client(endpoint: str, extra: dict) -> zenoh.Session:
    return zenoh.open(zenoh_config(connect=[endpoint], extra={**extra, "connect/timeout_ms": 1500}))


def test_certificate_files_have_private_modes(certs):
    """``mtd keys certs`` writes 0600 keys, a 0700 directory and one certificate per default node."""
    assert (certs.stat().st_mode & 0o777) == 0o700
    for name in ("router", "plant", "fusion", "scheduler", "sensors-a", "sensors-b", "attacker", "operator"):
        assert (certs / f"{name}.pem").exists()
        assert ((certs / f"{name}-key.pem").stat().st_mode & 0o777) == 0o600


@pytest.mark.time_limit(120)
def test_mtls_acl_run_and_denied_publishers(reaper, world, certs, free_ports):
    """An mTLS + ACL lockstep run equals the simulation; ACL-denied puts never reach a service."""
    endpoint = f"tls/127.0.0.1:{free_ports(1)[0]}"
    dep = Deployment(reaper, world, endpoint, deployment="sec")
    m, k = str(world["model"]), str(world["keys"])
    record = world["dir"] / "fused.jsonl"

    def tls(name: str) -> list[str]:
        return ["--tls-dir", str(certs), "--tls-name", name]

    dep.start("router", "router", *tls("router"), "--acl-sensors", "sensors-a=a", "--acl-sensors", "sensors-b=b")
    dep.start("scheduler", "scheduler", "--model", m, "--keys", k, "--lead", "2", *tls("scheduler"))
    dep.start("fusion", "fusion", "--model", m, "--keys", k, "--mode", "lockstep", "--feedback",
              "--record", str(record), "--audit", str(world["dir"] / "audit.sqlite"), *tls("fusion"))
    dep.start("sensors-a", "sensor", "--model", m, "--keys", k, "--host", "a", "--ids", SENSORS_A, *tls("sensors-a"))
    dep.start("sensors-b", "sensor", "--model", m, "--keys", k, "--host", "b", "--ids", SENSORS_B, "--tampered", SENSORS_B,
              *tls("sensors-b"))
    dep.start("attacker", "attacker", "--model", m, "--keys", k, "--policy", "guess", "--sensors", SENSORS_B, "--kappa", "2",
              "--start", "0", "--seed", str(SEED), *tls("attacker"))
    topics = Topics(dep.deployment)
    N = 50
    with _client(endpoint, tls_entries(certs, "attacker")) as attacker, \
            _client(endpoint, tls_entries(certs, "sensors-a")) as sensors_a, \
            _client(endpoint, tls_entries(certs, "operator")) as operator:
        dep.start("plant", "plant", "--model", m, "--keys", k, "--seed", str(SEED), "--steps", str(STEPS),
                  "--mode", "lockstep", "--record", str(world["dir"] / "truth.jsonl"), *tls("plant"))
        wait_for(lambda: record.exists() and len(read_jsonl(record)) > 20, 30, what="20 steps")
        forged_switch = seal_switch(epoch=1, mode=0, start_step=N, epoch_length=N, key=random_key())
        forged_estimate = seal(wire.Envelope("estimate", "sensor-b", time.time_ns(), 30, 0,
                                             {"zeta": np.zeros(3), "z": 0.0, "y": 0.0}), random_key())
        for _ in range(5):
            attacker.put(topics.switch, forged_switch)
            attacker.put(topics.estimates_of("a"), forged_estimate)
            attacker.put(topics.estimates_of("b"), forged_estimate)
            sensors_a.put(topics.estimates_of("b"), forged_estimate)  # another process's stream
            sensors_a.put(topics.switch, forged_switch)
        forged_admin = seal(wire.Envelope("admin", "operator", time.time_ns(), 0, 0, {"sensor": 5}), random_key())
        operator.put(topics.readmit, forged_admin)  # allowed by the ACL, refused by its tag: counted
        plant = dep.procs["plant"]
        wait_for(lambda: plant.poll() is not None, 60, interval=0.2, what="plant finishing")
    assert plant.returncode == 0, dep.log("plant")[-3000:]
    wait_for(lambda: len(read_jsonl(record)) >= STEPS, 10, what="fusion recording all steps")
    codes = dep.stop_all()
    assert codes == {name: 0 for name in codes}, codes
    lines = read_jsonl(record)
    records = [r for r in lines if "k" in r]
    _, modes, rec = reference(world, STEPS)
    compare(records, rec, modes, STEPS)
    assert set(ATTACKED) <= set(records[-1]["quarantined"])
    # The 25 denied puts never arrived anywhere; the one allowed forged command did, and was counted.
    assert lines[-1]["final"] and lines[-1]["rejected"] == {"tag": 1}, lines[-1]["rejected"]
    for name in ("sensors-a", "sensors-b", "plant"):
        assert "msg=message.rejected" not in dep.log(name), (name, dep.log(name)[-2000:])


def test_clients_without_a_valid_certificate_cannot_connect(reaper, world, certs, free_ports):
    """No client certificate, a certificate from another CA, or plain TCP: the session cannot open."""
    port = free_ports(1)[0]
    endpoint = f"tls/127.0.0.1:{port}"
    dep = Deployment(reaper, world, endpoint, deployment="sec")
    dep.start("router", "router", "--tls-dir", str(certs), "--tls-name", "router", "--acl-sensors", "sensors-a=a")
    other = world["dir"] / "other-ca"
    save_certs(other, make_bundle(["attacker"]))
    attempts = {
        "no client certificate": (endpoint, {"transport/link/tls/root_ca_certificate": str(certs / "ca.pem"),
                                             "transport/link/tls/enable_mtls": True}),
        "certificate of another CA": (endpoint, {**tls_entries(other, "attacker"),
                                                 "transport/link/tls/root_ca_certificate": str(certs / "ca.pem")}),
        "plain tcp": (f"tcp/127.0.0.1:{port}", {}),
    }
    for what, (ep, extra) in attempts.items():
        with pytest.raises(zenoh.ZError, match="Unable to connect"):
            _client(ep, extra).close()
            pytest.fail(f"{what}: connected")
    with _client(endpoint, tls_entries(certs, "fusion")):
        pass  # and a valid certificate does connect
    assert dep.stop_all() == {"router": 0}

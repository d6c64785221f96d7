"""The console without Zenoh: who the HTTP server refuses, the push stream, the downsampler, the page model,
and the replay of a recorded run."""

from __future__ import annotations

import http.client
import json
import socket
import sqlite3
import threading
import time
from itertools import pairwise
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from services.console.replay import RunReplay
from services.console.server import ConsoleServer, Hub, make_readmit_validator
from services.console.state import ConsoleState, Downsampler, frame_since
from services.recording import AuditLog, JsonlRecorder

NAMES = ("s0", "s1", "s2")


class FakeBackend:
    """A live-like backend whose readmit records what it was asked."""

    mode = "live"

    def __init__(self) -> None:
        self.hub = Hub()
        self.asked: list[tuple[Any, Any]] = []
        self._check = make_readmit_validator(3)

    def info(self) -> dict[str, Any]:
        return {"mode": "live", "m": 3}

    def frame(self, k: int | None) -> dict[str, Any]:
        return {"state": {"step": k}, "series": {}, "reset": True}

    def readmit(self, sensor: Any, operator: Any) -> tuple[int, dict[str, Any]]:
        bad = self._check(sensor, operator)
        if bad:
            return bad[0], {"ok": False, "error": bad[1]}
        self.asked.append((sensor, operator))
        return 202, {"ok": True}


@pytest.fixture
def console():
    backend = FakeBackend()
    server = ConsoleServer(backend, port=0).start()
    try:
        yield server, backend
    finally:
        server.close()


def request(server: ConsoleServer, method: str, path: str, *, headers: dict[str, str] | None = None,
            body: bytes | None = None, source: str | None = None) -> tuple[int, dict[str, str], bytes]:
    """One HTTP request to the console, optionally from another loopback source address."""
    conn = http.client.HTTPConnection("127.0.0.1", server.port, timeout=5,
                                      source_address=(source, 0) if source else None)
    try:
        conn.request(method, path, body=body, headers=headers or {})
        res = conn.getresponse()
        return res.status, {k.lower(): v for k, v in res.getheaders()}, res.read()
    finally:
        conn.close()


def test_the_page_needs_the_token_in_its_query_and_sets_a_strict_cookie(console):
    """No token or a wrong one is refused (403) and counted; the right one serves the page and sets an HttpOnly cookie."""
    server, _ = console
    assert request(server, "GET", "/")[0] == 403
    assert request(server, "GET", "/?token=" + "x" * len(server.token))[0] == 403
    status, headers, body = request(server, "GET", f"/?token={server.token}")
    assert status == 200 and b"MTD console" in body
    cookie = headers["set-cookie"]
    assert server.token in cookie and "HttpOnly" in cookie and "SameSite=Strict" in cookie
    assert "script-src 'self'" in headers["content-security-policy"]
    assert headers["referrer-policy"] == "no-referrer"
    assert server.counters()["refused"] == {"token": 2}


def test_assets_and_api_take_the_cookie_or_the_header_but_not_the_query(console):
    """Static files and the API accept the cookie or X-Console-Token; a token in the query is not enough there."""
    server, _ = console
    cookie = {"Cookie": f"mtd_console={server.token}"}
    assert request(server, "GET", "/static/console.js", headers=cookie)[0] == 200
    assert request(server, "GET", "/api/info", headers={"X-Console-Token": server.token})[0] == 200
    assert request(server, "GET", f"/api/info?token={server.token}")[0] == 403
    assert request(server, "GET", "/static/console.js")[0] == 403
    assert request(server, "GET", "/static/../__main__.py", headers=cookie)[0] == 404
    assert request(server, "GET", "/static/server.py", headers=cookie)[0] == 404
    assert server.counters()["refused"] == {"token": 2}


def test_another_address_and_another_host_name_are_refused_and_counted(console):
    """A client from 127.0.0.2 (loopback, not 127.0.0.1) and a request naming another Host get 403, even with the token."""
    server, _ = console
    ok = {"X-Console-Token": server.token}
    status, _, _ = request(server, "GET", "/api/info", headers=ok, source="127.0.0.2")
    assert status == 403
    assert request(server, "GET", "/api/info", headers={**ok, "Host": f"evil.example:{server.port}"})[0] == 403
    assert request(server, "GET", "/api/info", headers={**ok, "Host": f"localhost:{server.port}"})[0] == 200
    assert server.counters()["refused"] == {"address": 1, "host": 1}


def test_the_readmit_post_needs_the_header_and_a_valid_body(console):
    """POST /api/readmit: the cookie alone, a foreign Origin or bad fields are refused; a good request reaches the backend."""
    server, backend = console
    good = json.dumps({"sensor": 2, "operator": "alice"}).encode()
    jsonh = {"Content-Type": "application/json"}
    assert request(server, "POST", "/api/readmit", headers={**jsonh, "Cookie": f"mtd_console={server.token}"},
                   body=good)[0] == 403
    tok = {**jsonh, "X-Console-Token": server.token}
    assert request(server, "POST", "/api/readmit", headers={**tok, "Origin": "http://evil.example"}, body=good)[0] == 403
    assert request(server, "POST", "/api/readmit", headers=tok, body=b"not json")[0] == 400
    for bad in ({"sensor": 3, "operator": "a"}, {"sensor": True, "operator": "a"}, {"sensor": 1, "operator": ""},
                {"sensor": 1, "operator": "x" * 65}, {"sensor": 1, "operator": "<script>"}):
        assert request(server, "POST", "/api/readmit", headers=tok, body=json.dumps(bad).encode())[0] == 400
    origin = {"Origin": f"http://127.0.0.1:{server.port}"}
    status, _, body = request(server, "POST", "/api/readmit", headers={**tok, **origin}, body=good)
    assert status == 202 and json.loads(body)["ok"]
    assert backend.asked == [(2, "alice")]
    assert server.counters()["refused"] == {"token": 1, "origin": 1}


def test_the_server_binds_loopback_only():
    """Asking for any other address than 127.0.0.1 is an error."""
    with pytest.raises(ValueError, match="127.0.0.1 only"):
        ConsoleServer(FakeBackend(), port=0, host="0.0.0.0")


def _read_event(sock_file) -> dict:
    data = []
    while True:
        line = sock_file.readline()
        if not line:
            raise EOFError("stream closed")
        line = line.decode().rstrip("\n")
        if line.startswith("data: "):
            data.append(line[6:])
        elif line == "" and data:
            return json.loads("".join(data))


def test_the_stream_sends_new_points_only_and_a_stalled_page_never_blocks_publish(console):
    """A stream gets the whole window first, then only newer points; publish stays instant while a page reads nothing."""
    server, backend = console
    state = ConsoleState(NAMES, window=50)
    for k in range(5):
        state.on_fused(k, _fused(k), 100.0 + k)
    backend.hub.publish(state.snapshot())
    sock = socket.create_connection(("127.0.0.1", server.port), timeout=5)
    sock.sendall(f"GET /api/stream HTTP/1.1\r\nHost: 127.0.0.1:{server.port}\r\n"
                 f"Cookie: mtd_console={server.token}\r\n\r\n".encode())
    f = sock.makefile("rb")
    while f.readline() not in (b"\r\n", b""):
        pass  # response headers
    first = _read_event(f)
    assert first["reset"] and [p[0] for p in first["series"]["chi2"]] == [0, 1, 2, 3, 4]
    state.on_fused(5, _fused(5), 105.0)
    backend.hub.publish(state.snapshot())
    second = _read_event(f)
    assert not second["reset"] and [p[0] for p in second["series"]["chi2"]] == [5]
    assert "audit" in first["state"] and "audit" not in second["state"]   # unchanged audit rows are not resent
    state.set_audit([{"id": 1, "step": 5, "sensor": 2, "action": "quarantine", "reason": "chi2"}])
    backend.hub.publish(state.snapshot())
    third = _read_event(f)
    assert [a["id"] for a in third["state"]["audit"]] == [1] and third["series"]["chi2"] == []
    # A page that stops reading: the publisher never waits for it.
    stalled = socket.create_connection(("127.0.0.1", server.port), timeout=5)
    stalled.sendall(f"GET /api/stream HTTP/1.1\r\nHost: 127.0.0.1:{server.port}\r\n"
                    f"Cookie: mtd_console={server.token}\r\n\r\n".encode())
    big = ConsoleState(NAMES, window=5000)
    for k in range(5000):
        big.on_fused(k, _fused(k), 100.0 + k / 100)
    t0 = time.perf_counter()
    for _ in range(200):
        backend.hub.publish(big.snapshot())
    per_publish = (time.perf_counter() - t0) / 200
    assert per_publish < 0.05, per_publish
    stalled.close()
    sock.close()


def test_downsampler_pushes_at_most_max_hz_and_never_loses_the_last_change():
    """100 updates a second for 3 s become about 30 pushes; a change after the last push is pushed on the next poll."""
    ds = Downsampler(10.0)
    t, pushes = 0.0, []
    for i in range(300):
        t = i * 0.01
        ds.mark()
        if ds.due(t):
            pushes.append(t)
    assert 29 <= len(pushes) <= 31
    assert all(b - a >= 0.1 - 1e-9 for a, b in pairwise(pushes))
    assert not ds.due(t)            # within the period: not yet
    assert ds.wait_s(t, 1.0) <= 0.1
    assert ds.due(t + 0.1)          # the change of the last step, pushed at the next chance
    assert not ds.due(t + 0.5)      # nothing new: nothing pushed
    with pytest.raises(ValueError, match="max_hz"):
        Downsampler(0)


def _fused(k: int, *, quarantined=(), stats=(1.0, 2.0, 3.0), **extra) -> dict[str, Any]:
    return {"x": np.zeros(2), "x_kf": np.full(2, 0.5), "used": [s for s in range(3) if s not in quarantined],
            "quarantined": list(quarantined), "degraded": False, "stats": np.array(stats, float),
            "thresholds": np.full(3, 10.0), "central_alarm": False, **extra}


def test_page_model_shows_alarm_quarantine_with_reason_and_readmission():
    """A statistic over its threshold is alarmed; quarantine takes the reason and step of the event; readmit says who."""
    s = ConsoleState(NAMES)
    s.on_fused(0, _fused(0), 0.0)
    s.on_fused(1, _fused(1, stats=(1.0, 2.0, 50.0)), 0.04)
    assert [v.status for v in s.sensors] == ["trusted", "trusted", "alarmed"]
    s.on_fused(2, _fused(2, quarantined=(2,), stats=(1.0, 2.0, 80.0)), 0.08)
    s.on_event({"step": 2, "sensor": 2, "action": "quarantine", "reason": "chi2", "statistic": 80.0, "threshold": 10.0})
    q = s.view()["sensors"][2]
    assert (q["status"], q["since"], q["reason"], q["statistic"], q["threshold"]) == ("quarantined", 2, "chi2", 80.0, 10.0)
    s.on_event({"step": 9, "sensor": 2, "action": "readmit", "reason": "operator", "requested_by": "console:alice"})
    r = s.view()["sensors"][2]
    assert (r["status"], r["since"], r["requested_by"]) == ("trusted", 9, "console:alice")
    assert s.view()["rate_hz"] == pytest.approx(25.0)


def test_page_model_takes_an_event_that_comes_before_its_estimate():
    """A quarantine event seen before the fused estimate of its step still gives that step and reason."""
    s = ConsoleState(NAMES)
    s.on_fused(0, _fused(0), 0.0)
    s.on_event({"step": 1, "sensor": 1, "action": "quarantine", "reason": "exclusion", "statistic": 3.0,
                "threshold": 7.0, "evidence": {"accepted": [[1], [1, 2]], "n_accepted": 2}})
    assert s.sensors[1].status == "trusted"
    s.on_fused(1, _fused(1, quarantined=(1,)), 0.04)
    v = s.view()
    assert (v["sensors"][1]["status"], v["sensors"][1]["since"], v["sensors"][1]["reason"]) == ("quarantined", 1, "exclusion")
    assert v["explanations"] == {"step": 1, "accepted": [[1], [1, 2]], "n_accepted": 2, "from": "event:quarantine"}


def test_page_model_reads_resilient_and_explanation_fields_when_fusion_sends_them():
    """Optional body fields (resilient, x_resilient, accepted, n_accepted, central_stat) reach the page; NaN becomes null."""
    s = ConsoleState(NAMES)
    s.on_fused(0, _fused(0, resilient=True, x_resilient=np.ones(2), resilient_source="centre",
                          resilient_radius=float("nan"), accepted=[[1], [2]], n_accepted=2, central_stat=4.5,
                          central_threshold=9.0), 0.0)
    s.on_truth({"k": 0, "x": [0.0, 0.0]})
    v = s.view()
    assert v["resilient"] == {"step": 0, "on": True, "source": "centre", "radius": None, "safe": None}
    assert v["explanations"]["accepted"] == [[1], [2]] and v["explanations"]["n_accepted"] == 2
    assert v["central"]["stat"] == 4.5 and v["central"]["threshold"] == 9.0
    assert v["error"] == {"step": 0, "fused": 0.0, "central": pytest.approx(0.7071), "resilient": pytest.approx(1.414)}
    json.dumps(frame_since(s.snapshot(), None), allow_nan=False)


def test_page_model_takes_faults_from_fusions_record_and_truth_in_either_order():
    """Deadline misses and rejections come from the record; an error is computed whether truth or estimate came first."""
    s = ConsoleState(NAMES)
    s.on_truth({"k": 1, "x": [1.0, 0.0]})
    s.on_fused(0, _fused(0), 0.0)
    s.on_truth({"k": 0, "x": [0.0, 0.0]})
    s.on_fused(1, _fused(1), 0.04)
    for k in (0, 1):
        s.on_record({"k": k, "central_stat": 2.0 + k, "deadline_miss": k == 1, "missing": [2] if k else [],
                     "rejected": {"tag": k}, "late": 0})
    s.on_record({"final": True, "deadline_misses": 1, "late": 3, "rejected": {"tag": 1, "replay": 2}})
    v = s.view()
    assert [p[0] for p in s.error.points] == [0, 1]
    assert v["faults"]["deadline_misses"] == 1 and v["faults"]["late"] == 3 and v["faults"]["missing"] == [2]
    assert v["faults"]["rejected"] == {"tag": 1, "replay": 2}
    assert [p[1] for p in s.central.points] == [2.0, 3.0]


def _recorded_run(run_dir: Path) -> None:
    run_dir.mkdir()
    with JsonlRecorder(run_dir / "fusion.jsonl") as rec, JsonlRecorder(run_dir / "plant.jsonl") as truth:
        for k in range(40):
            q = [2] if 20 <= k < 30 else []
            rec.write({"k": k, "t": 1000 + k / 25, "x_fused": np.zeros(2), "x_kf": np.zeros(2), "used": [0, 1],
                       "quarantined": q, "degraded": False, "stats": [1.0, 1.0, 100.0 if 20 <= k < 30 else 1.0],
                       "thresholds": [10.0] * 3, "central_stat": 1.0, "central_alarm": False,
                       "deadline_miss": k == 5, "missing": [], "rejected": {}, "late": 0})
            truth.write({"k": k, "x": [0.0, 1.0], "mode": 0})
        rec.write({"final": True, "deadline_misses": 1, "late": 0, "rejected": {"tag": 4}})
    audit = AuditLog(run_dir / "audit.sqlite")
    audit.append(step=20, sensor=2, action="quarantine", reason="chi2", statistic=100.0, threshold=10.0)
    audit.append(step=30, sensor=2, action="readmit", reason="operator",
                 detail=json.dumps({"requested_by": "console:bob", "requested_at": 29}))
    audit.close()


def test_replay_frame_at_a_step_is_the_page_at_that_step(tmp_path):
    """Frames of a recorded run follow the slider both ways: status, audit rows up to the step, totals at the end."""
    _recorded_run(tmp_path / "run")
    replay = RunReplay(tmp_path / "run")
    assert replay.info()["first"] == 0 and replay.info()["last"] == 39
    at25 = replay.frame(25)["state"]
    assert at25["sensors"][2]["status"] == "quarantined" and at25["sensors"][2]["since"] == 20
    assert [a["action"] for a in at25["audit"]] == ["quarantine"]
    at10 = replay.frame(10)["state"]
    assert at10["sensors"][2]["status"] == "trusted" and at10["audit"] == []
    last = replay.frame(None)
    assert [a["action"] for a in last["state"]["audit"]] == ["readmit", "quarantine"]   # newest first
    assert last["state"]["sensors"][2]["requested_by"] == "console:bob"
    assert last["state"]["faults"]["rejected"] == {"tag": 4}
    assert [p[0] for p in last["series"]["error"]][-1] == 39 and last["reset"]
    with sqlite3.connect(tmp_path / "run" / "audit.sqlite") as db:   # the replay wrote nothing
        assert db.execute("SELECT COUNT(*) FROM audit").fetchone()[0] == 2


def test_replay_is_served_with_the_same_checks(tmp_path):
    """The replay backend behind the same server: frames need the token; readmit is refused as nothing live."""
    _recorded_run(tmp_path / "run")
    server = ConsoleServer(RunReplay(tmp_path / "run"), port=0).start()
    try:
        tok = {"X-Console-Token": server.token}
        status, _, body = request(server, "GET", "/api/frame?k=22", headers=tok)
        assert status == 200 and json.loads(body)["state"]["step"] == 22
        assert request(server, "GET", "/api/frame?k=22")[0] == 403
        assert request(server, "GET", "/api/frame?k=x", headers=tok)[0] == 400
        assert request(server, "GET", "/api/stream", headers=tok)[0] == 404
        body = json.dumps({"sensor": 2, "operator": "bob"}).encode()
        assert request(server, "POST", "/api/readmit", headers=tok, body=body)[0] == 409
    finally:
        server.close()


def test_hub_wait_returns_on_publish_and_on_close():
    """A waiting stream thread wakes at a publish and at close, without waiting out its timeout."""
    hub = Hub()
    got: list[int] = []
    t = threading.Thread(target=lambda: got.append(hub.wait(0, 10.0)[0]))
    t.start()
    hub.publish({"state": {}, "series": {}})
    t.join(2)
    assert got == [1]
    t = threading.Thread(target=lambda: got.append(hub.wait(1, 10.0)[0]))
    t.start()
    hub.close()
    t.join(2)
    assert got == [1, 1] and not t.is_alive()


def test_audit_view_keeps_quarantines_behind_a_flood_of_centralized_alarms():
    """Newest first; past MAX_AUDIT rows the centralized alarms stop but quarantines and readmissions stay."""
    from services.console.state import MAX_AUDIT

    rows = [{"id": 1000 - i, "step": 1000 - i, "sensor": None, "action": "alarm", "reason": "central"}
            for i in range(3 * MAX_AUDIT)]
    rows.append({"id": 5, "step": 5, "sensor": 7, "action": "quarantine", "reason": "chi2"})
    s = ConsoleState(NAMES)
    s.set_audit(rows)
    ids = [r["id"] for r in s.audit]
    assert ids == sorted(ids, reverse=True) and len(ids) == MAX_AUDIT + 1 and ids[-1] == 5


def test_router_acl_lets_the_console_put_admin_commands_only():
    """Under mTLS the console's certificate may publish admin/** and nothing else; its name is a default certificate."""
    from mtd.certs import default_cert_names
    from services.router.__main__ import deployment_acl

    acl = deployment_acl("demo", {"sensors-a": ["a"]})
    subject = next(s for s in acl["subjects"] if s["id"] == "console")
    assert subject["cert_common_names"] == ["console"]
    own = next(p for p in acl["policies"] if p["id"] == "console/own")
    rules = [r for r in acl["rules"] if r["id"] in own["rules"]]
    assert rules == [{"id": "console/put", "permission": "allow", "flows": ["ingress"], "messages": ["put"],
                      "key_exprs": ["mtd/demo/admin/**"]}]
    assert "console" in default_cert_names()


def test_audit_reader_is_read_only_and_waits_for_the_log(tmp_path):
    """No log yet gives no rows (and creates none); rows come newest first; a write through the reader fails."""
    from services.console.files import AuditReader

    path = tmp_path / "audit.sqlite"
    reader = AuditReader(path)
    assert reader.newest() == [] and not path.exists()
    log = AuditLog(path)
    log.append(step=3, sensor=1, action="quarantine", reason="chi2", statistic=50.0, threshold=40.0)
    log.append(step=4, sensor=None, action="alarm", reason="central")
    assert [(r["step"], r["action"]) for r in reader.newest()] == [(4, "alarm"), (3, "quarantine")]
    with pytest.raises(sqlite3.OperationalError, match="readonly"):
        reader._open().execute("INSERT INTO audit (step, time, action, reason) VALUES (1, 0, 'x', 'y')")
    reader.close()
    log.close()


def test_jsonl_tail_keeps_a_torn_line_for_later_and_rereads_a_replaced_file(tmp_path):
    """A line without its newline yet waits for the next call; a new file at the same path is read from its start."""
    from services.console.files import JsonlTail

    path = tmp_path / "f.jsonl"
    tail = JsonlTail(path)
    assert tail.read_new() == []
    path.write_text('{"k": 0}\n{"k": 1')
    assert tail.read_new() == [{"k": 0}]
    with open(path, "a") as fh:
        fh.write('}\n')
    assert tail.read_new() == [{"k": 1}]
    path.unlink()
    path.write_text('{"k": 7}\n')
    assert tail.read_new() == [{"k": 7}]
    tail.close()


def test_the_demo_finds_the_console_line_in_its_log():
    """deploy.demo prints the console's address line from the console's log, token included."""
    from deploy.demo import console_url_line

    log = "time=... msg=console.up port=8765\nconsole: http://127.0.0.1:8765/?token=abc_-1\nMTD-READY\n"
    assert console_url_line(log) == "console: http://127.0.0.1:8765/?token=abc_-1"
    assert console_url_line("MTD-READY\n") is None


def test_explanations_from_the_fused_estimates_fixed_size_array() -> None:
    """The fused estimate sends the accepted explanations as a (16, q) array padded with -1; only the
    first n_accepted rows count, without the padding."""
    import numpy as np

    from services.console.state import _explanations

    arr = np.full((16, 5), -1, dtype=np.int64)
    arr[0, :5] = [5, 6, 7, 8, 9]
    arr[1, :4] = [5, 6, 7, 8]
    assert _explanations(arr, 2) == [[5, 6, 7, 8, 9], [5, 6, 7, 8]]
    assert _explanations([[5, 6, -1], [9]]) == [[5, 6], [9]]

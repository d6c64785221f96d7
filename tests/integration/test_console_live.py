"""The console in a real deployment on 127.0.0.1: a stopped console never slows fusion; and in a real
browser (Debian's headless Chromium, driven by selenium): the attacked sensors turn quarantined, the
operator readmits one through the confirmation dialog, the audit entry appears; the replay's slider.

The browser tests need the ``chromium`` and ``chromium-driver`` packages: ``make test`` installs them
first (tools/install_chromium.sh, which the session fixture also runs once if they are missing); where
they cannot be installed the browser tests skip and say why.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import sqlite3
import subprocess
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from services.recording import AuditLog, JsonlRecorder, read_jsonl
from tests.integration.conftest import PYTHON, REPO_ROOT, wait_for
from tests.integration.test_services import SEED, Deployment, world  # noqa: F401 (fixture)

URL_LINE = re.compile(r"^console: (http://127\.0\.0\.1:(\d+)/\?token=([A-Za-z0-9_-]+))$", re.MULTILINE)
SCREENSHOT = REPO_ROOT / "runs" / "demo" / "console.png"


def start_realtime(dep: Deployment, *, steps: int, rate: int) -> dict:
    """Router, scheduler, fusion (realtime, deadline 40 ms), the console, ten sensors, the guessing
    attacker on 5-9 and the plant at ``rate`` Hz; returns the console's URL, port and token."""
    w = dep.world
    m, k, run = str(w["model"]), str(w["keys"]), w["dir"]
    dep.start("router", "router")
    dep.start("scheduler", "scheduler", "--model", m, "--keys", k)
    dep.start("fusion", "fusion", "--model", m, "--keys", k, "--mode", "realtime", "--deadline-ms", "40",
              "--record", str(run / "fusion.jsonl"), "--audit", str(run / "audit.sqlite"))
    dep.start("console", "console", "--model", m, "--keys", k, "--port", "0", "--record", str(run / "fusion.jsonl"),
              "--truth", str(run / "plant.jsonl"), "--audit", str(run / "audit.sqlite"))
    found = URL_LINE.search((run / "console.out").read_text())
    assert found, (run / "console.out").read_text()
    dep.start("sensors-a", "sensor", "--model", m, "--keys", k, "--host", "a", "--ids", "0-4", "--realtime")
    dep.start("sensors-b", "sensor", "--model", m, "--keys", k, "--host", "b", "--ids", "5-9", "--tampered", "5-9", "--realtime")
    dep.start("attacker", "attacker", "--model", m, "--keys", k, "--policy", "guess", "--sensors", "5-9",
              "--seed", str(SEED))
    dep.start("plant", "plant", "--model", m, "--keys", k, "--seed", str(SEED), "--steps", str(steps),
              "--mode", "realtime", "--rate", str(rate), "--record", str(run / "plant.jsonl"))
    return {"url": found.group(1), "port": int(found.group(2)), "token": found.group(3)}


def frame(console: dict) -> dict:
    req = urllib.request.Request(f"http://127.0.0.1:{console['port']}/api/frame",
                                 headers={"X-Console-Token": console["token"]})
    with urllib.request.urlopen(req, timeout=2) as res:
        return json.loads(res.read())


def fusion_records(run: Path) -> list[dict]:
    return [r for r in read_jsonl(run / "fusion.jsonl") if "k" in r] if (run / "fusion.jsonl").exists() else []


@pytest.mark.time_limit(90)
def test_a_stopped_console_never_slows_fusion(reaper, world, router_endpoint):  # noqa: F811
    """SIGSTOP the console for 3 s of a 40 Hz run: fusion keeps the plant's rate with no more deadline misses,
    and the console, continued, serves the newest steps again."""
    rate = 40
    dep = Deployment(reaper, world, router_endpoint)
    run = world["dir"]
    console = start_realtime(dep, steps=rate * 14, rate=rate)
    wait_for(lambda: len(fusion_records(run)) > 2 * rate, 20, what="fusion running")
    assert frame(console)["state"]["step"] is not None
    pgid = dep.procs["console"].pid
    os.killpg(pgid, signal.SIGSTOP)
    t_stop = time.time()
    try:
        k_stop = fusion_records(run)[-1]["k"]
        wait_for(lambda: fusion_records(run)[-1]["k"] >= k_stop + 3 * rate, 10, interval=0.1,
                 what="fusion going on while the console is stopped")
        t_cont = time.time()
    finally:
        os.killpg(pgid, signal.SIGCONT)
    records = fusion_records(run)
    during = [r for r in records if t_stop <= r["t"] <= t_cont]
    before = [r for r in records if r["t"] < t_stop][rate // 2:]   # after the first half second
    steps_per_s = len(during) / (t_cont - t_stop)
    assert steps_per_s >= 0.85 * rate, (steps_per_s, len(during))
    misses_during = sum(r["deadline_miss"] for r in during) / len(during)
    misses_before = sum(r["deadline_miss"] for r in before) / max(1, len(before))
    assert misses_during <= misses_before + 0.05, (misses_during, misses_before)
    print(f"\nconsole stopped {t_cont - t_stop:.1f} s: fusion {steps_per_s:.1f} steps/s (plant {rate} Hz), deadline "
          f"misses {misses_during:.1%} of {len(during)} steps (before: {misses_before:.1%} of {len(before)})")
    k_cont = records[-1]["k"]
    # Continued, it reconnects if the router dropped it (its lease is 1 s) and shows the newest steps.
    wait_for(lambda: (frame(console)["state"]["step"] or -1) > k_cont, 20, interval=0.2,
             what="the continued console showing steps after SIGCONT")
    os.killpg(dep.procs["plant"].pid, signal.SIGINT)
    codes = dep.stop_all()
    assert codes["console"] == 0 and codes["fusion"] == 0, codes
    assert "console.stopping" in dep.log("console")


# ---- the browser -------------------------------------------------------------------------------------


@pytest.fixture(scope="session")
def chromium() -> tuple[str, str]:
    """Paths of Debian's chromium and chromedriver, installed by tools/install_chromium.sh if missing."""
    def paths() -> tuple[str | None, str | None]:
        return shutil.which("chromium"), shutil.which("chromedriver")

    if None in paths():
        subprocess.run(["sh", str(REPO_ROOT / "tools" / "install_chromium.sh")], timeout=600,
                       stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, check=False)
    browser, driver = paths()
    if browser is None or driver is None:
        pytest.skip("Debian's chromium and chromium-driver are not installed and tools/install_chromium.sh could "
                    "not install them (no apt-get, not root, or no package archive reachable)")
    try:
        import selenium  # noqa: F401
    except ImportError:
        pytest.skip("selenium is not installed: pip install -e '.[test]'")
    return browser, driver


@pytest.fixture
def browser(chromium, reaper):
    from selenium import webdriver

    binary, driver_path = chromium
    opts = webdriver.ChromeOptions()
    opts.binary_location = binary
    for arg in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage", "--no-first-run",
                "--disable-extensions", "--disable-background-networking", "--disable-component-update",
                "--disable-sync", "--window-size=1400,1000", "--force-device-scale-factor=1"):
        opts.add_argument(arg)
    opts.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    service = webdriver.ChromeService(executable_path=driver_path, popen_kw={"start_new_session": True})
    driver = webdriver.Chrome(options=opts, service=service)
    reaper.add(driver.service.process.pid)   # chromedriver leads its group; chromium runs in it
    driver.set_page_load_timeout(20)
    try:
        yield driver
    finally:
        driver.quit()


def _severe(driver) -> list[str]:
    return [e["message"] for e in driver.get_log("browser") if e.get("level") == "SEVERE"]


def _full_page_screenshot(driver, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    height = driver.execute_script("return document.documentElement.scrollHeight")
    driver.set_window_size(1400, min(4000, int(height) + 40))
    time.sleep(0.3)  # one more frame at the new size (the charts redraw on resize)
    driver.save_screenshot(str(path))


@pytest.mark.time_limit(120)
def test_the_operator_sees_the_quarantine_and_readmits_in_a_browser(reaper, world, router_endpoint, browser):  # noqa: F811
    """Headless Chromium on the live page: 5-9 turn quarantined with their reason, readmit of 7 through the
    confirmation dialog is sealed by the console and fusion's audit entry (who, when) appears on the page."""
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support import expected_conditions as ec
    from selenium.webdriver.support.ui import WebDriverWait

    rate = 25
    dep = Deployment(reaper, world, router_endpoint)
    console = start_realtime(dep, steps=rate * 60, rate=rate)
    browser.get(console["url"])
    wait = WebDriverWait(browser, 30, poll_frequency=0.1)
    wait.until(lambda d: d.find_element(By.ID, "mode").text.lower() == "live")
    assert "token" not in browser.current_url          # taken out of the address bar

    def status(i: int) -> str:
        return browser.find_element(By.ID, f"sensor-{i}").get_attribute("data-status") or ""

    wait.until(lambda d: all(status(i) == "quarantined" for i in range(5, 10)))
    assert all(status(i) in ("trusted", "alarmed") for i in range(5))
    row7 = browser.find_element(By.ID, "sensor-7")
    assert "chi2" in row7.find_element(By.CSS_SELECTOR, ".reason").text
    assert not browser.find_element(By.ID, "readmit-3").is_displayed()
    # Let the charts and the error panel fill a little (2 s after the last quarantine), then the
    # screenshot at identification.
    identified = max(int(browser.find_element(By.ID, f"sensor-{i}").find_element(By.CSS_SELECTOR, ".since")
                         .text.split()[-1]) for i in range(5, 10))
    wait.until(lambda d: int(d.find_element(By.ID, "err-step").text or -1) >= identified + 2 * rate
               if d.find_element(By.ID, "err-step").text.isdigit() else False)
    _full_page_screenshot(browser, SCREENSHOT)
    browser.set_window_size(1400, 1000)

    browser.find_element(By.ID, "readmit-7").click()
    dialog = wait.until(ec.visibility_of_element_located((By.ID, "confirm")))
    assert "sensor 7" in dialog.text and "Quarantined since step" in dialog.text
    name = browser.find_element(By.ID, "confirm-operator")
    name.clear()
    name.send_keys("selenium-test")
    browser.find_element(By.ID, "confirm-ok").click()
    wait.until(ec.invisibility_of_element_located((By.ID, "confirm")))

    def audit_cells() -> list[str] | None:
        """The cells of the newest readmit row of sensor 7, read in one go (the table may be redrawn)."""
        cells = browser.execute_script(
            "const r = document.querySelector(\"#audit tbody tr[data-action='readmit'][data-sensor='7']\");"
            "return r ? Array.from(r.cells, (c) => c.textContent) : null;")
        return cells if cells and "console:selenium-test" in cells[8] else None

    cells = wait.until(lambda d: audit_cells())
    assert cells[4] == "readmit" and cells[5] == "operator" and re.match(r"\d\d:\d\d:\d\d\.\d{3}", cells[1]), cells
    assert "console:selenium-test" in cells[8]
    with sqlite3.connect(world["dir"] / "audit.sqlite") as db:
        detail = db.execute("SELECT detail FROM audit WHERE action = 'readmit' AND sensor = 7").fetchone()[0]
    assert json.loads(detail)["requested_by"] == "console:selenium-test"
    assert _severe(browser) == []
    state = frame(console)["state"]
    assert state["console"]["refused"] == {} and state["console"]["rejected"] == {}
    os.killpg(dep.procs["plant"].pid, signal.SIGINT)
    codes = dep.stop_all()
    assert all(c == 0 for c in codes.values()), codes


def _recorded_run(run_dir: Path, steps: int = 60) -> None:
    """A small recorded run: sensor 2 quarantined at step 20 and readmitted at step 40."""
    run_dir.mkdir(parents=True)
    rng = np.random.default_rng(0)
    with JsonlRecorder(run_dir / "fusion.jsonl") as rec, JsonlRecorder(run_dir / "plant.jsonl") as truth:
        for k in range(steps):
            bad = 20 <= k < 40
            x = rng.standard_normal(2)
            rec.write({"k": k, "t": 1000 + k / 25, "mode": 0, "x_fused": x + 0.1, "x_kf": x - 0.1, "used": [0, 1],
                       "quarantined": [2] if bad else [], "degraded": False,
                       "stats": [1.0 + k % 3, 2.0, 300.0 if bad else 1.5], "thresholds": [40.0] * 3,
                       "central_stat": 3.0, "central_alarm": False, "deadline_miss": k == 5, "missing": [],
                       "rejected": {}, "late": 0})
            truth.write({"k": k, "x": x, "mode": 0, "u": [0.0, 0.0]})
        rec.write({"final": True, "deadline_misses": 1, "late": 0, "rejected": {}})
    audit = AuditLog(run_dir / "audit.sqlite")
    audit.append(step=20, sensor=2, action="quarantine", reason="chi2", statistic=300.0, threshold=40.0)
    audit.append(step=40, sensor=2, action="readmit", reason="operator",
                 detail=json.dumps({"requested_by": "console:carol", "requested_at": 39}))
    audit.close()
    (run_dir / "run.json").write_text(json.dumps({"attacked": [2]}))


@pytest.mark.time_limit(60)
def test_replay_of_a_recorded_run_follows_the_time_slider(tmp_path, reaper, browser):
    """``mtd report RUN --serve`` serves the same page over the files; moving the slider moves the page."""
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import WebDriverWait

    run = tmp_path / "run"
    _recorded_run(run)
    out = tmp_path / "serve.out"
    with open(out, "wb") as fo:
        proc = reaper.spawn([PYTHON, "-m", "cli", "report", str(run), "--serve", "--port", "0"], stdout=fo,
                            stderr=subprocess.STDOUT, cwd=REPO_ROOT, env={**os.environ, "PYTHONPATH": str(REPO_ROOT)})
    found = wait_for(lambda: URL_LINE.search(out.read_text()) or proc.poll() is not None, 30, what="replay URL")
    assert proc.poll() is None, out.read_text()
    browser.get(found.group(1))
    wait = WebDriverWait(browser, 15, poll_frequency=0.1)
    wait.until(lambda d: d.find_element(By.ID, "mode").text.lower() == "replay")
    assert browser.find_element(By.ID, "replay-bar").is_displayed()

    def slide(k: int) -> None:
        browser.execute_script("const s = document.getElementById('slider'); s.value = arguments[0];"
                               "s.dispatchEvent(new Event('input'));", k)
        wait.until(lambda d: d.find_element(By.ID, "step").text == str(k))

    def status(i: int) -> str:
        return browser.find_element(By.ID, f"sensor-{i}").get_attribute("data-status") or ""

    slide(30)
    assert status(2) == "quarantined" and status(0) == "trusted"
    assert [r.get_attribute("data-action") for r in browser.find_elements(By.CSS_SELECTOR, "#audit tbody tr")] == [
        "quarantine"]
    assert not browser.find_element(By.ID, "readmit-2").is_displayed()   # nothing to act on in a replay
    slide(10)
    assert status(2) == "trusted"
    assert browser.find_elements(By.CSS_SELECTOR, "#audit tbody tr") == []
    slide(59)
    assert "console:carol" in browser.find_element(By.ID, "sensor-2").text
    assert _severe(browser) == []
    os.killpg(proc.pid, signal.SIGINT)
    assert proc.wait(timeout=10) == 0

// The MTD console page: renders the frames of services.console (live, pushed over Server-Sent Events)
// or of a recorded run (replay, fetched per step of the time slider). Plain DOM and canvas, no
// framework, nothing from the network but this page's own server. Every value from the server is put
// on the page as text (textContent), never as markup. The page holds no key: the readmit request
// carries only the console's access token; the console service seals the command.
"use strict";

(() => {
  const WINDOW = 600;
  const STALE_MS = 3000;
  const $ = (id) => document.getElementById(id);

  // The access token: from the address (then taken out of it, so it is not left in the history), or
  // from this tab's session storage after a reload. The HttpOnly cookie covers GETs; POSTs need it.
  const params = new URLSearchParams(location.search);
  let token = params.get("token");
  if (token) {
    sessionStorage.setItem("mtd-console-token", token);
    history.replaceState(null, "", location.pathname);
  } else {
    token = sessionStorage.getItem("mtd-console-token") || "";
  }

  let mode = "live";
  let state = null;
  let series = { chi2: [], central: [], error: [] };
  let lastFrameAt = 0;
  let drawPending = false;
  let confirmSensor = null;

  // ---- helpers ---------------------------------------------------------------------------------

  function fmt(v, digits = 3) {
    if (v === null || v === undefined || Number.isNaN(v)) return "-";
    if (typeof v !== "number") return String(v);
    const a = Math.abs(v);
    if (a !== 0 && (a >= 1e5 || a < 1e-3)) return v.toExponential(2);
    return Number(v.toPrecision(digits)).toString();
  }

  function text(node, value) {
    const s = value === null || value === undefined ? "-" : String(value);
    if (node.textContent !== s) node.textContent = s;
  }

  function cell(tr, value, cls) {
    const td = document.createElement("td");
    if (cls) td.className = cls;
    td.textContent = value === null || value === undefined ? "-" : String(value);
    tr.appendChild(td);
    return td;
  }

  // Rebuilds a table body only when its rows changed (a table redrawn at every push would lose the
  // reader's text selection, and is work for nothing).
  function setRows(tbody, rows, build) {
    const sig = JSON.stringify(rows);
    if (tbody.dataset.sig === sig) return;
    tbody.dataset.sig = sig;
    tbody.replaceChildren(...rows.map((r) => { const tr = document.createElement("tr"); build(tr, r); return tr; }));
  }

  function api(path, init = {}) {
    const headers = Object.assign({ "X-Console-Token": token }, init.headers || {});
    return fetch(path, Object.assign({}, init, { headers, credentials: "same-origin", cache: "no-store" }));
  }

  function toast(msg) {
    const t = $("toast");
    t.textContent = msg;
    t.hidden = false;
    clearTimeout(toast.timer);
    toast.timer = setTimeout(() => { t.hidden = true; }, 6000);
  }

  // ---- frames ----------------------------------------------------------------------------------

  function applyFrame(frame) {
    if (!frame || !frame.state) return;
    if (frame.reset) series = { chi2: [], central: [], error: [] };
    for (const [name, points] of Object.entries(frame.series || {})) {
      const arr = series[name] || (series[name] = []);
      for (const p of points) {
        if (!arr.length || p[0] > arr[arr.length - 1][0]) arr.push(p);
      }
      if (arr.length > WINDOW) arr.splice(0, arr.length - WINDOW);
    }
    if (!("audit" in frame.state)) frame.state.audit = state ? state.audit : [];  // unchanged: not resent
    state = frame.state;
    lastFrameAt = Date.now();
    if (!drawPending) {
      drawPending = true;
      requestAnimationFrame(() => { drawPending = false; render(); });
    }
  }

  // ---- rendering -------------------------------------------------------------------------------

  function render() {
    if (!state) return;
    const badge = $("mode");
    badge.textContent = mode;
    badge.className = "badge " + mode;
    text($("deployment"), state.deployment ? "deployment " + state.deployment : "");
    text($("step"), state.step);
    text($("rate"), fmt(state.rate_hz));
    text($("degraded"), state.degraded ? "degraded" : "nominal");
    renderSensors();
    renderCentral();
    renderExplanations();
    renderError();
    renderFaults();
    renderEvents();
    renderAudit();
    drawCharts();
  }

  function barPosition(v, lo, hi) {
    if (v === null || v === undefined || v <= 0) return 0;
    const f = (Math.log10(Math.max(v, lo)) - Math.log10(lo)) / (Math.log10(hi) - Math.log10(lo));
    return Math.max(0, Math.min(1, f));
  }

  function sensorRow(tbody, i) {
    let tr = $("sensor-" + i);
    if (tr) return tr;
    tr = document.createElement("tr");
    tr.id = "sensor-" + i;
    for (const cls of ["idx", "name", "st", "since", "reason wrap", "stat num", "limit num", "barcell", "act"]) {
      const td = document.createElement("td");
      td.className = cls;
      tr.appendChild(td);
    }
    const span = document.createElement("span");
    span.className = "status";
    tr.querySelector(".st").appendChild(span);
    const bar = document.createElement("div");
    bar.className = "bar";
    const fill = document.createElement("div");
    fill.className = "fill";
    const tick = document.createElement("div");
    tick.className = "tick";
    bar.append(fill, tick);
    tr.querySelector(".barcell").appendChild(bar);
    const btn = document.createElement("button");
    btn.type = "button";
    btn.id = "readmit-" + i;
    btn.textContent = "readmit";
    btn.addEventListener("click", () => openConfirm(i));
    tr.querySelector(".act").appendChild(btn);
    tbody.appendChild(tr);
    return tr;
  }

  function renderSensors() {
    const tbody = $("sensors").tBodies[0];
    for (const s of state.sensors) {
      const tr = sensorRow(tbody, s.i);
      tr.className = s.status;
      tr.dataset.status = s.status;
      text(tr.querySelector(".idx"), s.i);
      text(tr.querySelector(".name"), s.name + (s.used || s.status === "quarantined" ? "" : " (absent)"));
      const span = tr.querySelector(".status");
      span.className = "status " + s.status;
      text(span, s.status);
      text(tr.querySelector(".since"), s.since === null ? "-" : "step " + s.since);
      let why = s.reason || "";
      if (s.status === "quarantined" && s.statistic !== null && s.threshold !== null) {
        why += ` (${fmt(s.statistic)} > ${fmt(s.threshold)})`;
      }
      if (s.requested_by) why += " by " + s.requested_by;
      text(tr.querySelector(".reason"), why || "-");
      text(tr.querySelector(".stat"), fmt(s.stat));
      text(tr.querySelector(".limit"), fmt(s.limit));
      const hi = Math.max(10, (s.limit || 10) * 100), lo = 0.1;
      const fill = tr.querySelector(".fill"), tick = tr.querySelector(".tick");
      fill.style.width = (100 * barPosition(s.stat, lo, hi)).toFixed(1) + "%";
      fill.className = "fill" + (s.stat !== null && s.limit !== null && s.stat > s.limit ? " over" : "");
      tick.style.left = (100 * barPosition(s.limit, lo, hi)).toFixed(1) + "%";
      const btn = tr.querySelector("button");
      btn.hidden = !(mode === "live" && s.status === "quarantined");
    }
  }

  function renderCentral() {
    const c = state.central || {};
    text($("central-stat"), fmt(c.stat));
    text($("central-thr"), fmt(c.threshold));
    text($("central-alarm"), c.alarm ? "ALARM" : "no");
    text($("central-alarms"), c.alarms);
  }

  function renderExplanations() {
    const e = state.explanations, r = state.resilient;
    const many = e && e.n_accepted > 1;
    $("explanations-panel").hidden = !(many || r);
    const ul = $("explanations");
    if (many) {
      text($("explanations-note"), `${e.n_accepted} candidate attacked sets accepted at step ${e.step}` +
        (e.accepted.length < e.n_accepted ? ` (first ${e.accepted.length} shown)` : "") +
        ": the identifier cannot yet tell them apart.");
      ul.replaceChildren(...e.accepted.map((c) => {
        const li = document.createElement("li");
        li.textContent = "{" + c.map((i) => (state.names[i] || i)).join(", ") + "}";
        return li;
      }));
    } else {
      text($("explanations-note"), e ? `one explanation left at step ${e.step}` : "");
      ul.replaceChildren();
    }
    const box = $("resilient");
    box.replaceChildren();
    if (r) {
      for (const [k, v] of [["resilient estimate", r.on ? "on" : "off"], ["from", r.source], ["radius", fmt(r.radius)],
        ["safe policy", r.safe || "none"], ["since step", r.step]]) {
        const span = document.createElement("span");
        span.className = "kv";
        span.append(k + " ");
        const b = document.createElement("b");
        b.textContent = v === null || v === undefined ? "-" : String(v);
        span.appendChild(b);
        box.appendChild(span);
      }
    }
  }

  function renderError() {
    const e = state.error;
    text($("err-fused"), e ? fmt(e.fused) : "-");
    text($("err-central"), e ? fmt(e.central) : "-");
    text($("err-step"), e ? e.step : "-");
    $("err-res-kv").hidden = !(e && e.resilient !== null);
    if (e && e.resilient !== null) text($("err-res"), fmt(e.resilient));
    if (!e) text($("error-note"), "No ground truth yet (the console reads it with --truth, a local file).");
  }

  function renderFaults() {
    const f = state.faults || {};
    text($("misses"), f.deadline_misses);
    text($("late"), f.late);
    text($("missing"), (f.missing || []).length ? f.missing.join(", ") : "none");
    text($("records"), f.records ? `${f.records} (step ${f.record_step})` : "none (--record)");
    const rej = Object.entries(f.rejected || {}).sort((a, b) => b[1] - a[1]);
    setRows($("rejected").tBodies[0], rej.length ? rej : [["none", 0]], (tr, [r, n]) => {
      cell(tr, r);
      cell(tr, n, "num");
    });
    const c = state.console || {};
    const rows = [];
    for (const [r, n] of Object.entries(c.refused || {})) rows.push(["refused request: " + r, n]);
    for (const [r, n] of Object.entries(c.rejected || {})) rows.push(["rejected message: " + r, n]);
    if (c.skipped_steps !== undefined) rows.push(["steps not received", c.skipped_steps]);
    if (c.pushes !== undefined) rows.push([`pushes to the page (at most ${c.max_hz}/s)`, c.pushes]);
    setRows($("console-counts").tBodies[0], rows, (tr, [r, n]) => {
      cell(tr, r);
      cell(tr, n, "num");
    });
  }

  function sensorName(i) {
    return i === null || i === undefined ? "all" : (state.names[i] || String(i));
  }

  const isCentral = (e) => e.action === "alarm" && (e.sensor === null || e.sensor === undefined);

  function renderEvents() {
    const all = state.events || [];
    const shown = $("show-central").checked ? all : all.filter((e) => !isCentral(e));
    setRows($("events").tBodies[0], shown.slice(0, 20), (tr, e) => {
      cell(tr, e.step);
      cell(tr, sensorName(e.sensor));
      cell(tr, e.action);
      cell(tr, e.reason + (e.requested_by ? " by " + e.requested_by : ""));
      cell(tr, fmt(e.statistic), "num");
      cell(tr, fmt(e.threshold), "num");
    });
  }

  function who(detail) {
    if (!detail) return "";
    if (typeof detail === "string") return detail;
    if (detail.requested_by) return detail.requested_by + (detail.requested_at !== undefined ? ` (asked at step ${detail.requested_at})` : "");
    if (detail.accepted) return `${detail.n_accepted || detail.accepted.length} explanation(s) accepted, ${detail.n_rejected ?? "?"} rejected`;
    return JSON.stringify(detail);
  }

  function renderAudit() {
    const all = state.audit || [];
    const showCentral = $("show-central").checked;
    const shown = showCentral ? all : all.filter((a) => !isCentral(a));
    text($("central-count"), showCentral ? 0 : all.length - shown.length);
    setRows($("audit").tBodies[0], shown, (tr, a) => {
      tr.dataset.action = a.action;
      tr.dataset.sensor = a.sensor === null ? "" : String(a.sensor);
      cell(tr, a.id);
      cell(tr, a.time ? new Date(a.time * 1000).toLocaleTimeString([], { hour12: false }) + "." +
        String(Math.floor((a.time % 1) * 1000)).padStart(3, "0") : "-");
      cell(tr, a.step);
      cell(tr, sensorName(a.sensor));
      cell(tr, a.action);
      cell(tr, a.reason);
      cell(tr, fmt(a.statistic), "num");
      cell(tr, fmt(a.threshold), "num");
      cell(tr, who(a.detail), "wrap who");
    });
  }

  // ---- charts (canvas, hand-written) -----------------------------------------------------------

  function fitCanvas(cv) {
    const dpr = window.devicePixelRatio || 1;
    const w = Math.max(200, Math.round(cv.clientWidth * dpr));
    const h = Math.round(w * (cv.getAttribute("height") / cv.getAttribute("width")));
    if (cv.width !== w || cv.height !== h) { cv.width = w; cv.height = h; }
    return dpr;
  }

  // lines: [{pts: [[x, y]], color, width, dash}]; y on a log scale when logy.
  function chart(cv, lines, { logy = true, x0, x1, label = "" } = {}) {
    const dpr = fitCanvas(cv);
    const g = cv.getContext("2d");
    const W = cv.width, H = cv.height, L = 52 * dpr, R = 8 * dpr, T = 8 * dpr, B = 20 * dpr;
    g.clearRect(0, 0, W, H);
    let ymin = Infinity, ymax = -Infinity;
    for (const ln of lines) for (const [, y] of ln.pts) {
      if (y === null || y === undefined || (logy && y <= 0)) continue;
      if (y < ymin) ymin = y;
      if (y > ymax) ymax = y;
    }
    g.font = `${11 * dpr}px system-ui, sans-serif`;
    g.fillStyle = "#6b7380";
    if (!(ymax >= ymin) || x1 === undefined || x1 <= x0) {
      g.fillText("no data yet", L, H / 2);
      return;
    }
    const f = logy ? Math.log10 : (v) => v;
    let lo = f(ymin), hi = f(ymax);
    if (logy) { lo = Math.floor(lo); hi = Math.ceil(hi); if (hi === lo) hi = lo + 1; } else {
      const pad = (hi - lo) * 0.08 || 1; lo -= pad; hi += pad;
    }
    const X = (x) => L + (W - L - R) * (x - x0) / (x1 - x0);
    const Y = (y) => T + (H - T - B) * (1 - (f(y) - lo) / (hi - lo));
    g.strokeStyle = "#dde1e7";
    g.lineWidth = dpr;
    g.beginPath();
    const ticks = logy ? Array.from({ length: hi - lo + 1 }, (_, i) => Math.pow(10, lo + i)) :
      Array.from({ length: 5 }, (_, i) => lo + (hi - lo) * i / 4);
    for (const t of ticks) { const y = logy ? Y(t) : T + (H - T - B) * (1 - (t - lo) / (hi - lo)); g.moveTo(L, y); g.lineTo(W - R, y); }
    g.stroke();
    g.textAlign = "right";
    g.textBaseline = "middle";
    const step = Math.max(1, Math.ceil(ticks.length / 6));
    ticks.forEach((t, i) => {
      if (i % step) return;
      const y = logy ? Y(t) : T + (H - T - B) * (1 - (t - lo) / (hi - lo));
      g.fillText(logy ? "1e" + Math.round(Math.log10(t)) : fmt(t, 2), L - 4 * dpr, y);
    });
    g.textAlign = "center";
    g.textBaseline = "top";
    for (let i = 0; i <= 4; i++) {
      const x = x0 + (x1 - x0) * i / 4;
      g.fillText(String(Math.round(x)), X(x), H - B + 4 * dpr);
    }
    if (label) { g.textAlign = "left"; g.fillText(label, L + 4 * dpr, T); }
    for (const ln of lines) {
      g.strokeStyle = ln.color;
      g.lineWidth = (ln.width || 1.2) * dpr;
      g.setLineDash(ln.dash ? ln.dash.map((d) => d * dpr) : []);
      g.beginPath();
      let pen = false;
      for (const [x, y] of ln.pts) {
        if (y === null || y === undefined || (logy && y <= 0)) { pen = false; continue; }
        const px = X(x), py = Y(Math.min(Math.max(y, logy ? Math.pow(10, lo) : lo), logy ? Math.pow(10, hi) : hi));
        if (pen) g.lineTo(px, py); else g.moveTo(px, py);
        pen = true;
      }
      g.stroke();
    }
    g.setLineDash([]);
  }

  const COLORS = { trusted: "#9aa3ad", alarmed: "#d9822b", quarantined: "#c23030" };

  function drawCharts() {
    const c2 = series.chi2;
    if (c2.length) {
      const x0 = c2[0][0], x1 = Math.max(c2[c2.length - 1][0], x0 + 1);
      const lines = [];
      const thresholds = new Map();
      for (const p of c2) (p[2] || []).forEach((t) => { if (t !== null) thresholds.set(t, true); });
      const shown = Array.from(thresholds.keys()).slice(0, 4);
      for (const t of shown) lines.push({ pts: [[x0, t], [x1, t]], color: "#1d2430", width: 1, dash: [5, 4] });
      const order = state.sensors.slice().sort((a, b) => (a.status === "trusted") - (b.status === "trusted")).reverse();
      for (const s of order) {
        lines.push({ pts: c2.map((p) => [p[0], p[1][s.i]]), color: COLORS[s.status] || "#9aa3ad",
          width: s.status === "trusted" ? 1 : 1.6 });
      }
      chart($("chart-chi2"), lines, { x0, x1, label: "chi-square statistic per sensor" });
    } else chart($("chart-chi2"), [], {});
    const ce = series.central;
    if (ce.length) {
      const x0 = ce[0][0], x1 = Math.max(ce[ce.length - 1][0], x0 + 1);
      chart($("chart-central"), [
        { pts: ce.map((p) => [p[0], p[2]]), color: "#1d2430", width: 1, dash: [5, 4] },
        { pts: ce.map((p) => [p[0], p[1]]), color: "#2b6cb0", width: 1.4 },
      ], { x0, x1, label: "centralized statistic" });
    } else chart($("chart-central"), [], {});
    const er = series.error;
    if (er.length) {
      const x0 = er[0][0], x1 = Math.max(er[er.length - 1][0], x0 + 1);
      chart($("chart-error"), [
        { pts: er.map((p) => [p[0], p[2]]), color: "#9aa3ad", width: 1.2 },
        { pts: er.map((p) => [p[0], p[1]]), color: "#2b6cb0", width: 1.6 },
        { pts: er.map((p) => [p[0], p[3]]), color: "#7b3fb5", width: 1.2 },
      ], { x0, x1, label: "||x - x_hat||" });
    } else chart($("chart-error"), [], {});
  }

  // ---- the operator's command ------------------------------------------------------------------

  function openConfirm(i) {
    const s = state && state.sensors[i];
    if (!s) return;
    confirmSensor = i;
    text($("confirm-sensor"), `sensor ${s.i} (${s.name})`);
    text($("confirm-why"), `Quarantined since step ${s.since}: ${s.reason || "?"}` +
      (s.statistic !== null && s.threshold !== null ? ` (statistic ${fmt(s.statistic)} > threshold ${fmt(s.threshold)})` : "") + ".");
    text($("confirm-error"), "");
    $("confirm-ok").disabled = false;
    $("confirm").showModal();
  }

  async function confirmReadmit() {
    const i = confirmSensor;
    const operator = $("confirm-operator").value.trim();
    $("confirm-ok").disabled = true;
    try {
      const res = await api("/api/readmit", {
        method: "POST", headers: { "Content-Type": "application/json" },
        body: JSON.stringify({ sensor: i, operator }),
      });
      const body = await res.json().catch(() => ({}));
      if (!res.ok) {
        text($("confirm-error"), body.error || `refused (${res.status})`);
        $("confirm-ok").disabled = false;
        return;
      }
      $("confirm").close();
      toast(`readmit of sensor ${i} sent as ${body.requested_by}; fusion's audit entry follows`);
    } catch (err) {
      text($("confirm-error"), "could not reach the console: " + err);
      $("confirm-ok").disabled = false;
    }
  }

  $("confirm-ok").addEventListener("click", confirmReadmit);
  $("show-central").addEventListener("change", () => { if (state) { renderEvents(); renderAudit(); } });
  $("confirm-cancel").addEventListener("click", () => $("confirm").close());

  // ---- live and replay -------------------------------------------------------------------------

  function live() {
    const es = new EventSource("/api/stream");
    es.addEventListener("frame", (ev) => { applyFrame(JSON.parse(ev.data)); text($("conn"), ""); });
    es.onerror = () => text($("conn"), "connection lost, reconnecting ...");
    setInterval(() => {
      if (!lastFrameAt) return;
      const age = Date.now() - lastFrameAt;
      if (age > STALE_MS) {
        $("mode").className = "badge stale";
        text($("conn"), `no update for ${Math.round(age / 1000)} s`);
      }
    }, 1000);
  }

  function replay(info) {
    $("replay-bar").hidden = false;
    const slider = $("slider");
    slider.min = info.first;
    slider.max = info.last;
    slider.value = info.last;
    text($("slider-last"), info.last);
    let inflight = false, wanted = null, timer = null;
    async function show(k) {
      wanted = k;
      if (inflight) return;
      inflight = true;
      try {
        while (wanted !== null) {
          const kk = wanted;
          wanted = null;
          const res = await api("/api/frame?k=" + kk);
          if (res.ok) { applyFrame(await res.json()); text($("slider-step"), kk); }
        }
      } finally { inflight = false; }
    }
    slider.addEventListener("input", () => show(Number(slider.value)));
    $("play").addEventListener("click", () => {
      if (timer) { clearInterval(timer); timer = null; $("play").textContent = "play"; return; }
      if (Number(slider.value) >= info.last) slider.value = info.first;
      $("play").textContent = "pause";
      timer = setInterval(() => {
        const k = Math.min(info.last, Number(slider.value) + 2);
        slider.value = k;
        show(k);
        if (k >= info.last) { clearInterval(timer); timer = null; $("play").textContent = "play"; }
      }, 80);
    });
    show(info.last);
  }

  window.addEventListener("resize", () => { if (state) drawCharts(); });

  api("/api/info").then((r) => r.json()).then((info) => {
    mode = info.mode;
    if (mode === "replay") replay(info); else live();
  }).catch((err) => text($("conn"), "cannot reach the console: " + err));
})();

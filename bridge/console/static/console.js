// armbridge console: renders the console process's snapshots (/api/events, 10 Hz) and sends the
// operator's commands to its API with the page's token. No library, nothing fetched from elsewhere.
"use strict";

const TOKEN = document.querySelector('meta[name="console-token"]').content;
const $ = (id) => document.getElementById(id);
let last = null;
let busy = false;

function fmt(x, digits = 3) { return (x === null || x === undefined) ? "–" : Number(x).toFixed(digits); }

// The page is redrawn only where what it shows changed: on the rig's PC the browser shares the CPUs with
// the control loop, and a repaint of the whole page 10 times a second is CPU taken from it.
const shown = {};
function changed(key, ...what) {
  const sig = JSON.stringify(what);
  if (shown[key] === sig) return false;
  shown[key] = sig;
  return true;
}
function setText(id, text) { const e = $(id); if (e.textContent !== text) e.textContent = text; }
function setClass(e, cls) { if (e.className !== cls) e.className = cls; }
function setDisabled(id, off) { const e = $(id); if (e.disabled !== off) e.disabled = off; }

function el(tag, attrs = {}, text = "") {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) e.setAttribute(k, v);
  if (text) e.textContent = text;
  return e;
}

// a horizontal bar over [lo, hi]: the band [blo, bhi] shaded, the value marked, an optional set-point.
// Its parts are made once and moved in place: a rebuilt panel costs the browser a layout and a repaint.
function barShell() {
  const b = el("div", { class: "bar" });
  for (const part of ["band", "zero", "sp", "mark"]) b.appendChild(el("div", { class: part }));
  return b;
}

function setHidden(e, hide) { if (e.hidden !== hide) e.hidden = hide; }
function setStyle(e, key, value) { if (e.style[key] !== value) e.style[key] = value; }

function setBar(b, lo, hi, value, band, setpoint) {
  const [sBand, sZero, sSp, sMark] = b.children;
  const num = (v) => +(100 * (Math.min(Math.max(v, lo), hi) - lo) / (hi - lo)).toFixed(2);
  const per = (x) => `${+x.toFixed(2)}%`;   // as the browser writes it back ("75%"), so an unchanged one compares equal
  setHidden(sBand, !band);
  if (band) { setStyle(sBand, "left", per(num(band[0]))); setStyle(sBand, "width", per(num(band[1]) - num(band[0]))); }
  setHidden(sZero, !(lo < 0 && hi > 0));
  if (lo < 0 && hi > 0) setStyle(sZero, "left", per(num(0)));
  const hasSp = setpoint !== undefined && setpoint !== null;
  setHidden(sSp, !hasSp);
  if (hasSp) {
    const from = num(value ?? 0), to = num((value ?? 0) + setpoint * 0.25);  // 0.25 s of the commanded rate
    setStyle(sSp, "left", per(Math.min(from, to)));
    setStyle(sSp, "width", per(Math.max(Math.abs(to - from), 0.5)));
  }
  const hasValue = value !== null && value !== undefined;
  setHidden(sMark, !hasValue);
  if (hasValue) { setClass(sMark, "mark" + (value < lo || value > hi ? " out" : "")); setStyle(sMark, "left", per(num(value))); }
}

function bar(lo, hi, value, band, setpoint) {
  const b = barShell();
  setBar(b, lo, hi, value, band, setpoint);
  return b;
}

function row(label, barEl, valueText) {
  const r = el("div", { class: "row" });
  r.appendChild(el("div", {}, label)); r.appendChild(barEl); r.appendChild(el("div", { class: "val" }, valueText));
  return r;
}

// rows of label | bar | value, kept and updated in place: items [{label, lo, hi, value, band, setpoint, text}]
function updateRows(container, items) {
  while (container.children.length > items.length) container.lastChild.remove();
  items.forEach((it, i) => {
    let r = container.children[i];
    if (!r) { r = row("", barShell(), ""); container.appendChild(r); }
    const [label, b, val] = r.children;
    if (label.textContent !== it.label) label.textContent = it.label;
    setBar(b, it.lo, it.hi, it.value, it.band, it.setpoint);
    if (val.textContent !== it.text) val.textContent = it.text;
  });
}

// table rows of [dot, name | detail], updated in place
function updateLinkRows(body, items) {
  while (body.rows.length > items.length) body.lastChild.remove();
  items.forEach(([name, up, detail], i) => {
    let tr = body.rows[i];
    if (!tr) {
      tr = el("tr"); const td = el("td"); td.appendChild(el("span", { class: "dot" })); td.appendChild(document.createTextNode(""));
      tr.appendChild(td); tr.appendChild(el("td")); body.appendChild(tr);
    }
    const [dot, text] = tr.cells[0].childNodes;
    setClass(dot, "dot" + (up ? " up" : ""));
    if (text.data !== name) text.data = name;
    if (tr.cells[1].textContent !== detail) tr.cells[1].textContent = detail;
  });
}

function render(s) {
  last = s;
  const banner = $("banner");
  setClass(banner, "state-" + s.state);
  if (banner.dataset.state !== s.state) banner.dataset.state = s.state;
  setText("state", s.state);
  setText("reason", (s.reason || "") + (s.alarm ? `  —  ALARM: ${s.alarm}` : "") +
    (s.state_source === "heartbeat" ? "  (from the daemon's HEARTBEAT on the operator link; no live feed: " +
     "signals and joints need `armbridge run --foxglove`)" : ""));
  // the daemon decides whether to arm, and says why not: the page only leaves out what cannot be sent
  setDisabled("arm", busy || !s.connected || !s.operator.up || s.state === "ACTIVE");
  setDisabled("disarm", busy || !s.connected || s.state !== "ACTIVE");

  const links = [
    ["console ← live feed", s.live.up, s.live.up ? s.live.url : `${s.live.url}: ${s.live.error}`],
    ["console → operator link", s.operator.up, `${s.operator.url} as ${s.operator.sender.join("/")}` +
     (s.operator.signed ? ", signed" : ", unsigned") + (s.operator.up ? "" : " (no daemon heartbeat)") +
     (s.operator.error ? `: ${s.operator.error}` : "")],
  ];
  for (const l of s.links || []) {
    links.push([`daemon: ${l.link} link`, l.up, `in ${l.frames_in}  out ${l.frames_out}  crc ${l.crc_errors}  gaps ${l.seq_gaps}` +
                `  sig ${l.signature_rejects}  reconnects ${l.reconnects}`]);
  }
  updateLinkRows($("links").tBodies[0], links);

  const syn = s.synergy || {};
  setText("mode", syn.mode || "–");
  setText("limit", syn.mode ? `scale ${fmt(syn.scale, 2)}` + (syn.limit && syn.limit !== "none" ? `, limited by ${syn.limit}` : "") : "");

  const tol = s.neutral_tolerance;
  const u = (s.signals && s.signals.u) || [null, null, null];
  updateRows($("signals"), ["u1", "u2", "u3"].map((name, i) =>
    ({ label: name, lo: -1, hi: 1, value: u[i], band: [-tol, tol], text: fmt(u[i], 2) })));
  setText("signal-extra", s.signals ?
    `v_w ${fmt(s.signals.v_w, 3)} m/s, phi ${fmt(s.signals.phi, 2)} rad, theta ${fmt(s.signals.theta, 2)} rad, selector ${s.signals.selector}` +
    (s.signals.valid === false ? ` — invalid: ${s.signals.reason}` : "") : "");

  const q = s.joints || [];
  const v = (s.setpoint && s.setpoint.velocity) || [];
  updateRows($("joints"), s.joint_names.map((name, i) => ({
    label: name, lo: s.limits[i][0], hi: s.limits[i][1], value: q[i], setpoint: v[i],
    text: q[i] === undefined ? "–" : `${fmt(q[i], 2)} rad` })));

  if (changed("arm", s.arm_points)) {
    drawArm(s.arm_points);
    armPoints = s.arm_points || null; draw3d();
  }
  // the live counts matter only while a step runs: idle, a new transducer sample is no reason to redraw
  if (s.calibration && changed("calibration", calRunning(s.calibration) ? s.calibration : { ...s.calibration, live: null },
                               s.state)) renderCalibration(s.calibration, s);

  if (changed("texts", s.texts)) {
    const texts = $("texts"); texts.replaceChildren();
    for (const [t, text] of (s.texts || []).slice().reverse()) {
      texts.appendChild(el("li", {}, `${new Date(t * 1000).toLocaleTimeString()}  ${text}`));
    }
  }
}

const TOP_DX = 0.85;  // m: where the top view starts, right of the side view

function drawArm(points) {
  // the axes and labels are made once; the arm's polyline and wrist dot are moved in place
  const svg = $("armview");
  const NS = "http://www.w3.org/2000/svg";
  const add = (tag, attrs) => { const e = document.createElementNS(NS, tag); for (const [k, v] of Object.entries(attrs)) e.setAttribute(k, v); svg.appendChild(e); return e; };
  // side view: x right, z up (SVG y down); top view shifted right: x right, y up
  const views = [[0, "side (x, z)", (p) => [p[0], -p[2]]], [TOP_DX, "top (x, y)", (p) => [p[0], -p[1]]]];
  if (!svg.firstChild) {
    for (const [dx, name] of views) {
      add("line", { x1: dx - 0.05, y1: 0, x2: dx + 0.7, y2: 0, stroke: "#d1d5db", "stroke-width": 0.004 });
      add("text", { x: dx - 0.05, y: -0.55, "font-size": 0.05, fill: "#6b7280" }).textContent = name;
    }
    for (const [dx] of views) {
      add("polyline", { class: "arm", fill: "none", stroke: "#1d2330", "stroke-width": 0.02,
                        "stroke-linejoin": "round", "stroke-linecap": "round" });
      add("circle", { class: "wrist", r: 0.025, fill: "#2563eb" });
    }
  }
  const lines = svg.querySelectorAll("polyline.arm"), dots = svg.querySelectorAll("circle.wrist");
  views.forEach(([dx, , proj], k) => {
    setStyle(lines[k], "display", points ? "" : "none"); setStyle(dots[k], "display", points ? "" : "none");  // SVG has no .hidden
    if (!points) return;
    lines[k].setAttribute("points", points.map((p) => { const [a, b] = proj(p); return `${(a + dx).toFixed(4)},${b.toFixed(4)}`; }).join(" "));
    const w = proj(points[points.length - 1]);
    dots[k].setAttribute("cx", (w[0] + dx).toFixed(4)); dots[k].setAttribute("cy", w[1].toFixed(4));
  });
}

// ---- the arm in 3D: a perspective stick figure of the FK points on a canvas, no library ---------------
// body frame (Oxyz)_0: x forward, y left, z up, shoulder at the origin (armbridge.synergy.geometry)
let armPoints = null;
const cam = { yaw: -1.92, pitch: 0.45, dist: 1.6, target: [0.25, 0.05, -0.2] };  // from the patient's right, in front, above
const GROUND_Z = -0.55;  // m: the grid's plane, below the shoulder

function project(p, w, h) {
  // orbit camera around target: yaw about z, then pitch; returns [sx, sy, depth]
  const d = [p[0] - cam.target[0], p[1] - cam.target[1], p[2] - cam.target[2]];
  const cy = Math.cos(cam.yaw), sy = Math.sin(cam.yaw), cp = Math.cos(cam.pitch), sp = Math.sin(cam.pitch);
  const x1 = cy * d[0] - sy * d[1], y1 = sy * d[0] + cy * d[1];    // turned about z
  const right = y1, up = sp * x1 + cp * d[2], fwd = cp * x1 - sp * d[2];  // camera looks along +x1, tilted down
  const depth = cam.dist + fwd;
  const f = 1.5 * h / Math.max(depth, 0.05);
  return [w / 2 - f * right, h / 2 - f * up, depth];
}

function draw3d() {
  const c = $("arm3d"); if (!c) return;
  const dpr = window.devicePixelRatio || 1;   // drawn at the screen's resolution, sizes in CSS pixels
  const w = c.clientWidth || 640, h = c.clientHeight || 360;
  if (c.width !== Math.round(w * dpr)) { c.width = Math.round(w * dpr); c.height = Math.round(h * dpr); }
  const g = c.getContext("2d");
  g.setTransform(dpr, 0, 0, dpr, 0, 0);
  g.clearRect(0, 0, w, h);
  const line = (a, b, color, width) => {
    const p = project(a, w, h), q = project(b, w, h);
    g.strokeStyle = color; g.lineWidth = width; g.beginPath(); g.moveTo(p[0], p[1]); g.lineTo(q[0], q[1]); g.stroke();
  };
  g.lineCap = "round";
  for (let k = -5; k <= 10; k++) {   // the grid, 0.1 m
    line([k / 10, -0.6, GROUND_Z], [k / 10, 0.6, GROUND_Z], "#e5e7eb", 1);
    if (k >= -6 && k <= 6) line([-0.5, k / 10, GROUND_Z], [1.0, k / 10, GROUND_Z], "#e5e7eb", 1);
  }
  line([0, 0, 0], [0, 0, GROUND_Z], "#cbd5e1", 8);   // the patient's trunk, for orientation
  for (const [axis, color, name] of [[[0.15, 0, 0], "#dc2626", "x"], [[0, 0.15, 0], "#16a34a", "y"], [[0, 0, 0.15], "#2563eb", "z"]]) {
    line([0, 0, 0], axis, color, 2);
    const p = project(axis.map((v) => v * 1.2), w, h); g.fillStyle = color; g.font = "13px system-ui"; g.fillText(name, p[0], p[1]);
  }
  if (!armPoints) {
    g.fillStyle = "#6b7280"; g.font = "15px system-ui"; g.fillText("no joint positions", 12, 22); return;
  }
  const pts = armPoints;
  for (let i = 1; i < pts.length; i++) {   // the shadow on the grid helps to read depth
    line([pts[i - 1][0], pts[i - 1][1], GROUND_Z], [pts[i][0], pts[i][1], GROUND_Z], "rgba(29,35,48,.15)", 6);
  }
  const wristAt = pts.length - 2;
  for (let i = 1; i < pts.length; i++) {
    const depth = project(pts[i], w, h)[2];
    line(pts[i - 1], pts[i], i === pts.length - 1 ? "#2563eb" : "#1d2330", Math.max(3, 9 / depth));
  }
  pts.forEach((p, i) => {
    const [x, y, depth] = project(p, w, h);
    g.fillStyle = i === wristAt ? "#2563eb" : "#fff"; g.strokeStyle = "#1d2330"; g.lineWidth = 2;
    g.beginPath(); g.arc(x, y, Math.max(3, (i === wristAt ? 8 : 5) / depth), 0, 2 * Math.PI); g.fill(); g.stroke();
  });
  const wp = pts[wristAt];
  g.fillStyle = "#1d2330"; g.font = "13px system-ui";
  g.fillText(`wrist ${wp.map((v) => v.toFixed(2)).join(", ")} m`, 12, h - 12);
}

(function orbit() {
  const c = $("arm3d"); let drag = null;
  c.addEventListener("pointerdown", (e) => { drag = [e.clientX, e.clientY]; c.setPointerCapture(e.pointerId); });
  c.addEventListener("pointerup", () => { drag = null; });
  c.addEventListener("pointermove", (e) => {
    if (!drag) return;
    cam.yaw += (e.clientX - drag[0]) * 0.01;
    cam.pitch = Math.min(1.5, Math.max(-0.2, cam.pitch + (e.clientY - drag[1]) * 0.01));
    drag = [e.clientX, e.clientY]; draw3d();
  });
  window.addEventListener("resize", draw3d);   // drawn on change only: a new size is one
})();

async function command(what) {
  busy = true;
  if (last) render(last);
  const out = $("command-result");
  out.className = ""; out.textContent = `${what.toUpperCase()}: sent…`;
  try {
    const r = await fetch(`/api/${what}`, { method: "POST", headers: { "X-Console-Token": TOKEN } });
    const d = await r.json();
    const texts = (d.texts || []).join("; ");
    if (d.result === "ACCEPTED") {
      out.className = "accepted"; out.textContent = `${what.toUpperCase()} accepted` + (texts ? ` — ${texts}` : "");
    } else {
      out.className = "refused";
      out.textContent = `${what.toUpperCase()} refused: ` + (d.result || d.error || "no answer") + (texts ? ` — ${texts}` : "");
    }
  } catch (e) {
    out.className = "refused"; out.textContent = `${what.toUpperCase()}: the console did not answer (${e})`;
  } finally {
    busy = false;
    if (last) render(last);
  }
}

// ---- calibration: the console process runs the steps; the page shows them and asks -------------------
const COUNTS = [0, 65535];
let calShown = "";   // the digest of the result on the page: the write names exactly it

function calRunning(c) { return ["waiting", "ready", "recording"].includes(c.phase); }

function renderCalibration(c, s) {
  const running = calRunning(c);
  $("cal-phase").textContent = c.phase + (c.auto && running ? " (back to back)" : "");
  $("cal-phase").dataset.phase = c.phase;
  $("cal-guided").disabled = $("cal-auto").disabled = running || s.state === "ACTIVE";
  $("cal-next").disabled = c.phase !== "ready";
  $("cal-cancel").disabled = !running;
  const step = c.steps[c.step];
  let prompt = "";
  if (c.phase === "waiting") prompt = `${step.prompt} — waiting for transducer samples… (${fmt(c.waited_s, 0)} s)`;
  else if (c.phase === "ready") prompt = `Next: ${step.prompt}. Press “Start step” when ready.`;
  else if (c.phase === "recording") prompt = `${step.prompt} — ${fmt(c.remaining_s, 1)} s left`;
  else if (c.phase === "done") prompt = "Done: check the result below before writing it.";
  else if (c.phase === "written") prompt = `Written to ${c.written} (previous version kept as .bak).`;
  $("cal-prompt").textContent = prompt;

  const ol = $("cal-steps"); ol.replaceChildren();
  for (const st of c.steps) {
    ol.appendChild(el("li", { class: "cal-" + st.status }, `${st.role || "neutral"}: ${st.prompt}  [${st.status}, ${st.samples} samples]`));
  }
  // live feedback: each channel of the step, its span so far over the count range, the neutral found
  const live = $("cal-live"); live.replaceChildren();
  if (running && c.live) {
    for (const ch of c.live.channels) {
      const raw = c.live.raw ? c.live.raw[ch.channel] : null;
      const b = bar(COUNTS[0], COUNTS[1], raw, ch.n ? [ch.min, ch.max] : null);
      if (ch.neutral !== undefined) { const z = el("div", { class: "zero" }); z.style.left = (100 * ch.neutral / COUNTS[1]) + "%"; b.appendChild(z); }
      const txt = ch.n ? (c.step === 0 ? `mean ${fmt(ch.mean, 0)}, σ ${fmt(ch.sigma, 1)}` :
                          `span ${fmt(ch.min, 0)}…${fmt(ch.max, 0)}`) : "–";
      live.appendChild(row(`ch${ch.channel}`, b, ""));
      live.appendChild(el("div", { class: "cal-figures" }, `ch${ch.channel}: now ${raw ?? "–"} counts, ${txt}, ${ch.n} samples`));
    }
  }
  $("cal-message").textContent = c.error || "";
  $("cal-message").className = c.error ? "refused" : "";
  $("cal-results").hidden = !(c.results && c.results.length);
  const body = $("cal-results").tBodies[0]; body.replaceChildren();
  for (const r of c.results || []) {
    const tr = el("tr");
    for (const v of [r.channel, r.role, fmt(r.neutral, 1), fmt(r.deadband, 1), fmt(r.full_scale, 1), fmt(r.noise_sigma, 2),
                     `${r.n_quiet} + ${r.n_excursion}`, r.error ? `REJECTED: ${r.error}` : "ok"]) tr.appendChild(el("td", {}, String(v)));
    body.appendChild(tr);
  }
  const out = $("cal-output");
  out.hidden = !(c.phase === "done" || c.phase === "written");
  if (c.mapping_toml && calShown !== c.digest) {
    $("cal-mapping").textContent = c.mapping_toml; calShown = c.digest; $("cal-confirm").hidden = true;
  }
  $("cal-write").hidden = !c.config || c.phase !== "done";
  $("cal-write").textContent = `Write to ${c.config}…`;
  if (c.phase !== "done") $("cal-confirm").hidden = true;
}

async function calibration(what, body = {}) {
  const r = await fetch(`/api/calibration/${what}`, { method: "POST", body: JSON.stringify(body),
    headers: { "X-Console-Token": TOKEN, "Content-Type": "application/json" } });
  const d = await r.json();
  if (!r.ok) { $("cal-message").textContent = d.error; $("cal-message").className = "refused"; }
  else if (last) { last.calibration = d; render(last); }
}

async function loadRecordings() {
  try {
    const list = await (await fetch("/api/recordings")).json();
    const body = $("recordings").tBodies[0];
    body.replaceChildren();
    for (const r of list) {
      const tr = el("tr");
      tr.appendChild(el("td", {}, r.name));
      tr.appendChild(el("td", {}, `${(r.bytes / 1e6).toFixed(2)} MB`));
      tr.appendChild(el("td", {}, new Date(r.mtime * 1000).toLocaleString()));
      const td = el("td"); const b = el("button", { class: "link", "data-name": r.name }, "report");
      b.addEventListener("click", () => openReport(r.name)); td.appendChild(b); tr.appendChild(td);
      body.appendChild(tr);
    }
  } catch (e) { /* the console is restarting: the next refresh lists them */ }
}

async function openReport(name) {
  const rep = $("report");
  rep.replaceChildren(el("p", {}, `analyzing ${name}…`));
  const r = await fetch(`/api/recordings/${encodeURIComponent(name)}/report`);
  const d = await r.json();
  rep.replaceChildren();
  if (!r.ok) { rep.appendChild(el("p", { class: "refused" }, d.error)); return; }
  rep.appendChild(el("h3", {}, d.name));
  rep.appendChild(el("pre", { id: "report-text" }, d.text));
  for (const [k, url] of Object.entries(d.plots)) rep.appendChild(el("img", { src: url, alt: k }));
}

function connect() {
  const es = new EventSource("/api/events");
  es.onmessage = (ev) => render(JSON.parse(ev.data));
  es.onerror = () => {
    // the console process itself is gone or restarting: EventSource retries by itself
    $("banner").className = "state-DISCONNECTED"; $("banner").dataset.state = "DISCONNECTED";
    $("state").textContent = "DISCONNECTED"; $("reason").textContent = "the console process does not answer";
    $("arm").disabled = true; $("disarm").disabled = true;
  };
}

$("arm").addEventListener("click", () => command("arm"));
$("disarm").addEventListener("click", () => command("disarm"));
$("stop").addEventListener("click", () => command("stop"));  // never disabled: the daemon obeys a stop from anyone
$("cal-guided").addEventListener("click", () => calibration("start", { auto: false }));
$("cal-auto").addEventListener("click", () => calibration("start", { auto: true }));
$("cal-next").addEventListener("click", () => calibration("next"));
$("cal-cancel").addEventListener("click", () => calibration("cancel"));
// writing takes two clicks: the second names the file and the result shown (its digest)
$("cal-write").addEventListener("click", () => {
  const b = $("cal-confirm"); b.hidden = false;
  b.textContent = `Confirm: overwrite ${last.calibration.config} with the mapping shown (previous kept as .bak)`;
});
$("cal-confirm").addEventListener("click", () => calibration("write", { digest: calShown }));
connect();
loadRecordings();
setInterval(loadRecordings, 10000);

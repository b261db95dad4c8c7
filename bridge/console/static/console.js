// armbridge console: renders the console process's snapshots (/api/events, 10 Hz) and sends the
// operator's commands to its API with the page's token. No library, nothing fetched from elsewhere.
"use strict";

const TOKEN = document.querySelector('meta[name="console-token"]').content;
const $ = (id) => document.getElementById(id);
let last = null;
let busy = false;

function fmt(x, digits = 3) { return (x === null || x === undefined) ? "–" : Number(x).toFixed(digits); }

function el(tag, attrs = {}, text = "") {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) e.setAttribute(k, v);
  if (text) e.textContent = text;
  return e;
}

// a horizontal bar over [lo, hi]: the band [blo, bhi] shaded, the value marked, an optional set-point
function bar(lo, hi, value, band, setpoint) {
  const b = el("div", { class: "bar" });
  const pct = (v) => 100 * (Math.min(Math.max(v, lo), hi) - lo) / (hi - lo);
  if (band) {
    const s = el("div", { class: "band" });
    s.style.left = pct(band[0]) + "%"; s.style.width = (pct(band[1]) - pct(band[0])) + "%";
    b.appendChild(s);
  }
  if (lo < 0 && hi > 0) { const z = el("div", { class: "zero" }); z.style.left = pct(0) + "%"; b.appendChild(z); }
  if (setpoint !== undefined && setpoint !== null) {
    const sp = el("div", { class: "sp" });
    const from = pct(value ?? 0), to = pct((value ?? 0) + setpoint * 0.25);  // 0.25 s of the commanded rate
    sp.style.left = Math.min(from, to) + "%"; sp.style.width = Math.max(Math.abs(to - from), 0.5) + "%";
    b.appendChild(sp);
  }
  if (value !== null && value !== undefined) {
    const m = el("div", { class: "mark" + (value < lo || value > hi ? " out" : "") });
    m.style.left = pct(value) + "%"; b.appendChild(m);
  }
  return b;
}

function row(label, barEl, valueText) {
  const r = el("div", { class: "row" });
  r.appendChild(el("div", {}, label)); r.appendChild(barEl); r.appendChild(el("div", { class: "val" }, valueText));
  return r;
}

function render(s) {
  last = s;
  const banner = $("banner");
  banner.className = "state-" + s.state;
  banner.dataset.state = s.state;
  $("state").textContent = s.state;
  $("reason").textContent = (s.reason || "") + (s.alarm ? `  —  ALARM: ${s.alarm}` : "");
  // the daemon decides whether to arm, and says why not: the page only leaves out what cannot be sent
  $("arm").disabled = busy || !s.connected || !s.operator.up || s.state === "ACTIVE";
  $("disarm").disabled = busy || !s.connected || s.state !== "ACTIVE";

  const links = $("links").tBodies[0];
  links.replaceChildren();
  const dotRow = (name, up, detail) => {
    const tr = el("tr"); const td = el("td"); td.appendChild(el("span", { class: "dot" + (up ? " up" : "") }));
    td.appendChild(document.createTextNode(name)); tr.appendChild(td); tr.appendChild(el("td", {}, detail));
    links.appendChild(tr);
  };
  dotRow("console ← live feed", s.live.up, s.live.up ? s.live.url : `${s.live.url}: ${s.live.error}`);
  dotRow("console → operator link", s.operator.up, `${s.operator.url} as ${s.operator.sender.join("/")}` +
         (s.operator.signed ? ", signed" : ", unsigned") + (s.operator.up ? "" : " (no daemon heartbeat)") +
         (s.operator.error ? `: ${s.operator.error}` : ""));
  for (const l of s.links || []) {
    dotRow(`daemon: ${l.link} link`, l.up, `in ${l.frames_in}  out ${l.frames_out}  crc ${l.crc_errors}  gaps ${l.seq_gaps}` +
           `  sig ${l.signature_rejects}  reconnects ${l.reconnects}`);
  }

  const syn = s.synergy || {};
  $("mode").textContent = syn.mode || "–";
  $("limit").textContent = syn.mode ? `scale ${fmt(syn.scale, 2)}` + (syn.limit && syn.limit !== "none" ? `, limited by ${syn.limit}` : "") : "";

  const sig = $("signals"); sig.replaceChildren();
  const tol = s.neutral_tolerance;
  const u = (s.signals && s.signals.u) || [null, null, null];
  ["u1", "u2", "u3"].forEach((name, i) => sig.appendChild(row(name, bar(-1, 1, u[i], [-tol, tol]), fmt(u[i], 2))));
  $("signal-extra").textContent = s.signals ?
    `v_w ${fmt(s.signals.v_w, 3)} m/s, phi ${fmt(s.signals.phi, 2)} rad, theta ${fmt(s.signals.theta, 2)} rad, selector ${s.signals.selector}` +
    (s.signals.valid === false ? ` — invalid: ${s.signals.reason}` : "") : "";

  const j = $("joints"); j.replaceChildren();
  const q = s.joints || [];
  const v = (s.setpoint && s.setpoint.velocity) || [];
  s.joint_names.forEach((name, i) => {
    const [lo, hi] = s.limits[i];
    j.appendChild(row(name, bar(lo, hi, q[i], null, v[i]), q[i] === undefined ? "–" : `${fmt(q[i], 2)} rad`));
  });

  drawArm(s.arm_points);

  const texts = $("texts"); texts.replaceChildren();
  for (const [t, text] of (s.texts || []).slice().reverse()) {
    texts.appendChild(el("li", {}, `${new Date(t * 1000).toLocaleTimeString()}  ${text}`));
  }
}

const TOP_DX = 0.85;  // m: where the top view starts, right of the side view

function drawArm(points) {
  const svg = $("armview");
  svg.replaceChildren();
  const NS = "http://www.w3.org/2000/svg";
  const add = (tag, attrs) => { const e = document.createElementNS(NS, tag); for (const [k, v] of Object.entries(attrs)) e.setAttribute(k, v); svg.appendChild(e); return e; };
  for (const [dx, name] of [[0, "side (x, z)"], [TOP_DX, "top (x, y)"]]) {
    add("line", { x1: dx - 0.05, y1: 0, x2: dx + 0.7, y2: 0, stroke: "#d1d5db", "stroke-width": 0.004 });
    add("text", { x: dx - 0.05, y: -0.55, "font-size": 0.05, fill: "#6b7280" }).textContent = name;
  }
  if (!points) return;
  // side view: x right, z up (SVG y down); top view shifted right: x right, y up
  const views = [[0, (p) => [p[0], -p[2]]], [TOP_DX, (p) => [p[0], -p[1]]]];
  for (const [dx, proj] of views) {
    const pts = points.map((p) => { const [a, b] = proj(p); return `${(a + dx).toFixed(4)},${b.toFixed(4)}`; }).join(" ");
    add("polyline", { points: pts, fill: "none", stroke: "#1d2330", "stroke-width": 0.02, "stroke-linejoin": "round", "stroke-linecap": "round" });
    const w = proj(points[points.length - 1]);
    add("circle", { cx: w[0] + dx, cy: w[1], r: 0.025, fill: "#2563eb" });
  }
}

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
connect();
loadRecordings();
setInterval(loadRecordings, 10000);

// marvel-swarm live dashboard: one WebSocket, the belief map kept from deltas, drones drawn on top.
// Frames: cells are (x=col, y=row) of the map grid; drone positions are map-frame metres from the start cell.
// Authentication: the session cookie (HttpOnly: this script cannot read it) and the page token, which the login's
// redirect put in the URL fragment (never sent to a server); it moves to this tab's sessionStorage (this origin's
// only) and goes with each command (X-Marvel-Page) and as a WebSocket subprotocol. No secret comes over the socket.
"use strict";

const FREE = 255, OCC = 1;
const PALETTE = ["#2f8cff", "#19b37a", "#b05cff", "#ff7a1a", "#00b8c4", "#d6336c", "#8bc34a", "#f2c200"];
const MODE_MARK = { lost: "#ff9a2e", estop: "#ff2d2d", landed: "#8a8f98", landing: "#c9a0ff" };

const dash = {
  frames: 0, frameTimes: [], drones: {}, coverage: [], trails: {}, map: null, layers: null,
  commands: [], mission: "", state: "-", connected: false, downSince: null, lastFrame: 0, lastCommand: null,
  updatesPerSecond() {  // over the last 5 s, counted here in the page
    const now = performance.now();
    return this.frameTimes.filter((t) => now - t <= 5000).length / 5;
  },
};
window.marvelDash = dash;

const PAGE_KEY = "marvel-dashboard-page";
(() => {
  const m = location.hash.match(/^#t=([0-9a-f]{64})$/);
  if (m) { sessionStorage.setItem(PAGE_KEY, m[1]); history.replaceState(null, "", location.pathname); }
})();
const pageToken = sessionStorage.getItem(PAGE_KEY) || "";

const mapCanvas = document.getElementById("map");
const ctx = mapCanvas.getContext("2d");
const off = document.createElement("canvas");
const offCtx = off.getContext("2d");
let img = null, belief = null, scale = 4;
const base = document.createElement("canvas");  // the scaled map and layers, redrawn only when they change
const baseCtx = base.getContext("2d");
let baseDirty = true, lastTables = 0, lastCoverageDrawn = -1;

function b64bytes(s) {
  const bin = atob(s);
  const out = new Uint8Array(bin.length);
  for (let i = 0; i < bin.length; i++) out[i] = bin.charCodeAt(i);
  return out;
}

function paintCell(i, v) {
  const p = i * 4;
  const c = v === FREE ? [244, 246, 248] : v === OCC ? [29, 32, 38] : [138, 143, 152];
  img.data[p] = c[0]; img.data[p + 1] = c[1]; img.data[p + 2] = c[2]; img.data[p + 3] = 255;
}

function onInit(f) {
  dash.mission = f.mission;
  dash.fov = f.fov_deg; dash.range = f.range_m;
  document.getElementById("mission").textContent = f.mission;
  dash.coverage = f.coverage || [];
  if (!f.map) { dash.map = null; return; }
  const m = f.map;
  dash.map = m;
  belief = b64bytes(m.belief);
  off.width = m.width; off.height = m.height;
  img = offCtx.createImageData(m.width, m.height);
  for (let i = 0; i < belief.length; i++) paintCell(i, belief[i]);
  offCtx.putImageData(img, 0, 0);
  scale = Math.max(1, Math.min(6, Math.floor(900 / Math.max(m.width, m.height))));
  mapCanvas.width = base.width = m.width * scale; mapCanvas.height = base.height = m.height * scale;
  baseDirty = true;
}

function onTick(f) {
  dash.frames += 1;
  dash.frameTimes.push(performance.now());
  if (dash.frameTimes.length > 200) dash.frameTimes.shift();
  if (f.resync || (!dash.map && f.map_known)) { ws.send(JSON.stringify({ resync: true })); return; }
  if (f.cells && dash.map) {
    const cells = new Uint32Array(b64bytes(f.cells).buffer);
    const values = b64bytes(f.values);
    for (let k = 0; k < cells.length; k++) { belief[cells[k]] = values[k]; paintCell(cells[k], values[k]); }
    offCtx.putImageData(img, 0, 0);
    baseDirty = true;
  }
  for (const d of f.drones) {
    dash.drones[d.id] = d;
    const t = dash.trails[d.id] || (dash.trails[d.id] = []);
    const last = t[t.length - 1];
    if (!last || Math.hypot(last[0] - d.x, last[1] - d.y) > 0.2) t.push([d.x, d.y]);
    if (t.length > 3000) t.shift();
  }
  for (const c of f.coverage) dash.coverage.push(c);
  if (f.layers) { dash.layers = f.layers; baseDirty = true; }
  dash.commands = f.commands;
  dash.refused = f.refused || {};
  dash.state = f.mission_state;
  drawMap();
  if (dash.coverage.length !== lastCoverageDrawn) { drawCharts(); lastCoverageDrawn = dash.coverage.length; }
  const now = performance.now();
  const urgent = f.drones.some((d) => d.mode === "estop" || d.mode === "lost");
  if (now - lastTables > 500 || urgent) { drawTables(f); lastTables = now; }  // tables at 2 Hz, at once on alarm
}

function toPx(x_m, y_m) {  // map-frame metres -> canvas pixels (cell centres)
  const m = dash.map;
  return [(x_m / m.cell_m + m.start[0] + 0.5) * scale, (y_m / m.cell_m + m.start[1] + 0.5) * scale];
}

function drawBase() {  // the map and the planners' layers, at the page's scale
  baseCtx.imageSmoothingEnabled = false;
  baseCtx.drawImage(off, 0, 0, base.width, base.height);
  if (document.getElementById("layers").checked && dash.layers) {
    const L = dash.layers;
    baseCtx.strokeStyle = "rgba(60, 140, 255, 0.35)"; baseCtx.lineWidth = 1;
    baseCtx.beginPath();
    for (const [a, b] of L.edges) {
      const na = L.nodes[a], nb = L.nodes[b];
      baseCtx.moveTo((na[0] + 0.5) * scale, (na[1] + 0.5) * scale);
      baseCtx.lineTo((nb[0] + 0.5) * scale, (nb[1] + 0.5) * scale);
    }
    baseCtx.stroke();
    baseCtx.fillStyle = "rgba(60, 140, 255, 0.8)";
    for (const n of L.nodes) baseCtx.fillRect((n[0] + 0.5) * scale - 2, (n[1] + 0.5) * scale - 2, 4, 4);
    baseCtx.fillStyle = "#ffb300";
    for (const c of L.frontiers) baseCtx.fillRect(c[0] * scale, c[1] * scale, scale, scale);
  }
  baseDirty = false;
}

function drawMap() {
  if (!dash.map) return;
  if (baseDirty) drawBase();
  ctx.drawImage(base, 0, 0);
  const m = dash.map;
  const ids = Object.keys(dash.drones).sort();
  ids.forEach((id, i) => {
    const d = dash.drones[id];
    const color = PALETTE[i % PALETTE.length];
    const trail = dash.trails[id] || [];
    ctx.strokeStyle = color; ctx.globalAlpha = 0.55; ctx.lineWidth = 1.5;
    ctx.beginPath();
    trail.forEach(([x, y], k) => { const [px, py] = toPx(x, y); if (k) ctx.lineTo(px, py); else ctx.moveTo(px, py); });
    ctx.stroke();
    ctx.globalAlpha = 1;
    const [px, py] = toPx(d.x, d.y);
    const r = (dash.range / m.cell_m) * scale, half = (dash.fov * Math.PI) / 360;
    ctx.fillStyle = color; ctx.globalAlpha = 0.18;
    ctx.beginPath(); ctx.moveTo(px, py); ctx.arc(px, py, r, d.yaw - half, d.yaw + half); ctx.closePath(); ctx.fill();
    ctx.globalAlpha = 1;
    if (d.goal) {
      const [gx, gy] = toPx(d.goal[0], d.goal[1]);
      ctx.setLineDash([4, 3]); ctx.strokeStyle = color; ctx.beginPath(); ctx.moveTo(px, py); ctx.lineTo(gx, gy);
      ctx.stroke(); ctx.setLineDash([]);
      ctx.beginPath(); ctx.arc(gx, gy, 5, 0, 2 * Math.PI); ctx.stroke();
    }
    const mark = MODE_MARK[d.mode];
    ctx.fillStyle = mark || color;
    ctx.beginPath(); ctx.arc(px, py, 7, 0, 2 * Math.PI); ctx.fill();
    if (mark) { ctx.strokeStyle = mark; ctx.lineWidth = 3; ctx.beginPath(); ctx.arc(px, py, 12, 0, 2 * Math.PI); ctx.stroke(); }
    ctx.strokeStyle = "#fff"; ctx.lineWidth = 2;
    ctx.beginPath(); ctx.moveTo(px, py); ctx.lineTo(px + 14 * Math.cos(d.yaw), py + 14 * Math.sin(d.yaw)); ctx.stroke();
    ctx.fillStyle = "#111"; ctx.font = "bold 12px system-ui";
    ctx.fillText(`${id}${mark ? " " + d.mode.toUpperCase() : ""}`, px + 10, py - 10);
  });
}

function chart(canvas, points, xOf, xLabel) {
  const c = canvas.getContext("2d"), W = canvas.width, H = canvas.height, pad = 30;
  c.clearRect(0, 0, W, H);
  c.strokeStyle = "#3a424d"; c.fillStyle = "#93a1b0"; c.font = "10px system-ui";
  c.strokeRect(pad, 6, W - pad - 6, H - pad);
  const xmax = Math.max(1, ...points.map(xOf));
  c.fillText("100 %", 2, 12); c.fillText("0", 18, H - pad + 6);
  c.textAlign = "right"; c.fillText(xLabel, W - 8, H - 6); c.fillText(xmax.toFixed(0), W - 8, H - pad + 12);
  c.textAlign = "left";
  c.strokeStyle = "#7cc4ff"; c.lineWidth = 2; c.beginPath();
  points.forEach((p, k) => {
    const x = pad + ((W - pad - 6) * xOf(p)) / xmax, y = 6 + (H - pad) * (1 - p[1]);
    if (k) c.lineTo(x, y); else c.moveTo(x, y);
  });
  c.stroke();
}

function drawCharts() {
  const pts = dash.coverage;
  chart(document.getElementById("cov_path"), pts, (p) => p[2], "longest path [m]");
  chart(document.getElementById("cov_time"), pts, (p) => p[0], "time [s]");
  const last = pts[pts.length - 1];
  document.getElementById("coverage").textContent = last ? `${(100 * last[1]).toFixed(1)} %` : "0.0 %";
  document.getElementById("path").textContent = last ? `${last[2].toFixed(1)} m` : "0.0 m";
  document.getElementById("state").textContent = dash.state;
}

function cell(tr, text) { const td = document.createElement("td"); td.textContent = text; tr.appendChild(td); }

function drawTables(f) {
  const tb = document.querySelector("#drones tbody");
  tb.replaceChildren();
  for (const d of f.drones) {
    const tr = document.createElement("tr");
    tr.dataset.drone = d.id;
    if (d.mode === "lost" || d.mode === "estop") tr.className = d.mode;
    const yaw = ((d.yaw * 180) / Math.PI + 360) % 360;
    [d.id, d.mode, d.x.toFixed(1), d.y.toFixed(1), yaw.toFixed(0), d.goal ? `${d.goal[0].toFixed(1)}, ${d.goal[1].toFixed(1)}` : "-",
      d.path_m.toFixed(1), d.battery_v == null ? "-" : d.battery_v.toFixed(2)].forEach((v) => cell(tr, v));
    tb.appendChild(tr);
  }
  const sb = document.querySelector("#services tbody");
  sb.replaceChildren();
  for (const s of f.health.services) {
    const tr = document.createElement("tr");
    if (s.stale || s.token === false) tr.className = "stale";
    [s.name, s.token === null ? "?" : s.token ? "yes" : "GONE", `${s.age_s.toFixed(1)} s ago`, s.loop_hz, s.rejected,
      s.decisions ? `${s.errors}/${s.decisions}` : s.errors].forEach((v) => cell(tr, v));
    sb.appendChild(tr);
  }
  document.getElementById("rates").textContent = "messages/s: " +
    Object.entries(f.health.rates).map(([k, v]) => `${k} ${v}`).join(", ");
  const gone = f.health.tokens_gone;
  document.getElementById("gone").textContent = gone.length ? `liveliness gone: ${gone.join(", ")}` : "";
  const refused = Object.entries(dash.refused);
  document.getElementById("refused").textContent = refused.length ? "requests refused by the dashboard " +
    `(not from this page): ${refused.map(([k, v]) => `${k} ${v}`).join(", ")}` : "";
}

function hms(d) { return d.toTimeString().slice(0, 8); }

function setConnected(up, why) {  // the whole page says when what it shows is stale
  if (up) {
    dash.connected = true; dash.downSince = null;
    document.body.classList.remove("disconnected");
    document.getElementById("offline").hidden = true;
    link.textContent = "live"; link.className = "ok";
    return;
  }
  if (dash.connected || dash.downSince === null) dash.downSince = new Date();
  dash.connected = false;
  document.body.classList.add("disconnected");
  document.getElementById("offline_since").textContent = `since ${hms(dash.downSince)} (${why})`;
  document.getElementById("offline").hidden = false;
  link.textContent = "DISCONNECTED"; link.className = "bad";
}

function showResult(kind, title, detail) {
  const box = document.getElementById("cmdresult");
  box.className = kind;
  box.replaceChildren(document.createTextNode(title));
  if (detail) { const s = document.createElement("small"); s.textContent = detail; box.appendChild(s); }
  box.hidden = false;
}

async function command(what, label, question) {  // says at once whether the server published it
  if (!window.confirm(question)) return;
  const t0 = performance.now();
  showResult("pending", `${label}: sending...`);
  const ctl = new AbortController();
  const timer = setTimeout(() => ctl.abort(), 3000);
  let r = null, why = "";
  try {
    r = await fetch(`/api/${what}`, {
      method: "POST", headers: { "content-type": "application/json", "x-marvel-page": pageToken },
      body: JSON.stringify({ confirm: true }),
      credentials: "same-origin", cache: "no-store", signal: ctl.signal,
    });
  } catch (e) {
    why = ctl.signal.aborted ? "no answer from the dashboard server within 3 s"
      : "the dashboard server cannot be reached";
  } finally { clearTimeout(timer); }
  let answer = null;
  if (r) {
    try { answer = r.ok ? await r.json() : (await r.text()).trim(); } catch (e) { answer = null; }
    if (!r.ok) why = `the dashboard server refused it: ${r.status} ${answer || ""}`;
  }
  const delivered = Boolean(r && r.ok && answer && answer.sent === what);
  if (delivered) {
    showResult("ok", `${label} DELIVERED`, `the dashboard server published ${answer.message} for mission ` +
      `${answer.mission} at ${answer.at} (sender ${answer.sender}, seq ${answer.seq})`);
  } else {
    if (!why) why = "the dashboard server's answer is not a confirmation";
    showResult("fail", `${label} NOT DELIVERED`, `${why}. Use \`marvel estop\` (or the radio's kill switch) NOW.`);
  }
  dash.lastCommand = { what, delivered, why, answer, at: Date.now(), tookMs: performance.now() - t0 };
}

const link = document.getElementById("link");
document.getElementById("estop").onclick = () => command("estop", "EMERGENCY STOP",
  "EMERGENCY STOP: cut the motors of every drone of this mission now?");
document.getElementById("land").onclick = () => command("land", "LAND ALL",
  "Land every drone of this mission where it is?");
document.getElementById("cmdresult").onclick = (e) => { e.currentTarget.hidden = true; };
document.getElementById("layers").onchange = (e) => {
  if (ws && ws.readyState === WebSocket.OPEN) ws.send(JSON.stringify({ layers: e.target.checked }));
  baseDirty = true;
};

let ws = null;
function connect() {
  const sock = new WebSocket(`ws://${location.host}/ws`, ["marvel-dashboard", `t.${pageToken || "none"}`]);
  ws = sock;
  sock.onopen = () => {
    dash.lastFrame = performance.now(); setConnected(true);
    sock.send(JSON.stringify({ layers: document.getElementById("layers").checked }));
  };
  sock.onclose = () => {
    if (ws !== sock) return;
    setConnected(false, "connection lost");
    setTimeout(connect, 1000);
  };
  sock.onmessage = (ev) => {
    dash.lastFrame = performance.now();
    if (!dash.connected) setConnected(true);
    const f = JSON.parse(ev.data);
    if (f.type === "init") onInit(f); else onTick(f);
  };
}
setInterval(() => {  // an open socket that brings nothing (a frozen server) is stale too
  if (dash.connected && performance.now() - dash.lastFrame > 2000) setConnected(false, "no update for 2 s");
}, 500);
setConnected(false, pageToken ? "connecting" : "this tab has no page token: open the URL with the key again");
connect();

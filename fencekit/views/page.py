"""The live page: one HTML document with its style and script inline (no network at run time).

The script uses textContent only (a reason or a file name is never parsed as HTML) and is
allowed by its hash in the Content-Security-Policy, so nothing else can run on the page.
"""

from __future__ import annotations

import base64
import hashlib

SCRIPT = """
"use strict";
const token = new URLSearchParams(location.search).get("token");
const withToken = (path) => (token ? path + "?token=" + encodeURIComponent(token) : path);
const $ = (id) => document.getElementById(id);
const points = [];
const KEEP = 300;
const EVENTS = 50;

function show(value, unit, digits, factor = 1) {
  if (value === null || value === undefined) return "-";
  return (value * factor).toFixed(digits) + " " + unit;
}

function onStatus(s) {
  if (typeof s.t !== "number") return; // no frame yet
  const banner = $("banner");
  const mode = (s.mode || "").toUpperCase();
  banner.textContent = mode + " \\u2014 " + (s.reason || "");
  banner.className = s.mode || "";
  banner.dataset.mode = mode;
  banner.dataset.t = String(s.t);
  $("mode").textContent = mode;
  $("d").textContent = show(s.d, "s", 2);
  $("inference").textContent = show(s.inference_ms, "ms", 1);
  $("loop").textContent = show(s.loop_ms, "ms", 1);
  $("fps").textContent = show(s.fps, "", 1);
  $("age").textContent = show(s.frame_age_s, "ms", 0, 1000);
  $("frame").textContent = s.frame + (s.item ? " (" + s.item + ")" : "");
  $("faults").textContent = s.faults && s.faults.length ? s.faults.join("; ") : "none";
  points.push({ t: s.t, d: s.d, ms: s.loop_ms });
  if (points.length > KEEP) points.shift();
  draw();
}

function onChange(e) {
  const list = $("events");
  const item = document.createElement("li");
  const where = "frame " + e.frame + (e.item ? " (" + e.item + ")" : "");
  const faults = e.faults.length ? "  faults: " + e.faults.join("; ") : "";
  item.textContent = e.t.toFixed(2) + " s  " + where + "  " + e.mode.toUpperCase() + ": " +
    e.reason + faults;
  item.className = e.mode;
  list.prepend(item);
  while (list.children.length > EVENTS) list.lastChild.remove();
}

function draw() {
  const canvas = $("chart");
  const g = canvas.getContext("2d");
  const W = canvas.width, H = canvas.height;
  g.clearRect(0, 0, W, H);
  g.strokeStyle = "#333";
  g.lineWidth = 1;
  for (let k = 1; k < 4; k++) {
    g.beginPath(); g.moveTo(0, (H * k) / 4); g.lineTo(W, (H * k) / 4); g.stroke();
  }
  if (points.length < 2) return;
  const t0 = points[0].t;
  const span = Math.max(points[points.length - 1].t - t0, 1e-6);
  const top = (get) => 1.1 * Math.max(1, ...points.map((p) => get(p) || 0));
  const series = (get, max, colour) => {
    g.strokeStyle = colour;
    g.lineWidth = 2;
    g.beginPath();
    let drawing = false;
    for (const p of points) {
      const v = get(p);
      if (v === null || v === undefined) { drawing = false; continue; }
      const x = ((p.t - t0) / span) * W, y = H - (v / max) * H;
      if (drawing) g.lineTo(x, y); else g.moveTo(x, y);
      drawing = true;
    }
    g.stroke();
  };
  const dMax = top((p) => p.d), msMax = top((p) => p.ms);
  series((p) => p.d, dMax, "#4fc3f7");
  series((p) => p.ms, msMax, "#ffb74d");
  g.fillStyle = "#bbb";
  g.font = "12px sans-serif";
  g.fillText("d* (0 to " + dMax.toFixed(1) + " s)", 6, 14);
  g.fillText("loop latency (0 to " + msMax.toFixed(1) + " ms)", W - 190, 14);
  g.fillText(span.toFixed(1) + " s", W - 40, H - 4);
}

const events = new EventSource(withToken("events"));
events.addEventListener("status", (m) => onStatus(JSON.parse(m.data)));
events.addEventListener("change", (m) => onChange(JSON.parse(m.data)));
events.onerror = () => {
  const banner = $("banner");
  banner.textContent = "no connection to fencekit: retrying";
  banner.className = "";
  banner.dataset.mode = "DISCONNECTED";
};
window.addEventListener("load", () => {
  $("stream").src = withToken("stream.mjpg");
  for (const link of document.querySelectorAll("a[data-path]")) {
    link.href = withToken(link.dataset.path);
  }
});
"""

STYLE = """
body { margin: 0; font: 14px system-ui, sans-serif; background: #111; color: #eee; }
#banner { padding: 10px 16px; font-size: 22px; font-weight: 600; background: #555; }
#banner.normal { background: #4caf50; }
#banner.slow { background: #ffa500; color: #111; }
#banner.stop { background: #f44336; }
main { display: grid; grid-template-columns: minmax(0, 3fr) minmax(260px, 1fr); gap: 12px;
       padding: 12px; }
img { width: 100%; background: #000; display: block; aspect-ratio: 16 / 9; }
canvas { width: 100%; height: 160px; background: #1b1b1b; margin-top: 8px; }
dl { display: grid; grid-template-columns: auto 1fr; gap: 2px 12px; margin: 0; }
dt { color: #aaa; }
dd { margin: 0; font-variant-numeric: tabular-nums; }
#faults { color: #ff8a80; }
h2 { font-size: 15px; margin: 16px 0 6px; }
#events { list-style: none; padding: 0; margin: 0; max-height: 360px; overflow: auto;
          font-size: 12px; }
#events li { border-bottom: 1px solid #333; padding: 3px 0; }
#events li.stop { color: #ff8a80; }
#events li.slow { color: #ffcc80; }
.legend { color: #bbb; font-size: 12px; }
a { color: #90caf9; }
"""

HTML = f"""<!doctype html>
<html lang="en">
<head>
<meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>fencekit: what the fence sees</title>
<style>{STYLE}</style>
</head>
<body>
<div id="banner" data-mode="" data-t="">connecting to fencekit</div>
<main>
<section>
<img id="stream" alt="the annotated camera view">
<canvas id="chart" width="900" height="160"></canvas>
<div class="legend"><span style="color:#4fc3f7">&#9632; d* (s)</span>
<span style="color:#ffb74d">&#9632; loop latency (ms)</span></div>
</section>
<aside>
<dl>
<dt>mode</dt><dd id="mode">-</dd>
<dt>d*</dt><dd id="d">-</dd>
<dt>inference</dt><dd id="inference">-</dd>
<dt>loop</dt><dd id="loop">-</dd>
<dt>fps</dt><dd id="fps">-</dd>
<dt>frame age</dt><dd id="age">-</dd>
<dt>frame</dt><dd id="frame">-</dd>
<dt>faults</dt><dd id="faults">none</dd>
</dl>
<h2>recent events</h2>
<ol id="events"></ol>
<p class="legend">Read-only view: nothing here can move or configure the robot.
<a data-path="status" href="status">status</a>,
<a data-path="metrics" href="metrics">metrics</a>,
<a data-path="snapshot.jpg" href="snapshot.jpg">snapshot</a></p>
</aside>
</main>
<script>{SCRIPT}</script>
</body>
</html>
""".encode()

_SCRIPT_HASH = base64.b64encode(hashlib.sha256(SCRIPT.encode()).digest()).decode()
CSP = (
    "default-src 'none'; img-src 'self'; connect-src 'self'; style-src 'unsafe-inline'; "
    f"script-src 'sha256-{_SCRIPT_HASH}'; base-uri 'none'; form-action 'none'; "
    "frame-ancestors 'none'"
)

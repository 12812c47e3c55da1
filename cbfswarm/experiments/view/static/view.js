// cbfswarm view: draws the frames the server sends (cbfswarm/experiments/view/model.py).
// window.cbfswarmView holds what was drawn last (tests read it); setting its `hold` to
// true keeps the drawing still while live frames go on arriving (a test's screenshot and
// the state it checks are then of the same frame).
"use strict";

const CLASSES = {
  ok: "#2ca02c", modified: "#ff7f0e", braking: "#d62728",
  stale: "#9467bd", deadlock: "#1f77b4", idle: "#7f7f7f",
};
const TRAIL_FRAMES = 80;       // 8 s of trail at 10 frames/s
const LIVE_FRAMES = 3000;      // live: the last 5 min are kept for trails and the chart
const FRAME_PERIOD_MS = 100;

const arena = document.getElementById("arena");
const chart = document.getElementById("chart");
const frames = [];
let current = -1;
let replay = false;
let playing = null;
let bounds = null;

const view = { frame: null, drawn: [], frames: 0, replay: false, title: "", hold: false };
window.cbfswarmView = view;

function $(id) { return document.getElementById(id); }

function grow(frame) {
  // World bounds that only grow (robots do not jump around the canvas).
  for (const r of frame.robots) {
    for (const p of [[r.x, r.y], r.goal || [null, null]]) {
      if (p[0] === null || p[1] === null) continue;
      if (bounds === null) bounds = { x0: p[0], x1: p[0], y0: p[1], y1: p[1] };
      bounds.x0 = Math.min(bounds.x0, p[0]); bounds.x1 = Math.max(bounds.x1, p[0]);
      bounds.y0 = Math.min(bounds.y0, p[1]); bounds.y1 = Math.max(bounds.y1, p[1]);
    }
  }
}

function transform(ds) {
  const margin = ds + 0.1;
  const b = bounds || { x0: -1, x1: 1, y0: -1, y1: 1 };
  const w = Math.max(b.x1 - b.x0 + 2 * margin, 0.5), h = Math.max(b.y1 - b.y0 + 2 * margin, 0.5);
  const scale = Math.min(arena.width / w, arena.height / h);
  const cx = (b.x0 + b.x1) / 2, cy = (b.y0 + b.y1) / 2;
  return {
    scale,
    px: (x) => arena.width / 2 + (x - cx) * scale,
    py: (y) => arena.height / 2 - (y - cy) * scale,
  };
}

function drawArena(index) {
  const frame = frames[index];
  const ctx = arena.getContext("2d");
  ctx.clearRect(0, 0, arena.width, arena.height);
  const t = transform(frame.ds);
  const radius = Math.max(2, (frame.ds / 2) * t.scale);
  // Grid every 0.5 m.
  ctx.strokeStyle = "#eee"; ctx.lineWidth = 1;
  const step = 0.5 * t.scale;
  for (let x = t.px(0) % step; x < arena.width; x += step) {
    ctx.beginPath(); ctx.moveTo(x, 0); ctx.lineTo(x, arena.height); ctx.stroke();
  }
  for (let y = t.py(0) % step; y < arena.height; y += step) {
    ctx.beginPath(); ctx.moveTo(0, y); ctx.lineTo(arena.width, y); ctx.stroke();
  }
  // Trails.
  ctx.lineWidth = 1.5;
  frame.robots.forEach((robot, i) => {
    ctx.strokeStyle = "rgba(120,120,120,0.45)";
    ctx.beginPath();
    let started = false;
    for (let k = Math.max(0, index - TRAIL_FRAMES); k <= index; k++) {
      const r = frames[k].robots[i];
      if (!r || r.id !== robot.id || r.x === null) continue;
      if (!started) { ctx.moveTo(t.px(r.x), t.py(r.y)); started = true; }
      else ctx.lineTo(t.px(r.x), t.py(r.y));
    }
    ctx.stroke();
  });
  // Goals.
  ctx.strokeStyle = "#555"; ctx.lineWidth = 1.5;
  for (const r of frame.robots) {
    if (!r.goal) continue;
    const gx = t.px(r.goal[0]), gy = t.py(r.goal[1]), s = 4;
    ctx.beginPath();
    ctx.moveTo(gx - s, gy - s); ctx.lineTo(gx + s, gy + s);
    ctx.moveTo(gx - s, gy + s); ctx.lineTo(gx + s, gy - s);
    ctx.stroke();
  }
  // Discs and headings.
  const drawn = [];
  for (const r of frame.robots) {
    if (r.x === null) continue;
    const x = t.px(r.x), y = t.py(r.y);
    ctx.fillStyle = CLASSES[r.cls] || "#7f7f7f";
    ctx.strokeStyle = "#333"; ctx.lineWidth = 1;
    ctx.beginPath(); ctx.arc(x, y, radius, 0, 2 * Math.PI); ctx.fill(); ctx.stroke();
    const hx = Math.cos(r.th), hy = -Math.sin(r.th);
    ctx.strokeStyle = "#fff"; ctx.lineWidth = 2;
    ctx.beginPath(); ctx.moveTo(x, y); ctx.lineTo(x + hx * radius, y + hy * radius); ctx.stroke();
    drawn.push({ id: r.id, cls: r.cls, colour: CLASSES[r.cls], x, y, r: radius,
                 probe: [x - 0.55 * radius * hx, y - 0.55 * radius * hy] });
  }
  // Binding pairs, over the discs.
  ctx.strokeStyle = "#111"; ctx.lineWidth = 2;
  for (const [i, j] of frame.pairs) {
    const a = frame.robots[i], b = frame.robots[j];
    if (a.x === null || b.x === null) continue;
    ctx.beginPath(); ctx.moveTo(t.px(a.x), t.py(a.y)); ctx.lineTo(t.px(b.x), t.py(b.y)); ctx.stroke();
  }
  // Labels beside the discs.
  ctx.fillStyle = "#222"; ctx.font = "11px sans-serif";
  for (const d of drawn) ctx.fillText(d.id, d.x + d.r + 2, d.y - d.r);
  // Page coordinates of what was drawn (the canvas is shown at its pixel size).
  const box = arena.getBoundingClientRect();
  for (const d of drawn) {
    d.page = [box.left + d.x, box.top + d.y];
    d.probePage = [box.left + d.probe[0], box.top + d.probe[1]];
  }
  return drawn;
}

function drawChart(index) {
  const ctx = chart.getContext("2d");
  ctx.clearRect(0, 0, chart.width, chart.height);
  const first = replay ? 0 : Math.max(0, index - LIVE_FRAMES);
  const points = [];
  for (let k = first; k <= index; k++) if (frames[k].dmin !== null) points.push([frames[k].t, frames[k].dmin]);
  const ds = frames[index].ds;
  const t0 = frames[first].t, t1 = Math.max(frames[replay ? frames.length - 1 : index].t, t0 + 1);
  const top = Math.max(ds * 1.5, ...points.map((p) => p[1])) * 1.05;
  const px = (t) => 30 + ((t - t0) / (t1 - t0)) * (chart.width - 36);
  const py = (d) => chart.height - 18 - (d / top) * (chart.height - 26);
  ctx.strokeStyle = "#ccc"; ctx.lineWidth = 1;
  ctx.beginPath(); ctx.moveTo(30, 4); ctx.lineTo(30, chart.height - 18); ctx.lineTo(chart.width, chart.height - 18); ctx.stroke();
  ctx.strokeStyle = "#d62728"; ctx.setLineDash([4, 3]);
  ctx.beginPath(); ctx.moveTo(30, py(ds)); ctx.lineTo(chart.width, py(ds)); ctx.stroke();
  ctx.setLineDash([]);
  ctx.strokeStyle = "#1f77b4"; ctx.lineWidth = 1.5;
  ctx.beginPath();
  points.forEach((p, k) => (k ? ctx.lineTo(px(p[0]), py(p[1])) : ctx.moveTo(px(p[0]), py(p[1]))));
  ctx.stroke();
  ctx.fillStyle = "#666"; ctx.font = "10px sans-serif";
  ctx.fillText(`${top.toFixed(2)} m`, 0, 12);
  ctx.fillText("0", 18, chart.height - 18);
  ctx.fillText(`${(t1 - t0).toFixed(0)} s`, chart.width - 30, chart.height - 4);
  return points.length;
}

function show(index) {
  current = index;
  const frame = frames[index];
  const drawn = drawArena(index);
  const chartPoints = drawChart(index);
  const counts = {};
  for (const r of frame.robots) counts[r.cls] = (counts[r.cls] || 0) + 1;
  $("time").textContent = `${(frame.t - frames[0].t).toFixed(1)} s`;
  $("robots").textContent = `${frame.robots.length}`;
  $("tick-rate").textContent = `${frame.tick_hz.toFixed(1)} Hz`;
  $("latency").textContent = frame.latency_ms === null ? "-" : `${frame.latency_ms.toFixed(1)} ms`;
  $("dmin").textContent = frame.dmin === null ? "-" : `${frame.dmin.toFixed(3)} m (${frame.ds} m)`;
  $("pairs").textContent = `${frame.pairs.length}`;
  $("legend").innerHTML = Object.entries(CLASSES).map(([name, colour]) =>
    `<tr><td><span class="swatch" style="background:${colour}"></span>${name}</td>` +
    `<td class="value">${counts[name] || 0}</td></tr>`).join("");
  if (replay) {
    $("slider").value = index;
    $("clock").textContent = `${(frame.t - frames[0].t).toFixed(1)} / ${(frames[frames.length - 1].t - frames[0].t).toFixed(1)} s`;
  }
  Object.assign(view, { frame, drawn, frames: frames.length, index, chartPoints });
}

function play() {
  if (playing !== null) { clearInterval(playing); playing = null; $("play").textContent = "play"; return; }
  if (current >= frames.length - 1) show(0);
  $("play").textContent = "pause";
  playing = setInterval(() => {
    if (current >= frames.length - 1) { play(); return; }
    show(current + 1);
  }, FRAME_PERIOD_MS / Number($("speed").value));
}

function connect() {
  const socket = new WebSocket(`ws://${location.host}/ws`);
  socket.onopen = () => { $("connection").textContent = "connected"; };
  socket.onclose = () => {
    $("connection").textContent = replay ? "recording loaded" : "disconnected: retrying";
    if (!replay) setTimeout(connect, 1000);
  };
  socket.onmessage = (event) => {
    const message = JSON.parse(event.data);
    if (message.kind === "hello") {
      $("title").textContent = message.title;
      view.title = message.title;
      replay = view.replay = message.replay;
    } else if (message.kind === "replay") {
      frames.push(...message.frames);
      frames.forEach(grow);
      $("replay").hidden = false;
      $("slider").max = frames.length - 1;
      $("slider").oninput = (e) => show(Number(e.target.value));
      $("play").onclick = play;
      $("connection").textContent = `recording: ${frames.length} frames`;
      show(0);
    } else if (message.kind === "live") {
      frames.push(message.frame);
      if (frames.length > LIVE_FRAMES + TRAIL_FRAMES) frames.splice(0, frames.length - LIVE_FRAMES);
      grow(message.frame);
      if (!view.hold) show(frames.length - 1);
    }
  };
}

connect();

// superfusion map viewer: plain JavaScript, no libraries, no build step.
// The server tells the mode at /api/viewer: "service" (superfusion serve: upload a frame,
// POST /v1/map/json?view=true; with --drives-dir, watch a live drive: ?drive=ID polls
// GET /v1/drives/ID/map) or "batch" (superfusion view OUT: /api/batch/...).
// ?demo=1 opens the bundled example.json. Every drawing is in ego metres (x forward,
// y left) for frames and in global metres (x east, y north) for stitched scene maps.
"use strict";

const $ = (id) => document.getElementById(id);
// text from the server or a file (scene names, tokens, warnings) goes into HTML escaped
const esc = (x) => String(x).replace(/[&<>"']/g, (c) => ({ "&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;", "'": "&#39;" }[c]));
const state = {
  mode: null, classes: {}, ego: { label: "Ego car and path", colour: [90, 220, 90] }, frame: null, image: null, scene: null,
  show: { gt: true, lidar: true, ego: true, latest: true, cls: {} }, highlight: -1, drive: null,
  view: { cx: 0, cy: 0, zoom: 1 },
};

function setStatus(text, error) {
  const el = $("status");
  el.textContent = text;
  el.classList.toggle("error", !!error);
}

function colour(cls, alpha) {
  const c = (state.classes[cls] || { colour: [200, 200, 200] }).colour;
  return `rgba(${c[0]},${c[1]},${c[2]},${alpha === undefined ? 1 : alpha})`;
}

// the ego car, its path and poses: a colour of its own (the server's palette), no class's
function egoColour(alpha) {
  const c = state.ego.colour;
  return `rgba(${c[0]},${c[1]},${c[2]},${alpha === undefined ? 1 : alpha})`;
}

// whole numbers (line / sample counts) print as integers, never "2.00"
function fmtCount(x) { return String(Math.round(Number(x))); }

// {cls: how many elements}
function countByClass(elements) {
  const n = {};
  for (const e of elements || []) n[e.cls] = (n[e.cls] || 0) + 1;
  return n;
}

async function getJSON(url, options) {
  const r = await fetch(url, options);
  let body = null;
  try { body = await r.json(); } catch (e) { body = null; }
  if (!r.ok) {
    const err = body && body.error ? `${body.error.field}: ${body.error.message} (expected ${body.error.expected})`
      : `HTTP ${r.status}`;
    throw new Error(err);
  }
  return body;
}

function classToggles() {
  const box = $("tg-classes");
  box.innerHTML = "";
  for (const [id, c] of Object.entries(state.classes)) {
    state.show.cls[id] = true;
    const label = document.createElement("label");
    label.innerHTML = `<input type="checkbox" checked data-cls="${id}"> <span class="swatch" style="background:${colour(id)}"></span>${esc(c.label)}`;
    label.querySelector("input").addEventListener("change", (ev) => {
      state.show.cls[id] = ev.target.checked;
      redraw();
    });
    box.appendChild(label);
  }
  $("sw-ego").style.background = egoColour();
  $("lb-ego").textContent = state.ego.label;
}

// ---- geometry ---------------------------------------------------------------------------
function invertRigid(T) {
  // inverse of a 4x4 rigid transform [R t; 0 1]
  const R = [[T[0][0], T[1][0], T[2][0]], [T[0][1], T[1][1], T[2][1]], [T[0][2], T[1][2], T[2][2]]];
  const t = [0, 1, 2].map((i) => -(R[i][0] * T[0][3] + R[i][1] * T[1][3] + R[i][2] * T[2][3]));
  return [[...R[0], t[0]], [...R[1], t[1]], [...R[2], t[2]], [0, 0, 0, 1]];
}

function densify(pts, step) {
  const out = [];
  for (let i = 0; i + 1 < pts.length; i++) {
    const [x0, y0] = pts[i], [x1, y1] = pts[i + 1];
    const n = Math.max(1, Math.ceil(Math.hypot(x1 - x0, y1 - y0) / step));
    for (let k = 0; k < n; k++) out.push([x0 + (x1 - x0) * k / n, y0 + (y1 - y0) * k / n]);
  }
  if (pts.length) out.push(pts[pts.length - 1]);
  return out;
}

function lengthOf(pts) {
  let s = 0;
  for (let i = 0; i + 1 < pts.length; i++) s += Math.hypot(pts[i + 1][0] - pts[i][0], pts[i + 1][1] - pts[i][1]);
  return s;
}

// ego ground point -> image pixel (or null behind / too close to the camera)
function projector(calib, scale) {
  const E = invertRigid(calib.cam_to_ego), K = calib.K;
  return ([x, y]) => {
    const X = E[0][0] * x + E[0][1] * y + E[0][3], Y = E[1][0] * x + E[1][1] * y + E[1][3];
    const Z = E[2][0] * x + E[2][1] * y + E[2][3];
    if (Z < 1.0) return null;
    return [(K[0][0] * X + K[0][1] * Y + K[0][2] * Z) / Z * scale, (K[1][1] * Y + K[1][2] * Z) / Z * scale];
  };
}

// ---- frame view ---------------------------------------------------------------------------
function visible(e) { return state.show.cls[e.cls] !== false; }

function drawCamera() {
  const f = state.frame, cv = $("camera-canvas"), g = cv.getContext("2d");
  const img = state.image;
  const w = 800;
  const iw = img ? img.naturalWidth : (f.calibration ? f.calibration.image_size[0] : 1600);
  const ih = img ? img.naturalHeight : (f.calibration ? f.calibration.image_size[1] : 900);
  const s = w / iw;
  cv.width = w;
  cv.height = Math.round(ih * s);
  g.fillStyle = "#181818";
  g.fillRect(0, 0, cv.width, cv.height);
  if (img) g.drawImage(img, 0, 0, cv.width, cv.height);
  else {
    g.fillStyle = "#888";
    g.fillText("no camera image for this frame", 20, 30);
  }
  if (!f.calibration) return;
  const cal = { K: f.calibration.K, cam_to_ego: f.calibration.cam_to_ego };
  // intrinsics refer to calibration.image_size; the drawn image may have another size
  const proj = projector(cal, w / f.calibration.image_size[0]);
  const line = (pts, style, width, dash) => {
    g.strokeStyle = style;
    g.lineWidth = width;
    g.setLineDash(dash || []);
    g.beginPath();
    let open = false;
    for (const p of densify(pts, 1.0)) {
      const q = proj(p);
      if (!q) { open = false; continue; }
      if (open) g.lineTo(q[0], q[1]); else g.moveTo(q[0], q[1]);
      open = true;
    }
    g.stroke();
    g.setLineDash([]);
  };
  if (state.show.gt && f.gt) for (const e of f.gt) if (visible(e)) line(e.pts, "rgba(255,255,255,0.8)", 1, [4, 4]);
  f.elements.forEach((e, i) => {
    if (visible(e)) line(e.pts, colour(e.cls), i === state.highlight ? 5 : 2.5);
  });
}

function drawBEV() {
  const f = state.frame, cv = $("bev-canvas"), g = cv.getContext("2d");
  const [, xmin, xmax, ymin, ymax] = f.grid;
  const s = 6; // pixels per metre
  cv.width = Math.round((ymax - ymin) * s);
  cv.height = Math.round((xmax - xmin) * s);
  const px = ([x, y]) => [(ymax - y) * s, (xmax - x) * s];
  g.fillStyle = "#181818";
  g.fillRect(0, 0, cv.width, cv.height);
  g.strokeStyle = "#333";
  g.fillStyle = "#777";
  g.font = "10px sans-serif";
  for (let x = 10; x < xmax; x += 10) {
    const v = (xmax - x) * s;
    g.beginPath(); g.moveTo(0, v); g.lineTo(cv.width, v); g.stroke();
    g.fillText(`${x} m`, 2, v - 2);
  }
  const P = f.points_dm || [];
  if (state.show.lidar && P.length) {
    g.fillStyle = "rgba(150,150,150,0.7)";
    for (let i = 0; i + 1 < P.length; i += 2) {
      const [u, v] = px([P[i] / 10, P[i + 1] / 10]);
      g.fillRect(u, v, 1, 1);
    }
  }
  const line = (pts, style, width, dash) => {
    g.strokeStyle = style;
    g.lineWidth = width;
    g.setLineDash(dash || []);
    g.beginPath();
    pts.forEach((p, k) => { const [u, v] = px(p); if (k) g.lineTo(u, v); else g.moveTo(u, v); });
    g.stroke();
    g.setLineDash([]);
  };
  if (state.show.gt && f.gt) for (const e of f.gt) if (visible(e)) line(e.pts, "rgba(255,255,255,0.85)", 1, [3, 3]);
  f.elements.forEach((e, i) => { if (visible(e)) line(e.pts, colour(e.cls), i === state.highlight ? 4 : 2); });
  // the ego car at the bottom edge
  if (state.show.ego) {
    g.fillStyle = egoColour();
    const [u0, v0] = px([Math.max(xmin, 0), 0]);
    g.beginPath(); g.moveTo(u0, v0 - 8); g.lineTo(u0 - 4, v0); g.lineTo(u0 + 4, v0); g.fill();
  }
}

// the class ids to list: the palette's, then any other id the elements carry, in id order
function classIds(...lists) {
  const ids = new Set(Object.keys(state.classes));
  for (const l of lists) for (const e of l || []) ids.add(String(e.cls));
  return [...ids].sort((a, b) => Number(a) - Number(b));
}

function classCell(cls, fallback) {
  const label = (state.classes[cls] || { label: fallback || `class ${cls}` }).label;
  return `<span class="swatch" style="background:${colour(cls)}"></span>${esc(label)}`;
}

// lines per class, predicted and GT, with their totals: the numbers of the frame's header
function fillCounts() {
  const f = state.frame, body = $("counts-table").querySelector("tbody");
  const pred = countByClass(f.elements), gt = f.gt ? countByClass(f.gt) : null;
  const names = {};
  for (const e of [...f.elements, ...(f.gt || [])]) names[e.cls] = e.type;
  body.innerHTML = "";
  let np = 0, ng = 0;
  for (const id of classIds(f.elements, f.gt)) {
    np += pred[id] || 0;
    ng += gt ? gt[id] || 0 : 0;
    body.insertAdjacentHTML("beforeend", `<tr data-cls="${esc(id)}"><td></td><td>${classCell(id, names[id])}</td>` +
      `<td>${fmtCount(pred[id] || 0)}</td><td>${gt ? fmtCount(gt[id] || 0) : "-"}</td></tr>`);
  }
  body.insertAdjacentHTML("beforeend", `<tr class="total"><td></td><td>total</td><td>${fmtCount(np)}</td>` +
    `<td>${gt ? fmtCount(ng) : "-"}</td></tr>`);
}

function fillTables() {
  fillCounts();
  const f = state.frame, body = $("elements-table").querySelector("tbody");
  body.innerHTML = "";
  f.elements.forEach((e, i) => {
    const tr = document.createElement("tr");
    const xs = e.pts.map((p) => p[0]);
    tr.innerHTML = `<td>${i + 1}</td><td>${classCell(e.cls, e.type)}</td>` +
      `<td>${e.confidence_level === null || e.confidence_level === undefined ? "-" : e.confidence_level.toFixed(2)}</td>` +
      `<td>${e.pts.length}</td><td>${lengthOf(e.pts).toFixed(1)}</td>` +
      `<td>${Math.min(...xs).toFixed(0)}–${Math.max(...xs).toFixed(0)}</td>`;
    tr.addEventListener("mouseenter", () => { state.highlight = i; tr.classList.add("hl"); drawFrame(); });
    tr.addEventListener("mouseleave", () => { state.highlight = -1; tr.classList.remove("hl"); drawFrame(); });
    body.appendChild(tr);
  });
  const tb = $("timings-table").querySelector("tbody");
  tb.innerHTML = "";
  const t = f.timings_ms || {};
  const keys = Object.keys(t).filter((k) => !k.includes("."));
  if (!keys.length) tb.innerHTML = "<tr><td colspan=2>not recorded (batch outputs keep no timings; predict prints them)</td></tr>";
  for (const k of keys) tb.insertAdjacentHTML("beforeend", `<tr><td>${esc(k)}</td><td>${Number(t[k]).toFixed(1)} ms</td></tr>`);
  const w = $("warnings");
  w.innerHTML = "";
  for (const m of f.warnings || []) w.insertAdjacentHTML("beforeend", `<li>${esc(m)}</li>`);
}

function drawFrame() {
  if (!state.frame) return;
  drawCamera();
  drawBEV();
}

function showFrame(frame, imageUrl) {
  stopDrive();
  $("drive-view").hidden = true;
  state.frame = frame;
  state.highlight = -1;
  $("empty").hidden = true;
  $("scene-view").hidden = true;
  $("frame-view").hidden = false;
  // the same counts as the "lines per class" table's total row
  $("frame-title").textContent = `${frame.scene ? frame.scene + " · " : ""}${frame.token || "frame"} · ` +
    `${frame.elements.length} predicted` + (frame.gt ? ` · GT ${frame.gt.length}` : "") + " lines";
  fillTables();
  document.querySelectorAll("#scene-list .frames a").forEach((a) => a.classList.toggle("current", a.dataset.token === frame.token));
  return new Promise((resolve) => {
    if (!imageUrl) { state.image = null; drawFrame(); resolve(); return; }
    const img = new Image();
    img.onload = () => { state.image = img; drawFrame(); resolve(); };
    img.onerror = () => { state.image = null; drawFrame(); resolve(); };
    img.src = imageUrl;
  });
}

// ---- stitched scene map -------------------------------------------------------------------
function drawScene() {
  if (state.scene) drawGlobalMap($("scene-canvas"), state.scene, state.view);
}

// a map in global metres on a pan / zoom canvas: the scene map of a predict output, or a
// live drive (then m.latest, the frame applied last, is drawn over it: its BEV patch and its
// own lines, thicker, on a light halo)
function drawGlobalMap(cv, m, v) {
  const g = cv.getContext("2d");
  const W = cv.width, H = cv.height;
  const px = ([x, y]) => [(x - v.cx) * v.zoom + W / 2, H / 2 - (y - v.cy) * v.zoom];
  g.fillStyle = "#181818";
  g.fillRect(0, 0, W, H);
  // a 10 m / 50 m grid in global metres
  const step = v.zoom > 4 ? 10 : 50;
  g.strokeStyle = "#262626";
  g.lineWidth = 1;
  const x0 = v.cx - W / 2 / v.zoom, x1 = v.cx + W / 2 / v.zoom, y0 = v.cy - H / 2 / v.zoom, y1 = v.cy + H / 2 / v.zoom;
  for (let x = Math.ceil(x0 / step) * step; x < x1; x += step) { const [u] = px([x, 0]); g.beginPath(); g.moveTo(u, 0); g.lineTo(u, H); g.stroke(); }
  for (let y = Math.ceil(y0 / step) * step; y < y1; y += step) { const [, w] = px([0, y]); g.beginPath(); g.moveTo(0, w); g.lineTo(W, w); g.stroke(); }
  const line = (pts, style, width, dash) => {
    g.strokeStyle = style; g.lineWidth = width; g.setLineDash(dash || []);
    g.beginPath();
    pts.forEach((p, k) => { const [a, b] = px(p); if (k) g.lineTo(a, b); else g.moveTo(a, b); });
    g.stroke(); g.setLineDash([]);
  };
  if (state.show.gt && m.gt) for (const e of m.gt) if (visible(e)) line(e.pts, "rgba(255,255,255,0.7)", 1, [4, 3]);
  for (const e of m.elements) if (visible(e)) line(e.pts, colour(e.cls), 2);
  const latest = m.latest && state.show.latest ? m.latest : null;
  if (latest) {
    g.fillStyle = "rgba(255,255,255,0.06)";
    g.beginPath();
    latest.footprint.forEach((p, k) => { const [a, b] = px(p); if (k) g.lineTo(a, b); else g.moveTo(a, b); });
    g.closePath();
    g.fill();
    g.strokeStyle = "rgba(255,255,255,0.5)"; g.lineWidth = 1; g.setLineDash([6, 4]); g.stroke(); g.setLineDash([]);
    for (const e of latest.elements) if (visible(e)) line(e.pts, "rgba(255,255,255,0.55)", 7);
    for (const e of latest.elements) if (visible(e)) line(e.pts, colour(e.cls), 3.5);
  }
  if (state.show.ego) {
    if (m.ego_path.length) line(m.ego_path, egoColour(), 2);
    g.fillStyle = egoColour();
    for (const p of m.poses) { const [a, b] = px(p.xy); g.beginPath(); g.arc(a, b, 3.5, 0, 2 * Math.PI); g.fill(); }
    if (m.latest) {
      // the newest pose as the ego car: a triangle pointing along its heading
      const [a, b] = px([m.latest.x, m.latest.y]), t = -m.latest.yaw_deg * Math.PI / 180;
      g.save(); g.translate(a, b); g.rotate(t);
      g.beginPath(); g.moveTo(11, 0); g.lineTo(-6, 6); g.lineTo(-6, -6); g.closePath(); g.fill();
      g.restore();
    }
  }
  g.fillStyle = "#aaa";
  g.font = "11px sans-serif";
  g.fillText(`${step} m grid · north up · ${m.elements.length} predicted polylines` +
    (m.gt ? ` · ${m.gt.length} GT polylines drawn` : "") +
    (latest ? ` · newest frame ${latest.token}: ${latest.elements.length} lines (highlighted)` : ""), 8, H - 8);
}

function fitView(cv, b) {
  state.view.cx = (b[0] + b[1]) / 2;
  state.view.cy = (b[2] + b[3]) / 2;
  state.view.zoom = 0.9 * Math.min(cv.width / Math.max(1, b[1] - b[0]), cv.height / Math.max(1, b[3] - b[2]));
}

function fitScene() { fitView($("scene-canvas"), state.scene.box); }

// the stitched-map scores (evaluation.stitched.map_agreement): per class, then "all classes"
const SCORE_COLUMNS = [
  ["precision", "precision", "rate"], ["recall", "recall", "rate"], ["f1", "F1", "rate"],
  ["mean_error_m", "mean error m", "metres"],
  ["pred_lines", "pred lines", "count"], ["gt_lines", "GT lines", "count"],
  ["pred_samples", "pred samples", "count"], ["gt_samples", "GT samples", "count"],
];

function scoreRows(scores) {
  // the class rows: every entry but "mean", in class id order (unknown names last)
  const order = {};
  for (const [id, c] of Object.entries(state.classes)) order[c.name] = Number(id);
  return Object.entries(scores).filter(([k, v]) => k !== "mean" && v && typeof v === "object")
    .sort(([a], [b]) => (order[a] ?? 1e9) - (order[b] ?? 1e9) || a.localeCompare(b));
}

// the count columns summed over the classes (what the scene header says)
function scoreTotals(scores) {
  const t = {};
  for (const [, v] of scoreRows(scores)) for (const [k, , kind] of SCORE_COLUMNS) if (kind === "count") t[k] = (t[k] || 0) + (v[k] || 0);
  return t;
}

function fillScores(scores) {
  const t = $("scores-table");
  t.querySelector("thead").innerHTML = "";
  const body = t.querySelector("tbody");
  body.innerHTML = "";
  t.querySelector("tfoot")?.remove();
  if (!scores) { body.innerHTML = "<tr><td>no scores (no GT map for this scene)</td></tr>"; return; }
  const rows = scoreRows(scores);
  const known = new Set(SCORE_COLUMNS.map(([k]) => k));
  const extra = [...new Set(rows.flatMap(([, v]) => Object.keys(v).filter((k) => !known.has(k) && typeof v[k] === "number")))]
    .map((k) => [k, k, rows.every(([, v]) => v[k] === undefined || v[k] === null || Number.isInteger(v[k])) ? "count" : "number"]);
  const cols = [...SCORE_COLUMNS.filter(([k]) => rows.some(([, v]) => k in v)), ...extra];
  const fmt = (x, kind) => {
    if (x === null || x === undefined) return "-";
    if (kind === "rate") return (100 * x).toFixed(1) + " %";
    if (kind === "count") return fmtCount(x);
    return Number(x).toFixed(2);
  };
  t.querySelector("thead").innerHTML = `<tr><th></th><th>class</th>${cols.map(([, label]) => `<th>${esc(label)}</th>`).join("")}</tr>`;
  const byName = {};
  for (const [id, c] of Object.entries(state.classes)) byName[c.name] = id;
  for (const [name, v] of rows) {
    const label = name in byName ? classCell(byName[name]) : esc(name);
    body.insertAdjacentHTML("beforeend", `<tr data-class="${esc(name)}"><td></td><td>${label}</td>` +
      cols.map(([k, , kind]) => `<td data-col="${esc(k)}">${fmt(v[k], kind)}</td>`).join("") + "</tr>");
  }
  const total = scoreTotals(scores), mean = scores.mean || {};
  body.insertAdjacentHTML("beforeend", `<tr class="total" data-class="all"><td></td><td>all classes</td>` +
    cols.map(([k, , kind]) => `<td data-col="${esc(k)}">${fmt(kind === "count" ? total[k] : kind === "rate" ? mean[k] : null, kind)}</td>`).join("") + "</tr>");
  t.insertAdjacentHTML("beforeend", `<tfoot><tr><td colspan="${cols.length + 2}" class="note">` +
    "Lines and samples: those in the area the frames saw, summed over the classes in \"all classes\". " +
    "Precision, recall, F1 of \"all classes\": the mean over the classes with GT there.</td></tr></tfoot>");
}

async function showScene(name) {
  setStatus(`loading the stitched map of ${name}…`);
  const m = await getJSON(`/api/batch/stitched/${encodeURIComponent(name)}`);
  state.scene = m;
  stopDrive();
  $("drive-view").hidden = true;
  $("empty").hidden = true;
  $("frame-view").hidden = true;
  $("scene-view").hidden = false;
  // the line counts of the scores table's "all classes" row (the GT drawn reaches further)
  const tot = m.scores ? scoreTotals(m.scores) : null;
  $("scene-title").textContent = `${name} · stitched map · ${m.poses.length} frames` +
    (tot ? ` · scored lines: ${fmtCount(tot.pred_lines || 0)} predicted · GT ${fmtCount(tot.gt_lines || 0)}`
      : m.gt ? ` · GT ${m.gt.length} lines drawn` : "");
  $("scene-gt-note").textContent = m.gt ? `GT (white dashes) drawn up to ${m.gt_margin_m} m around the frames: ` +
    `${m.gt.length} lines; the table counts those in the area the frames saw` : "";
  fitScene();
  drawScene();
  fillScores(m.scores);
  setStatus(`${name}: ${m.elements.length} polylines in global metres${m.location ? " (" + m.location + ")" : ""}`);
}

// drag to pan, wheel to zoom on a global-map canvas; a click (no drag) near an ego pose
// calls onPose with it
function mapInteraction(cv, getMap, draw, onPose, onMove) {
  onMove = onMove || (() => {});
  let drag = null;
  const canvasXY = (ev) => {
    const r = cv.getBoundingClientRect();
    return [(ev.clientX - r.left) * cv.width / r.width, (ev.clientY - r.top) * cv.height / r.height];
  };
  cv.addEventListener("mousedown", (ev) => { drag = { xy: canvasXY(ev), cx: state.view.cx, cy: state.view.cy, moved: false }; });
  window.addEventListener("mouseup", () => {
    const m = getMap();
    if (drag && !drag.moved && m && onPose) {
      // a click: the nearest ego pose within 8 px
      const [a, b] = drag.xy, v = state.view;
      let best = null, bestD = 8;
      for (const p of m.poses) {
        const u = (p.xy[0] - v.cx) * v.zoom + cv.width / 2, w = cv.height / 2 - (p.xy[1] - v.cy) * v.zoom;
        const d = Math.hypot(u - a, w - b);
        if (d < bestD) { best = p; bestD = d; }
      }
      if (best) onPose(best);
    }
    if (drag && drag.moved) onMove();
    drag = null;
  });
  cv.addEventListener("mousemove", (ev) => {
    if (!drag || !getMap()) return;
    const [a, b] = canvasXY(ev);
    if (Math.hypot(a - drag.xy[0], b - drag.xy[1]) > 3) drag.moved = true;
    state.view.cx = drag.cx - (a - drag.xy[0]) / state.view.zoom;
    state.view.cy = drag.cy + (b - drag.xy[1]) / state.view.zoom;
    draw();
  });
  cv.addEventListener("wheel", (ev) => {
    if (!getMap()) return;
    ev.preventDefault();
    const [a, b] = canvasXY(ev), v = state.view;
    const wx = v.cx + (a - cv.width / 2) / v.zoom, wy = v.cy - (b - cv.height / 2) / v.zoom;
    v.zoom *= Math.exp(-ev.deltaY * 0.0015);
    v.zoom = Math.min(200, Math.max(0.05, v.zoom));
    v.cx = wx - (a - cv.width / 2) / v.zoom;
    v.cy = wy + (b - cv.height / 2) / v.zoom;
    onMove();
    draw();
  }, { passive: false });
}

function sceneInteraction() {
  mapInteraction($("scene-canvas"), () => state.scene, drawScene, (p) => openBatchFrame(p.token));
  mapInteraction($("drive-canvas"), () => state.drive && state.drive.map, drawDrive,
    (p) => setStatus(`drive ${state.drive.id}: frame ${p.token} at (${p.xy[0].toFixed(1)}, ${p.xy[1].toFixed(1)}) m`),
    () => { if (state.drive) state.drive.moved = true; });
}

// ---- a live drive (superfusion serve --drives-dir: GET /v1/drives/{id}/map, polled) ---------
// Every DRIVE_POLL_MS the page asks for the map with the ETag of the version it has
// (If-None-Match); the server answers 304 until a frame changes the map, then the new
// version: the map so far, the ego path and the newest frame, drawn over it.
const DRIVE_POLL_MS = 1000;

function driveUrl(id, suffix) { return `/v1/drives/${encodeURIComponent(id)}${suffix || ""}`; }

// the json answer of GET /v1/drives/{id}/map as the map canvas draws it
function driveMap(body) {
  const e = body.extent || [0, 0, 1, 1];
  return { elements: body.elements, gt: null, latest: body.latest,
    ego_path: body.ego_path.map((p) => [p.x, p.y]),
    poses: body.ego_path.map((p) => ({ token: p.token, xy: [p.x, p.y], yaw_deg: p.yaw_deg })),
    box: [e[0], e[2], e[1], e[3]] };
}

function drawDrive() {
  const d = state.drive;
  if (d && d.map) drawGlobalMap($("drive-canvas"), d.map, state.view);
}

function stopDrive() {
  if (!state.drive) return;
  clearTimeout(state.drive.timer);
  state.drive = null;
}

function fillDrive() {
  const d = state.drive, b = d.body, L = b.latest;
  $("drive-title").textContent = `drive ${d.id} · live · ${b.frames} frames · version ${b.version} · ` +
    `${b.elements.length} polylines`;
  const counts = countByClass(b.elements), newest = L ? countByClass(L.elements) : {};
  const body = $("drive-table").querySelector("tbody");
  body.innerHTML = "";
  for (const id of classIds(b.elements, L ? L.elements : [])) {
    body.insertAdjacentHTML("beforeend", `<tr data-cls="${esc(id)}"><td></td><td>${classCell(id)}</td>` +
      `<td>${fmtCount(counts[id] || 0)}</td><td>${L ? fmtCount(newest[id] || 0) : "-"}</td></tr>`);
  }
  $("drive-latest").textContent = L ? `newest frame: ${L.token}` + (L.timestamp === null ? "" : ` · t = ${(L.timestamp / 1e6).toFixed(3)} s`) +
    ` · at (${L.x.toFixed(1)}, ${L.y.toFixed(1)}) m, heading ${L.yaw_deg.toFixed(0)}°` : "no frame yet";
  document.body.dataset.driveVersion = String(b.version);
}

// Until the view is moved (drag or wheel) each new version shows the whole drive; after
// that, with "follow" on, the view keeps the newest pose in sight: it re-centres on it when
// it leaves the middle 70 % of the canvas.
function placeView() {
  const d = state.drive, e = d.body.extent;
  if (!d.moved && e) fitView($("drive-canvas"), [e[0] - 10, e[2] + 10, e[1] - 10, e[3] + 10]);
  else if (d.moved) followLatest();
}

function followLatest() {
  const d = state.drive, L = d.body.latest, cv = $("drive-canvas"), v = state.view;
  if (!L || !$("tg-follow").checked) return;
  const u = (L.x - v.cx) * v.zoom, w = (L.y - v.cy) * v.zoom;
  if (Math.abs(u) > 0.35 * cv.width || Math.abs(w) > 0.35 * cv.height) { v.cx = L.x; v.cy = L.y; }
}

async function pollDrive(d) {
  if (state.drive !== d) return;
  let r = null, body = null;
  try {
    const headers = authHeaders(d.etag ? { "If-None-Match": d.etag } : {});
    r = await fetch(driveUrl(d.id, "/map?format=json"), { headers, cache: "no-store" });
    if (r.status !== 304) { try { body = await r.json(); } catch (e) { body = null; } }
  } catch (e) {
    r = null;
  }
  if (state.drive !== d) return; // another drive (or view) was opened meanwhile
  const again = () => { d.timer = setTimeout(() => pollDrive(d), DRIVE_POLL_MS); };
  if (!r) { setStatus(`drive ${d.id}: the server does not answer; trying again`, true); again(); return; }
  if (r.status === 304) { setStatus(`drive ${d.id} · live · version ${d.body.version} · checked ${new Date().toLocaleTimeString()}`); again(); return; }
  if (!r.ok) {
    const msg = body && body.error ? `${body.error.field}: ${body.error.message}` : `HTTP ${r.status}`;
    if (r.status === 401 || r.status === 404) {
      stopDrive();
      setStatus(`drive ${d.id}: ${msg}` + (r.status === 401 ? " (enter the bearer token above, then Watch)"
        : " (closed, expired, or another token's)"), true);
      return;
    }
    setStatus(`drive ${d.id}: ${msg}; trying again`, true);
    again();
    return;
  }
  d.etag = r.headers.get("ETag");
  d.body = body;
  d.map = driveMap(body);
  placeView();
  if ($("drive-list").childElementCount) listDrives(); // (the picker's frame counts)
  fillDrive();
  drawDrive();
  setStatus(`drive ${d.id} · live · version ${body.version} · ${body.frames} frames` + (body.location ? ` (${body.location})` : ""));
  again();
}

function watchDrive(id) {
  id = String(id || "").trim();
  if (!id) { setStatus("drive id: paste the drive_id POST /v1/drives returned, or pick one from the list", true); return; }
  stopDrive();
  state.drive = { id, etag: null, timer: null, map: null, body: null, moved: false };
  state.view.cx = 0; state.view.cy = 0; state.view.zoom = 1;
  $("in-drive").value = id;
  $("empty").hidden = true;
  $("frame-view").hidden = true;
  $("scene-view").hidden = true;
  $("drive-view").hidden = false;
  $("drive-title").textContent = `drive ${id} · connecting…`;
  const url = new URL(location.href);
  url.searchParams.set("drive", id);
  history.replaceState(null, "", url);
  pollDrive(state.drive);
}

async function listDrives() {
  const list = $("drive-list");
  try {
    const r = await getJSON("/v1/drives", { headers: authHeaders({}) });
    list.innerHTML = r.drives.length ? "" : "<li class=\"dim\">no open drive</li>";
    for (const d of r.drives) {
      const li = document.createElement("li");
      const a = document.createElement("a");
      a.textContent = d.drive_id;
      a.dataset.drive = d.drive_id;
      a.addEventListener("click", () => watchDrive(d.drive_id));
      li.append(a, ` · ${fmtCount(d.frames)} frames` + (d.location ? ` · ${d.location}` : ""));
      list.appendChild(li);
    }
  } catch (e) {
    list.innerHTML = "";
    setStatus(`drives: ${e.message}`, true);
  }
}

// ---- modes ----------------------------------------------------------------------------------
async function openBatchFrame(token) {
  setStatus(`loading ${token}…`);
  const f = await getJSON(`/api/batch/frame/${encodeURIComponent(token)}`);
  await showFrame(f, f.camera ? `/api/batch/camera/${encodeURIComponent(token)}` : null);
  setStatus(`${token}: ${f.elements.length} elements` + (f.camera ? "" : " (dataset not available: no camera / LiDAR)"));
}

async function startBatch() {
  $("batch").hidden = false;
  const b = await getJSON("/api/batch");
  $("batch-info").textContent = `${b.out}: ${b.scenes.length} scene(s)` + (b.dataset ? "" : ` — dataset not available (${b.dataset_error || "?"})`);
  const list = $("scene-list");
  list.innerHTML = "";
  for (const s of b.scenes) {
    const li = document.createElement("li");
    li.innerHTML = `<div class="scene-name">${esc(s.name)}</div><div class="frames"></div>`;
    if (s.stitched) {
      const a = document.createElement("a");
      a.className = "scene-map";
      a.textContent = "scene map";
      a.addEventListener("click", () => showScene(s.name).catch((e) => setStatus(e.message, true)));
      li.querySelector(".scene-name").append(" ", a);
    }
    s.frames.forEach((tok, i) => {
      const a = document.createElement("a");
      a.textContent = String(i + 1);
      a.title = tok;
      a.dataset.token = tok;
      a.addEventListener("click", () => openBatchFrame(tok).catch((e) => setStatus(e.message, true)));
      li.querySelector(".frames").appendChild(a);
    });
    list.appendChild(li);
  }
  setStatus(`${b.scenes.length} scene(s), ${b.scenes.reduce((n, s) => n + s.frames.length, 0)} frames`);
  if (b.scenes.length) {
    const first = b.scenes[0];
    if (first.stitched) await showScene(first.name);
    else if (first.frames.length) await openBatchFrame(first.frames[0]);
  }
}

function fileB64(file) {
  return new Promise((resolve, reject) => {
    const r = new FileReader();
    r.onload = () => resolve(String(r.result).split(",", 2)[1] || "");
    r.onerror = () => reject(new Error(`cannot read ${file.name}`));
    r.readAsDataURL(file);
  });
}

function authHeaders(headers) {
  const token = $("in-token").value.trim();
  if (token) headers.Authorization = `Bearer ${token}`;
  return headers;
}

async function mapRequest(body) {
  const headers = authHeaders({ "Content-Type": "application/json" });
  return getJSON("/v1/map/json?view=true", { method: "POST", headers, body: JSON.stringify(body) });
}

function frameFromResponse(r, gt) {
  const v = r.view || {};
  return { token: r.token, scene: v.scene, grid: v.grid, calibration: v.calibration, points_dm: v.points_dm || [],
    elements: r.elements, gt: gt || null, timings_ms: r.timings_ms, warnings: r.warnings };
}

async function submitUpload(ev) {
  ev.preventDefault();
  const img = $("in-image").files[0], pts = $("in-points").files[0];
  if (!img) { setStatus("image: choose the camera image (JPEG or PNG)", true); return; }
  if (!pts) { setStatus("points: choose the LiDAR file (.pcd.bin or .npy)", true); return; }
  let calibText = $("in-calib").value.trim();
  if ($("in-calib-file").files[0]) calibText = await $("in-calib-file").files[0].text();
  let calibration;
  try { calibration = JSON.parse(calibText); } catch (e) { setStatus("calibration: expected a JSON object", true); return; }
  $("btn-map").disabled = true;
  setStatus("mapping…");
  try {
    const body = { image_b64: await fileB64(img), points_b64: await fileB64(pts),
      points_format: pts.name.endsWith(".npy") ? "npy" : "pcd.bin", calibration };
    const r = await mapRequest(body);
    await showFrame(frameFromResponse(r, null), URL.createObjectURL(img));
    setStatus(`${r.elements.length} elements in ${Object.values(r.timings_ms).reduce((a, b) => a + b, 0).toFixed(0)} ms (server)`);
  } catch (e) {
    setStatus(e.message, true);
  } finally {
    $("btn-map").disabled = false;
  }
}

async function loadExample() {
  // behind the token where the server has one (it names the bundled model's file and sha256)
  return getJSON("example.json", { headers: authHeaders({}) });
}

async function sendExample() {
  $("btn-example").disabled = true;
  setStatus("sending the example frame to the model…");
  try {
    const ex = await loadExample();
    const r = await mapRequest(ex.request);
    await showFrame(frameFromResponse(r, ex.gt), `data:image/jpeg;base64,${ex.request.image_b64}`);
    setStatus(`example frame: ${r.elements.length} elements from the served model (GT: the simulator's map)`);
  } catch (e) {
    setStatus(e.message, true);
  } finally {
    $("btn-example").disabled = false;
  }
}

async function showDemo() {
  const ex = await loadExample();
  const f = Object.assign({}, ex.view, { elements: ex.response.elements, gt: ex.gt, timings_ms: ex.response.timings_ms,
    warnings: ex.response.warnings, token: ex.view.token });
  await showFrame(f, `data:image/jpeg;base64,${ex.request.image_b64}`);
  setStatus(`bundled example: ${ex.response.elements.length} elements predicted by ${ex.model}, GT from the simulator`);
}

function redraw() {
  if (!$("frame-view").hidden) drawFrame();
  if (!$("scene-view").hidden && state.scene) drawScene();
  if (!$("drive-view").hidden) drawDrive();
}

async function main() {
  $("tg-gt").addEventListener("change", (ev) => { state.show.gt = ev.target.checked; redraw(); });
  $("tg-lidar").addEventListener("change", (ev) => { state.show.lidar = ev.target.checked; redraw(); });
  $("tg-ego").addEventListener("change", (ev) => { state.show.ego = ev.target.checked; redraw(); });
  sceneInteraction();
  const params = new URLSearchParams(location.search);
  let cfg = { mode: "static", classes: {} };
  try { cfg = await getJSON("/api/viewer"); } catch (e) { /* a plain file server: the demo only */ }
  state.mode = cfg.mode;
  state.classes = cfg.classes || {};
  if (cfg.ego) state.ego = cfg.ego;
  classToggles();
  document.body.dataset.mode = state.mode;
  if (state.mode === "service") {
    $("upload").hidden = false;
    $("upload-form").addEventListener("submit", (ev) => submitUpload(ev));
    $("btn-example").addEventListener("click", () => sendExample());
    setStatus(cfg.model ? `service ready · model ${cfg.model}` : "service (model loading…)");
    if (cfg.drives) {
      $("drives").hidden = false;
      $("btn-watch").addEventListener("click", () => watchDrive($("in-drive").value));
      $("in-drive").addEventListener("keydown", (ev) => { if (ev.key === "Enter") watchDrive($("in-drive").value); });
      $("btn-drives").addEventListener("click", () => listDrives());
      $("tg-latest").addEventListener("change", (ev) => { state.show.latest = ev.target.checked; redraw(); });
      if (!cfg.auth) await listDrives(); // (with a token: after it is entered, "List drives")
    }
  }
  if (params.get("demo") === "1") await showDemo();
  else if (state.mode === "service" && params.get("drive")) watchDrive(params.get("drive"));
  else if (state.mode === "batch") await startBatch();
  document.body.dataset.ready = "1";
}

main().catch((e) => { setStatus(e.message, true); document.body.dataset.ready = "1"; });

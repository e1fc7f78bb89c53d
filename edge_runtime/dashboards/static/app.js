// The crew page: polls /state.json twice a second and draws it. No framework, no build, no CDN.
"use strict";
const NEAR_M = 20;          // as the preview draws them: nearer is red
const STALE_S = 3;          // no detections for this long: the banner says so, whatever status says
const CELL_COLOURS = ["#7a7a7a", "#1e90ff", "#e02020"];  // unknown, free, occupied
let previewSeq = -1;

function text(tag, value, cls) {
  const el = document.createElement(tag);
  el.textContent = value;
  if (cls) el.className = cls;
  return el;
}

function showHealth(state) {
  const banner = document.getElementById("health");
  const status = state.status;
  const det = state.detections;
  const ageS = det ? (state.server_wall_ns - det.arrival_wall_ns) / 1e9 : null;
  let health = status ? status.health : "none";
  if (det === null || ageS > STALE_S) health = det === null ? "none" : "stale";
  banner.className = "health health-" + health;
  banner.dataset.health = health;
  const words = {ok: "OK", degraded: "DEGRADED", failed: "FAILED", none: "NO DATA", stale: "NO DATA"};
  document.getElementById("health-word").textContent = words[health] || health.toUpperCase();
  document.getElementById("vessel").textContent = state.vessel ? "vessel " + state.vessel : "";
  document.getElementById("age").textContent = ageS === null ? "" : "detections " + ageS.toFixed(1) + " s old";
  const reasons = document.getElementById("reasons");
  reasons.replaceChildren(...(status ? status.degraded : []).map(r => text("li", r)));
  if (health === "stale") reasons.prepend(text("li", "no detections for " + ageS.toFixed(0) + " s"));
}

function showDetections(det) {
  const table = document.getElementById("detections");
  const body = table.querySelector("tbody");
  if (!det) { body.replaceChildren(); table.dataset.seq = ""; return; }
  table.dataset.seq = String(det.seq);
  body.replaceChildren(...det.detections.map(d => {
    const row = document.createElement("tr");
    row.className = "detection";
    row.dataset.cls = d.class_name;
    row.dataset.score = d.score.toFixed(2);
    row.dataset.range = d.range_m === null ? "" : d.range_m.toFixed(1);
    const near = d.range_m !== null && d.range_m < NEAR_M;
    row.append(text("td", d.class_name), text("td", d.score.toFixed(2)),
               text("td", d.range_m === null ? "?" : d.range_m.toFixed(1) + " m", near ? "near" : ""),
               text("td", d.bearing_deg === null ? "" : d.bearing_deg.toFixed(0) + "\u00b0"),
               text("td", d.range_source));
    return row;
  }));
}

function showGrid(grid, det) {
  const canvas = document.getElementById("grid");
  const ctx = canvas.getContext("2d");
  if (!grid) return;
  const cells = Uint8Array.from(atob(grid.cells_b64), c => c.charCodeAt(0));
  canvas.width = grid.cols;
  canvas.height = grid.rows;
  canvas.dataset.seq = String(grid.seq);
  const image = ctx.createImageData(grid.cols, grid.rows);
  const rgb = CELL_COLOURS.map(h => [1, 3, 5].map(i => parseInt(h.substr(i, 2), 16)));
  for (let r = 0; r < grid.rows; r++) {
    for (let c = 0; c < grid.cols; c++) {
      const colour = rgb[cells[r * grid.cols + c]] || rgb[0];
      const o = ((grid.rows - 1 - r) * grid.cols + c) * 4;  // row 0 (nearest) at the bottom: bow up
      image.data.set([colour[0], colour[1], colour[2], 255], o);
    }
  }
  ctx.putImageData(image, 0, 0);
  if (!det) return;
  const dot = Math.max(2, grid.cols / 60);
  ctx.font = Math.max(8, grid.cols / 22) + "px sans-serif";
  for (const d of det.detections) {
    if (!d.position_body_m) continue;
    const [x, y] = d.position_body_m;
    const px = (y - grid.y_min) / grid.cell_m, py = grid.rows - (x - grid.x_min) / grid.cell_m;
    ctx.fillStyle = "#000";
    ctx.fillRect(px - dot - 1, py - dot - 1, 2 * dot + 2, 2 * dot + 2);
    ctx.fillStyle = d.range_m !== null && d.range_m < NEAR_M ? "#ff2020" : "#ffc400";
    ctx.fillRect(px - dot, py - dot, 2 * dot, 2 * dot);
    ctx.fillStyle = "#000";
    ctx.fillText(d.class_name + " " + d.range_m.toFixed(0) + " m", px + dot + 1, py);
  }
  ctx.fillStyle = "#000";  // the vessel, bottom centre
  const vx = (0 - grid.y_min) / grid.cell_m;
  ctx.beginPath(); ctx.moveTo(vx, grid.rows - 1); ctx.lineTo(vx - dot * 2, grid.rows + dot * 2);
  ctx.lineTo(vx + dot * 2, grid.rows + dot * 2); ctx.fill();
}

function showNumbers(state) {
  const list = document.getElementById("numbers");
  const items = [];
  const det = state.detections;
  if (det && det.latency_ms.total !== undefined) items.push(["latency", det.latency_ms.total.toFixed(0) + " ms"]);
  const comps = state.status ? state.status.components : {};
  for (const [name, c] of Object.entries(comps)) {
    const rates = Object.entries(c.rates_hz).map(([k, v]) => k + " " + v.toFixed(1) + " Hz").join(", ");
    items.push([name, c.state + (rates ? " \u2013 " + rates : "")]);
  }
  list.replaceChildren(...items.flatMap(([k, v]) => [text("dt", k), text("dd", v)]));
}

async function refresh() {
  try {
    const response = await fetch("/state.json", {cache: "no-store"});
    const state = await response.json();
    showHealth(state);
    showDetections(state.detections);
    showGrid(state.grid, state.detections);
    showNumbers(state);
    if (state.preview_seq !== previewSeq && state.preview_seq > 0) {
      previewSeq = state.preview_seq;
      document.getElementById("preview").src = "/preview.jpg?seq=" + previewSeq;
    }
    document.body.dataset.updated = String(state.server_wall_ns);
  } catch (error) {
    const banner = document.getElementById("health");
    banner.className = "health health-none";
    banner.dataset.health = "none";
    document.getElementById("health-word").textContent = "NO CONNECTION";
  }
}

refresh();
setInterval(refresh, 500);

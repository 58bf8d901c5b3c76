/* marloc operator console. Plain JavaScript, no dependency, no external request.
 *
 * It reads only documented endpoints of this same origin:
 *   GET /v1/admin/coverage, GET /v1/admin/traffic, GET /v1/admin/traffic/{batch_id}, GET /v1/admin/operations,
 *   POST /v1/admin/imports/mapillary, DELETE /v1/admin/imports/{job_id}
 * with the admin key entered in the login form, kept in sessionStorage (this tab only).
 * Plots are in a local ENU frame (x east, y north, metres) at the chosen area's centre; WGS84 geodesy below.
 */
"use strict";

const KEY_NAME = "marloc.adminKey";
const state = { tab: "coverage", coverage: null, area: null, selectedRef: null, batch: null, timer: null };

// ------------------------------------------------------------------------------------------------ geodesy (WGS84)
const A = 6378137.0, F = 1 / 298.257223563, E2 = F * (2 - F);
const rad = (d) => (d * Math.PI) / 180;
function ecef(lat, lon, h) {
  const la = rad(lat), lo = rad(lon), n = A / Math.sqrt(1 - E2 * Math.sin(la) ** 2);
  return [(n + h) * Math.cos(la) * Math.cos(lo), (n + h) * Math.cos(la) * Math.sin(lo), (n * (1 - E2) + h) * Math.sin(la)];
}
/** [east, north, up] metres of (lat, lon, h) in the ENU frame at origin {lat, lon, h}. */
function enu(origin, lat, lon, h) {
  const p = ecef(lat, lon, h ?? origin.h), p0 = ecef(origin.lat, origin.lon, origin.h);
  const d = [p[0] - p0[0], p[1] - p0[1], p[2] - p0[2]];
  const la = rad(origin.lat), lo = rad(origin.lon);
  const sl = Math.sin(la), cl = Math.cos(la), so = Math.sin(lo), co = Math.cos(lo);
  return [-so * d[0] + co * d[1], -sl * co * d[0] - sl * so * d[1] + cl * d[2], cl * co * d[0] + cl * so * d[1] + sl * d[2]];
}

// ------------------------------------------------------------------------------------------------ HTTP
function key() { return sessionStorage.getItem(KEY_NAME); }

class ApiError extends Error {
  constructor(status, problem) {
    super(`${status} ${problem.title || ""}: ${problem.detail || ""}`);
    this.status = status; this.problem = problem;
  }
}

async function api(method, path, body, withKey) {
  const headers = { Accept: "application/json" };
  const k = withKey ?? key();
  if (k) headers.Authorization = `Bearer ${k}`;
  if (body !== undefined) headers["Content-Type"] = "application/json";
  const r = await fetch(path, { method, headers, body: body === undefined ? undefined : JSON.stringify(body) });
  const text = await r.text();
  let data = null;
  try { data = text ? JSON.parse(text) : null; } catch (e) { data = { detail: text.slice(0, 300) }; }
  if (!r.ok) {
    if (r.status === 401 && k === key()) logout("The service no longer accepts this key (401).");
    throw new ApiError(r.status, data || {});
  }
  return data;
}

// ------------------------------------------------------------------------------------------------ small DOM helpers
const $ = (sel) => document.querySelector(sel);
function el(tag, attrs = {}, ...children) {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) {
    if (k === "class") e.className = v; else if (k.startsWith("on")) e.addEventListener(k.slice(2), v);
    else if (v !== undefined && v !== null) e.setAttribute(k, v);
  }
  for (const c of children) e.append(c instanceof Node ? c : document.createTextNode(String(c)));
  return e;
}
const SVGNS = "http://www.w3.org/2000/svg";
function sv(tag, attrs = {}, text) {
  const e = document.createElementNS(SVGNS, tag);
  for (const [k, v] of Object.entries(attrs)) if (v !== undefined && v !== null) e.setAttribute(k, v);
  if (text !== undefined) e.textContent = text;
  return e;
}
const fmtTime = (t) => new Date(t * 1000).toLocaleTimeString([], { hour12: false });
const fmtS = (s) => (s == null ? "–" : s < 1 ? `${(s * 1000).toFixed(0)} ms` : `${s.toFixed(2)} s`);
function status(msg) { $("#status-line").textContent = msg; }

// ------------------------------------------------------------------------------------------------ login
async function login(candidate) {
  const err = $("#login-error");
  err.hidden = true;
  try {
    await api("GET", "/v1/admin/operations", undefined, candidate);
  } catch (e) {
    err.textContent = e instanceof ApiError
      ? (e.status === 401 ? "Wrong key: the service does not know it (401)."
        : e.status === 403 ? "This key is not an admin key (403): the console needs an admin key."
          : `The service answered ${e.message}`)
      : `Cannot reach the service: ${e.message}`;
    err.hidden = false;
    return false;
  }
  sessionStorage.setItem(KEY_NAME, candidate);
  showApp();
  return true;
}

function logout(message) {
  sessionStorage.removeItem(KEY_NAME);
  clearInterval(state.timer);
  $("#tabs").hidden = true; $("#who").hidden = true;
  document.querySelectorAll("section.tab").forEach((s) => { s.hidden = true; });
  $("#login").hidden = false;
  if (message) { $("#login-error").textContent = message; $("#login-error").hidden = false; }
}

function showApp() {
  $("#login").hidden = true; $("#tabs").hidden = false; $("#who").hidden = false;
  $("#who-text").textContent = "admin key held for this tab";
  switchTab(state.tab);
  clearInterval(state.timer);
  state.timer = setInterval(() => refresh(false), 5000);
}

function switchTab(name) {
  state.tab = name;
  document.querySelectorAll("nav button").forEach((b) => b.classList.toggle("active", b.dataset.tab === name));
  document.querySelectorAll("section.tab").forEach((s) => { s.hidden = s.id !== name; });
  refresh(true);
}

async function refresh(full) {
  try {
    if (state.tab === "coverage") await loadCoverage(full);
    else if (state.tab === "traffic") await loadTraffic();
    else await loadOperations();
    status(`updated ${new Date().toLocaleTimeString([], { hour12: false })}`);
  } catch (e) {
    status(`error: ${e.message}`);
  }
}

// ------------------------------------------------------------------------------------------------ plot
/** A local ENU plot: fits the given points (metres), draws a grid, optional tiles; returns a mapper. */
function makePlot(svg, origin, pointsEN, tile) {
  svg.replaceChildren();
  const W = 800, H = 600, pad = 40;
  let xs = pointsEN.map((p) => p[0]), ys = pointsEN.map((p) => p[1]);
  if (!xs.length) { xs = [0]; ys = [0]; }
  let minX = Math.min(...xs), maxX = Math.max(...xs), minY = Math.min(...ys), maxY = Math.max(...ys);
  const span = Math.max(maxX - minX, maxY - minY, 2) * 1.2;
  const cx = (minX + maxX) / 2, cy = (minY + maxY) / 2;
  const scale = Math.min(W - 2 * pad, H - 2 * pad) / span;
  const X = (e) => W / 2 + (e - cx) * scale, Y = (n) => H / 2 - (n - cy) * scale;
  const inv = (px, py) => [cx + (px - W / 2) / scale, cy - (py - H / 2) / scale];
  if (tile && tile.template) drawTiles(svg, origin, tile, X, Y, inv, W, H);
  const step = niceStep(span / 8);
  const [e0, n1] = inv(0, 0), [e1, n0] = inv(W, H);
  for (let e = Math.ceil(e0 / step) * step; e <= e1; e += step) {
    svg.append(sv("line", { class: "grid", x1: X(e), x2: X(e), y1: 0, y2: H }));
    svg.append(sv("text", { class: "axis-label", x: X(e) + 2, y: H - 4 }, `${+e.toFixed(2)} m E`));
  }
  for (let n = Math.ceil(n0 / step) * step; n <= n1; n += step) {
    svg.append(sv("line", { class: "grid", x1: 0, x2: W, y1: Y(n), y2: Y(n) }));
    svg.append(sv("text", { class: "axis-label", x: 2, y: Y(n) - 2 }, `${+n.toFixed(2)} m N`));
  }
  svg.append(sv("text", { class: "axis-label", x: W - 330, y: 14 },
    `ENU at ${origin.lat.toFixed(6)}, ${origin.lon.toFixed(6)} (x east, y north)`));
  return { X, Y, scale, step };
}

function niceStep(x) {
  const p = 10 ** Math.floor(Math.log10(x)), m = x / p;
  return (m < 1.5 ? 1 : m < 3.5 ? 2 : m < 7.5 ? 5 : 10) * p;
}

/** Slippy-map tiles (Web Mercator, {z}/{x}/{y}) under the plot, only when the operator configured a template. */
function drawTiles(svg, origin, tile, X, Y, inv, W, H) {
  const ll = ([e, n]) => {  // small-area inverse of enu(): good to millimetres over a few km
    const lat = origin.lat + (n / 6378137) * (180 / Math.PI);
    const lon = origin.lon + (e / (6378137 * Math.cos(rad(origin.lat)))) * (180 / Math.PI);
    return [lat, lon];
  };
  const [latN, lonW] = ll(inv(0, 0)), [latS, lonE] = ll(inv(W, H));
  const mpp = (lonE - lonW) / W;  // degrees per pixel
  let z = Math.round(Math.log2(360 / (256 * mpp)));
  z = Math.max(0, Math.min(tile.max_zoom ?? 19, z));
  const n = 2 ** z;
  const tx = (lon) => ((lon + 180) / 360) * n;
  const ty = (lat) => ((1 - Math.log(Math.tan(rad(lat)) + 1 / Math.cos(rad(lat))) / Math.PI) / 2) * n;
  const tlon = (x) => (x / n) * 360 - 180;
  const tlat = (y) => (Math.atan(Math.sinh(Math.PI * (1 - (2 * y) / n))) * 180) / Math.PI;
  const g = sv("g", { class: "tiles", opacity: 0.85 });
  for (let x = Math.floor(tx(lonW)); x <= Math.floor(tx(lonE)); x++) {
    for (let y = Math.floor(ty(latN)); y <= Math.floor(ty(latS)); y++) {
      const a = enu(origin, tlat(y), tlon(x), origin.h), b = enu(origin, tlat(y + 1), tlon(x + 1), origin.h);
      const href = tile.template.replace("{z}", z).replace("{x}", x).replace("{y}", y);
      g.append(sv("image", { href, x: X(a[0]), y: Y(a[1]), width: X(b[0]) - X(a[0]), height: Y(b[1]) - Y(a[1]),
        preserveAspectRatio: "none" }));
    }
  }
  svg.append(g);
  if (tile.attribution) svg.append(sv("text", { class: "axis-label", x: 4, y: 14 }, tile.attribution));
}

function drawReferences(svg, plot, origin, refs, opts = {}) {
  const len = Math.max(18, 0.6 * plot.step * plot.scale);
  for (const r of refs) {
    const [e, n] = enu(origin, r.lat, r.lon, r.h);
    const x = plot.X(e), y = plot.Y(n);
    const v = r.view_enu || [0, 0, 0], vn = Math.hypot(v[0], v[1]) || 1;
    svg.append(sv("line", { class: "view", x1: x, y1: y, x2: x + (len * v[0]) / vn, y2: y - (len * v[1]) / vn }));
    const used = opts.used && opts.used.has(r.id);
    const sh = r.position_sigma_m ? Math.hypot(r.position_sigma_m[0], r.position_sigma_m[1]) : 0;
    if (sh * plot.scale > 2) {  // the stated horizontal 1-sigma, drawn to scale where it is visible
      svg.append(sv("circle", { class: "sigma", cx: x, cy: y, r: sh * plot.scale }));
    }
    const c = sv("circle", { class: `ref${used ? " used" : ""}`, cx: x, cy: y, r: used ? 7 : 5,
      "data-ref-id": r.id });
    c.append(sv("title", {}, refTitle(r)));
    if (opts.onSelect) {
      c.addEventListener("mouseenter", () => opts.onSelect(r, c, false));
      c.addEventListener("click", () => opts.onSelect(r, c, true));
    }
    svg.append(c);
  }
}

function refTitle(r) {
  const a = r.attribution || {};
  return `${r.source}:${r.source_id}\n${a.creator || "unknown creator"}${a.license ? ` · ${a.license}` : ""}` +
    `\nstated σ ${sigmaText(r.position_sigma_m, "m")} / ${sigmaText(r.orientation_sigma_deg, "°")}`;
}

function sigmaText(s, unit) {
  // a stated per-axis 1-sigma [east, north, up]; one number when the axes agree
  if (!s) return "not stated";
  const v = s.map((x) => +x.toPrecision(3));
  return (v.every((x) => x === v[0]) ? `${v[0]}` : `[${v.join(", ")}]`) + ` ${unit}`;
}

// ------------------------------------------------------------------------------------------------ coverage
async function loadCoverage(full) {
  if (!full && state.coverage) return;  // the coverage does not change every 5 s; refresh on tab switch
  const q = state.area ? `?lat=${state.area.lat}&lon=${state.area.lon}` : "";
  const cov = await api("GET", `/v1/admin/coverage${q}`);
  state.coverage = cov;
  $("#ref-count").textContent = cov.total;
  const areas = $("#areas tbody");
  areas.replaceChildren(...cov.areas.map((a) => {
    const tr = el("tr", { onclick: () => { state.area = a; loadCoverage(true); } },
      el("td", {}, `${a.lat.toFixed(5)}, ${a.lon.toFixed(5)}`), el("td", {}, a.count));
    if (Math.abs(a.lat - cov.origin.lat) < 1e-9 && Math.abs(a.lon - cov.origin.lon) < 1e-9) tr.className = "selected";
    return tr;
  }));
  $("#sources tbody").replaceChildren(...cov.sources.map((s) => el("tr", {}, el("td", {}, s.source), el("td", {}, s.count))));
  drawCoverage($("#plot"), cov, null);
  $("#coverage-title").textContent = cov.references.length
    ? `${cov.references.length} references within ${cov.radius_m} m of the area centre`
    : "No references yet: ingest some (e.g. `marloc demo`) or start an import in Operations.";
  $("#plot-hint").textContent = cov.truncated ? `Showing the first ${cov.references.length} references.` : "";
}

function drawCoverage(svg, cov, batch) {
  const origin = cov.origin;
  const pts = cov.references.map((r) => enu(origin, r.lat, r.lon, r.h));
  const frames = batch ? batch.frames.filter((f) => f.position) : [];
  for (const f of frames) pts.push(enu(origin, f.position.lat, f.position.lon, f.position.h));
  const plot = makePlot(svg, origin, pts, cov.tiles);
  const used = batch ? new Set((batch.references_used || []).map((r) => r.id)) : null;
  drawReferences(svg, plot, origin, cov.references, { used, onSelect: batch ? null : selectRef });
  if (batch) {
    const xy = frames.map((f) => { const p = enu(origin, f.position.lat, f.position.lon, f.position.h); return [plot.X(p[0]), plot.Y(p[1])]; });
    if (xy.length > 1) svg.append(sv("polyline", { class: "track", points: xy.map((p) => p.join(",")).join(" ") }));
    frames.forEach((f, i) => {
      const [x, y] = xy[i];
      const shape = f.status === "localized"
        ? sv("circle", { class: "frame-loc", cx: x, cy: y, r: 6, "data-frame": f.image_id, "data-status": f.status })
        : sv("rect", { class: "frame-prop", x: x - 5, y: y - 5, width: 10, height: 10, "data-frame": f.image_id,
          "data-status": f.status });
      shape.append(sv("title", {}, `${f.image_id}: ${f.status}${f.num_inliers ? `, ${f.num_inliers} inliers` : ""}`));
      svg.append(shape);
    });
  }
}

function selectRef(r, node, sticky) {
  if (!sticky && state.selectedRef) return;  // a clicked reference stays until another click
  if (sticky) {
    document.querySelectorAll("#plot circle.selected").forEach((c) => c.classList.remove("selected"));
    node.classList.add("selected");
    state.selectedRef = r;
  }
  const a = r.attribution || {};
  const rows = [["id", r.id], ["source", `${r.source}: ${r.source_id}`], ["creator", a.creator], ["licence", a.license],
    ["attribution notes", a.notes], ["captured", r.captured_at ? new Date(r.captured_at * 1000).toISOString() : null],
    ["position", `${r.lat.toFixed(7)}, ${r.lon.toFixed(7)}, h ${r.h.toFixed(2)} m`],
    ["ENU (m)", r.enu ? r.enu.map((v) => v.toFixed(2)).join(", ") : null],
    ["stated σ position (E, N, U)", sigmaText(r.position_sigma_m, "m")],
    ["stated σ orientation (E, N, U)", sigmaText(r.orientation_sigma_deg, "°")],
    ["capture", r.capture_id],
    ["registered: refined σ (E, N, U)", r.refined_position_sigma_m ? sigmaText(r.refined_position_sigma_m, "m") : null]];
  $("#ref-detail").replaceChildren(el("table", {}, el("tbody", {}, ...rows.filter(([, v]) => v)
    .map(([k, v]) => el("tr", {}, el("th", {}, k), el("td", {}, v))))));
}

// ------------------------------------------------------------------------------------------------ traffic
async function loadTraffic() {
  const t = await api("GET", "/v1/admin/traffic?limit=100");
  const body = $("#batches tbody");
  if (!t.batches.length) {
    body.replaceChildren(el("tr", {}, el("td", { colspan: 9 }, "No batches yet (run `marloc demo`).")));
    return;
  }
  body.replaceChildren(...t.batches.map((b) => {
    const reasons = Object.entries(b.failed_reasons || {}).map(([k, v]) => `${k} ×${v}`).join(", ");
    const stages = Object.entries(b.timings || {}).filter(([k]) => k !== "total")
      .sort((x, y) => y[1] - x[1]).slice(0, 3).map(([k, v]) => `${k} ${fmtS(v)}`).join(", ");
    const tr = el("tr", { "data-batch-id": b.batch_id, onclick: () => openBatch(b.batch_id) },
      el("td", {}, fmtTime(b.time)), el("td", {}, b.identity || "–"), el("td", {}, b.device_id || "–"),
      el("td", {}, b.query_id || "–"),
      el("td", { class: "status-localized" }, b.counts.localized), el("td", { class: "status-propagated" }, b.counts.propagated),
      el("td", { class: b.counts.failed ? "status-failed" : "" },
        `${b.counts.failed}${reasons ? ` (${reasons})` : ""}${b.http_status !== 200 ? ` HTTP ${b.http_status} ${b.reason || ""}` : ""}`),
      el("td", {}, fmtS(b.latency_s)), el("td", {}, stages));
    if (state.batch && state.batch.batch_id === b.batch_id) tr.className = "selected";
    return tr;
  }));
}

async function openBatch(batchId) {
  const b = await api("GET", `/v1/admin/traffic/${encodeURIComponent(batchId)}`);
  state.batch = b;
  document.querySelectorAll("#batches tbody tr").forEach((tr) => tr.classList.toggle("selected", tr.dataset.batchId === batchId));
  const framesWithPos = b.frames.filter((f) => f.position);
  const centre = b.enu_origin || (framesWithPos[0] && framesWithPos[0].position);
  const q = centre ? `?lat=${centre.lat}&lon=${centre.lon}` : "";
  const cov = await api("GET", `/v1/admin/coverage${q}`);
  $("#batch-detail").hidden = false;
  $("#batch-title").textContent = `Batch ${b.query_id || b.batch_id} · ${b.identity} · ${b.device_id || "no device"} · `
    + `${b.counts.localized} localized, ${b.counts.propagated} propagated, ${b.counts.failed} failed · ${fmtS(b.latency_s)}`;
  drawCoverage($("#batch-plot"), cov, b);
  $("#batch-frames tbody").replaceChildren(...b.frames.map((f) => el("tr", { "data-frame": f.image_id },
    el("td", { title: f.image_id, class: "nowrap" }, String(f.image_id).split("/").pop()),
    el("td", { class: `status-${f.status === "localized" || f.status === "propagated" ? f.status : "failed"}` },
      f.status, f.reason && f.reason !== f.status ? el("span", { class: "reason" }, f.reason) : ""),
    el("td", { class: "nowrap" }, f.num_inliers ?? 0),
    el("td", { class: "nowrap" }, f.accuracy && f.accuracy.position_m != null ? (100 * f.accuracy.position_m).toFixed(1) : "–"))));
  $("#batch-refs").replaceChildren(...(b.references_used || []).map((r) =>
    el("li", {}, `${r.source_id || r.id}${r.num_inliers != null ? ` · ${r.num_inliers} inliers` : ""}`)));
  $("#batch-timings tbody").replaceChildren(...Object.entries(b.timings || {}).map(([k, v]) =>
    el("tr", {}, el("th", {}, k), el("td", {}, fmtS(v)))));
}

// ------------------------------------------------------------------------------------------------ operations
async function loadOperations() {
  const o = await api("GET", "/v1/admin/operations");
  const w = o.workers, qd = o.queue;
  const rows = [["workers (alive / configured)", `${w.alive} / ${w.configured}`], ["busy workers", w.busy],
    ["queue depth / capacity", `${qd.depth} / ${qd.capacity}`], ["state backend", o.state_backend],
    ["recent-batch buffer", `${o.recent_batches.count} / ${o.recent_batches.maxlen}`], ["config hash", o.config_hash]];
  $("#workers tbody").replaceChildren(...rows.map(([k, v]) => el("tr", {}, el("th", {}, k), el("td", {}, v))));
  $("#config").textContent = JSON.stringify(o.config, null, 1);
  const h = o.last_hour;
  $("#hour-summary").textContent = h.batches
    ? `${h.batches} batches, ${h.frames} frames, localized ratio ${(100 * h.localized_ratio).toFixed(1)} %, latency p50 ${fmtS(h.latency_s.p50)}, p90 ${fmtS(h.latency_s.p90)}, p99 ${fmtS(h.latency_s.p99)} (${h.source})`
    : `No batches in the last hour (${h.source}).`;
  drawChart($("#hour-chart"), h);
  const imports = $("#imports tbody");
  imports.replaceChildren(...(o.imports.length ? o.imports.map(importRow)
    : [el("tr", {}, el("td", { colspan: 5 }, "No import jobs."))]));
}

function importRow(j) {
  const p = j.progress || {}, total = p.total || 0, done = (p.done || 0) + (p.failed || 0);
  const pct = j.status === "succeeded" ? 100 : total ? Math.min(100, (100 * done) / total) : 0;
  const fill = el("div");
  fill.style.width = `${pct}%`;  // CSSOM, not a style attribute: the page's CSP allows no inline styles
  const bar = el("div", { class: "progress", title: `${done}/${total}` }, fill);
  const running = j.status === "queued" || j.status === "running";
  const cancel = running ? el("button", { type: "button", class: "cancel", onclick: () => cancelImport(j.job_id) }, "Cancel") : "";
  return el("tr", { "data-job-id": j.job_id }, el("td", {}, j.job_id), el("td", { class: "job-status" }, j.status),
    el("td", {}, bar, ` ${p.done || 0} done, ${p.failed || 0} failed of ${total || "?"}`,
      p.message ? el("span", { class: "reason" }, p.message) : ""),
    el("td", {}, fmtTime(j.created_at)), el("td", {}, cancel));
}

async function cancelImport(jobId) {
  try { await api("DELETE", `/v1/admin/imports/${encodeURIComponent(jobId)}`); } catch (e) { $("#import-error").textContent = e.message; }
  await loadOperations();
}

async function startImport(ev) {
  ev.preventDefault();
  $("#import-error").textContent = "";
  const bbox = $("#imp-bbox").value.split(",").map(Number);
  try {
    await api("POST", "/v1/admin/imports/mapillary",
      { bbox, access_token: $("#imp-token").value, limit: Number($("#imp-limit").value) });
    $("#imp-token").value = "";
  } catch (e) { $("#import-error").textContent = e.message; }
  await loadOperations();
}

function drawChart(svg, h) {
  svg.replaceChildren();
  const W = 600, H = 200, L = 40, R = 40, T = 10, B = 24, bins = h.bins || [];
  const n = Math.max(bins.length, 1), bw = (W - L - R) / n;
  const maxLat = Math.max(0.001, ...bins.map((b) => b.p90_s || 0));
  svg.append(sv("line", { class: "grid", x1: L, x2: W - R, y1: H - B, y2: H - B }));
  bins.forEach((b, i) => {
    if (b.batches) svg.append(sv("rect", { class: "bar", x: L + i * bw + 1, width: bw - 2, y: T + (1 - b.localized_ratio) * (H - T - B),
      height: b.localized_ratio * (H - T - B) }, undefined));
  });
  const line = (key, cls) => {
    const pts = bins.map((b, i) => (b.batches ? [L + (i + 0.5) * bw, T + (1 - (b[key] || 0) / maxLat) * (H - T - B)] : null))
      .filter(Boolean);
    if (pts.length > 1) svg.append(sv("polyline", { class: cls, points: pts.map((p) => p.join(",")).join(" ") }));
    for (const [x, y] of pts) svg.append(sv("circle", { class: `${cls}-dot`, cx: x, cy: y, r: 3.5 }));
  };
  line("p50_s", "p50"); line("p90_s", "p90");
  svg.append(sv("text", { class: "axis-label", x: 2, y: T + 8 }, "100 %"));
  svg.append(sv("text", { class: "axis-label", x: W - R + 2, y: T + 8 }, fmtS(maxLat)));
  svg.append(sv("text", { class: "axis-label", x: L, y: H - 6 }, "−60 min"));
  svg.append(sv("text", { class: "axis-label", x: W - R - 24, y: H - 6 }, "now"));
  svg.append(sv("text", { class: "axis-label", x: L + 80, y: H - 6 }, "bars: localized ratio · green: p50 · orange: p90 latency"));
}

// ------------------------------------------------------------------------------------------------ wiring
document.addEventListener("DOMContentLoaded", () => {
  $("#login-form").addEventListener("submit", (ev) => { ev.preventDefault(); login($("#key").value.trim()); });
  $("#logout").addEventListener("click", () => logout());
  document.querySelectorAll("nav button").forEach((b) => b.addEventListener("click", () => switchTab(b.dataset.tab)));
  $("#traffic-refresh").addEventListener("click", () => loadTraffic());
  $("#import-form").addEventListener("submit", startImport);
  if (key()) showApp();
});

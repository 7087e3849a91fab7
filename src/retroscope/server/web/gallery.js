// Gallery: thumbnails filtered by text (name, slide, specimen, stain, notes), type and tag; the capture viewer
// (a zoomable tile view, or the video player) with its numbers, go to position, measure, download, delete,
// and the slide metadata and tags (PATCH /captures/{id}).
"use strict";

const gallery = { page: 1, pageSize: 24, total: 0 };

function galleryQuery() {
  const q = new URLSearchParams({ page_size: String(gallery.pageSize * gallery.page) });
  const text = $("gallery-text").value.trim(), type = $("gallery-type").value, tag = $("gallery-tag").value.trim();
  if (text) q.set("text", text);
  if (type) q.set("type", type);
  if (tag) q.set("tag", tag);
  return q.toString();
}

// a scan cut short (cancelled, stopped, failed): {acquired, tiles}, else null
function scanPartial(c) {
  return (c.type === "scan" && c.params && c.params.workflow === "scan" && (c.params.params || {}).partial) || null;
}

async function loadGallery() {
  const r = await api("GET", "/captures?" + galleryQuery());
  gallery.total = r.total;
  const g = $("gallery"); g.innerHTML = "";
  for (const c of r.items) {
    const a = document.createElement("a"); a.href = `${API}/captures/${c.id}/file`;
    a.title = [c.type, c.name, c.slide && c.slide.slide_id, c.slide && c.slide.specimen].filter(Boolean).join(" · ");
    a.className = "capture"; a.dataset.id = c.id; a.dataset.type = c.type;
    const im = document.createElement("img"); im.loading = "lazy"; im.src = `${API}/captures/${c.id}/preview.jpg?size=160`;
    const lab = document.createElement("span");
    const part = scanPartial(c);
    lab.textContent = (c.type === "video" ? "▶ " : "") + (c.slide && c.slide.slide_id ? c.slide.slide_id : c.type) +
                      (part ? ` · partial ${part.acquired}/${part.tiles}` : "");
    if (part) a.classList.add("partial");
    a.append(im, lab); g.append(a);
    a.addEventListener("click", (e) => { e.preventDefault(); openViewer(c.id); });
  }
  $("gallery-count").textContent = `${r.items.length} of ${r.total}`;
  $("gallery-more").hidden = r.items.length >= r.total;
}
let galleryTimer = null;
["gallery-text", "gallery-tag"].forEach((id) => $(id).addEventListener("input", () => {
  clearTimeout(galleryTimer); gallery.page = 1; galleryTimer = setTimeout(() => loadGallery().catch(() => {}), 300);
}));
$("gallery-type").addEventListener("change", () => { gallery.page = 1; loadGallery().catch(() => {}); });
$("gallery-more").addEventListener("click", () => { gallery.page++; loadGallery().catch(() => {}); });
onTab("gallery", () => loadGallery().catch(() => {}));

// --- the capture viewer ---------------------------------------------------------------------------------
const viewer = { cap: null };
const tileViewer = new TileViewer($("viewer-canvas"));
// the tile view works in the capture's own (level-0) pixels: µm = image px × the capture's µm/px
const viewerUmPerPx = () => viewer.cap && viewer.cap.um_per_px;
const viewerMeasure = new Measure($("viewer-measure-result"), viewerUmPerPx);
tileViewer.umPerPx = viewerUmPerPx;  // its scale bar
state.viewerMeasure = viewerMeasure; state.viewer = viewer; state.tileViewer = tileViewer;
viewerMeasure.redraw = () => tileViewer.requestDraw();
tileViewer.onDraw = (g) => {
  viewerMeasure.draw(g, (x, y) => tileViewer.toScreen(x, y));
  drawArea(g);
  const L = tileViewer.info.levels[tileViewer.level];
  if (!L) return;
  $("viewer-level").textContent = `${(tileViewer.scale * 100).toPrecision(3)} % · level ${tileViewer.level} (1/${L.downsample})`;
};
tileViewer.onTap = (x, y) => {
  if (pointGo.on) { setPointGo(false); const [sx, sy] = toStage([x, y]); goToStage(sx, sy, "the point tapped"); }
  else if (area.on) { area.points.push([x, y]); showArea(); } else if (viewerMeasure.active) viewerMeasure.add(x, y);
};

async function openViewer(id) {
  const c = await api("GET", "/captures/" + id);
  viewer.cap = c; viewerMeasure.toggle(false); $("viewer-measure").classList.remove("active");
  $("viewer").hidden = false; $("viewer-side").scrollTop = 0;
  const video = c.type === "video";
  $("viewer-canvas").hidden = video; $("viewer-zoom").hidden = video; $("viewer-video").hidden = !video;
  $("viewer-measure").disabled = video;
  showViewerInfo(c);
  $("viewer-goto").disabled = c.x_um === null || c.y_um === null;
  $("viewer-area").hidden = !overviewMap(); setArea(false);
  $("viewer-point").hidden = !overviewMap(); setPointGo(false);
  $("viewer-download").href = `${API}/captures/${id}/file`;
  fillMeta(c);
  const folder = c.type === "scan" && c.params && c.params.workflow === "scan" && (c.params.params || {}).folder;
  const part = scanPartial(c);
  $("viewer-stitch").hidden = !folder || !!part; $("viewer-stitch").disabled = false; $("viewer-stitch-msg").textContent = "";
  $("viewer-resume").hidden = !part; $("viewer-resume").disabled = false;
  if (part) $("viewer-stitch-msg").textContent = `partial scan: ${part.acquired} of ${part.tiles} tiles; resume it or delete it`;
  showPlanes(c).catch(() => {});
  if (video) {
    tileViewer.close();
    $("viewer-video").poster = `${API}/captures/${id}/preview.jpg?size=1024`;
    $("viewer-video").src = `${API}/captures/${id}/file`;
  } else {
    $("viewer-video").removeAttribute("src"); $("viewer-video").load();
    await tileViewer.open(id);
  }
}
// a stack: step through its planes (each with its z) beside the fused image (position 0 of the slider)
const planes = { z: [] };
async function showPlanes(c) {
  const box = $("viewer-planes"), slider = $("viewer-plane");
  planes.z = []; box.hidden = true; showPlane(0);
  if (c.type !== "stack" || !(c.files || []).some((f) => f.role === "planes")) return;
  const r = await api("GET", `/captures/${c.id}/planes`);
  if (!viewer.cap || viewer.cap.id !== c.id || !r.planes) return;
  planes.z = r.z_um; slider.max = String(r.planes); slider.value = "0"; box.hidden = false; showPlane(0);
}
function showPlane(k) {
  const img = $("viewer-plane-img"), c = viewer.cap, n = planes.z.length;
  k = Math.max(0, Math.min(n, k)); $("viewer-plane").value = String(k);
  img.hidden = k === 0;  // the fused image's view and its zoom controls step aside while a plane shows
  $("viewer-canvas").style.visibility = $("viewer-zoom").style.visibility = k === 0 ? "" : "hidden";
  if (k > 0) img.src = `${API}/captures/${c.id}/planes/${k - 1}.jpg`;
  $("viewer-plane-label").textContent = k === 0 ? `fused image (${n} planes)`
    : `plane ${k} of ${n} · z ${planes.z[k - 1].toFixed(2)} µm`;
}
$("viewer-plane").addEventListener("input", (e) => showPlane(parseInt(e.target.value, 10)));
$("viewer-plane-prev").addEventListener("click", () => showPlane(parseInt($("viewer-plane").value, 10) - 1));
$("viewer-plane-next").addEventListener("click", () => showPlane(parseInt($("viewer-plane").value, 10) + 1));

function showViewerInfo(c) {
  const f = (v, d = 1) => (v === null || v === undefined ? "—" : v.toFixed(d));
  const lines = [`${c.type} · ${c.name}`, `${c.width} × ${c.height} px${c.planes > 1 ? ` × ${c.planes} planes` : ""}`,
                 `${c.objective || "?"} · ${f(c.um_per_px, 3)} µm/px`, `x ${f(c.x_um)}  y ${f(c.y_um)}  z ${f(c.z_um, 2)} µm`,
                 new Date(c.created).toLocaleString()];
  if (c.type === "video" && c.params) lines.splice(2, 0, `${c.params.frames} frames · ${f(c.params.duration_s)} s`);
  if (c.frame_note) lines.splice(lines.length - 1, 0, `⚠ position of an earlier stage frame (${c.frame_note})`);
  $("viewer-info").innerHTML = "";
  for (const line of lines) { const d = document.createElement("div"); d.textContent = line; $("viewer-info").append(d); }
}
const SLIDE_FIELDS = ["slide_id", "specimen", "stain", "operator", "notes"];
function fillMeta(c) {
  const f = $("viewer-meta").elements, s = c.slide || {};
  f.name.value = c.name || ""; f.tags.value = (c.tags || []).join(", ");
  for (const k of SLIDE_FIELDS) f[k].value = s[k] || "";
  $("viewer-meta").querySelector(".msg").textContent = "";
  showTagChoices();
  if (!SLIDE_FIELDS.some((k) => s[k]) && !(c.tags || []).length) carryOverMeta(c).catch(() => {});
}
// a capture with no slide metadata yet: offer the previous capture's slide (most captures in a row are of one
// slide), filled in but not saved — the operator checks it and saves, so a swapped slide is never mislabelled
async function carryOverMeta(c) {
  const r = await api("GET", "/captures?page_size=50");
  const prev = r.items.find((p) => p.id !== c.id && p.created <= c.created && p.slide && p.slide.slide_id);
  if (!prev || !viewer.cap || viewer.cap.id !== c.id) return;
  const f = $("viewer-meta").elements;
  if (SLIDE_FIELDS.some((k) => f[k].value) || f.tags.value) return;  // the operator is already typing
  for (const k of SLIDE_FIELDS) if (k !== "notes") f[k].value = prev.slide[k] || "";
  f.tags.value = (prev.tags || []).join(", ");
  const msg = $("viewer-meta").querySelector(".msg");
  msg.textContent = `filled from ${prev.name} (slide ${prev.slide.slide_id}): check and Save`; msg.className = "msg";
}
// the tags in use, tappable: one tap adds it to the list (no retyping, no near-duplicate spellings)
async function showTagChoices() {
  const box = $("viewer-tag-choices"); box.innerHTML = "";
  const tags = Object.keys((await api("GET", "/captures?page_size=1")).all_tags || {});
  for (const t of tags) {
    const b = document.createElement("button"); b.type = "button"; b.className = "tag-chip"; b.textContent = t;
    b.addEventListener("click", () => {
      const f = $("viewer-meta").elements.tags, have = f.value.split(",").map((x) => x.trim()).filter(Boolean);
      if (!have.includes(t)) f.value = [...have, t].join(", ");
    });
    box.append(b);
  }
}
$("viewer-meta").addEventListener("submit", async (e) => {
  e.preventDefault();
  const f = e.target.elements, c = viewer.cap, msg = e.target.querySelector(".msg");
  const body = { tags: f.tags.value.split(",").map((t) => t.trim()).filter(Boolean), slide: {} };
  if (f.name.value.trim()) body.name = f.name.value.trim();
  for (const k of SLIDE_FIELDS) body.slide[k] = f[k].value;
  try {
    viewer.cap = await api("PATCH", `/captures/${c.id}`, body);
    fillMeta(viewer.cap); showViewerInfo(viewer.cap);
    msg.textContent = "saved"; msg.className = "msg ok";
    loadGallery().catch(() => {});
  } catch (err) { msg.textContent = err.message; msg.className = "msg bad"; }
});
$("viewer-measure").addEventListener("click", () => {
  viewerMeasure.mode = $("viewer-measure-mode").value;
  viewerMeasure.toggle();
  if (viewerMeasure.active) setArea(false);
  $("viewer-measure").classList.toggle("active", viewerMeasure.active);
});
$("viewer-measure-mode").addEventListener("change", (e) => viewerMeasure.setMode(e.target.value));
$("viewer-zoom-in").addEventListener("click", () => tileViewer.zoomBy(2));  // about the view's centre
$("viewer-zoom-out").addEventListener("click", () => tileViewer.zoomBy(0.5));
$("viewer-fit").addEventListener("click", () => tileViewer.fit());
function closeViewer() { showPlane(0); $("viewer").hidden = true; $("viewer-video").pause(); tileViewer.close(); }
$("viewer-close").addEventListener("click", closeViewer);
$("viewer-delete").addEventListener("click", async () => {
  const c = viewer.cap; if (!c) return;
  const part = scanPartial(c);
  if (!confirm(part ? `Delete the partial scan "${c.name}" and its ${part.acquired} tiles?`
                    : `Delete ${c.type} "${c.name}" and its files?`)) return;
  try { await api("DELETE", `/captures/${c.id}`); closeViewer(); loadGallery().catch(() => {}); log(`deleted ${c.name}`); } catch (e) {}
});
// a job run to its end (its progress shown in the job panel, cancellable there); null if it did not end in time
async function runJob(kind, params, timeoutMs = 300000) {
  const r = await api("POST", "/jobs/" + kind, params);
  showJob({ id: r.id, kind, state: r.state, progress: 0, message: "" });
  const tEnd = Date.now() + timeoutMs;
  while (Date.now() < tEnd) {
    const j = await api("GET", "/jobs/" + r.id);
    if (["completed", "failed", "cancelled"].includes(j.state)) return j;
    await new Promise((res) => setTimeout(res, 300));
  }
  return null;
}
// go to a stage position seen in the viewer, then focus there
async function goToStage(x, y, what) {
  const c = viewer.cap; if (!c) return;
  if (c.frame_note && !confirm(`This position was stored before the stage's frame changed (${c.frame_note}): ` +
                               "the stage may land elsewhere. Go there anyway?")) return;
  // x/y only, then focus there: a stored z may belong to another z frame (Home Z re-zeroes z) and would leave a
  // featureless blur; the autofocus finds the plane from the z in use, which is near it on the same slide.
  // An open-loop stage errs by ~2 % of a long move (tens of µm across a slide at 4x): on a scan, the view where
  // the move ended is found on that scan (re-localization) and a short closed-loop second move corrects the rest
  const body = { x_um: x, y_um: y, relative: false };
  const folder = c.type === "scan" && c.params && (c.params.params || {}).folder;
  try {
    log(`going to ${what}: x ${x.toFixed(1)} y ${y.toFixed(1)} µm, then focusing`);
    closeViewer();
    await queueMove("/stage/move", body); await stageIdle(60000);
    if (folder) {
      const j = await runJob("relocalize", { overview: folder }).catch(() => null);
      // closed loop: a short move still loses a reversal's jitter (±5 steps, tens of µm); the camera checks it
      // where its camera↔stage matrix is measured (a nominal one misreads the view's shift; blank glass cannot be
      // registered: both are left to the open loop)
      const active = state.objectives && state.objectives.items.find((o) => o.active);
      const cameraStage = WIZARDS.find((w) => w.id === "camera_stage");
      const closedLoop = !!(active && cameraStage.done(active));
      if (j && j.state === "completed") {
        await queueMove("/stage/move", { ...body, closed_loop: closedLoop }).catch(() => queueMove("/stage/move", body));
        await stageIdle(60000);
      }
      else log(`the view was not found on the scan (${(j && j.error) || "no answer"}): the stage stays where the move put it`);
    }
    const r = await api("POST", "/jobs/autofocus", jobParams("autofocus"));
    showJob({ id: r.id, kind: "autofocus", state: r.state, progress: 0, message: "" });
  } catch (e) {}
}
$("viewer-goto").addEventListener("click", () => {
  const c = viewer.cap; if (c) goToStage(c.x_um, c.y_um, c.name);
});
// a scan's overview or mosaic: tap a point of it, and the stage brings that point to the centre of the view
const pointGo = { on: false };
state.pointGo = pointGo;
function setPointGo(on) {
  pointGo.on = on; $("viewer-point").classList.toggle("active", on);
  if (on) { setArea(false); if (viewerMeasure.active) { viewerMeasure.toggle(false); $("viewer-measure").classList.remove("active"); } }
  $("viewer-area-msg").textContent = on ? "tap the point to bring to the centre of the live view" : "";
}
$("viewer-point").addEventListener("click", () => setPointGo(!pointGo.on));

// --- scan an area drawn on a scan's overview: two opposite corners (a rectangle) or a polygon's corners, in the
// overview's pixels; its own map (px_to_stage_um, stored with it) turns them into stage positions. The scan job
// covers them at the objective in use, with that objective's acquisition settings (overlap, focus)
const area = { on: false, points: [] };
state.scanArea = area;
function overviewMap() {
  const p = viewer.cap && viewer.cap.params && viewer.cap.params.params;
  return (p && p.px_to_stage_um) || null;
}
function areaCorners() {
  const p = area.points;
  if (p.length !== 2) return p;
  const [[x0, y0], [x1, y1]] = p;
  return [[x0, y0], [x1, y0], [x1, y1], [x0, y1]];
}
function toStage([x, y]) {
  const m = overviewMap();
  return [m[0][0] * x + m[0][1] * y + m[0][2], m[1][0] * x + m[1][1] * y + m[1][2]];
}
function setArea(on) {
  area.on = on; area.points = [];
  if (on && pointGo.on) setPointGo(false);
  $("viewer-area").classList.toggle("active", on);
  if (on && viewerMeasure.active) { viewerMeasure.toggle(false); $("viewer-measure").classList.remove("active"); }
  showArea();
}
function showArea() {
  const msg = $("viewer-area-msg");
  $("viewer-area-scan").hidden = !area.on || area.points.length < 2;
  if (!area.on) msg.textContent = "";
  else if (area.points.length < 2) msg.textContent = "tap two opposite corners of the area to scan (or more corners: a polygon)";
  else {
    const st = areaCorners().map(toStage), xs = st.map((p) => p[0]), ys = st.map((p) => p[1]);
    const mm = (v) => ((Math.max(...v) - Math.min(...v)) / 1000).toFixed(2);
    msg.textContent = `${mm(xs)} × ${mm(ys)} mm, to scan with the ${$("objective").value}`;
  }
  tileViewer.requestDraw();
}
function drawArea(g) {
  if (!area.on || !area.points.length) return;
  const pts = areaCorners().map(([x, y]) => tileViewer.toScreen(x, y));
  g.strokeStyle = "#0ff"; g.fillStyle = "#0ff"; g.lineWidth = 2;
  g.beginPath(); pts.forEach(([x, y], i) => (i ? g.lineTo(x, y) : g.moveTo(x, y)));
  if (pts.length >= 3) { g.closePath(); g.save(); g.globalAlpha = 0.15; g.fill(); g.restore(); }
  g.stroke();
  for (const [x, y] of pts) { g.beginPath(); g.arc(x, y, 4, 0, 7); g.fill(); }
}
$("viewer-area").addEventListener("click", () => setArea(!area.on));
$("viewer-area-scan").addEventListener("click", async () => {
  const c = viewer.cap; if (!c || !overviewMap()) return;
  const params = jobParams("scan");
  const plan = Object.assign({}, params.plan || {}, { kind: "polygon", polygon_um: areaCorners().map(toStage) });
  delete plan.rows; delete plan.cols;  // a grid's size: the area decides
  try {
    const r = await api("POST", "/jobs/scan", Object.assign(params, { plan }));
    area.lastJob = r.id; setArea(false); closeViewer(); switchTab("control");
    showJob({ id: r.id, kind: "scan", state: r.state, progress: 0, message: "" });
    log(`scanning the area drawn on ${c.name}`);
  } catch (e) { $("viewer-area-msg").textContent = e.message; }
});

// --- resume a partial scan: the scan job on its own folder (the folder says its plan); the complete overview
// replaces the partial one in the gallery
$("viewer-resume").addEventListener("click", async () => {
  const c = viewer.cap; if (!c || !scanPartial(c)) return;
  try {
    const r = await api("POST", "/jobs/scan", { out: c.params.params.folder });
    $("viewer-resume").disabled = true; closeViewer(); switchTab("control");
    showJob({ id: r.id, kind: "scan", state: r.state, progress: 0, message: "" });
    log(`resuming ${c.name}`);
  } catch (e) { $("viewer-stitch-msg").textContent = e.message; }
});

// --- stitch: a scan overview → the full-resolution mosaic (a job; the viewer opens the result) --------------
$("viewer-stitch").addEventListener("click", async () => {
  const c = viewer.cap; if (!c) return;
  try {
    const r = await api("POST", "/jobs", { kind: "stitch", params: { capture_id: c.id } });
    viewer.stitchJob = r.id; $("viewer-stitch").disabled = true;
    showJob({ id: r.id, kind: "stitch", state: r.state, progress: 0, message: "" });
  } catch (e) { $("viewer-stitch-msg").textContent = e.message; }
});
state.jobListeners.push(async (ev) => {
  if (ev.id !== viewer.stitchJob) return;
  const msg = $("viewer-stitch-msg");
  msg.className = "msg"; msg.textContent = `stitching · ${Math.round(100 * (ev.progress || 0))} % · ${ev.message || ""}`;
  if (!["completed", "failed", "cancelled"].includes(ev.state)) return;
  viewer.stitchJob = null;
  const j = await api("GET", "/jobs/" + ev.id);
  if (j.state === "completed") { loadGallery().catch(() => {}); if (!$("viewer").hidden) openViewer(j.result.capture_id); }
  else { msg.className = "msg bad"; msg.textContent = j.error || j.state; $("viewer-stitch").disabled = false; }
});

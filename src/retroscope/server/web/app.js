// RetroScope touch UI: plain JS, no build step. Every action is an API call; workflows are jobs on the server.
"use strict";
const API = "/api/v1";
// The page's credential is the secret the server set as an HttpOnly cookie (the page load, or the handshake
// below): scripts never see it and every same-site request carries it. `clientId` is only a label shown beside
// the page's public id (`state.client`); naming someone else's id gives no control.
const clientId = localStorage.getItem("retroscope_client") ||
  (() => { const id = "ui-" + Math.random().toString(36).slice(2, 10); localStorage.setItem("retroscope_client", id); return id; })();
const $ = (id) => document.getElementById(id);
const state = { camera: null, objectives: null, status: null, frames: 0, lastFrameIndex: -1, ws: null,
                jog: [0, 0, 0], jogTimer: null, jobs: {}, zoom: 1, tab: "control", tabListeners: {},
                jobListeners: [], focusMax: 0 };
window.retroscope = state;  // for tests and the curious

$("log").addEventListener("click", () => $("log").classList.toggle("open"));
$("unverified-banner").addEventListener("click", (e) => { if (e.target.tagName !== "BUTTON") $("unverified-banner").classList.toggle("open"); });
function log(msg) {
  const d = document.createElement("div");
  d.textContent = new Date().toLocaleTimeString() + " " + msg;
  $("log").prepend(d);
  while ($("log").childElementCount > 50) $("log").lastChild.remove();
}

async function api(method, path, body) {
  const opts = { method, headers: { "X-Client-Id": clientId } };
  if (body !== undefined) { opts.headers["Content-Type"] = "application/json"; opts.body = JSON.stringify(body); }
  const r = await fetch(API + path, opts);
  const text = await r.text();
  let data = null;
  try { data = text ? JSON.parse(text) : null; } catch (e) { data = text; }
  if (!r.ok) {
    const raw = (data && data.detail) || r.statusText;
    const msg = plainError(r.status, String(raw));
    console.debug(`${method} ${path}: ${r.status} ${raw}`);  // the API's words, for whoever debugs
    log(msg);
    if (r.status === 401) askToken();
    const err = new Error(msg); err.status = r.status; err.field = data && data.field; err.raw = raw;
    throw err;
  }
  return data;
}

// The bench's words for what the API said: what happened and what to do (no routes, status codes, field paths
// or CLI commands). A field's own label is added where its form shows the error (settings.js).
const WIZARD_TITLES = { pixel_scale: "Pixel scale", camera_stage: "Camera ↔ stage", stage_scale: "Stage scale",
                        backlash: "Backlash", offsets: "Objective offsets", check: "Health check" };
function plainError(status, detail) {
  if (status === 409 && /still moving/.test(detail)) return "The stage is still moving: wait for it to stop.";
  let s = detail.split("; ").map((part) => part.replace(/^(?=[\w.\[\]]*[._])[\w.\[\]]+: /, "")).join("; ");
  s = s.replace(/Input should be greater than or equal to /g, "at least ")
       .replace(/Input should be less than or equal to /g, "at most ")
       .replace(/Input should be greater than /g, "more than ").replace(/Input should be less than /g, "less than ")
       .replace(/Input should be a valid number[^;]*/g, "a number is needed")
       .replace(/Field required/g, "needed");
  // "run the calibrate.pixel_scale job" / "retroscope calibrate pixel-scale": the wizard that does it
  s = s.replace(/(?:the )?(?:calibrate\.|retroscope calibrate )([a-z_-]+)(?: job)?/g,
                (m, k) => { const t = WIZARD_TITLES[k.replace(/-/g, "_")]; return t ? `the ${t} wizard (Calibrate tab)` : m; });
  return s;
}

// Moves from the panel wait their turn: one sent while the stage still moves is sent when it stops (a queued
// move), never refused with "still moving".
let moveQueue = Promise.resolve();
async function stageIdle(timeoutMs = 20000) {
  const tEnd = Date.now() + timeoutMs;
  while (Date.now() < tEnd) {
    try { if (!(await api("GET", "/status")).stage.moving) return; } catch (e) { return; }
    await new Promise((r) => setTimeout(r, 150));
  }
}
function queueMove(path, body) {
  const run = async () => { await stageIdle(); return api("POST", path, body); };
  const p = moveQueue.then(run, run);
  moveQueue = p.catch(() => {});
  return p;
}

// bound beyond loopback the server wants a token: kept as a cookie, so streams and the socket carry it too
function setToken(tok) {
  document.cookie = `retroscope_token=${encodeURIComponent(tok)}; path=/; SameSite=Strict`;
}
function askToken() {
  if (state.askedToken) return;
  state.askedToken = true;
  switchTab("settings");
  $("set-network").querySelector(".msg").textContent = "This server wants a token (printed where it was started).";
  $("set-network").elements.token.focus();
}

// --- side panel tabs -------------------------------------------------------------------------------------
function switchTab(name) {
  document.querySelectorAll("#tabs button").forEach((b) => b.classList.toggle("active", b.dataset.tab === name));
  document.querySelectorAll("#side .tab").forEach((t) => { t.hidden = t.id !== "tab-" + name; });
  state.tab = name; $("side").dataset.tab = name;
  (state.tabListeners[name] || []).forEach((fn) => fn());
}
function onTab(name, fn) { (state.tabListeners[name] = state.tabListeners[name] || []).push(fn); }
document.querySelectorAll("#tabs button").forEach((b) => b.addEventListener("click", () => switchTab(b.dataset.tab)));

// --- live view: the MJPEG stream read with fetch, so each part's headers (timestamp, index) are seen ---------
// The stream is sent smaller than the camera mode's frame (cheaper); each part says the full frame's size.
// Taps, measures and the scale bar are in full-frame pixels (what /stage/move_image and µm/px are in):
// map through liveFrameSize(), never through the JPEG's naturalWidth.
function liveFrameSize() {
  const img = $("live");
  return state.frameSize || state.decodedSize || [img.naturalWidth, img.naturalHeight];
}
async function liveLoop() {
  const img = $("live");
  // a stream that does not say its full size: the size last decoded (naturalWidth is 0 while src changes)
  img.addEventListener("load", () => { if (img.naturalWidth) state.decodedSize = [img.naturalWidth, img.naturalHeight]; });
  let prevUrl = null, t0 = performance.now(), n0 = 0;
  for (;;) {
    try {
      const r = await fetch(API + "/camera/stream.mjpg?client=" + clientId, { cache: "no-store" });
      const reader = r.body.getReader();
      let buf = new Uint8Array(0);
      const append = (chunk) => { const b = new Uint8Array(buf.length + chunk.length); b.set(buf); b.set(chunk, buf.length); buf = b; };
      const findHeaderEnd = () => { for (let i = 0; i + 3 < buf.length; i++)
        if (buf[i] === 13 && buf[i + 1] === 10 && buf[i + 2] === 13 && buf[i + 3] === 10) return i; return -1; };
      for (;;) {
        let he = findHeaderEnd();
        while (he < 0) { const { value, done } = await reader.read(); if (done) throw new Error("stream ended"); append(value); he = findHeaderEnd(); }
        const head = new TextDecoder().decode(buf.slice(0, he));
        const len = parseInt((/Content-Length:\s*(\d+)/i.exec(head) || [])[1] || "0", 10);
        const ts = parseFloat((/X-Timestamp:\s*([\d.]+)/i.exec(head) || [])[1] || "0");
        const idx = parseInt((/X-Frame-Index:\s*(\d+)/i.exec(head) || [])[1] || "-1", 10);
        const fullW = parseInt((/X-Full-Width:\s*(\d+)/i.exec(head) || [])[1] || "0", 10);
        const fullH = parseInt((/X-Full-Height:\s*(\d+)/i.exec(head) || [])[1] || "0", 10);
        while (buf.length < he + 4 + len) { const { value, done } = await reader.read(); if (done) throw new Error("stream ended"); append(value); }
        const jpeg = buf.slice(he + 4, he + 4 + len);
        buf = buf.slice(he + 4 + len);
        const url = URL.createObjectURL(new Blob([jpeg], { type: "image/jpeg" }));
        img.src = url;
        state.frameSize = fullW && fullH ? [fullW, fullH] : null;  // null: a stream that does not say (its own size)
        if (prevUrl) URL.revokeObjectURL(prevUrl);
        prevUrl = url;
        state.frames++; state.lastFrameIndex = idx;
        $("frame-index").textContent = idx;
        $("latency").textContent = ts ? Math.round(Date.now() - ts * 1000) + " ms" : "";
        const now = performance.now();
        if (now - t0 > 1000) { $("fps").textContent = ((state.frames - n0) * 1000 / (now - t0)).toFixed(1) + " fps"; t0 = now; n0 = state.frames; }
      }
    } catch (e) {
      await new Promise((res) => setTimeout(res, 1000));
    }
  }
}

function drawOverlay() {
  const img = $("live"), cv = $("overlay");
  if (!img.naturalWidth) return;
  cv.width = img.clientWidth; cv.height = img.clientHeight;
  cv.style.left = img.offsetLeft + "px"; cv.style.top = img.offsetTop + "px";
  const g = cv.getContext("2d");
  g.clearRect(0, 0, cv.width, cv.height);
  g.strokeStyle = "rgba(255,255,0,.8)"; g.lineWidth = 1;
  const cx = cv.width / 2, cy = cv.height / 2;
  g.beginPath(); g.moveTo(cx - 20, cy); g.lineTo(cx + 20, cy); g.moveTo(cx, cy - 20); g.lineTo(cx, cy + 20); g.stroke();
  if ($("grid").checked) {
    g.strokeStyle = "rgba(255,255,255,.3)";
    for (let i = 1; i < 3; i++) { g.beginPath(); g.moveTo(cv.width * i / 3, 0); g.lineTo(cv.width * i / 3, cv.height);
      g.moveTo(0, cv.height * i / 3); g.lineTo(cv.width, cv.height * i / 3); g.stroke(); }
  }
  const [fw] = liveFrameSize();
  const k = cv.width / fw;  // full-frame px → canvas px
  liveMeasure.draw(g, (x, y) => [x * k, y * k]);
  // scale bar: image pixels × calibrated µm/px, shown at the displayed scale (never screen pixels as µm)
  const upp = state.camera && state.camera.um_per_px;
  if (upp) {
    const umPerScreenPx = upp * fw / (img.clientWidth * state.zoom);  // µm/px is of the full frame
    const target = umPerScreenPx * cv.width / 5;
    const nice = [1, 2, 5, 10, 20, 50, 100, 200, 500, 1000, 2000, 5000].reduce((a, b) => (b <= target ? b : a), 1);
    $("scalebar-bar").style.width = (nice / umPerScreenPx) + "px";
    // until the pixel scale is measured the bar is the nominal optics' guess: say so, never look real
    const from = state.camera.um_per_px_derived_from;  // scaled from another objective's measured pixel scale
    const nominal = !state.camera.um_per_px_calibrated && !from;
    $("scalebar").classList.toggle("nominal", nominal);
    $("scalebar-label").textContent = nice + " µm" + (nominal ? " (nominal)" : from ? ` (from ${from})` : "");
    $("scalebar").title = nominal ? "nominal scale: run the Pixel scale calibration"
      : from ? `scaled from the ${from}'s measured pixel scale by the magnifications: run the Pixel scale ` +
               "calibration on this objective to measure it" : "calibrated scale";
  }
}

// --- live view zoom: the centre of the image enlarged (taps and measures map through the transform) --------
const ZOOMS = [1, 1.5, 2, 3, 4, 6, 8];
function setZoom(z) {
  state.zoom = z;
  $("live-zoom").style.transform = z === 1 ? "" : `scale(${z})`;
  $("zoom-level").textContent = (Number.isInteger(z) ? z : z.toFixed(1)) + "×";
  drawOverlay();
}
function stepZoom(dir) {
  const i = ZOOMS.indexOf(state.zoom) + dir;
  setZoom(ZOOMS[Math.min(Math.max(i, 0), ZOOMS.length - 1)]);
}
$("zoom-in").addEventListener("click", () => stepZoom(1));
$("zoom-out").addEventListener("click", () => stepZoom(-1));

// --- histogram of the displayed frame (R, G, B and luma), drawn over the live view -------------------------
const histSrc = document.createElement("canvas"); histSrc.width = 160; histSrc.height = 90;
function drawHistogram() {
  const img = $("live"), cv = $("histogram");
  if (cv.hidden || !img.naturalWidth) return;
  const sg = histSrc.getContext("2d", { willReadFrequently: true });
  sg.drawImage(img, 0, 0, histSrc.width, histSrc.height);
  const px = sg.getImageData(0, 0, histSrc.width, histSrc.height).data, B = 64;
  const h = [new Array(B).fill(0), new Array(B).fill(0), new Array(B).fill(0), new Array(B).fill(0)];
  for (let i = 0; i < px.length; i += 4) {
    h[0][px[i] >> 2]++; h[1][px[i + 1] >> 2]++; h[2][px[i + 2] >> 2]++;
    h[3][(0.299 * px[i] + 0.587 * px[i + 1] + 0.114 * px[i + 2]) >> 2]++;
  }
  const g = cv.getContext("2d"), W = cv.width, H = cv.height;
  const top = Math.max(...h.map((c) => Math.max(...c)), 1);
  g.clearRect(0, 0, W, H); g.fillStyle = "rgba(0,0,0,.55)"; g.fillRect(0, 0, W, H);
  g.fillStyle = "rgba(220,220,220,.45)";
  h[3].forEach((v, i) => { const y = H * v / top; g.fillRect(i * W / B, H - y, W / B, y); });
  ["#f44", "#4f4", "#48f"].forEach((col, c) => {
    g.strokeStyle = col; g.lineWidth = 1; g.beginPath();
    h[c].forEach((v, i) => { const x = (i + 0.5) * W / B, y = H - H * v / top; i ? g.lineTo(x, y) : g.moveTo(x, y); });
    g.stroke();
  });
  const clipped = h[3][B - 1] / (histSrc.width * histSrc.height);
  state.histogram = h; state.clipped = clipped;
  if (clipped > 0.01) { g.fillStyle = "#f80"; g.font = "bold 11px sans-serif"; g.fillText(`${(clipped * 100).toFixed(0)}% clipped`, 4, 12); }
}
$("show-hist").addEventListener("change", (e) => { $("histogram").hidden = !e.target.checked; drawHistogram(); });
setInterval(drawHistogram, 500);

// --- focus score of the newest frame (the server's focus measure), with the best seen as the bar's end -----
async function pollFocus() {
  if ($("focus-meter").hidden) return;
  try {
    const f = await api("GET", "/camera/focus");
    // scores compare only at one frame size (the live view's): another camera mode starts the best afresh
    if (f.width !== state.focusWidth) { state.focusWidth = f.width; state.focusMax = 0; }
    state.focusScore = f.score; state.focusMax = Math.max(state.focusMax, f.score);
    $("focus-score").textContent = f.score.toPrecision(3);
    $("focus-bar").firstElementChild.style.width = (100 * f.score / (state.focusMax || 1)).toFixed(0) + "%";
  } catch (e) {}
}
$("show-focus").addEventListener("change", (e) => { $("focus-meter").hidden = !e.target.checked; state.focusMax = 0; pollFocus(); });
$("focus-meter").addEventListener("click", () => { state.focusMax = 0; });
setInterval(pollFocus, 500);

// tap / click: bring that point to the centre
$("live").addEventListener("click", async (ev) => {
  const img = ev.currentTarget, rect = img.getBoundingClientRect();
  const [fw, fh] = liveFrameSize();  // full-frame px, whatever size the stream is sent at
  if (!fw || !rect.width) return;
  const x = (ev.clientX - rect.left) * fw / rect.width;
  const y = (ev.clientY - rect.top) * fh / rect.height;
  if (liveMeasure.active) { liveMeasure.add(x, y); return; }
  const dx = x - (fw - 1) / 2, dy = y - (fh - 1) / 2;
  try { await queueMove("/stage/move_image", { dx_px: dx, dy_px: dy }); log(`tap-to-move ${dx.toFixed(0)}, ${dy.toFixed(0)} px`); } catch (e) {}
});

// --- events --------------------------------------------------------------------------------------------
function connectEvents() {
  const ws = new WebSocket((location.protocol === "https:" ? "wss://" : "ws://") + location.host + API + "/events?client=" + clientId);
  state.ws = ws;
  ws.onopen = () => { $("conn").textContent = "online"; $("conn").classList.remove("off"); };
  ws.onclose = () => { $("conn").textContent = "offline"; $("conn").classList.add("off"); state.ws = null; setTimeout(connectEvents, 1000); };
  ws.onmessage = (m) => {
    const ev = JSON.parse(m.data);
    if (ev.type === "hello") showStatus(ev.status);
    else if (ev.type === "position") {
      showStage(ev.stage);
      // a job may turn the nosepiece (the offsets calibration): follow it
      if (ev.objective && state.objectives && $("objective").value !== ev.objective) { $("objective").value = ev.objective; loadCamera().catch(() => {}); }
    }
    else if (ev.type === "job") showJob(ev);
    else if (ev.type === "capture_added" || ev.type === "capture_updated") loadGallery();
    else if (ev.type === "position_unverified") { log("position unverified: " + ev.reason); refreshStatus(); }
    else if (ev.type === "position_verified") refreshStatus();
    else if (ev.type === "homed") { log("homed " + ev.axes.join(", ") + ": 0 µm is now at the switch"); refreshStatus(); }
    else if (ev.type === "estop") showEstop(ev);
    else if (ev.type === "log") log(ev.message);
    else if (ev.type === "error") log("error: " + ev.detail);
    else if (ev.type === "objective") { $("objective").value = ev.objective; loadCamera(); showOffer(null); }
    else if (ev.type === "camera") showCamera(ev);
    else if (ev.type === "objective_suggestion") showOffer(ev);
  };
}

function showStage(s) {
  if (!s || s.error) return;
  $("position").textContent = `x ${s.x_um.toFixed(1)}  y ${s.y_um.toFixed(1)}  z ${s.z_um.toFixed(2)} µm` + (s.moving ? " ·moving" : "");
  $("unverified").hidden = !!s.position_verified;
  $("unverified-banner").hidden = !!s.position_verified;
  $("unverified-reason").textContent = s.unverified_reason || "unknown reason";
}
function showStatus(st) {
  state.status = st; $("mode").textContent = st.mode; showStage(st.stage); if (st.objective) $("objective").value = st.objective;
  if (st.camera) showCamera(st.camera);
  showOffer(st.objective_suggestion || null);
}
// the live view says so when the camera is lost, instead of showing a frozen last frame
function showCamera(c) { $("camera-lost").hidden = c.state === "ok" || c.state === "starting"; $("camera-lost-msg").textContent = c.message || c.state; }
function showOffer(s) {
  state.offer = s; $("objective-offer").hidden = !s;
  if (s) $("offer-name").textContent = `${s.objective} (from ${s.from})`;
}
$("offer-yes").addEventListener("click", async () => {
  const s = state.offer; showOffer(null);
  if (s) { try { await api("POST", "/objectives/active", { name: s.objective }); await loadCamera(); } catch (e) { loadObjectives(); } }
});
$("offer-no").addEventListener("click", () => showOffer(null));

function showJob(ev) {
  let el = document.getElementById("job-" + ev.id);
  if (!el) {
    el = document.createElement("div"); el.className = "job"; el.id = "job-" + ev.id;
    el.innerHTML = `<button class="cancel" title="cancel">✕</button><span class="title"></span><progress max="1" value="0"></progress><div class="msg"></div>`;
    el.querySelector(".cancel").onclick = () => api("DELETE", "/jobs/" + ev.id).catch(() => {});
    $("jobs").prepend(el);
    while ($("jobs").childElementCount > 5) $("jobs").lastChild.remove();
  }
  el.dataset.state = ev.state;
  el.querySelector(".title").textContent = `${ev.kind} · ${ev.state}`;
  el.querySelector("progress").value = ev.progress;
  el.querySelector(".msg").textContent = ev.message || "";
  if (["completed", "failed", "cancelled"].includes(ev.state)) el.querySelector(".cancel").disabled = true;
  state.jobs[ev.id] = ev;
  if (ev.kind === "autofocus") showFocus(ev);
  if (ev.kind === "record") showRecording(ev);
  state.jobListeners.forEach((fn) => { try { fn(ev); } catch (e) { console.error(e); } });
}

// --- autofocus: the focus curve while it runs (each progress event carries the samples so far) -------------
function showFocus(ev) {
  $("af-panel").hidden = false;
  if (state.afJob !== ev.id) {
    state.afJob = ev.id; state.afCurve = []; state.afResult = null;
    { const tab = $("tab-control"), af = $("af-panel");  // scroll the panel only, never the page
      tab.scrollTop = Math.max(0, af.offsetTop - tab.offsetTop - tab.clientHeight + af.offsetHeight + 8); }  // the curve in sight while it runs (800×480 scrolls)
  }
  if (ev.state === "completed" && !state.afResult && !ev.data) {  // the final event has no result: ask once
    state.afResult = "pending";
    api("GET", "/jobs/" + ev.id).then((j) => { state.afResult = j.result; showFocus({ ...ev, data: j.result }); }).catch(() => {});
  }
  if (ev.data && ev.data.curve) state.afCurve = ev.data.curve;
  const pts = state.afCurve || [];
  const cv = $("focus-curve"), g = cv.getContext("2d");
  g.clearRect(0, 0, cv.width, cv.height);
  const pad = 14;
  let info = `${ev.state} · ${Math.round(100 * (ev.progress || 0))} % · ${pts.length} samples`;
  if (pts.length) {
    const zs = pts.map((p) => p[0]), ss = pts.map((p) => p[1]);
    const z0 = Math.min(...zs), z1 = Math.max(...zs), s1 = Math.max(...ss, 1e-12);
    const X = (z) => pad + (cv.width - 2 * pad) * (z1 > z0 ? (z - z0) / (z1 - z0) : 0.5);
    const Y = (v) => cv.height - pad - (cv.height - 2 * pad) * v / s1;
    g.strokeStyle = "#555"; g.beginPath(); g.moveTo(pad, cv.height - pad); g.lineTo(cv.width - pad, cv.height - pad); g.stroke();
    const sorted = pts.slice().sort((a, b) => a[0] - b[0]);
    g.strokeStyle = "#4af"; g.lineWidth = 1.5; g.beginPath();
    sorted.forEach((p, i) => (i ? g.lineTo(X(p[0]), Y(p[1])) : g.moveTo(X(p[0]), Y(p[1])))); g.stroke();
    g.fillStyle = "#fff"; for (const p of pts) { g.beginPath(); g.arc(X(p[0]), Y(p[1]), 2.5, 0, 7); g.fill(); }
    const last = pts[pts.length - 1]; g.fillStyle = "#ff0"; g.beginPath(); g.arc(X(last[0]), Y(last[1]), 4, 0, 7); g.fill();
    g.fillStyle = "#aaa"; g.font = "10px sans-serif";
    g.fillText(`z ${z0.toFixed(1)}`, pad, cv.height - 2); g.fillText(`${z1.toFixed(1)} µm`, cv.width - pad - 40, cv.height - 2);
  }
  if (ev.state === "completed" && ev.data && ev.data.z_um !== undefined) {
    info = `focus at z ${ev.data.z_um.toFixed(2)} µm · confidence ${ev.data.confidence.toFixed(2)} · ${pts.length} samples`;
    if (ev.data.samples) state.afCurve = ev.data.samples;
  } else if (ev.state === "failed") info = "autofocus failed: " + (ev.message || "");
  $("af-info").textContent = info;
  (state.afHistory = state.afHistory || []).push({ id: ev.id, state: ev.state, progress: ev.progress, n: pts.length });
}

// --- measure on the live view: distance, angle, area (measure.js) ----------------------------------------
const liveMeasure = new Measure($("measure-result"), () => state.camera && state.camera.um_per_px);
state.liveMeasure = liveMeasure;
liveMeasure.redraw = drawOverlay;
$("measure-btn").addEventListener("click", () => { liveMeasure.toggle(); $("measure-btn").classList.toggle("active", liveMeasure.active); });
$("measure-mode").addEventListener("change", (e) => liveMeasure.setMode(e.target.value));


// --- jog: held buttons and arrow keys; renewed every 200 ms (the server's dead-man expires after 0.5 s) ------
function sendJog() {
  const [vx, vy, vz] = state.jog;
  const msg = { type: "jog", vx_um_s: vx, vy_um_s: vy, vz_um_s: vz };
  if (state.ws && state.ws.readyState === 1) state.ws.send(JSON.stringify(msg));
  else api("POST", "/stage/jog", { vx_um_s: vx, vy_um_s: vy, vz_um_s: vz }).catch(() => {});
}
function startJog(dir) {
  const speed = parseFloat($("jog-speed").value);
  state.jog = dir.map((c) => c * speed);
  sendJog();
  clearInterval(state.jogTimer);
  state.jogTimer = setInterval(sendJog, 200);
}
function stopJog() {
  if (state.jogTimer === null && state.jog.every((c) => c === 0)) return;
  clearInterval(state.jogTimer); state.jogTimer = null;
  state.jog = [0, 0, 0]; sendJog();
  document.querySelectorAll(".jog.held").forEach((b) => b.classList.remove("held"));
}
document.querySelectorAll(".jog").forEach((b) => {
  const dir = b.dataset.v.split(",").map(Number);
  b.addEventListener("pointerdown", (e) => { e.preventDefault(); b.classList.add("held"); b.setPointerCapture(e.pointerId); startJog(dir); });
  ["pointerup", "pointercancel", "lostpointercapture"].forEach((t) => b.addEventListener(t, stopJog));
});
const KEYS = { ArrowUp: [0, -1, 0], ArrowDown: [0, 1, 0], ArrowLeft: [-1, 0, 0], ArrowRight: [1, 0, 0], PageUp: [0, 0, 1], PageDown: [0, 0, -1] };
document.addEventListener("keydown", (e) => {
  if (e.key === "Escape") { estop(); return; }
  if (["INPUT", "TEXTAREA", "SELECT"].includes(document.activeElement && document.activeElement.tagName)) return;
  if (e.key === "+" || e.key === "=") { stepZoom(1); return; }
  if (e.key === "-") { stepZoom(-1); return; }
  if (KEYS[e.key] && !e.repeat) { e.preventDefault(); startJog(KEYS[e.key]); }
});
document.addEventListener("keyup", (e) => { if (KEYS[e.key]) stopJog(); });
window.addEventListener("blur", stopJog);

// --- focus: steps in depth of field of the active objective ----------------------------------------------
function dofUm() {
  const o = state.objectives && state.objectives.items.find((i) => i.name === $("objective").value);
  return o ? o.dof_um : 10;
}
document.querySelectorAll(".focus button[data-dz]").forEach((b) => b.addEventListener("click", () => {
  queueMove("/stage/move", { z_um: parseFloat(b.dataset.dz) * dofUm(), relative: true }).catch(() => {});
}));
$("live-wrap").addEventListener("wheel", (e) => {
  e.preventDefault();
  api("POST", "/stage/move", { z_um: (e.deltaY < 0 ? 0.25 : -0.25) * dofUm(), relative: true }).catch(() => {});
}, { passive: false });

// --- jobs ----------------------------------------------------------------------------------------------
// job kinds and their parameters' schemas (GET /job_kinds): a form's defaults come from there, never from here
async function jobKind(kind) {
  if (!state.jobKinds) {
    state.jobKinds = Object.fromEntries((await api("GET", "/job_kinds")).items.map((k) => [k.kind, k]));
  }
  return state.jobKinds[kind];
}
function paramDefault(info, name) {
  const p = info && info.params_schema.properties[name];
  return p === undefined ? undefined : p.default;
}

// every job kind gets a form made from its Params schema (a new job kind appears here with no UI edit); fields
// the server fills when left empty (folders, profiles, the position) are simply left empty
function schemaInput(name, prop) {
  const p = prop.anyOf ? (prop.anyOf.find((a) => a.type !== "null") || prop) : prop;
  let input;
  if (p.enum) {
    input = document.createElement("select");
    for (const v of p.enum) { const op = document.createElement("option"); op.value = op.textContent = v; input.append(op); }
    if (prop.default !== undefined && prop.default !== null) input.value = prop.default;
  } else if (p.type === "boolean") {
    input = document.createElement("input"); input.type = "checkbox"; input.checked = !!prop.default;
  } else {
    input = document.createElement("input");
    if (p.type === "integer" || p.type === "number") { input.type = "number"; input.step = p.type === "integer" ? "1" : "any"; }
    const d = prop.default;
    input.value = d === undefined || d === null ? "" : (typeof d === "object" ? JSON.stringify(d) : d);
  }
  input.name = name; input.dataset.kind = p.enum ? "enum" : (p.type || "json");
  return input;
}
function schemaValue(input) {
  const k = input.dataset.kind;
  if (k === "boolean") return input.checked;
  if (input.value === "") return undefined;
  if (k === "integer" || k === "number") return parseFloat(input.value);
  if (k === "string" || k === "enum") return input.value;
  try { return JSON.parse(input.value); } catch (e) { return input.value; }
}
async function showJobForm(kind) {
  const info = await jobKind(kind);
  const form = $("job-form"); form.innerHTML = ""; form.dataset.kind = kind;
  const props = info.params_schema.properties || {};
  for (const [name, prop] of Object.entries(props)) {
    const lab = document.createElement("label"); lab.textContent = name + " ";
    if (prop.description) lab.title = prop.description;
    lab.append(schemaInput(name, prop)); form.append(lab);
  }
  const start = document.createElement("button"); start.type = "submit"; start.textContent = "Start " + kind;
  start.id = "job-form-start"; form.append(start);
}
$("job-forms").addEventListener("toggle", async () => {
  if (!$("job-forms").open || $("job-kind").options.length) return;
  await jobKind("snapshot");
  for (const kind of Object.keys(state.jobKinds)) {
    const op = document.createElement("option"); op.value = op.textContent = kind; $("job-kind").append(op);
  }
  showJobForm($("job-kind").value);
});
$("job-kind").addEventListener("change", (e) => showJobForm(e.target.value));
$("job-form").addEventListener("submit", async (e) => {
  e.preventDefault();
  const form = $("job-form"), kind = form.dataset.kind, params = {};
  for (const input of form.querySelectorAll("[name]")) {
    const v = schemaValue(input);
    const d = state.jobKinds[kind].params_schema.properties[input.name].default;
    if (v !== undefined && JSON.stringify(v) !== JSON.stringify(d)) params[input.name] = v;  // the rest: its defaults
  }
  stopJog();
  try { const r = await api("POST", "/jobs/" + kind, params);
        showJob({ id: r.id, kind, state: r.state, progress: 0, message: "" }); } catch (err) {}
});

// the job buttons start a job with its own defaults (POST /jobs/{kind})
document.querySelectorAll(".jobs button").forEach((b) => b.addEventListener("click", async () => {
  stopJog();
  try { const r = await api("POST", "/jobs/" + b.dataset.kind, jobParams(b.dataset.kind));
        showJob({ id: r.id, kind: b.dataset.kind, state: r.state, progress: 0, message: "" }); } catch (e) {}
}));

// homing moves z a long way down, to the switch: asked first; its progress shows in the job list like any job's
$("home-z").addEventListener("click", async () => {
  stopJog();
  if (!confirm("Home Z: drive the focus DOWN to its limit switch, which becomes z = 0 µm, then back up to " +
               "where it is now. Is the way clear?")) return;
  try { const r = await api("POST", "/jobs", { kind: "home", params: { axes: ["z"], return_to_start: true } });
        showJob({ id: r.id, kind: "home", state: r.state, progress: 0, message: "" }); } catch (e) {}
});

// --- record: a video of the live view; the button stops it early (the video is kept) ------------------------
function showRecording(ev) {
  const running = !["completed", "failed", "cancelled"].includes(ev.state);
  state.recordJob = running ? ev.id : null;
  $("record-btn").textContent = running ? `■ Stop (${Math.round(100 * (ev.progress || 0))} %)` : "● Record";
  $("record-btn").classList.toggle("recording", running);
}
$("record-btn").addEventListener("click", async () => {
  if (state.recordJob) { try { await api("POST", `/jobs/${state.recordJob}/finish`); } catch (e) {} return; }
  try {
    const r = await api("POST", "/jobs/record", { duration_s: parseFloat($("record-duration").value) });
    showJob({ id: r.id, kind: "record", state: r.state, progress: 0, message: "" });
  } catch (e) {}
});

async function estop() {
  stopJog();
  try {
    const r = await api("POST", "/stage/stop");
    if (r.stopped === false) showEstopBanner(r.detail || "the board did not confirm the stop: the stage may still be moving", true);
    log(`stopped in ${r.elapsed_ms} ms`);
  } catch (e) {
    // not acknowledged (the link is down): said in red, never a quiet success
    const d = $("log").firstChild; if (d) { d.style.color = "#ff4040"; d.style.fontWeight = "bold"; }
    showEstopBanner(e.message + " — the stage may still be moving", true);
  }
}
// what the stop did, in one banner over the live view until acknowledged (every client sees it)
function showEstop(ev) {
  const jobs = (ev.cancelled || []).map((id) => (state.jobs[id] && state.jobs[id].kind) || id);
  const text = "Stage stopped. " + (jobs.length ? "Cancelled: " + jobs.join(", ") + "." : "No job was running.") +
    ((ev.finished || []).length ? " The recording was kept." : "") + " Nothing moves until you move it.";
  log("EMERGENCY STOP: " + text);
  showEstopBanner(text, false);
}
function showEstopBanner(text, bad) {
  $("estop-msg").textContent = text; $("estop-banner").classList.toggle("unknown", bad); $("estop-banner").hidden = false;
}
$("estop-ok").addEventListener("click", () => { $("estop-banner").hidden = true; });
$("estop").addEventListener("pointerdown", (e) => { e.preventDefault(); estop(); });

// --- objectives, camera, gallery -------------------------------------------------------------------------
async function loadObjectives() {
  state.objectives = await api("GET", "/objectives");
  const sel = $("objective"); sel.innerHTML = "";
  for (const o of state.objectives.items) { const op = document.createElement("option"); op.value = op.textContent = o.name; sel.append(op); }
  sel.value = state.objectives.active;
}
$("objective").addEventListener("change", async (e) => {
  try { await api("POST", "/objectives/active", { name: e.target.value }); await loadCamera(); } catch (err) { loadObjectives(); }
});
async function loadCamera() { state.camera = await api("GET", "/camera/settings"); }
setInterval(drawOverlay, 250);
const JOB_RANK = { pending: 0, running: 1 };  // then the end states
// events may be lost (a socket that reconnects, a loaded Pi): jobs the page shows as unfinished are re-read
setInterval(async () => {
  for (const j of Object.values(state.jobs)) {
    if (["completed", "failed", "cancelled"].includes(j.state)) continue;
    try { const r = await api("GET", "/jobs/" + j.id);
          // only what is newer than the page has now: an event may have come in while the poll was answered
          // (a progress bar never steps back to the poll's older snapshot)
          const cur = state.jobs[j.id] || j, rank = (st) => JOB_RANK[st] ?? 2;
          if (rank(r.state) > rank(cur.state) || (r.state === cur.state && r.progress > cur.progress))
            showJob({ id: r.id, kind: r.kind, state: r.state, progress: r.progress, message: r.error || r.message,
                      event: "poll", data: r.state === "completed" ? r.result : undefined });
          if (r.state === "completed" && r.result && (r.result.capture_id || r.result.capture_ids)) loadGallery();
    } catch (e) { if (String(e).includes("no job")) delete state.jobs[j.id]; }
  }
}, 2000);
(async () => {
  try { state.client = (await api("POST", "/client")).client; } catch (e) {}  // the secret cookie, if not yet set
  connectEvents();
  liveLoop();
  try { await loadObjectives(); await loadCamera(); showStatus(await api("GET", "/status")); await loadGallery(); } catch (e) { log(String(e)); }
})();

// position integrity: a hand move seen by the camera makes the position unverified; find it again or keep it
function refreshStatus() { api("GET", "/status").then(showStatus).catch(() => {}); }
$("relocalize").onclick = () => api("POST", "/jobs", { kind: "relocalize", params: {} })
  .then((j) => log("re-localizing (job " + j.id + ")")).catch(() => {});
$("confirm-position").onclick = () => api("POST", "/stage/confirm_position").then(showStage).catch(() => {});

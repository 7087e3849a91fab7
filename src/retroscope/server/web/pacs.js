// Telepathology in the gallery (server/pacs.py): a badge per capture with its publication state (queued /
// sending / sent / failed), a Publish button and the PACS's answer in the viewer of a stitched slide, the PACS
// settings, and the PACS's slides (every instrument's scans, QIDO-RS) opened in the same tile viewer from
// WADO-RS frames. Everything here is built by this file; index.html only loads it.
"use strict";

const pacs = { slide: null, jobs: new Set() };

function pacsEl(tag, props = {}, ...children) {
  const e = Object.assign(document.createElement(tag), props);
  e.append(...children);
  return e;
}
const isSlide = (c) => c && c.type === "scan" && c.params && c.params.workflow === "stitch";
const PUB_LABEL = { queued: "⇡ queued", sending: "⇡ sending", sent: "✓ PACS", failed: "✗ PACS" };

// --- the viewer: Publish, and what the PACS said -----------------------------------------------------------
const pubBox = pacsEl("div", { id: "viewer-pacs" },
  pacsEl("button", { id: "viewer-publish", textContent: "Publish to PACS",
                     title: "Send this slide to the lab's PACS as a DICOM whole-slide image" }),
  pacsEl("div", { id: "viewer-publish-msg", className: "msg" }),
  pacsEl("a", { id: "viewer-pacs-open", className: "button", target: "_blank", textContent: "Open in the PACS viewer",
                hidden: true }));
$("viewer-stitch-msg").after(pubBox);

function showPublication(p) {
  const msg = $("viewer-publish-msg"), open = $("viewer-pacs-open");
  open.hidden = !(p && p.viewer_url);
  if (p && p.viewer_url) open.href = p.viewer_url;
  if (!p) { msg.className = "msg"; msg.textContent = "not published"; return; }
  const parts = [`${p.state}`, `${p.instances_sent}/${p.instances_total || "?"} instances`];
  if (p.state === "queued" && p.retry_utc) parts.push(`retry at ${new Date(p.retry_utc).toLocaleTimeString()}`);
  if (p.last_error) parts.push(p.last_error);
  msg.className = "msg " + (p.state === "sent" ? "ok" : p.state === "failed" ? "bad" : "");
  msg.textContent = parts.join(" · ");
  $("viewer-publish").disabled = p.state === "sent" || p.state === "sending";
}

async function refreshPublication() {
  const c = state.viewer.cap;
  if (!isSlide(c) || pacs.slide) return;
  // the list route answers "not published" with no entry: a slide never sent is not an error for the log
  try { showPublication((await api("GET", "/publications?ids=" + c.id)).items[c.id] || null); }
  catch (e) { /* the API's words are in the log already */ }
}

// the gallery rewrites the viewer's info on every open (and after a save): show the slide's state then
new MutationObserver(() => {
  const c = state.viewer.cap;
  if (pacs.slide && !$("viewer").classList.contains("pacs-mode")) pacs.slide = null;
  pubBox.hidden = !isSlide(c) || !!pacs.slide;
  $("viewer-publish").disabled = false;
  refreshPublication();
}).observe($("viewer-info"), { childList: true });

$("viewer-publish").addEventListener("click", async () => {
  const c = state.viewer.cap; if (!c) return;
  try {
    const r = await api("POST", `/captures/${c.id}/publish`);
    showPublication(r.publication);
    if (r.job_id) { pacs.jobs.add(r.job_id); showJob({ id: r.job_id, kind: "publish", state: "pending", progress: 0, message: "" }); }
  } catch (e) { const m = $("viewer-publish-msg"); m.className = "msg bad"; m.textContent = e.message; }
});

state.jobListeners.push((ev) => {
  if (ev.kind !== "publish") return;
  if (pacs.jobs.has(ev.id) && !["completed", "failed", "cancelled"].includes(ev.state)) {
    const m = $("viewer-publish-msg");
    m.className = "msg"; m.textContent = `publishing · ${Math.round(100 * (ev.progress || 0))} % · ${ev.message || ""}`;
    return;
  }
  if (["completed", "failed", "cancelled"].includes(ev.state)) {
    pacs.jobs.delete(ev.id);
    refreshPublication(); decorateCards();
  }
});

// --- gallery cards: the publication state of each --------------------------------------------------------
let decorating = false, decorateAgain = false;
async function decorateCards() {
  if (decorating) { decorateAgain = true; return; }  // the cards changed while asking: ask again after
  decorating = true; decorateAgain = false;
  try {
    const cards = [...$("gallery").querySelectorAll("a.capture")];
    const ids = cards.filter((a) => a.dataset.type === "scan").map((a) => a.dataset.id);
    const items = ids.length ? (await api("GET", "/publications?ids=" + ids.join(","))).items : {};
    for (const a of cards) {
      let b = a.querySelector(".pacs-badge");
      const p = items[a.dataset.id];
      if (!p) { if (b) b.remove(); continue; }
      if (!b) { b = pacsEl("b", { className: "pacs-badge" }); a.append(b); }
      b.textContent = PUB_LABEL[p.state]; b.dataset.state = p.state; b.title = p.last_error || p.state;
    }
  } catch (e) { /* the gallery works without */ } finally { decorating = false; }
  if (decorateAgain) decorateCards();
}
new MutationObserver(() => decorateCards()).observe($("gallery"), { childList: true });

// --- the PACS's slides: every instrument's scans, opened in the tile viewer --------------------------------
const pacsList = pacsEl("div", { id: "pacs-slides" });
const pacsSearch = pacsEl("input", { id: "pacs-search", type: "search", placeholder: "slide id" });
const pacsMsg = pacsEl("div", { className: "msg" });
const pacsSection = pacsEl("section", { id: "pacs" },
  pacsEl("h3", { textContent: "PACS slides" }),
  pacsEl("div", { className: "filter" }, pacsSearch,
         pacsEl("button", { id: "pacs-refresh", className: "small", textContent: "refresh" })),
  pacsMsg, pacsList, pacsSettingsForm());
$("gallery-more").after(pacsSection);

async function loadPacsSlides() {
  pacsList.innerHTML = "";
  let r;
  try {
    const q = pacsSearch.value.trim();
    r = await api("GET", "/pacs/slides" + (q ? "?slide_id=" + encodeURIComponent(q) : ""));
  } catch (e) { pacsMsg.className = "msg bad"; pacsMsg.textContent = e.message; return; }
  pacsMsg.className = "msg"; pacsMsg.textContent = `${r.items.length} slide series in the PACS`;
  for (const s of r.items) {
    const base = `${API}/pacs/slides/${s.study_uid}/${s.series_uid}`;
    const a = pacsEl("a", { href: "#", className: "capture pacs-slide",
                            title: [s.slide_id, s.series, s.station, s.operator, s.date].filter(Boolean).join(" · ") });
    a.dataset.series = s.series_uid;
    a.append(pacsEl("img", { loading: "lazy", src: `${base}/slide_files/8/0_0.jpeg` }),  // ≤ 256 px (Deep Zoom level 8)
             pacsEl("span", { textContent: [s.slide_id || "?", s.station].filter(Boolean).join(" · ") }));
    a.addEventListener("click", (e) => { e.preventDefault(); openPacsSlide(s).catch((err) => log(err.message)); });
    pacsList.append(a);
  }
}
pacsSearch.addEventListener("input", () => { clearTimeout(pacs.timer); pacs.timer = setTimeout(loadPacsSlides, 400); });
$("pacs-refresh").addEventListener("click", loadPacsSlides);
onTab("gallery", async () => {
  try { if ((await api("GET", "/pacs")).configured) loadPacsSlides(); else pacsMsg.textContent = "no PACS configured"; }
  catch (e) {}
});

async function openPacsSlide(s) {
  const base = `/pacs/slides/${s.study_uid}/${s.series_uid}/tiles`;
  const info = await api("GET", base);
  pacs.slide = s;
  state.viewer.cap = { id: null, type: "pacs", um_per_px: info.um_per_px };  // the measure tool's scale
  $("viewer").classList.add("pacs-mode"); $("viewer").hidden = false;
  const lines = [`PACS · slide ${s.slide_id || "?"}`, `${info.width} × ${info.height} px · ${info.levels.length} levels`,
                 `${(info.um_per_px || 0).toFixed(3)} µm/px`, [s.station, s.operator].filter(Boolean).join(" · "),
                 [s.date, s.series].filter(Boolean).join(" · ")];
  $("viewer-info").innerHTML = "";
  for (const line of lines) $("viewer-info").append(pacsEl("div", { textContent: line }));
  await tileViewer.openDzi(info, `${API}/pacs/slides/${s.study_uid}/${s.series_uid}/slide.dzi`);
}
new MutationObserver(() => {
  if ($("viewer").hidden) { $("viewer").classList.remove("pacs-mode"); pacs.slide = null; }
}).observe($("viewer"), { attributes: true, attributeFilter: ["hidden"] });
// a local capture opened after a PACS slide: back to the normal viewer
document.addEventListener("click", (e) => {
  if (e.target.closest && e.target.closest("#gallery a.capture")) $("viewer").classList.remove("pacs-mode");
}, true);

// --- settings ---------------------------------------------------------------------------------------------
function pacsSettingsForm() {
  const f = pacsEl("form", { id: "pacs-settings", className: "settings" });
  const field = (name, label, type = "text", ph = "") =>
    pacsEl("label", {}, label, pacsEl("input", { name, type, placeholder: ph, autocomplete: "off" }));
  f.append(pacsEl("h3", { textContent: "PACS" }),
           field("url", "DICOMweb URL", "url", "http://pacs:8042/dicom-web"), field("username", "username"),
           field("password", "password", "password", "unchanged"), field("station_name", "this stand's name"),
           field("viewer_url", "PACS viewer URL", "text", "http://pacs:8042/wsi/app/viewer.html?series={orthanc_series}"),
           pacsEl("label", {}, pacsEl("input", { name: "auto_publish", type: "checkbox" }), "publish every stitched slide"),
           pacsEl("button", { type: "submit", textContent: "Save" }), pacsEl("div", { className: "msg" }));
  f.addEventListener("submit", async (e) => {
    e.preventDefault();
    const el = f.elements, msg = f.querySelector(".msg");
    const body = { url: el.url.value.trim(), auto_publish: el.auto_publish.checked };
    for (const k of ["username", "password", "station_name", "viewer_url"]) if (el[k].value.trim()) body[k] = el[k].value.trim();
    try { fillPacsSettings(await api("PUT", "/pacs", body)); msg.className = "msg ok"; msg.textContent = "saved"; loadPacsSlides(); }
    catch (err) { msg.className = "msg bad"; msg.textContent = err.message; }
  });
  return f;
}
function fillPacsSettings(s) {
  const el = $("pacs-settings").elements;
  for (const k of ["url", "username", "station_name", "viewer_url"]) el[k].value = (s && s[k]) || "";
  el.password.value = ""; el.password.placeholder = s && s.password_set ? "unchanged" : "";
  el.auto_publish.checked = !!(s && s.auto_publish);
}
onTab("gallery", () => api("GET", "/pacs").then(fillPacsSettings).catch(() => {}));

// Acquisition settings: scan size and overlap, how a scan focuses, stack planes and step. What the operator
// sets is kept per objective (in this browser) and sent with the job; a field left empty sends nothing, so the
// job's own default applies (shown as the placeholder): a default lives in one place.
"use strict";

const ACQ_FIELDS = [
  { id: "rows", kind: "scan", path: ["plan", "rows"], label: "rows", num: true },
  { id: "cols", kind: "scan", path: ["plan", "cols"], label: "columns", num: true },
  { id: "overlap_pct", kind: "scan", path: ["plan", "overlap_pct"], label: "overlap %", num: true },
  { id: "focus_mode", kind: "scan", path: ["focus", "mode"], label: "focus",
    options: [["auto", "auto (map above 9 tiles)"], ["none", "none"], ["every", "autofocus every tile"], ["map", "focus map"]] },
  { id: "planes", kind: "stack", path: ["planes"], label: "stack planes", num: true },
  { id: "step_um", kind: "stack", path: ["step_um"], label: "stack step µm", num: true, hint: "DOF / 2" },
];
const acqKey = () => "retroscope_acq_" + ($("objective").value || "?");
const acqSaved = () => { try { return JSON.parse(localStorage.getItem(acqKey())) || {}; } catch (e) { return {}; } };
const getPath = (o, path) => path.reduce((v, k) => (v && typeof v === "object" ? v[k] : undefined), o);
function setPath(o, path, value) {
  let cur = o;
  for (const k of path.slice(0, -1)) cur = cur[k] = Object.assign({}, cur[k]);
  cur[path[path.length - 1]] = value;
}

// the params a job button sends: the page's own (JOB_PARAMS) with the operator's settings for this objective
function jobParams(kind) {
  const params = JSON.parse(JSON.stringify(JOB_PARAMS[kind] || {}));
  const saved = acqSaved();
  for (const f of ACQ_FIELDS) if (f.kind === kind && saved[f.id] !== undefined) setPath(params, f.path, saved[f.id]);
  return params;
}

function buildAcqForm() {
  const form = $("acq-form"); form.innerHTML = "";
  for (const f of ACQ_FIELDS) {
    const lab = document.createElement("label"); lab.textContent = f.label + " ";
    let input;
    if (f.options) {
      input = document.createElement("select");
      const dflt = getPath(JOB_PARAMS[f.kind] || {}, f.path);
      for (const [v, text] of f.options) { const o = document.createElement("option"); o.value = v; o.textContent = text + (v === dflt ? " ·default" : ""); input.append(o); }
    } else {
      input = document.createElement("input"); input.type = "number"; input.step = "any";
      const dflt = getPath(JOB_PARAMS[f.kind] || {}, f.path);
      input.placeholder = dflt !== undefined ? String(dflt) : (f.hint || "default");
    }
    input.name = f.id; lab.append(input); form.append(lab);
  }
  const reset = document.createElement("button"); reset.type = "button"; reset.className = "small"; reset.textContent = "Defaults";
  reset.addEventListener("click", () => { localStorage.removeItem(acqKey()); showAcq(); });
  form.append(reset);
  form.addEventListener("change", saveAcq);
}
function showAcq() {
  const saved = acqSaved(), form = $("acq-form");
  for (const f of ACQ_FIELDS) {
    const el = form.elements[f.id];
    el.value = saved[f.id] !== undefined ? saved[f.id] : (f.options ? getPath(JOB_PARAMS[f.kind] || {}, f.path) : "");
  }
  const scan = jobParams("scan"), stack = jobParams("stack");
  $("job-scan").textContent = `Scan ${scan.plan.rows}×${scan.plan.cols}`;
  $("acq-summary").textContent = `${$("objective").value}: scan ${scan.plan.rows}×${scan.plan.cols}, ` +
    `${scan.plan.overlap_pct}% overlap, focus ${scan.focus.mode}; stack ${stack.planes} planes` +
    (stack.step_um ? ` × ${stack.step_um} µm` : "");
}
function saveAcq() {
  const form = $("acq-form"), saved = {};
  for (const f of ACQ_FIELDS) {
    const v = form.elements[f.id].value;
    if (v === "") continue;
    const dflt = getPath(JOB_PARAMS[f.kind] || {}, f.path);
    if (f.options) { if (v !== dflt) saved[f.id] = v; } else if (Number.isFinite(Number(v))) saved[f.id] = Number(v);
  }
  localStorage.setItem(acqKey(), JSON.stringify(saved));
  showAcq();
}
buildAcqForm();
$("objective").addEventListener("change", showAcq);
// the objective list arrives after the page: show this objective's settings once it is known
(async () => { for (let i = 0; i < 50 && !$("objective").value; i++) await new Promise((r) => setTimeout(r, 200)); showAcq(); })();

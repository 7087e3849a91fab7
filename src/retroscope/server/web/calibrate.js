// Calibration wizards: prepare (what to put under the objective, the few parameters), run (the calibrate.* job's
// progress, cancel), result (its numbers and the report's plots). Each wizard only starts the job. A field's
// starting value is the job's own default (its Params schema, GET /job_kinds) unless the wizard names a choice.
"use strict";

const WIZARDS = [
  { id: "pixel_scale", kind: "calibrate.pixel_scale", title: "Pixel scale", what: "µm per image pixel",
    prepare: "Put a stage micrometer under the objective and focus it (both rulers in view). Or measure by hand: " +
             "tap two points on the live image a known distance apart and give that distance.",
    fields: [{ name: "division_um", label: "micrometer division (µm)" }],
    manual: true, done: (o) => o.calibrated.some((k) => k.startsWith("pixel_scale")) || !!derivedFrom(o, "pixel_scale") },
  { id: "camera_stage", kind: "calibrate.camera_stage", title: "Camera ↔ stage", what: "rotation, flips, px per step",
    prepare: "Focus a textured part of the slide (not blank glass). The stage makes small moves in x and y and " +
             "follows the image. Needs the pixel scale.",
    fields: [{ name: "moves", label: "moves per axis" }],
    done: (o) => o.calibrated.some((k) => k.startsWith("camera_stage")) || !!derivedFrom(o, "camera_stage") },
  { id: "stage_scale", kind: "calibrate.stage_scale", title: "Stage scale", what: "µm per motor step, x and y",
    prepare: "Focus a textured area with room around it (a few hundred µm each way). Repeated moves are measured " +
             "in the image. Needs the camera ↔ stage calibration.",
    fields: [{ name: "n", label: "trials per axis, at least" }, { name: "max_n", label: "at most (until the mean is sure)" },
             { name: "steps", label: "steps per move" }],
    done: (o, m) => m && m.axes.x.calibrated.includes("stage_scale") },
  { id: "backlash", kind: "calibrate.backlash", title: "Backlash", what: "lost motion at reversals, x y z",
    prepare: "Focus a textured area. Each axis is reversed a few times and the lost motion is found from the " +
             "images (z uses the high-NA objective's focus curve).",
    fields: [{ name: "axes", label: "axes", list: true }, { name: "reversals", label: "reversals" }],
    done: (o, m) => m && m.axes.x.calibrated.includes("backlash") },
  { id: "offsets", kind: "calibrate.offsets", title: "Objective offsets", what: "parfocal z and parcentric xy",
    prepare: "Centre and focus a textured spot with the reference objective. The nosepiece is switched to the " +
             "objective to calibrate (on real hardware: turn it when asked) and the same spot is found again.",
    fields: [{ name: "reference", label: "reference objective", objective: true, value: "4x" },
             { name: "objective", label: "objective to calibrate", objective: true, value: "10x" },
             { name: "z_range_um", label: "parfocal search (± µm)" }],
    done: (o) => o.calibrated.includes("offsets") },
  { id: "all", kind: "calibrate.all", title: "Whole chain from scratch", what: "all of the above, in order",
    prepare: "Put the stage micrometer on and focus it. The pixel scale of every objective is measured; then the " +
             "job asks for the tissue slide: put it on, centre and focus a textured area, and tap \u201cSlide " +
             "changed\u201d. Camera ↔ stage, stage scale (x, y, z), backlash and offsets follow. A step that fails " +
             "stops the chain with what to do; what was measured before it is kept.",
    fields: [{ name: "stage_scale_n", label: "stage scale: moves per axis" }],
    done: (o) => o.calibrated.includes("offsets") && o.calibrated.some((k) => k.startsWith("camera_stage")) },
];

// an objective whose matrix the offsets wizard scaled from a calibrated reference (same camera, same stage: only the
// magnification differs) counts as calibrated for that step, and says from which: the reference's name, else null
function derivedFrom(o, step) {
  const ref = o.derived_from && state.objectives && state.objectives.items.find((r) => r.name === o.derived_from);
  return ref && ref.calibrated.some((k) => k.startsWith(step)) ? ref.name : null;
}

const wiz = { cur: null, job: null, motion: null };
state.wizard = wiz;

async function loadWizardList() {
  try { await loadObjectives(); wiz.motion = await api("GET", "/motion/settings"); } catch (e) {}
  const active = state.objectives && state.objectives.items.find((o) => o.active);
  const list = $("wizard-list"); list.innerHTML = "";
  const head = document.createElement("div"); head.className = "hint";
  head.textContent = `Objective ${active ? active.name : "?"} — calibrate in this order:`;
  list.append(head);
  for (const w of WIZARDS) {
    const b = document.createElement("button"); b.className = "wizard-btn"; b.id = "wizard-" + w.id;
    const done = active && w.done(active, wiz.motion);
    b.innerHTML = `<b></b><small></small>`;
    const step = { pixel_scale: "pixel_scale", camera_stage: "camera_stage" }[w.id];
    const from = done && step && !active.calibrated.some((k) => k.startsWith(step)) ? derivedFrom(active, step) : null;
    b.querySelector("b").textContent = (done ? "✓ " : "") + w.title + (from ? ` (from ${from})` : "");
    b.querySelector("small").textContent = w.what;
    b.classList.toggle("done", !!done);
    b.addEventListener("click", () => openWizard(w));
    list.append(b);
  }
}
onTab("calibrate", () => { if (!wiz.cur) loadWizardList(); });

function wizardShell(w, step) {
  const el = $("wizard"); el.hidden = false; $("wizard-list").hidden = true; el.innerHTML = "";
  el.dataset.step = step; el.dataset.wizard = w.id;
  const h = document.createElement("h3"); h.textContent = w.title;
  const steps = document.createElement("ol"); steps.className = "steps";
  ["Prepare", "Run", "Result"].forEach((s, i) => {
    const li = document.createElement("li"); li.textContent = s;
    li.className = ["prepare", "run", "result"][i] === step ? "cur" : "";
    steps.append(li);
  });
  el.append(h, steps);
  return el;
}

async function openWizard(w) {
  wiz.cur = w; wiz.job = null;
  let info = null;
  try { info = await jobKind(w.kind); } catch (e) {}
  const initial = (f) => {
    const v = f.value !== undefined ? f.value : paramDefault(info, f.name);
    return Array.isArray(v) ? v.join(",") : (v === undefined || v === null ? "" : v);
  };
  const el = wizardShell(w, "prepare");
  const p = document.createElement("p"); p.textContent = w.prepare; el.append(p);
  const form = document.createElement("form"); form.className = "settings"; form.id = "wizard-form";
  for (const f of w.fields) {
    const lab = document.createElement("label"); lab.textContent = f.label + " ";
    let input;
    if (f.objective) {
      input = document.createElement("select");
      for (const o of (state.objectives ? state.objectives.items : [])) {
        const op = document.createElement("option"); op.value = op.textContent = o.name; input.append(op);
      }
      input.value = initial(f);
    } else {
      input = document.createElement("input"); input.value = initial(f);
      if (!f.list) { input.type = "number"; input.step = "any"; }
    }
    input.name = f.name; lab.append(input); form.append(lab);
  }
  if (w.manual) {
    const box = document.createElement("div"); box.className = "manual";
    box.innerHTML = `<label><input type="checkbox" name="manual"> by hand: two taps on the live image</label>
      <label>known distance (µm) <input name="distance_um" type="number" step="any" min="0"></label>
      <div class="taps hint">—</div>`;
    form.append(box);
    form.elements.manual.addEventListener("change", (e) => {
      liveMeasure.mode = "distance"; liveMeasure.toggle(e.target.checked);
      $("measure-btn").classList.toggle("active", liveMeasure.active);
    });
    wiz.tapsTimer = setInterval(() => {
      const t = form.querySelector(".taps");
      if (!t) return clearInterval(wiz.tapsTimer);
      const pts = liveMeasure.points;
      t.textContent = form.elements.manual.checked ? (pts.length === 2 ?
        `tapped ${Math.hypot(pts[1][0] - pts[0][0], pts[1][1] - pts[0][1]).toFixed(1)} px apart` : `tap ${2 - pts.length} more`) : "—";
    }, 250);
  }
  const row = document.createElement("div"); row.className = "row";
  const start = document.createElement("button"); start.type = "submit"; start.textContent = "Start"; start.id = "wizard-start";
  const back = document.createElement("button"); back.type = "button"; back.textContent = "Back"; back.className = "small";
  back.addEventListener("click", closeWizard);
  row.append(start, back); form.append(row);
  const msg = document.createElement("div"); msg.className = "msg bad"; form.append(msg);
  form.addEventListener("submit", (e) => { e.preventDefault(); startWizard(w, form, msg); });
  el.append(form);
}

function wizardParams(w, form) {
  const params = {};
  for (const f of w.fields) {
    const v = form.elements[f.name].value;
    params[f.name] = f.objective ? v : f.list ? v.split(",").map((s) => s.trim()).filter(Boolean) : parseFloat(v);
  }
  if (w.manual && form.elements.manual.checked) {
    const pts = liveMeasure.points;
    if (pts.length !== 2) throw new Error("tap two points on the live image first");
    params.points_px = pts.map(([x, y]) => [x, y]);
    params.distance_um = parseFloat(form.elements.distance_um.value);
  }
  return params;
}

async function startWizard(w, form, msg) {
  let params;
  try { params = wizardParams(w, form); } catch (e) { msg.textContent = e.message; return; }
  try {
    stopJog();
    const r = await api("POST", "/jobs/" + w.kind, params);
    if (w.manual) { liveMeasure.toggle(false); $("measure-btn").classList.remove("active"); }
    wiz.job = r.id;
    showJob({ id: r.id, kind: w.kind, state: r.state, progress: 0, message: "" });
    showRun(w, { state: r.state, progress: 0, message: "starting" });
  } catch (e) { msg.textContent = e.message; }
}

function showRun(w, ev) {
  let el = $("wizard");
  if (el.dataset.step !== "run") {
    el = wizardShell(w, "run");
    el.insertAdjacentHTML("beforeend", `<progress id="wizard-progress" max="1" value="0"></progress><div id="wizard-msg"></div>`);
    const cancel = document.createElement("button"); cancel.textContent = "Cancel"; cancel.id = "wizard-cancel";
    cancel.addEventListener("click", () => api("DELETE", "/jobs/" + wiz.job).catch(() => {}));
    el.append(cancel);
  }
  const waiting = (ev.message || "").startsWith("slide change");  // calibrate.all waits for the tissue slide
  let go = $("wizard-slide-changed");
  if (waiting && !go) {
    go = document.createElement("button"); go.textContent = "Slide changed: go on"; go.id = "wizard-slide-changed";
    go.addEventListener("click", () => api("POST", `/jobs/${wiz.job}/finish`).then(() => go.remove()).catch(() => {}));
    el.append(go);
  } else if (!waiting && go) go.remove();
  $("wizard-progress").value = ev.progress || 0;
  $("wizard-msg").textContent = `${ev.state} · ${Math.round(100 * (ev.progress || 0))} % · ${ev.message || ""}`;
}

const num = (v, d = 3) => (typeof v === "number" ? v.toFixed(d) : "—");
function resultLines(w, r) {
  switch (w.id) {
    case "pixel_scale": return [`${num(r.um_per_px, 4)} µm/px`, `objective ${r.objective}, mode ${r.camera_mode}`,
                                `method ${r.method}, confidence ${num(r.confidence, 2)}`];
    case "camera_stage": return [`rotation ${num(r.rotation_deg, 2)}°`, `flip x ${r.flip_x ? "yes" : "no"}, flip y ${r.flip_y ? "yes" : "no"}`,
                                 `A = [${r.matrix.map((row) => row.map((v) => v.toFixed(4)).join(", ")).join("; ")}] px/µm`];
    case "stage_scale": return ["x", "y"].filter((a) => r[a]).map((a) =>
      `${a}: ${num(r[a].um_per_step, 4)} ± ${num(r[a].sd, 4)} µm/step (n ${r[a].n})`);
    case "backlash": return ["x", "y", "z"].filter((a) => r[a]).map((a) => `${a}: ${num(r[a].steps, 1)} ± ${num(r[a].sd, 1)} steps`);
    case "all": {
      const s = r.summary || {};
      return [...Object.entries(s.um_per_px || {}).map(([k, v]) => `pixel scale ${k}: ${num(v, 4)} µm/px`),
              s.rotation_deg !== undefined ? `rotation ${num(s.rotation_deg, 2)}°, flip x ${s.flip_x ? "yes" : "no"}, flip y ${s.flip_y ? "yes" : "no"}` : "",
              ...Object.entries(s.um_per_step || {}).map(([a, v]) => `stage scale ${a}: ${num(v, 5)} µm/step`),
              ...Object.entries(s.backlash_steps || {}).map(([a, v]) => `backlash ${a}: ${num(v, 1)} steps`),
              ...Object.entries(s.offsets || {}).map(([k, o]) => `offsets ${k}: parfocal ${num(o.parfocal_um, 2)} µm`)].filter(Boolean);
    }
    case "offsets": return [`${r.objective} vs ${r.reference}`, `parfocal ${num(r.parfocal_um, 2)} µm`,
                            `parcentric x ${num(r.parcentric_um[0], 1)}, y ${num(r.parcentric_um[1], 1)} µm`,
                            r.derived ? "scale and matrix derived from the reference (calibrate them too)" : ""].filter(Boolean);
  }
  return [JSON.stringify(r)];
}

async function showResult(w, job) {
  const el = wizardShell(w, "result");
  const box = document.createElement("div"); box.id = "wizard-result";
  if (job.state !== "completed") {
    box.className = "msg bad";
    box.textContent = job.state === "cancelled" ? "cancelled: nothing was written" : (job.error || job.message || "failed");
    el.append(box);
  } else {
    for (const line of resultLines(w, job.result)) { const d = document.createElement("div"); d.className = "num"; d.textContent = line; box.append(d); }
    el.append(box);
    const plots = document.createElement("div"); plots.id = "wizard-plots"; el.append(plots);
    if (job.result.report_name) {
      try {
        const rep = await api("GET", `/calibration/reports/${job.result.report_name}`);
        wiz.report = rep;
        for (const p of rep.plots) {
          const im = document.createElement("img");
          im.src = `${API}/calibration/reports/${rep.name}/${p.replace(/\.png$/, "")}.png`; im.alt = p; im.title = "tap to enlarge";
          im.addEventListener("click", () => { $("plot-img").src = im.src; $("plot-view").hidden = false; });
          plots.append(im);
        }
      } catch (e) {}
    }
  }
  const row = document.createElement("div"); row.className = "row";
  const again = document.createElement("button"); again.textContent = "Run again"; again.className = "small";
  again.addEventListener("click", () => openWizard(w));
  const done = document.createElement("button"); done.textContent = "Done"; done.id = "wizard-done";
  done.addEventListener("click", closeWizard);
  row.append(again, done); el.append(row);
  loadCamera().catch(() => {});  // a new pixel scale changes the scale bar
}

function closeWizard() {
  wiz.cur = null; wiz.job = null; $("wizard").hidden = true; $("wizard-list").hidden = false;
  if (liveMeasure.active) { liveMeasure.toggle(false); $("measure-btn").classList.remove("active"); }
  loadWizardList();
}
$("plot-close").addEventListener("click", () => { $("plot-view").hidden = true; });

state.jobListeners.push((ev) => {
  if (!wiz.cur || ev.id !== wiz.job) return;
  if (["completed", "failed", "cancelled"].includes(ev.state)) {
    if ($("wizard").dataset.step === "result") return;
    $("wizard").dataset.step = "finishing";
    api("GET", "/jobs/" + ev.id).then((j) => showResult(wiz.cur, j)).catch(() => {});
  } else showRun(wiz.cur, ev);
});

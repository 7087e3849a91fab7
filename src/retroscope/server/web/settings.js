// Settings: motion (PUT /motion/settings), camera (PUT /camera/settings), objectives (PUT /objectives/{name}),
// storage (GET /storage) and network/token (GET /server). A refused value is shown at its field.
"use strict";

function fieldError(form, err) {
  form.querySelectorAll(".bad-field").forEach((e) => e.classList.remove("bad-field"));
  const msg = form.querySelector(".msg");
  const leaf = (err.field || "").split(".").pop();
  const names = { x_um: ["x_lo", "x_hi"], y_um: ["y_lo", "y_hi"], white_balance: ["wb_r", "wb_g", "wb_b"] }[leaf] || [leaf];
  const fields = names.map((n) => form.elements[n]).filter((el) => el instanceof Element);
  fields.forEach((el) => el.classList.add("bad-field"));
  // name the field as its form does ("soft limit x (µm)"), not as the API does ("limits.x_um")
  const label = fields.length ? fieldLabel(fields[0]) : "";
  msg.textContent = label ? `${label}: ${err.message}` : err.message; msg.className = "msg bad";
  if (fields.length) { fields[0].scrollIntoView({ block: "center" }); fields[0].focus({ preventScroll: true }); }
  else msg.scrollIntoView({ block: "nearest" });
}
function fieldLabel(el) {
  const holder = el.closest("label, .pair");
  if (!holder) return "";
  const own = holder.matches("label") ? [...holder.childNodes].filter((n) => n.nodeType === 3).map((n) => n.textContent).join("")
                                      : (holder.querySelector("span") || {}).textContent || "";
  return own.trim();
}
function ok(form, text) {
  form.querySelectorAll(".bad-field").forEach((e) => e.classList.remove("bad-field"));
  const msg = form.querySelector(".msg"); msg.textContent = text; msg.className = "msg ok";
}
const numOrNull = (v) => (v === "" ? null : Number(v));

async function loadMotionSettings() {
  const m = await api("GET", "/motion/settings"), f = $("set-motion").elements;
  const sel = f.compensation; sel.innerHTML = "";
  for (const c of m.compensations) { const o = document.createElement("option"); o.value = o.textContent = c; sel.append(o); }
  sel.value = m.compensation; f.closed_loop.checked = m.closed_loop;
  f.step_delay_us.value = m.step_delay_us ?? ""; f.step_delay_us.disabled = !m.step_delay_settable;
  [f.x_lo.value, f.x_hi.value] = m.limits.x_um; [f.y_lo.value, f.y_hi.value] = m.limits.y_um;
  f.z_min_um.value = m.limits.z_min_um ?? "";
  const ax = $("set-motion").querySelector(".axes"); ax.innerHTML = "";
  for (const [a, v] of Object.entries(m.axes)) {
    const d = document.createElement("div");
    d.textContent = `${a}: ${v.um_per_step.toPrecision(4)} µm/step, backlash ${v.backlash_steps.toFixed(0)} steps` +
                    (v.calibrated.length ? ` (calibrated: ${v.calibrated.join(", ")})` : " (not calibrated)");
    ax.append(d);
  }
  state.motionSettings = m;
}
$("set-motion").addEventListener("submit", async (e) => {
  e.preventDefault();
  const f = e.target.elements;
  const body = { compensation: f.compensation.value, closed_loop: f.closed_loop.checked,
                 limits: { x_um: [Number(f.x_lo.value), Number(f.x_hi.value)], y_um: [Number(f.y_lo.value), Number(f.y_hi.value)],
                           z_min_um: numOrNull(f.z_min_um.value) } };
  if (!f.step_delay_us.disabled && f.step_delay_us.value !== "") body.step_delay_us = Number(f.step_delay_us.value);
  try { await api("PUT", "/motion/settings", body); await loadMotionSettings(); ok(e.target, "saved"); }
  catch (err) { fieldError(e.target, err); }
});

async function loadCameraSettings() {
  const c = await api("GET", "/camera/settings"), f = $("set-camera").elements;
  state.camera = c;
  const sel = f.mode; sel.innerHTML = "";
  for (const m of c.modes) { const o = document.createElement("option"); o.value = m.name; o.textContent = `${m.name} ${m.width}×${m.height}`; sel.append(o); }
  sel.value = c.mode; f.exposure_ms.value = c.exposure_ms; f.gain.value = c.gain;
  [f.wb_r.value, f.wb_g.value, f.wb_b.value] = c.white_balance;
  const msg = $("set-camera").querySelector(".msg");
  if (c.locked_by) { msg.textContent = `locked by ${c.locked_by} while it runs`; msg.className = "msg"; }
}
$("set-camera").addEventListener("submit", async (e) => {
  e.preventDefault();
  const f = e.target.elements;
  const body = { exposure_ms: Number(f.exposure_ms.value), gain: Number(f.gain.value),
                 white_balance: [Number(f.wb_r.value), Number(f.wb_g.value), Number(f.wb_b.value)] };
  if (f.mode.value !== state.camera.mode) body.mode = f.mode.value;
  try { await api("PUT", "/camera/settings", body); await loadCameraSettings(); ok(e.target, "saved"); }
  catch (err) { fieldError(e.target, err); }
});

async function loadObjectiveSettings() {
  const r = await api("GET", "/objectives"), list = $("set-objectives").querySelector(".list");
  list.innerHTML = "";
  const mode = state.camera ? state.camera.mode : null;
  for (const o of r.items) {
    const form = document.createElement("form"); form.className = "objective"; form.dataset.name = o.name;
    const upp = mode && o.um_per_px[mode];
    form.innerHTML = `<b></b> <small></small>
      <div class="pair"><label>magnification <input name="magnification" type="number" step="any"></label>
        <label>NA <input name="na" type="number" step="0.01"></label><label>parfocal µm <input name="parfocal_um" type="number" step="any"></label></div>
      <button type="submit" class="small">Save</button><div class="msg"></div>`;
    form.querySelector("b").textContent = o.name + (o.active ? " (in use)" : "");
    form.querySelector("small").textContent = `${upp ? upp.toFixed(4) + " µm/px" : "no pixel scale"} · DOF ${o.dof_um.toFixed(1)} µm · ${o.source}`;
    form.elements.magnification.value = o.magnification; form.elements.na.value = o.na; form.elements.parfocal_um.value = o.parfocal_um;
    form.addEventListener("submit", async (e) => {
      e.preventDefault();
      const f = form.elements;
      try {
        await api("PUT", `/objectives/${encodeURIComponent(o.name)}`, { magnification: Number(f.magnification.value),
          na: Number(f.na.value), parfocal_um: Number(f.parfocal_um.value) });
        ok(form, "saved"); loadObjectives().catch(() => {});
      } catch (err) { fieldError(form, err); }
    });
    list.append(form);
  }
}

async function loadStorage() {
  const s = await api("GET", "/storage"), box = $("set-storage").querySelector(".info");
  const gb = (b) => (b / 1e9).toFixed(1) + " GB";
  box.innerHTML = "";
  for (const line of [`data: ${s.data_dir}`, `library: ${s.library}`, `${gb(s.free_bytes)} free of ${gb(s.total_bytes)}`,
                      `${s.captures} captures`, `profiles: ${s.config_dir}`]) {
    const d = document.createElement("div"); d.textContent = line; box.append(d);
  }
  if (s.free_bytes < 2e9) box.insertAdjacentHTML("beforeend", `<div class="msg bad">less than 2 GB free</div>`);
}

async function loadNetwork() {
  const n = await api("GET", "/server"), box = $("set-network").querySelector(".info");
  box.innerHTML = "";
  const lines = [`listening on ${n.host}`, n.token_required ? "a token is required (bound beyond this machine)"
                                                            : "no token (only this machine can connect)"];
  for (const line of lines) { const d = document.createElement("div"); d.textContent = line; box.append(d); }
  if (n.token) {  // only ever sent to a client on the instrument itself
    const d = document.createElement("div"); d.className = "token";
    d.innerHTML = `token: <code hidden></code> <button type="button" class="small">show</button>`;
    d.querySelector("code").textContent = n.token;
    d.querySelector("button").addEventListener("click", (e) => { const c = d.querySelector("code"); c.hidden = !c.hidden; e.target.textContent = c.hidden ? "show" : "hide"; });
    box.append(d);
  }
}
$("set-network").addEventListener("submit", (e) => {
  e.preventDefault();
  const tok = e.target.elements.token.value.trim();
  if (!tok) return;
  setToken(tok); ok(e.target, "token stored in this browser; reloading");
  setTimeout(() => location.reload(), 300);
});

onTab("settings", () => {
  loadMotionSettings().catch(() => {});
  loadCameraSettings().then(loadObjectiveSettings).catch(() => {});
  loadStorage().catch(() => {});
  loadNetwork().catch(() => {});
});

// First start, and every start until it is done: say plainly what is not calibrated yet for the objective in
// use and offer the wizards in their order (the Calibrate tab). The wizards' own `done` tests decide.
"use strict";

async function refreshCalibrationHint() {
  let motion = null;
  try { await loadObjectives(); motion = await api("GET", "/motion/settings"); } catch (e) { return; }
  const active = state.objectives && state.objectives.items.find((o) => o.active);
  const missing = active ? WIZARDS.filter((w) => !w.done(active, motion)).map((w) => w.title) : [];
  const hint = $("calib-hint");
  hint.hidden = missing.length === 0;
  if (missing.length)
    hint.querySelector("span").textContent = `${active.name} not calibrated: ${missing.join(", ")}`;
  hint.title = "Until calibrated, sizes and moves use the nominal optics and stage";
}
$("calib-hint-open").addEventListener("click", () => $("tab-btn-calibrate").click());
// a wizard's result changes what is missing; the wizard list is re-read when one closes
onTab("control", refreshCalibrationHint);
$("objective").addEventListener("change", () => setTimeout(refreshCalibrationHint, 300));
refreshCalibrationHint();

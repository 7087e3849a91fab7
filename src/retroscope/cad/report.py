"""report.json and report.md: derived dimensions, print settings, bill of materials, checks."""

from __future__ import annotations

import math

from retroscope.cad.geometry import Derived
from retroscope.cad.sheet import Sheet


def bill_of_materials(sheet: Sheet) -> list[dict]:
    """The parts that are bought, not printed, for one microscope."""
    m = sheet.drive.motor.name
    return [
        {"qty": 3, "item": f"{m} stepper motor", "for": "fine focus, X and Y"},
        {"qty": 1, "item": "Sangaboard v0.5 motor controller (or 3 x ULN2003 driver boards and an Arduino Nano)",
         "for": "driving the three motors"},
        {"qty": 1, "item": "KW10-type microswitch with lever (20 x 6.4 x 10.2 mm, 9.5 mm hole spacing)",
         "for": "Z endstop"},
        {"qty": 8, "item": "M3x8 screw + M3 nut", "for": "motor ears (2 per motor); focus motor bracket to the "
                                                          "feet bracket (2, nuts in its traps)"},
        {"qty": 2, "item": "M3x12 screw + M3 nut", "for": "Z endstop bracket to the focus motor bracket"},
        {"qty": 1, "item": "M3x16 screw + M3 nut", "for": "XY gearbox clamp ring"},
        {"qty": 2, "item": "M3x6 grub screw", "for": "focus coupler on the knob, camera tube on the phototube"},
        {"qty": 2, "item": "M2x8 self-tapping screw", "for": "microswitch"},
        {"qty": 1, "item": "2-core cable, 0.5 m, and a 2-pin connector", "for": "Z endstop to the controller"},
    ]


def print_settings(sheet: Sheet) -> dict:
    p = sheet.print
    return {"nozzle_mm": p.nozzle_mm, "layer_height_mm": p.layer_height_mm, "material": p.material,
            "infill_percent": p.infill_percent, "wall_thickness_mm": p.wall_thickness_mm,
            "perimeters": math.ceil(p.wall_thickness_mm / p.nozzle_mm - 1e-9),
            "press_fit_clearance_mm": p.press_fit_clearance_mm, "sliding_clearance_mm": p.sliding_clearance_mm,
            "note": "gears and pinions at 100% infill; the camera thread at 0.12 mm layers"}


def derived_summary(sheet: Sheet, der: Derived) -> dict:
    mot = sheet.drive.motor
    axes = {}
    for a, ax in der.axes.items():
        knob = sheet.stage_knobs.x if a == "x" else sheet.stage_knobs.y
        axes[a] = {
            "module_mm": ax.module_mm, "pinion": ax.pinion.summary(), "sleeve_gear": ax.sleeve.summary(),
            "standard_centre_distance_mm": round(ax.standard_centre_distance_mm, 4),
            "centre_distance_mm": round(ax.centre_distance_mm, 4),
            "reduction": ax.reduction, "knob_travel_per_turn_mm": knob.travel_per_turn_mm,
            "um_per_step": round(ax.um_per_step, 4), "motor_azimuth_deg": ax.azimuth_deg,
            "sleeve_bore_mm": round(ax.sleeve_bore_mm, 4), "sleeve_z_mm": ax.sleeve_z,
            "pinion_z_mm": ax.pinion_z, "upper_knob": ax.is_upper,
        }
    return {
        "gear_module": {"module_mm": der.module.module_mm, "why": der.module.why, "bounds": der.module.bounds},
        "axes": axes,
        "focus": {"coupling": "1:1 shaft coupler", "knob_travel_per_turn_um": sheet.fine_focus.travel_per_turn_um,
                  "um_per_step": round(der.focus_um_per_step, 5), "coupler_bore_mm": round(der.coupler_bore_mm, 4),
                  "coupler_x_mm": der.coupler_x, "motor_plate_x_mm": round(der.focus_plate_x, 4)},
        "motor": {"name": mot.name, "steps_per_revolution": mot.steps_per_revolution,
                  "steps_basis": "half-steps: 64 per rotor turn x 63.68395:1 gear train (about 4076; the "
                                 "nominal 4096 would overstate the reduction by 0.5%)",
                  "shaft_bore_mm": round(der.shaft_bore_mm, 4), "shaft_flats_bore_mm": round(der.shaft_flats_bore_mm, 4)},
        "gearbox": {"plate_mm": der.gearbox_plate_mm, "plate_top_z_mm": der.gearbox_plate_top_z,
                    "clamp_ring_z_mm": der.clamp_ring_z, "clamp_ring_bore_mm": round(der.clamp_ring_bore_mm, 4),
                    "spine_azimuth_deg": round(der.spine_azimuth_deg, 2), "spine_radius_mm": round(der.spine_radius_mm, 3)},
        "feet_bracket": {"plate_mm": der.feet_bracket_mm, "pad_mm": der.feet_pad_mm, "feet": der.feet_bracket_feet},
        "camera": der.camera,
        "z_endstop": der.endstop,
        "design_rules": der.design_rules,
    }


def markdown(report: dict) -> str:
    d = report["derived"]
    lines = [f"# Adapter parts for {report['sheet']['name']}", "",
             f"Sheet: `{report['sheet']['path']}`. Status: **{'all checks pass' if report['ok'] else 'CHECKS FAIL'}** "
             f"({report['checks_passed']} passed, {report['checks_failed']} failed).", "",
             "## Gears", "", d["gear_module"]["why"] + ".", "",
             "| axis | module | pinion : sleeve | pitch diameters (mm) | tip diameters (mm) | centre distance (mm) "
             "| reduction | knob travel/turn (mm) | µm/step |", "|---|---|---|---|---|---|---|---|---|"]
    for a, ax in d["axes"].items():
        lines.append(f"| {a.upper()} | {ax['module_mm']:g} | {ax['pinion']['teeth']} : {ax['sleeve_gear']['teeth']} | "
                     f"{ax['pinion']['pitch_diameter_mm']:g} / {ax['sleeve_gear']['pitch_diameter_mm']:g} | "
                     f"{ax['pinion']['tip_diameter_mm']:g} / {ax['sleeve_gear']['tip_diameter_mm']:g} | "
                     f"{ax['centre_distance_mm']:.3f} (standard {ax['standard_centre_distance_mm']:g}) | "
                     f"{ax['reduction']:g}:1 | {ax['knob_travel_per_turn_mm']:g} | {ax['um_per_step']:.4f} |")
    f = d["focus"]
    m = d["motor"]
    lines += ["", f"Fine focus: {f['coupling']}, {f['knob_travel_per_turn_um']:g} µm per knob turn → "
              f"**{f['um_per_step']:.4f} µm/step**.", "",
              f"Motor: {m['name']}, {m['steps_per_revolution']:g} steps per output turn ({m['steps_basis']}).", "",
              "Module bounds considered:", ""]
    for b in d["gear_module"]["bounds"]:
        lines.append(f"- module {'≥' if b['kind'] == 'min' else '≤'} {b['module_mm']:g}: {b['reason']}")
    c = d["camera"]
    lines += ["", "## Other derived dimensions", "",
              f"- Gearbox plate {d['gearbox']['plate_mm']:g} mm, top at z {d['gearbox']['plate_top_z_mm']:g}; clamp "
              f"ring bore {d['gearbox']['clamp_ring_bore_mm']:g} mm at z {d['gearbox']['clamp_ring_z_mm'][0]:g}–"
              f"{d['gearbox']['clamp_ring_z_mm'][1]:g}.",
              f"- Focus coupler bore {f['coupler_bore_mm']:g} mm; focus motor plate at x {f['motor_plate_x_mm']:g}.",
              f"- Feet bracket {d['feet_bracket']['plate_mm']:g} mm under the base, pad {d['feet_bracket']['pad_mm']:g} mm.",
              f"- Camera: {c['mount']} thread {c['thread_major_mm']:g} x {c['thread_pitch_mm']:g} mm, bore "
              f"{c['bore_mm']:g} mm; sensor {c['sensor_above_phototube_top_mm']:.2f} mm above the phototube top "
              f"(flange focal distance {c['flange_focal_distance_mm']:g} mm).", "",
              "## Parts", "", "| part | files | size on the bed (mm) | volume (cm³) | print |", "|---|---|---|---|---|"]
    for p in report["parts"]:
        s = p["bed_size_mm"]
        lines.append(f"| {p['title']} | `{p['files']['stl']}`, `.3mf`, `.step` | {s[0]:.1f} x {s[1]:.1f} x {s[2]:.1f} | "
                     f"{p['volume_mm3'] / 1000:.2f} | {p['print_notes']} |")
    ps = report["print_settings"]
    lines += ["", "## Print settings", "",
              f"{ps['material']}, {ps['nozzle_mm']:g} mm nozzle, {ps['layer_height_mm']:g} mm layers, "
              f"{ps['perimeters']} perimeters ({ps['wall_thickness_mm']:g} mm walls), {ps['infill_percent']:g}% infill; "
              f"{ps['note']}. Clearances: press fit {ps['press_fit_clearance_mm']:g} mm, sliding "
              f"{ps['sliding_clearance_mm']:g} mm (diametral).", "",
              "## Bill of materials (not printed)", "", "| qty | item | for |", "|---|---|---|"]
    for b in report["bom"]:
        lines.append(f"| {b['qty']} | {b['item']} | {b['for']} |")
    lines += ["", "## Checks", "", "| check | subject | result | detail |", "|---|---|---|---|"]
    for ch in report["checks"]:
        lines.append(f"| {ch['name']} | {ch['subject']} | {'pass' if ch['passed'] else '**FAIL**'} | {ch['message']} |")
    lines += ["", "## Pictures", ""]
    for pic in report["pictures"]:
        lines.append(f"![{pic}]({pic})")
    return "\n".join(lines) + "\n"

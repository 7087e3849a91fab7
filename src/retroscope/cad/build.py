"""One build: sheet → derived geometry → parts → files → checks on the written solids → pictures → report."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from retroscope.atomic import write_bytes_atomic
from retroscope.cad import checks as ck
from retroscope.cad.export import read_step, write_part
from retroscope.cad.geometry import Derived, derive
from retroscope.cad.microscope import hardware_items, microscope_items
from retroscope.cad.parts import Part, build_parts
from retroscope.cad.render import HARDWARE, MICROSCOPE, PRINTED, Drawable, render
from retroscope.cad.report import bill_of_materials, derived_summary, markdown, print_settings
from retroscope.cad.sheet import Sheet, load_sheet

Progress = Callable[[str, int, int], None]  # (what, done, total)


@dataclass
class BuildResult:
    report: dict
    parts: list[Part]
    derived: Derived
    out_dir: Path

    @property
    def ok(self) -> bool:
        return self.report["ok"]


def build(sheet: Sheet | str | Path, out_dir: str | Path, *, pictures: bool = True,
          progress: Progress | None = None) -> BuildResult:
    """Build every part of `sheet` into `out_dir`. Raises SheetError or SheetConflict for a bad sheet."""
    sheet_path = None
    if not isinstance(sheet, Sheet):
        sheet_path = Path(sheet)
        sheet = load_sheet(sheet_path)
    out = Path(out_dir)
    der = derive(sheet)
    out.mkdir(parents=True, exist_ok=True)
    n_parts = 10
    total = n_parts * 2 + 3 + (n_parts + 3 if pictures else 0)
    step = [0]

    def tick(what: str) -> None:
        step[0] += 1
        if progress:
            progress(what, step[0], total)

    parts = build_parts(sheet, der, progress=lambda key: tick(f"built {key}"))
    checks: list[ck.Check] = []
    part_rows = []
    for p in parts:
        bed = p.printable()
        files = write_part(bed, out, p.key, p.title)
        solid = read_step(files["step"])  # every measurement is on the written files
        checks.append(ck.check_manifold(p, files["stl"], solid))
        checks += ck.check_walls(p, solid)
        checks += ck.check_bores(p, solid)
        bb = bed.bounding_box()
        part_rows.append({"key": p.key, "title": p.title, "files": {k: v.name for k, v in files.items()},
                          "bed_size_mm": [round(bb.size.X, 2), round(bb.size.Y, 2), round(bb.size.Z, 2)],
                          "volume_mm3": round(float(p.solid.volume), 1), "carrier": p.carrier,
                          "print_notes": p.print_notes})
        tick(f"wrote and measured {p.key}")
    by_key = {p.key: p for p in parts}
    checks += ck.check_gear_mesh(sheet, der, by_key, steps=3)
    tick("gear mesh")
    hardware = hardware_items(sheet, der)
    scope = microscope_items(sheet)
    inter, inter_summary = ck.check_interference(sheet, ck.bodies_for_checks(parts, hardware, scope))
    checks += inter
    tick("interference through the stage travel")
    pictures_written: list[str] = []
    if pictures:
        for p in parts:
            name = f"{p.key}.png"
            render([Drawable(p.printable(), PRINTED)], out / name, p.title, tolerance=0.05, size_px=(700, 600))
            pictures_written.append(name)
            tick(f"picture of {p.key}")
        scene = ([Drawable(i.solid, MICROSCOPE, 0.35) for i in scope] + [Drawable(h.solid, HARDWARE) for h in hardware]
                 + [Drawable(p.solid, PRINTED) for p in parts])
        render(scene, out / "assembly.png", f"{sheet.name}: parts on the microscope", tolerance=0.5,
               size_px=(1200, 1000))
        tick("assembly picture")
        k = sheet.stage_knobs
        r = max(ax.centre_distance_mm for ax in der.axes.values()) + 45
        lo = np.array([k.axis_x_mm - r, k.axis_y_mm - r, der.gearbox_plate_top_z - 35])
        hi = np.array([k.axis_x_mm + r, k.axis_y_mm + r, der.clamp_ring_z[1] + 20])
        render(scene, out / "assembly-xy-drive.png", "XY drive: sleeve gears, pinions, gearbox bracket", view=(18, -50),
               tolerance=0.2, bounds=(lo, hi))
        tick("XY drive picture")
        ff = sheet.fine_focus
        lo = np.array([ff.coarse_knob_face_x_mm - 20, ff.axle_y_mm - 60, 0])
        hi = np.array([der.focus_plate_x + 45, ff.axle_y_mm + 60, max(der.focus_plate_top_z, der.endstop["lever_top_z_mm"]) + 15])
        render(scene, out / "assembly-focus-drive.png", "Focus drive: coupler, motor bracket, endstop, feet bracket",
               view=(20, -35), tolerance=0.2, bounds=(lo, hi))
        tick("focus drive picture")
        pictures_written += ["assembly.png", "assembly-xy-drive.png", "assembly-focus-drive.png"]
    failed = [c for c in checks if not c.passed]
    report = {
        "sheet": {"name": sheet.name, "path": str(sheet_path) if sheet_path else None},
        "ok": not failed,
        "checks_passed": len(checks) - len(failed),
        "checks_failed": len(failed),
        "derived": derived_summary(sheet, der),
        "print_settings": print_settings(sheet),
        "parts": part_rows,
        "bom": bill_of_materials(sheet),
        "interference": inter_summary,
        "checks": [c.as_dict() for c in checks],
        "pictures": pictures_written,
        "sheet_values": sheet.model_dump(mode="json"),
    }
    write_bytes_atomic(out / "report.json", (json.dumps(report, indent=2, default=_json) + "\n").encode())
    write_bytes_atomic(out / "report.md", markdown(report).encode())
    return BuildResult(report, parts, der, out)


def _json(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, tuple):
        return list(o)
    raise TypeError(f"not JSON: {type(o)}")

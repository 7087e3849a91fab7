"""Checks before printing, measured on the solids: closed manifold parts, wall thicknesses, bores, the gear
mesh, and interference between the parts and the microscope anywhere in the stage travel.

Every check returns a `Check` (name, passed, measured figures, a message); `failed` ones are what the
build refuses to call printable.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import build123d as bd
import numpy as np
from OCP.BRepAdaptor import BRepAdaptor_Surface

from retroscope.cad.geometry import Derived, knob_offset, stage_positions
from retroscope.cad.microscope import Item
from retroscope.cad.parts import Bore, Part, WallProbe, knob_axis, motor_xy
from retroscope.cad.sheet import Sheet

VOLUME_TOL_MM3 = 0.01  # an overlap below this is touching faces, not interference
RADIUS_TOL_MM = 1e-3


@dataclass
class Check:
    name: str
    subject: str
    passed: bool
    message: str
    figures: dict = field(default_factory=dict)

    def as_dict(self) -> dict:
        return {"name": self.name, "subject": self.subject, "passed": self.passed, "message": self.message,
                "figures": self.figures}


# --- measuring -------------------------------------------------------------------------------------------

def _xform(loc: bd.Location, point, direction) -> tuple[bd.Vector, bd.Vector]:
    p = (loc * bd.Location(tuple(point))).position
    q = (loc * bd.Location(tuple(np.add(point, direction)))).position
    return p, (q - p).normalized()


def coaxial_cylinders(solid: bd.Shape, point: bd.Vector, direction: bd.Vector) -> list[tuple[bd.Face, float]]:
    """Cylindrical faces of `solid` whose axis runs through `point` along `direction`, with their radii."""
    out = []
    for f in solid.faces():
        if f.geom_type != bd.GeomType.CYLINDER:
            continue
        cyl = BRepAdaptor_Surface(f.wrapped).Cylinder()
        ax = cyl.Axis()
        d = bd.Vector(ax.Direction().X(), ax.Direction().Y(), ax.Direction().Z())
        if abs(abs(d.dot(direction)) - 1) > 1e-6:
            continue
        o = bd.Vector(ax.Location().X(), ax.Location().Y(), ax.Location().Z())
        off = point - o
        if (off - d * off.dot(d)).length > 1e-3:
            continue
        out.append((f, cyl.Radius()))
    return out


def measure_bore(solid: bd.Shape, bore: Bore, loc: bd.Location) -> float:
    """Diameter of the hole at the probe: the innermost coaxial cylinder there ('round'), or twice the
    distance from the axis to the solid (the width across the flats, 'double-d')."""
    p, d = _xform(loc, bore.point, bore.direction)
    if bore.shape == "double-d":
        return 2 * solid.distance_to(p)
    here = [r for f, r in coaxial_cylinders(solid, p, d) if abs(f.distance_to(p) - r) < 1e-4]
    return 2 * min(here) if here else math.nan


def measure_wall(solid: bd.Shape, probe: WallProbe, loc: bd.Location) -> float:
    """Least distance from the hole's faces to every face that does not touch them."""
    p, d = _xform(loc, probe.point, probe.direction)
    inner = [f for f, r in coaxial_cylinders(solid, p, d) if abs(r - probe.radius_mm) < RADIUS_TOL_MM]
    if not inner:
        return math.nan
    inner_edges = [e for f in inner for e in f.edges()]
    others = []
    for f in solid.faces():
        if any(f.is_same(g) for g in inner):
            continue
        if any(e.is_same(g) for e in f.edges() for g in inner_edges):
            continue  # touches the hole: an end face or a hole that breaks into it
        others.append(f)
    if not others:
        return math.inf
    return bd.Compound(inner).distance_to(bd.Compound(others))


def mesh_of(path: Path):
    import trimesh

    return trimesh.load_mesh(str(path), force="mesh")


# --- per-part checks on the written files ----------------------------------------------------------------

def check_manifold(part: Part, stl: Path, step_solid: bd.Shape) -> Check:
    mesh = mesh_of(stl)
    bodies = len(mesh.split(only_watertight=False))
    solids = len(step_solid.solids())
    vol_err = abs(mesh.volume - part.solid.volume) / part.solid.volume
    ok = (bool(mesh.is_watertight) and bool(mesh.is_winding_consistent) and bodies == 1 and solids == 1
          and bool(step_solid.is_valid) and mesh.volume > 0 and vol_err < 0.01)
    figs = {"watertight": bool(mesh.is_watertight), "winding_consistent": bool(mesh.is_winding_consistent),
            "mesh_bodies": bodies, "step_solids": solids, "step_valid": bool(step_solid.is_valid),
            "volume_mm3": round(float(part.solid.volume), 2), "stl_volume_mm3": round(float(mesh.volume), 2),
            "triangles": int(len(mesh.faces))}
    msg = (f"one closed manifold solid, {figs['volume_mm3']} mm3" if ok else
           f"not one closed manifold solid: {figs}")
    return Check("closed manifold solid", part.key, ok, msg, figs)


def check_walls(part: Part, step_solid: bd.Shape) -> list[Check]:
    out = []
    for w in part.walls:
        t = measure_wall(step_solid, w, part.to_print)
        ok = not math.isnan(t) and t >= w.min_mm - 1e-3
        out.append(Check("wall thickness", part.key, ok,
                         f"{w.label}: {t:.3f} mm (minimum {w.min_mm:g})" if not math.isnan(t) else
                         f"{w.label}: hole of radius {w.radius_mm:g} not found on the solid",
                         {"label": w.label, "measured_mm": round(t, 4), "minimum_mm": w.min_mm}))
    return out


def check_bores(part: Part, step_solid: bd.Shape) -> list[Check]:
    out = []
    for b in part.bores:
        d = measure_bore(step_solid, b, part.to_print)
        ok = not math.isnan(d) and abs(d - b.expected_mm) < 0.01
        out.append(Check("bore uses the sheet's clearance", part.key, ok,
                         f"{b.label}: {d:.3f} mm = {b.nominal_mm:g} + {b.clearance_name} {b.clearance_mm:g}"
                         if ok else f"{b.label}: measured {d:.3f} mm, expected {b.nominal_mm:g} + "
                         f"{b.clearance_name} {b.clearance_mm:g} = {b.expected_mm:g}",
                         {"label": b.label, "measured_mm": round(d, 4), "nominal_mm": b.nominal_mm,
                          "clearance_mm": b.clearance_mm, "clearance_field": b.clearance_name}))
    return out


# --- gear mesh -------------------------------------------------------------------------------------------

def _mesh_volumes(sheet: Sheet, der: Derived, sleeve: Part, pinion: Part, axis: str, shift_mm: float,
                  steps: int) -> list[float]:
    """Overlap of the pair turned through one pinion pitch, the pinion moved `shift_mm` towards the knob."""
    ax = der.axes[axis]
    kx, ky = knob_axis(sheet)
    shaft, _, _ = motor_xy(sheet, ax)
    u = np.array([kx, ky]) - shaft
    u = u / np.linalg.norm(u) * shift_mm
    pin_axis = bd.Axis((float(shaft[0]), float(shaft[1]), 0), (0, 0, 1))
    knob = bd.Axis((kx, ky, 0), (0, 0, 1))
    vols = []
    for i in range(steps):
        theta = 360.0 / ax.pinion.teeth * i / steps
        p = pinion.solid.rotate(pin_axis, theta).moved(bd.Location((float(u[0]), float(u[1]), 0)))
        g = sleeve.solid.rotate(knob, -theta * ax.pinion.teeth / ax.sleeve.teeth)
        common = p & g
        vols.append(float(common.volume) if common is not None else 0.0)
    return vols


def contact_ratio(der: Derived, axis: str) -> float:
    ax = der.axes[axis]
    p, g = ax.pinion, ax.sleeve
    alpha = math.radians(p.pressure_angle_deg)
    a = ax.centre_distance_mm
    ra1, ra2 = p.tip_diameter_mm / 2, g.tip_diameter_mm / 2
    rb1, rb2 = p.base_diameter_mm / 2, g.base_diameter_mm / 2
    alpha_w = math.acos((rb1 + rb2) / a)
    length = math.sqrt(ra1**2 - rb1**2) + math.sqrt(ra2**2 - rb2**2) - a * math.sin(alpha_w)
    return length / (math.pi * ax.module_mm * math.cos(alpha))


def check_gear_mesh(sheet: Sheet, der: Derived, parts: dict[str, Part], steps: int = 6) -> list[Check]:
    out = []
    for axis in ("x", "y"):
        ax = der.axes[axis]
        sleeve, pinion = parts[f"{axis}-knob-sleeve-gear"], parts[f"{axis}-motor-pinion"]
        at = _mesh_volumes(sheet, der, sleeve, pinion, axis, 0.0, steps)
        closer = ax.centre_distance_mm - ax.standard_centre_distance_mm + 0.25 * ax.module_mm
        near = _mesh_volumes(sheet, der, sleeve, pinion, axis, closer, 1)
        eps = contact_ratio(der, axis)
        ok = max(at) < VOLUME_TOL_MM3 and max(near) > VOLUME_TOL_MM3 and eps >= 1.2
        figs = {"centre_distance_mm": round(ax.centre_distance_mm, 4), "steps_through_one_pitch": steps,
                "max_overlap_mm3": round(max(at), 5),
                "overlap_0.25_module_closer_mm3": round(max(near), 3), "contact_ratio": round(eps, 3)}
        msg = (f"{axis.upper()} pair meshes at {ax.centre_distance_mm:.3f} mm without interference through one "
               f"pitch (overlap {max(at):.4f} mm3; {max(near):.1f} mm3 when 0.25 module closer); contact ratio "
               f"{eps:.2f}") if ok else (f"{axis.upper()} pair: overlap {max(at):.4f} mm3 at the centre distance, "
                                         f"{max(near):.3f} mm3 0.25 module closer, contact ratio {eps:.2f} (>= 1.2)")
        out.append(Check("gear mesh without interference", f"{axis}-gear-pair", ok, msg, figs))
    return out


# --- interference anywhere in the stage travel -----------------------------------------------------------

@dataclass
class Body:
    key: str
    title: str
    solid: bd.Shape
    carrier: str
    kind: str  # printed, hardware, microscope
    skip: frozenset = frozenset()


def bodies_for_checks(parts: list[Part], hardware: list[Item], scope: list[Item]) -> list[Body]:
    out = [Body(p.key, p.title, p.sweep, p.carrier, "printed", frozenset({p.meshes_with} - {None})) for p in parts]
    out += [Body(h.key, h.title, h.solid, h.carrier, h.kind) for h in hardware + scope]
    return out


def _offset(sheet: Sheet, carrier: str, dx: float, dy: float) -> tuple[float, float]:
    if carrier == "stage":
        return dx, dy
    if carrier == "knobs":
        return knob_offset(sheet, dx, dy)
    return 0.0, 0.0


def _bbox_overlap(a, b, da, db) -> bool:
    amin, amax = (a.min.X, a.min.Y, a.min.Z), (a.max.X, a.max.Y, a.max.Z)
    bmin, bmax = (b.min.X, b.min.Y, b.min.Z), (b.max.X, b.max.Y, b.max.Z)
    return all(amin[i] + da[i] < bmax[i] + db[i] and bmin[i] + db[i] < amax[i] + da[i] for i in range(3))


def check_interference(sheet: Sheet, bodies: list[Body]) -> tuple[list[Check], dict]:
    """Every pair that may touch (not two microscope bodies, not a meshing gear pair), at each stage
    position for pairs on different carriers; one Check per pair of bodies, failing if any position overlaps."""
    boxes = [b.solid.bounding_box() for b in bodies]
    worst: dict[tuple[int, int], tuple[float, tuple[float, float]]] = {}
    tested = 0
    seen = set()
    for dx, dy in stage_positions(sheet):
        offs = [_offset(sheet, b.carrier, dx, dy) for b in bodies]
        for i in range(len(bodies)):
            for j in range(i + 1, len(bodies)):
                a, b = bodies[i], bodies[j]
                if a.kind == "microscope" and b.kind == "microscope":
                    continue
                if b.key in a.skip or a.key in b.skip:
                    continue
                rel = (round(offs[j][0] - offs[i][0], 6), round(offs[j][1] - offs[i][1], 6))
                if (i, j, rel) in seen:
                    continue
                seen.add((i, j, rel))
                da, db = (offs[i][0], offs[i][1], 0.0), (offs[j][0], offs[j][1], 0.0)
                worst.setdefault((i, j), (0.0, (dx, dy)))
                if not _bbox_overlap(boxes[i], boxes[j], da, db):
                    continue
                tested += 1
                sa = a.solid.moved(bd.Location(da))
                sb = b.solid.moved(bd.Location(db))
                common = sa & sb
                v = float(common.volume) if common is not None else 0.0
                if v > worst[(i, j)][0]:
                    worst[(i, j)] = (v, (dx, dy))
    checks = []
    for (i, j), (v, (dx, dy)) in sorted(worst.items()):
        a, b = bodies[i], bodies[j]
        if v > VOLUME_TOL_MM3:
            checks.append(Check("no interference", f"{a.key} / {b.key}", False,
                                f"{a.title} intersects {b.title} by {v:.1f} mm3 with the stage at "
                                f"({dx:+g}, {dy:+g}) mm from mid-travel",
                                {"overlap_mm3": round(v, 3), "stage_offset_mm": [dx, dy]}))
    n_pairs = len(worst)
    summary = {"pairs": n_pairs, "boolean_tests": tested, "stage_positions": stage_positions(sheet),
               "tolerance_mm3": VOLUME_TOL_MM3}
    if not checks:
        checks.append(Check("no interference", "all parts", True,
                            f"no part intersects another or the microscope at {len(stage_positions(sheet))} stage "
                            f"positions ({n_pairs} pairs, {tested} solid intersections computed)", summary))
    return checks, summary

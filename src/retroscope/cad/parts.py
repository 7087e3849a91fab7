"""The printed parts, one function each, built with build123d (OpenCascade) in the microscope's frame.

Each part is made where it sits on the microscope (table frame, mm; see `sheet`), which is what the
interference checks and the assembly picture use; `to_print` turns it onto the print bed for the files.
Bores and wall probes are given in the table frame, so that the checks can measure the written solids.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import build123d as bd
import numpy as np
from bd_warehouse.gear import SpurGear
from scipy.spatial import ConvexHull

from retroscope.cad.geometry import (
    M3_CLEAR_MM,
    M3_TAP_MM,
    NUT_POCKET_MM,
    RUNNING_GAP_MM,
    SET_SCREW_BOSS_MM,
    SWITCH_BODY_MM,
    SWITCH_HOLE_SPACING_MM,
    FOCUS_PLATE_MM,
    AxisDrive,
    Derived,
)
from retroscope.cad.sheet import Sheet

MIN3 = (bd.Align.MIN, bd.Align.MIN, bd.Align.MIN)
CCM = (bd.Align.CENTER, bd.Align.CENTER, bd.Align.MIN)
X, Y, Z = (1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)


@dataclass(frozen=True)
class Bore:
    """A hole that fits something: measured on the written solid as twice the distance from its axis."""

    label: str
    point: tuple[float, float, float]  # on the axis, inside the hole
    direction: tuple[float, float, float]
    nominal_mm: float  # what goes in (measured on the microscope or the motor)
    clearance_mm: float  # from the sheet
    clearance_name: str  # which sheet field
    shape: str = "round"  # or "double-d": then the inscribed width is measured (flats)

    @property
    def expected_mm(self) -> float:
        return self.nominal_mm + self.clearance_mm


@dataclass(frozen=True)
class WallProbe:
    """A designed wall around a cylindrical hole: the least distance from the hole's faces to every face
    not touching them must be >= min_mm."""

    label: str
    point: tuple[float, float, float]
    direction: tuple[float, float, float]
    radius_mm: float
    min_mm: float


@dataclass
class Part:
    key: str  # file stem
    title: str
    solid: bd.Part  # in the table frame
    carrier: str  # "stand" (fixed), "stage" (moves with the stage), "knobs" (moves with the knob axis)
    to_print: bd.Location  # table frame -> print bed
    envelope: bd.Part | None = None  # what a turning part sweeps (None: the solid itself)
    bores: list[Bore] = field(default_factory=list)
    walls: list[WallProbe] = field(default_factory=list)
    meshes_with: str | None = None
    print_notes: str = ""
    printed: bool = True

    @property
    def sweep(self) -> bd.Part:
        return self.envelope if self.envelope is not None else self.solid

    def printable(self) -> bd.Part:
        return self.solid.moved(self.to_print)


# --- helpers ---------------------------------------------------------------------------------------------

def box(x0, x1, y0, y1, z0, z1) -> bd.Part:
    return bd.Box(x1 - x0, y1 - y0, z1 - z0, align=MIN3).moved(bd.Location((x0, y0, z0)))


def zcyl(r, z0, z1, x=0.0, y=0.0) -> bd.Part:
    return bd.Cylinder(r, z1 - z0, align=CCM).moved(bd.Location((x, y, z0)))


def xcyl(r, x0, x1, y=0.0, z=0.0) -> bd.Part:
    """A cylinder along +x from x0 to x1."""
    return bd.Cylinder(r, x1 - x0, align=CCM).moved(bd.Location((x0, y, z), (0, 90, 0)))


def hull_plate(points: list[tuple[float, float]], z0: float, z1: float) -> bd.Part:
    pts = np.asarray(points)
    hull = ConvexHull(pts)
    poly = [tuple(map(float, pts[i])) for i in hull.vertices]
    face = bd.Face(bd.Wire.make_polygon([bd.Vector(x, y, 0) for x, y in poly], close=True))
    return bd.extrude(face, z1 - z0).moved(bd.Location((0, 0, z0)))


def circle_pts(cx, cy, r, n=48) -> list[tuple[float, float]]:
    r = r / math.cos(math.pi / n)  # the polygon contains the circle
    return [(cx + r * math.cos(2 * math.pi * i / n), cy + r * math.sin(2 * math.pi * i / n)) for i in range(n)]


def to_bed(solid: bd.Part, rotation: tuple[float, float, float] = (0, 0, 0)) -> bd.Location:
    """The placement that turns `solid` by `rotation` and sets it centred on the bed, bottom at z = 0."""
    rot = bd.Location((0, 0, 0), rotation)
    bb = solid.moved(rot).bounding_box()
    c = (bb.min + bb.max) / 2
    return bd.Location((-c.X, -c.Y, -bb.min.Z)) * rot


def double_d(diameter: float, flats: float, z0: float, z1: float) -> bd.Part:
    """A shaft (or hole) of `diameter` with two flats `flats` apart, along z."""
    return zcyl(diameter / 2, z0, z1) & box(-diameter, diameter, -flats / 2, flats / 2, z0, z1)


def gear(teeth: int, module: float, pressure_angle: float, z0: float, z1: float, root_fillet: float) -> bd.Part:
    """Involute spur gear along z (bd_warehouse), turned so that a tooth points along +x."""
    g = SpurGear(module, teeth, pressure_angle, z1 - z0, root_fillet=root_fillet, align=CCM)
    return g.rotate(bd.Axis.Z, -180.0 / teeth).moved(bd.Location((0, 0, z0)))


def external_thread(major: float, pitch: float, length: float) -> tuple[bd.Part, float]:
    """A solid core with a 60-degree (ISO/UN basic profile) male thread, along z from 0 to `length`.

    Swept along a helix and trimmed to length: tessellates into a closed mesh, which bd_warehouse's
    thread (faded ends) does not. Returns the solid and the core (minor) radius.
    """
    depth = 0.5413 * pitch  # 5/8 of the fundamental triangle's height
    r_min = major / 2 - depth
    x0 = r_min - 0.1  # the profile's root sinks into the core so that the fuse is clean
    helix = bd.Helix(pitch, length + 2 * pitch, x0, center=(0, 0, -pitch))
    prof = bd.Face(bd.Wire.make_polygon([bd.Vector(x0, 0, -pitch - 0.4 * pitch),
                                         bd.Vector(major / 2, 0, -pitch - pitch / 16),
                                         bd.Vector(major / 2, 0, -pitch + pitch / 16),
                                         bd.Vector(x0, 0, -pitch + 0.4 * pitch)], close=True))
    thread = bd.sweep(prof, helix, is_frenet=True) & zcyl(major / 2 + 1, 0, length)
    return zcyl(r_min, 0, length) + thread, r_min


def unit(az_deg: float) -> np.ndarray:
    return np.array([math.cos(math.radians(az_deg)), math.sin(math.radians(az_deg))])


# --- XY drive --------------------------------------------------------------------------------------------

def knob_axis(sheet: Sheet) -> tuple[float, float]:
    return sheet.stage_knobs.axis_x_mm, sheet.stage_knobs.axis_y_mm


def motor_xy(sheet: Sheet, ax: AxisDrive) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Shaft position, can centre and the ear direction of an XY motor, in plan."""
    k = np.array(knob_axis(sheet))
    u = unit(ax.azimuth_deg)
    shaft = k + ax.centre_distance_mm * u
    can = shaft + sheet.drive.motor.shaft_offset_mm * u  # the can sits outboard of its shaft
    return shaft, can, np.array([-u[1], u[0]])


def sleeve_gear(sheet: Sheet, der: Derived, axis: str) -> Part:
    ax = der.axes[axis]
    kx, ky = knob_axis(sheet)
    z0, z1 = ax.sleeve_z
    g = gear(ax.sleeve.teeth, ax.module_mm, ax.sleeve.pressure_angle_deg, z0, z1, 0.2 * ax.module_mm)
    # A tooth gap faces the pinion (a pinion tooth points at the knob axis).
    g = g.rotate(bd.Axis.Z, ax.azimuth_deg + 180.0 / ax.sleeve.teeth).moved(bd.Location((kx, ky, 0)))
    solid = g - zcyl(ax.sleeve_bore_mm / 2, z0 - 1, z1 + 1, kx, ky)
    env = zcyl(ax.sleeve.tip_diameter_mm / 2, z0, z1, kx, ky) - zcyl(ax.sleeve_bore_mm / 2, z0 - 1, z1 + 1, kx, ky)
    knob = sheet.stage_knobs.x if axis == "x" else sheet.stage_knobs.y
    mid = (kx, ky, (z0 + z1) / 2)
    return Part(f"{axis}-knob-sleeve-gear", f"{axis.upper()} knob sleeve gear ({ax.sleeve.teeth} teeth, module "
                f"{ax.module_mm:g})", solid, "knobs", to_bed(solid), env,
                bores=[Bore(f"{axis} knob bore", mid, Z, knob.diameter_mm, sheet.print.press_fit_clearance_mm,
                            "print.press_fit_clearance_mm")],
                walls=[WallProbe(f"{axis} sleeve wall under the tooth roots", mid, Z, ax.sleeve_bore_mm / 2,
                                 sheet.print.wall_thickness_mm)],
                meshes_with=f"{axis}-motor-pinion",
                print_notes="print standing on an end face; no supports. Press onto the knob (warm it if tight).")


def motor_pinion(sheet: Sheet, der: Derived, axis: str) -> Part:
    ax = der.axes[axis]
    mot = sheet.drive.motor
    shaft, _, _ = motor_xy(sheet, ax)
    p0, p1 = ax.pinion_z
    t0, t1 = ax.pinion_teeth_z
    local = gear(ax.pinion.teeth, ax.module_mm, ax.pinion.pressure_angle_deg, t0, t1, 0.2 * ax.module_mm)
    env = zcyl(ax.pinion.tip_diameter_mm / 2, t0, t1)
    if t0 > p0 + 1e-9:  # the upper pinion reaches up past the lower gear on a thinner hub
        local = local + zcyl(ax.pinion_hub_diameter_mm / 2, p0, t0 + 0.01)
        env = env + zcyl(ax.pinion_hub_diameter_mm / 2, p0, t0 + 0.01)
    shaft_top = der.gearbox_plate_top_z - der.gearbox_plate_mm + mot.shaft_length_mm
    hole = double_d(der.shaft_bore_mm, der.shaft_flats_bore_mm, p0 - 1, shaft_top + RUNNING_GAP_MM)
    local = local - hole
    env = env - hole
    # A pinion tooth points at the knob axis; the flats turn with it (any angle works for the shaft).
    place = bd.Location((float(shaft[0]), float(shaft[1]), 0), (0, 0, ax.azimuth_deg + 180))
    solid = local.moved(place)
    mid = (float(shaft[0]), float(shaft[1]), (p0 + min(shaft_top, t1)) / 2)
    return Part(f"{axis}-motor-pinion", f"{axis.upper()} motor pinion ({ax.pinion.teeth} teeth)", solid, "knobs",
                to_bed(solid), env.moved(place),
                bores=[Bore(f"{axis} pinion shaft bore", mid, Z, mot.shaft_diameter_mm,
                            sheet.print.press_fit_clearance_mm, "print.press_fit_clearance_mm"),
                       Bore(f"{axis} pinion shaft flats", mid, Z, mot.shaft_flats_mm,
                            sheet.print.press_fit_clearance_mm, "print.press_fit_clearance_mm", "double-d")],
                walls=[WallProbe(f"{axis} pinion wall around the shaft", mid, Z, der.shaft_bore_mm / 2,
                                 sheet.print.wall_thickness_mm)],
                meshes_with=f"{axis}-knob-sleeve-gear",
                print_notes="print with the shaft hole down; 100% infill for the teeth. Press onto the motor shaft.")


def xy_gearbox_bracket(sheet: Sheet, der: Derived) -> Part:
    p, mot = sheet.print, sheet.drive.motor
    w = p.wall_thickness_mm
    k = np.array(knob_axis(sheet))
    top = der.gearbox_plate_top_z
    bot = top - der.gearbox_plate_mm
    pts: list[tuple[float, float]] = []
    holes: list[bd.Part] = []
    walls: list[WallProbe] = []
    bores: list[Bore] = []
    boss_hole = mot.boss_diameter_mm + p.sliding_clearance_mm
    for ax in der.axes.values():
        shaft, can, ear = motor_xy(sheet, ax)
        pts += circle_pts(*shaft, boss_hole / 2 + w)
        pts += circle_pts(*can, mot.body_diameter_mm / 2)
        for s in (-1, 1):
            e = can + s * mot.ear_spacing_mm / 2 * ear
            pts += circle_pts(*e, mot.screw_clearance_mm / 2 + w + 0.5)
            holes.append(zcyl(mot.screw_clearance_mm / 2, bot - 1, top + 1, *e))
            walls.append(WallProbe(f"{ax.axis} motor screw hole", (float(e[0]), float(e[1]), (top + bot) / 2), Z,
                                   mot.screw_clearance_mm / 2, w))
        holes.append(zcyl(boss_hole / 2, bot - 1, top + 1, *shaft))
        c = (float(shaft[0]), float(shaft[1]), (top + bot) / 2)
        bores.append(Bore(f"{ax.axis} motor boss hole", c, Z, mot.boss_diameter_mm, p.sliding_clearance_mm,
                          "print.sliding_clearance_mm"))
        walls.append(WallProbe(f"{ax.axis} plate around the motor boss", c, Z, boss_hole / 2, w))
    # Spine: from the plate up to the clamp ring, outside every turning gear, away from the motors.
    su = unit(der.spine_azimuth_deg)
    sc = k + der.spine_radius_mm * su
    spine_w, spine_d = 10.0, 6.0
    r0, r1 = der.clamp_ring_z
    spine = (bd.Box(spine_d, spine_w, r1 - bot, align=CCM)
             .rotate(bd.Axis.Z, der.spine_azimuth_deg).moved(bd.Location((float(sc[0]), float(sc[1]), bot))))
    for dx, dy in ((-1, -1), (-1, 1), (1, -1), (1, 1)):
        corner = sc + su * dx * spine_d / 2 + np.array([-su[1], su[0]]) * dy * spine_w / 2
        pts.append((float(corner[0]), float(corner[1])))
    plate = hull_plate(pts, bot, top)
    # Clamp ring on the fixed knob housing, split on the side away from the spine, one M3 screw across.
    ring_in = der.clamp_ring_bore_mm / 2
    ring_out = ring_in + w + 1.0
    ring = zcyl(ring_out, r0, r1, *k)
    arm_len = der.spine_radius_mm - ring_out + 1.0
    arm = (bd.Box(arm_len, spine_w, r1 - r0, align=(bd.Align.MIN, bd.Align.CENTER, bd.Align.MIN))
           .moved(bd.Location((ring_out - 1.0, 0, r0))).rotate(bd.Axis.Z, der.spine_azimuth_deg)
           .moved(bd.Location((float(k[0]), float(k[1]), 0))))
    ear_len, ear_w = 9.0, 12.0
    cu = -su
    ears = (bd.Box(ring_out - 1 + ear_len, ear_w, r1 - r0, align=(bd.Align.MIN, bd.Align.CENTER, bd.Align.MIN))
            .moved(bd.Location((0, 0, r0))).rotate(bd.Axis.Z, der.spine_azimuth_deg + 180)
            .moved(bd.Location((float(k[0]), float(k[1]), 0))))
    slit = (bd.Box(ring_out + ear_len + 2, 1.5, r1 - r0 + 2, align=(bd.Align.MIN, bd.Align.CENTER, bd.Align.MIN))
            .moved(bd.Location((0, 0, r0 - 1))).rotate(bd.Axis.Z, der.spine_azimuth_deg + 180)
            .moved(bd.Location((float(k[0]), float(k[1]), 0))))
    hc = k + cu * (ring_out + ear_len / 2)
    screw = (bd.Cylinder(M3_CLEAR_MM / 2, ear_w + 2, align=CCM)
             .moved(bd.Location((0, -(ear_w + 2) / 2, 0), (-90, 0, 0)))
             .rotate(bd.Axis.Z, der.spine_azimuth_deg + 180)
             .moved(bd.Location((float(hc[0]), float(hc[1]), (r0 + r1) / 2))))
    solid = plate + spine + ring + arm + ears
    solid = solid - zcyl(ring_in, r0 - 1, r1 + 1, *k) - slit - screw
    for h in holes:
        solid = solid - h
    mid = (float(k[0]), float(k[1]), (r0 + r1) / 2)
    bores.append(Bore("clamp ring on the knob housing", mid, Z, sheet.stage_knobs.housing_diameter_mm,
                      p.sliding_clearance_mm, "print.sliding_clearance_mm"))
    walls.append(WallProbe("clamp ring", mid, Z, ring_in, w))
    return Part("xy-gearbox-bracket", "XY gearbox bracket (both motors, clamp on the knob housing)", solid,
                "knobs", to_bed(solid), bores=bores, walls=walls,
                print_notes="print plate-down with supports under the clamp ring and its arm. Motors hang under "
                            "the plate (M3x8 + nuts); the clamp screw is an M3x16 + nut.")


# --- fine focus ------------------------------------------------------------------------------------------

def focus_coupler(sheet: Sheet, der: Derived) -> Part:
    ff, p, mot = sheet.fine_focus, sheet.print, sheet.drive.motor
    y, z = ff.axle_y_mm, ff.axle_height_mm
    x0, x1 = der.coupler_x
    w0, w1 = der.coupler_web_x
    r_out = der.coupler_outer_mm / 2
    body = xcyl(r_out, x0, x1, y, z)
    xm = (x0 + w0) / 2  # the set screw grips the middle of the knob
    boss = box(xm - 4, xm + 4, y - 4, y + 4, z, z + der.coupler_bore_mm / 2 + SET_SCREW_BOSS_MM)
    body = body + boss
    body = body - xcyl(der.coupler_bore_mm / 2, x0 - 1, w0, y, z)
    dd = (double_d(der.shaft_bore_mm, der.shaft_flats_bore_mm, 0, x1 - w1 + 1)
          .moved(bd.Location((0, 0, 0), (0, 90, 0))).moved(bd.Location((w1, y, z))))
    body = body - dd - zcyl(M3_TAP_MM / 2, z, z + der.coupler_bore_mm / 2 + SET_SCREW_BOSS_MM + 1, xm, y)
    env = xcyl(der.coupler_swept_radius_mm, x0, x1, y, z) - xcyl(der.coupler_bore_mm / 2, x0 - 1, w0, y, z) - dd
    knob_mid = ((x0 + w0) / 2 - 3, y, z)
    d_mid = ((w1 + x1) / 2, y, z)
    return Part("focus-shaft-coupler", "Fine-focus shaft coupler (knob bore, M3 set screw, D-shaft end)", body,
                "stand", to_bed(body, (0, 90, 0)), env,
                bores=[Bore("fine-focus knob bore", knob_mid, X, ff.knob_diameter_mm, p.sliding_clearance_mm,
                            "print.sliding_clearance_mm"),
                       Bore("focus motor shaft bore", d_mid, X, mot.shaft_diameter_mm, p.press_fit_clearance_mm,
                            "print.press_fit_clearance_mm"),
                       Bore("focus motor shaft flats", d_mid, X, mot.shaft_flats_mm, p.press_fit_clearance_mm,
                            "print.press_fit_clearance_mm", "double-d")],
                walls=[WallProbe("coupler wall around the knob", knob_mid, X, der.coupler_bore_mm / 2,
                                 p.wall_thickness_mm),
                       WallProbe("coupler wall around the shaft", d_mid, X, der.shaft_bore_mm / 2,
                                 p.wall_thickness_mm)],
                print_notes="print with the shaft end down; no supports. M3 grub screw self-tapped into the boss.")


def focus_motor_bracket(sheet: Sheet, der: Derived) -> Part:
    ff, p, mot = sheet.fine_focus, sheet.print, sheet.drive.motor
    w = p.wall_thickness_mm
    x0 = der.focus_plate_x
    x1 = x0 + FOCUS_PLATE_MM
    y0, y1 = der.focus_plate_y
    zb = der.feet_pad_mm
    zt = der.focus_plate_top_z
    can_z = ff.axle_height_mm - mot.shaft_offset_mm
    plate = box(x0, x1, y0, y1, zb, zt)
    flange_len = 30.0
    flange = box(x0, x1 + flange_len, y0, y1, zb, zb + 4)
    rib_t = 3.0
    rib_h = max(5.0, min(60.0, can_z - mot.ear_width_mm / 2 - 1 - zb))
    solid = plate + flange
    for ry in (y0, y1 - rib_t):
        tri = bd.Face(bd.Wire.make_polygon([bd.Vector(x1 - 0.01, 0, zb), bd.Vector(x1 + flange_len, 0, zb),
                                            bd.Vector(x1 - 0.01, 0, zb + rib_h)], close=True))
        solid = solid + bd.extrude(tri, rib_t, dir=(0, 1, 0)).moved(bd.Location((0, ry, 0)))
    boss_hole = mot.boss_diameter_mm + p.sliding_clearance_mm
    solid = solid - xcyl(boss_hole / 2, x0 - 1, x1 + 1, ff.axle_y_mm, ff.axle_height_mm)
    walls = [WallProbe("plate around the motor boss", ((x0 + x1) / 2, ff.axle_y_mm, ff.axle_height_mm), X,
                       boss_hole / 2, w)]
    for s in (-1, 1):
        ey = ff.axle_y_mm + s * mot.ear_spacing_mm / 2
        solid = solid - xcyl(mot.screw_clearance_mm / 2, x0 - 1, x1 + 1, ey, can_z)
        walls.append(WallProbe("motor screw hole", ((x0 + x1) / 2, ey, can_z), X, mot.screw_clearance_mm / 2, w))
    for hz in endstop_hole_z(der):
        solid = solid - xcyl(M3_CLEAR_MM / 2, x0 - 1, x1 + 1, sheet.z_endstop.switch_y_mm, hz)
    for fy in flange_hole_y(der):
        solid = solid - zcyl(M3_CLEAR_MM / 2, zb - 1, zb + 5, x1 + flange_len - 8, fy)
        walls.append(WallProbe("flange screw hole", (x1 + flange_len - 8, fy, zb + 2), Z, M3_CLEAR_MM / 2, w))
    return Part("focus-motor-bracket", "Focus motor bracket (stands on the feet bracket)", solid, "stand",
                to_bed(solid),
                bores=[Bore("focus motor boss hole", ((x0 + x1) / 2, ff.axle_y_mm, ff.axle_height_mm), X,
                            mot.boss_diameter_mm, p.sliding_clearance_mm, "print.sliding_clearance_mm")],
                walls=walls,
                print_notes="print standing on its flange; no supports (holes bridge). Motor on the outer face "
                            "with 2 x M3x8 + nuts; 2 x M3x8 down into the nuts in the feet bracket.")


def flange_hole_y(der: Derived) -> tuple[float, float]:
    y0, y1 = der.focus_plate_y
    return (y0 + 7.0, y1 - 7.0)


def endstop_hole_z(der: Derived) -> tuple[float, float]:
    return (der.focus_plate_top_z - 5.0, der.focus_plate_top_z - 15.0)


def z_endstop_bracket(sheet: Sheet, der: Derived) -> Part:
    p = sheet.print
    x0 = der.focus_plate_x
    sy = sheet.z_endstop.switch_y_mm
    sx = sheet.z_endstop.switch_x_mm
    top = der.endstop["arm_top_z_mm"]
    zt = der.focus_plate_top_z
    tab_t, half = 4.0, 6.0
    arm_t = 4.0
    z_lo = min(zt - 20.0, top - arm_t)
    z_hi = max(zt, top)
    tab = box(x0 - tab_t, x0, sy - half, sy + half, z_lo, z_hi)
    arm = box(sx - SWITCH_BODY_MM[0] / 2 - 2, x0 - tab_t + 0.01, sy - half, sy + half, top - arm_t, top)
    solid = tab + arm
    walls = []
    for hz in endstop_hole_z(der):
        solid = solid - xcyl(M3_CLEAR_MM / 2, x0 - tab_t - 1, x0 + 1, sy, hz)
        walls.append(WallProbe("tab screw hole", (x0 - tab_t / 2, sy, hz), X, M3_CLEAR_MM / 2, p.wall_thickness_mm))
    for s in (-1, 1):
        hx = sx + s * SWITCH_HOLE_SPACING_MM / 2
        solid = solid - zcyl(1.8 / 2, top - arm_t - 1, top + 1, hx, sy)  # M2 self-tapping
        walls.append(WallProbe("switch screw hole", (hx, sy, top - arm_t / 2), Z, 0.9, p.wall_thickness_mm))
    return Part("z-endstop-bracket", "Z endstop bracket (microswitch under the focus-moving part)", solid, "stand",
                to_bed(solid, (0, 90, 0)), walls=walls,
                print_notes="print lying on the face that meets the focus bracket; no supports. Switch with 2 x "
                            "M2x8 self-tapping screws; 2 x M3x12 + nuts to the focus bracket.")


# --- feet and camera -------------------------------------------------------------------------------------

def feet_bracket(sheet: Sheet, der: Derived) -> Part:
    p = sheet.print
    w = p.wall_thickness_mm
    t = der.feet_bracket_mm
    x0 = der.focus_plate_x
    x1 = x0 + FOCUS_PLATE_MM + 30.0
    y0, y1 = der.focus_plate_y
    pad = [(x0, y0), (x1, y0), (x0, y1), (x1, y1)]
    cuts: list[bd.Part] = []
    bores, walls = [], []
    solid = box(x0, x1, y0, y1, 0, der.feet_pad_mm)
    for i in der.feet_bracket_feet:  # one tapered arm from each ring to the pad
        f = sheet.feet[i]
        bore = f.diameter_mm + p.sliding_clearance_mm
        solid = solid + hull_plate(circle_pts(f.x_mm, f.y_mm, bore / 2 + w) + pad, 0, t)
        cuts.append(zcyl(bore / 2, -1, t + 1, f.x_mm, f.y_mm))
        c = (f.x_mm, f.y_mm, t / 2)
        bores.append(Bore(f"foot {i} ring", c, Z, f.diameter_mm, p.sliding_clearance_mm, "print.sliding_clearance_mm"))
        walls.append(WallProbe(f"foot {i} ring", c, Z, bore / 2, w))
    # The two tower screws come down through the pad into nuts set in the underside.
    for fy in flange_hole_y(der):
        hx = x1 - 8
        cuts.append(zcyl(M3_CLEAR_MM / 2, -1, der.feet_pad_mm + 1, hx, fy))
        nut = bd.extrude(bd.RegularPolygon((5.5 + 0.3) / math.sqrt(3), 6), NUT_POCKET_MM)
        cuts.append(nut.moved(bd.Location((hx, fy, -0.01))))  # leaves pad - pocket >= the wall above the nut
    for c in cuts:
        solid = solid - c
    return Part("feet-mounting-bracket", "Feet mounting bracket (rings round two feet, pad for the focus tower)",
                solid, "stand", to_bed(solid), bores=bores, walls=walls,
                print_notes="print flat; no supports. Lift the microscope, set the rings round its right-hand feet.")


def camera_adapter_tube(sheet: Sheet, der: Derived) -> Part:
    cam, p = sheet.camera, sheet.print
    w = p.wall_thickness_mm
    c = der.camera
    x, y = cam.phototube_x_mm, cam.phototube_y_mm
    bore = c["bore_mm"]
    z0 = c["tube_bottom_z_mm"]
    zs = c["shoulder_z_mm"]
    top_in = cam.phototube_top_z_mm + RUNNING_GAP_MM
    major = c["thread_major_mm"] - p.press_fit_clearance_mm  # a printed male thread runs a little small
    threaded, core_r = external_thread(major, c["thread_pitch_mm"], c["thread_length_mm"])
    aperture = min(core_r - w, bore / 2)
    outer = max(bore / 2 + w, c["thread_major_mm"] / 2 + 1.5)
    tube = zcyl(outer, z0, zs, x, y) + threaded.moved(bd.Location((x, y, zs - 0.01)))
    zb = z0 + min(8.0, cam.insertion_mm / 2)
    boss = box(x + outer - 1, x + bore / 2 + SET_SCREW_BOSS_MM, y - 4, y + 4, zb - 4, zb + 4)
    tube = tube + boss
    tube = tube - zcyl(bore / 2, z0 - 1, top_in, x, y) - zcyl(aperture, top_in - 0.01, zs + c["thread_length_mm"] + 1, x, y)
    tube = tube - xcyl(M3_TAP_MM / 2, x, x + bore / 2 + SET_SCREW_BOSS_MM + 1, y, zb)
    mid = (x, y, (z0 + top_in) / 2 - 2)
    mount = {"c-mount": "C-mount (1\"-32 UN)", "t2": "T2 (M42x0.75)", "dslr-t2": "T2 (M42x0.75) for a DSLR T2 ring"}
    return Part("camera-adapter-tube", f"Camera adapter tube ({mount[cam.mount]} male thread)", tube, "stand",
                to_bed(tube),
                bores=[Bore("phototube bore", mid, Z, cam.phototube_diameter_mm, p.sliding_clearance_mm,
                            "print.sliding_clearance_mm")],
                walls=[WallProbe("tube wall over the phototube", mid, Z, bore / 2, w)],
                print_notes="print standing, thread up; 0.12 mm layers for the thread. M3 grub screw in the boss.")


def build_parts(sheet: Sheet, der: Derived, progress=None) -> list[Part]:
    """Every printed part, in the table frame."""
    makers = [
        lambda: focus_coupler(sheet, der),
        lambda: focus_motor_bracket(sheet, der),
        lambda: z_endstop_bracket(sheet, der),
        lambda: sleeve_gear(sheet, der, "x"),
        lambda: sleeve_gear(sheet, der, "y"),
        lambda: motor_pinion(sheet, der, "x"),
        lambda: motor_pinion(sheet, der, "y"),
        lambda: xy_gearbox_bracket(sheet, der),
        lambda: feet_bracket(sheet, der),
        lambda: camera_adapter_tube(sheet, der),
    ]
    parts = []
    for make in makers:
        parts.append(make())
        if progress:
            progress(parts[-1].key)
    return parts

"""A simple solid model of the microscope (what the parts must not touch) and of the bought parts.

Boxes and cylinders from the sheet's measurements: base, feet, pillar, focus knobs, stage, the stacked
XY knobs with their housing, the phototube; and the 28BYJ-48 motors and the endstop switch where the
parts hold them. Each item says what carries it, so that the checks can move it through the stage travel.
"""

from __future__ import annotations

from dataclasses import dataclass

import math

import build123d as bd

from retroscope.cad.geometry import SWITCH_BODY_MM, SWITCH_LEVER_MM, FOCUS_PLATE_MM, Derived, stacked_knobs
from retroscope.cad.parts import box, double_d, motor_xy, xcyl, zcyl
from retroscope.cad.sheet import Sheet


@dataclass
class Item:
    key: str
    title: str
    solid: bd.Part
    carrier: str  # "stand", "stage" or "knobs"
    kind: str  # "microscope" or "hardware"


def microscope_items(sheet: Sheet) -> list[Item]:
    s = sheet
    fh, bt = s.feet_height_mm, s.base_top_z_mm
    items = [Item(f"foot-{i}", f"foot {i}", zcyl(f.diameter_mm / 2, 0, f.height_mm, f.x_mm, f.y_mm), "stand",
                  "microscope") for i, f in enumerate(s.feet)]
    b = s.base
    items.append(Item("base", "base", box(-b.width_mm / 2, b.width_mm / 2, -b.depth_mm / 2, b.depth_mm / 2, fh, bt),
                      "stand", "microscope"))
    st = s.stand
    items.append(Item("pillar", "pillar", box(st.centre_x_mm - st.width_mm / 2, st.centre_x_mm + st.width_mm / 2,
                                              st.centre_y_mm - st.depth_mm / 2, st.centre_y_mm + st.depth_mm / 2,
                                              bt - 0.01, st.top_z_mm), "stand", "microscope"))
    ff = s.fine_focus
    side = st.centre_x_mm + st.width_mm / 2
    for sign, name in ((1, "right"), (-1, "left")):
        c0, c1 = sorted((sign * (side - 0.01), sign * ff.coarse_knob_face_x_mm))
        f0, f1 = sorted((sign * ff.coarse_knob_face_x_mm, sign * ff.knob_face_x_mm))
        items.append(Item(f"coarse-knob-{name}", f"{name} coarse-focus knob",
                          xcyl(ff.coarse_knob_diameter_mm / 2, c0, c1, ff.axle_y_mm, ff.axle_height_mm), "stand",
                          "microscope"))
        items.append(Item(f"fine-knob-{name}", f"{name} fine-focus knob",
                          xcyl(ff.knob_diameter_mm / 2, f0, f1, ff.axle_y_mm, ff.axle_height_mm), "stand",
                          "microscope"))
    sg = s.stage
    z0 = sg.underside_z_mm
    items.append(Item("stage", "stage plate", box(sg.centre_x_mm - sg.width_mm / 2, sg.centre_x_mm + sg.width_mm / 2,
                                                  sg.centre_y_mm - sg.depth_mm / 2, sg.centre_y_mm + sg.depth_mm / 2,
                                                  z0, z0 + sg.thickness_mm), "stage", "microscope"))
    k = s.stage_knobs
    (la, lk), (ua, uk) = stacked_knobs(s)
    for axis, knob in ((la, lk), (ua, uk)):
        items.append(Item(f"{axis}-knob", f"{axis.upper()} stage knob",
                          zcyl(knob.diameter_mm / 2, knob.z_bottom_mm, knob.z_bottom_mm + knob.length_mm,
                               k.axis_x_mm, k.axis_y_mm), "knobs", "microscope"))
    top = uk.z_bottom_mm + uk.length_mm
    items.append(Item("knob-housing", "knob housing", zcyl(k.housing_diameter_mm / 2, top - 0.01,
                                                           top + k.housing_length_mm, k.axis_x_mm, k.axis_y_mm),
                      "knobs", "microscope"))
    items.append(Item("knob-shaft", "knob shaft", zcyl(min(lk.diameter_mm, uk.diameter_mm) / 4,
                                                       lk.z_bottom_mm + lk.length_mm - 0.01, uk.z_bottom_mm + 0.01,
                                                       k.axis_x_mm, k.axis_y_mm), "knobs", "microscope"))
    cam = s.camera
    items.append(Item("phototube", "phototube", zcyl(cam.phototube_diameter_mm / 2,
                                                     max(bt, cam.phototube_top_z_mm - cam.insertion_mm - 30),
                                                     cam.phototube_top_z_mm, cam.phototube_x_mm, cam.phototube_y_mm),
                      "stand", "microscope"))
    return items


def motor_solid_z(sheet: Sheet, shaft_xy, can_xy, ear_dir, face_z: float, flats_deg: float) -> bd.Part:
    """A 28BYJ-48-like motor hanging under a plate whose underside is at `face_z`, shaft pointing up."""
    m = sheet.drive.motor
    can = zcyl(m.body_diameter_mm / 2, face_z - m.body_height_mm, face_z - 0.01, *can_xy)
    ears = (bd.Box(m.ear_spacing_mm + m.ear_width_mm, m.ear_width_mm, m.ear_thickness_mm,
                   align=(bd.Align.CENTER, bd.Align.CENTER, bd.Align.MAX))
            .rotate(bd.Axis.Z, _deg(ear_dir)).moved(bd.Location((float(can_xy[0]), float(can_xy[1]), face_z - 0.01))))
    boss = zcyl(m.boss_diameter_mm / 2, face_z - 0.02, face_z + m.boss_height_mm, *shaft_xy)
    shaft = (double_d(m.shaft_diameter_mm, m.shaft_flats_mm, face_z, face_z + m.shaft_length_mm)
             .rotate(bd.Axis.Z, flats_deg).moved(bd.Location((float(shaft_xy[0]), float(shaft_xy[1]), 0))))
    return can + ears + boss + shaft


def _deg(v) -> float:
    return math.degrees(math.atan2(float(v[1]), float(v[0])))


def hardware_items(sheet: Sheet, der: Derived) -> list[Item]:
    """The bought parts where the printed parts hold them."""
    items = []
    face = der.gearbox_plate_top_z - der.gearbox_plate_mm
    for ax in der.axes.values():
        shaft, can, ear = motor_xy(sheet, ax)
        # The flats turn with the pinion's D-bore (the pinion is turned so a tooth points at the knob axis).
        body = motor_solid_z(sheet, shaft, can, ear, face, ax.azimuth_deg + 180)
        items.append(Item(f"{ax.axis}-motor", f"{ax.axis.upper()} motor ({sheet.drive.motor.name})", body, "knobs",
                          "hardware"))
    # Focus motor: mounting face on the plate's outer face, shaft along -x into the coupler.
    ff, m = sheet.fine_focus, sheet.drive.motor
    xf = der.focus_plate_x + FOCUS_PLATE_MM
    can_z = ff.axle_height_mm - m.shaft_offset_mm
    can = xcyl(m.body_diameter_mm / 2, xf + 0.01, xf + m.body_height_mm, ff.axle_y_mm, can_z)
    ears = box(xf + 0.01, xf + m.ear_thickness_mm, ff.axle_y_mm - (m.ear_spacing_mm + m.ear_width_mm) / 2,
               ff.axle_y_mm + (m.ear_spacing_mm + m.ear_width_mm) / 2, can_z - m.ear_width_mm / 2,
               can_z + m.ear_width_mm / 2)
    boss = xcyl(m.boss_diameter_mm / 2, xf - m.boss_height_mm, xf + 0.02, ff.axle_y_mm, ff.axle_height_mm)
    shaft = (double_d(m.shaft_diameter_mm, m.shaft_flats_mm, 0, m.shaft_length_mm)
             .moved(bd.Location((0, 0, 0), (0, -90, 0))).moved(bd.Location((xf, ff.axle_y_mm, ff.axle_height_mm))))
    items.append(Item("focus-motor", f"focus motor ({m.name})", can + ears + boss + shaft, "stand", "hardware"))
    ze = sheet.z_endstop
    top = der.endstop["arm_top_z_mm"]
    L, W, H = SWITCH_BODY_MM
    sw = box(ze.switch_x_mm - L / 2, ze.switch_x_mm + L / 2, ze.switch_y_mm - W / 2 + 0.3, ze.switch_y_mm + W / 2 - 0.3,
             top + 0.01, top + H)
    lever = box(ze.switch_x_mm - L / 2 + 2, ze.switch_x_mm + 2, ze.switch_y_mm - 2, ze.switch_y_mm + 2, top + H - 0.01,
                top + H + SWITCH_LEVER_MM)
    items.append(Item("z-endstop-switch", "Z endstop microswitch", sw + lever, "stand", "hardware"))
    return items

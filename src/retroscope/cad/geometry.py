"""Derived geometry: pure functions from a measurement sheet to the numbers the parts are built from.

No CAD kernel here: gear sizes, the module choice, centre distances, reductions, µm per step, where each
part sits, and the conflicts that make a sheet impossible (each naming the measurements and by how much).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from retroscope.cad.sheet import Knob, Sheet

# ISO 54 series I modules (mm): the standard values a gear pair is chosen from.
STANDARD_MODULES_MM = (0.5, 0.6, 0.8, 1.0, 1.25, 1.5, 2.0, 2.5, 3.0, 4.0, 5.0, 6.0)
ADDENDUM = 1.0  # x module (bd_warehouse's involute profile: addendum m, dedendum 1.25 m)
DEDENDUM = 1.25

# Design rules (mm) of the parts, not measurements: named here so that the report can state them.
RUNNING_GAP_MM = 0.5  # axial gap between a turning part and its neighbour
GEARBOX_PLATE_MIN_MM = 3.0  # XY gearbox motor plate
FOCUS_PLATE_MM = 4.0  # focus motor bracket's vertical plate
CLAMP_RING_MIN_HEIGHT_MM = 5.0  # gearbox clamp ring on the knob housing
SET_SCREW_BOSS_MM = 6.0  # radial length of the boss an M3 grub screw self-taps into
M3_TAP_MM = 2.5  # hole an M3 screw self-taps into plastic
M3_CLEAR_MM = 3.4  # through hole for an M3 screw
PINION_MIN_ENGAGEMENT_MM = 3.0  # shaft length that must sit inside a pinion's D-bore
FEET_BRACKET_MAX_MM = 4.0  # feet bracket plate thickness when the feet leave room
NUT_POCKET_MM = 2.6  # M3 nut trap depth (nut 2.4 thick)
SWITCH_BODY_MM = (20.0, 6.4, 10.2)  # KW10-type microswitch: length (x), width (y), height (z)
SWITCH_HOLE_SPACING_MM = 9.5
SWITCH_LEVER_MM = 3.0  # lever travel above the body at rest (the switch clicks about halfway)
CAMERA_MOUNTS = {  # kind: (thread major diameter, pitch, engaged length, flange focal distance), mm
    "c-mount": (25.4, 25.4 / 32, 4.0, 17.526),
    "t2": (42.0, 0.75, 6.0, 55.0),
    "dslr-t2": (42.0, 0.75, 6.0, 55.0),
}


class SheetConflict(ValueError):
    """The sheet describes parts that cannot be made or cannot fit; one line per conflict."""

    def __init__(self, conflicts: list[str]):
        self.conflicts = list(conflicts)
        super().__init__("the sheet yields impossible parts:\n" + "\n".join(f"  - {c}" for c in self.conflicts))


def _f(v: float) -> str:
    return f"{v:.3f}".rstrip("0").rstrip(".")


# --- gears -----------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Gear:
    teeth: int
    module_mm: float
    pressure_angle_deg: float

    @property
    def pitch_diameter_mm(self) -> float:
        return self.module_mm * self.teeth

    @property
    def tip_diameter_mm(self) -> float:
        return self.module_mm * (self.teeth + 2 * ADDENDUM)

    @property
    def root_diameter_mm(self) -> float:
        return self.module_mm * (self.teeth - 2 * DEDENDUM)

    @property
    def base_diameter_mm(self) -> float:
        return self.pitch_diameter_mm * math.cos(math.radians(self.pressure_angle_deg))

    def summary(self) -> dict:
        return {"teeth": self.teeth, "module_mm": self.module_mm, "pitch_diameter_mm": self.pitch_diameter_mm,
                "tip_diameter_mm": self.tip_diameter_mm, "root_diameter_mm": self.root_diameter_mm,
                "base_diameter_mm": round(self.base_diameter_mm, 4)}


def centre_distance_mm(pinion: Gear, gear: Gear, backlash_mm: float) -> float:
    """Standard centre distance plus the stretch that opens `backlash_mm` at the pitch circle."""
    standard = (pinion.pitch_diameter_mm + gear.pitch_diameter_mm) / 2
    return standard + backlash_mm / (2 * math.tan(math.radians(pinion.pressure_angle_deg)))


@dataclass(frozen=True)
class Bound:
    """One constraint on the module: m >= value (kind 'min') or m <= value (kind 'max')."""

    kind: str
    value: float
    reason: str
    # For 'max' bounds: the free space (mm) and a function of m giving the space needed, for "by how much".
    available_mm: float = 0.0
    needed_per_module: float = 0.0
    needed_offset_mm: float = 0.0
    what: str = ""

    def needed_mm(self, m: float) -> float:
        return self.needed_per_module * m + self.needed_offset_mm


def module_bounds(sheet: Sheet) -> list[Bound]:
    """Every constraint the gear module must meet, as lower and upper bounds."""
    d, p, mot = sheet.drive, sheet.print, sheet.drive.motor
    z1, z2 = d.pinion_teeth, d.sleeve_teeth
    w, clr = p.wall_thickness_mm, p.obstacle_clearance_mm
    stretch = d.gear_backlash_mm / (2 * math.tan(math.radians(d.pressure_angle_deg)))
    bounds = [Bound("min", 2 * p.nozzle_mm, f"teeth printable with a {_f(p.nozzle_mm)} mm nozzle: "
                    f"module >= 2 x print.nozzle_mm")]
    shaft_bore = mot.shaft_diameter_mm + p.press_fit_clearance_mm
    bounds.append(Bound("min", (shaft_bore + 2 * w) / (z1 - 2 * DEDENDUM),
                        f"pinion root around the {_f(shaft_bore)} mm shaft bore with {_f(w)} mm walls: "
                        f"module >= ({_f(shaft_bore)} + 2 x {_f(w)}) / ({z1} - 2.5)"))
    lower, upper = stacked_knobs(sheet)
    hub_r = shaft_bore / 2 + w
    bounds.append(Bound("min", 2 * (hub_r + clr - stretch) / (z1 - 2 * ADDENDUM) if z1 > 2 else math.inf,
                        f"the upper ({upper[0]}) pinion's hub (radius {_f(hub_r)}) passes the lower ({lower[0]}) "
                        f"sleeve gear's tips with {_f(clr)} mm clearance"))
    for axis, knob in (("x", sheet.stage_knobs.x), ("y", sheet.stage_knobs.y)):
        bore = knob.diameter_mm + p.press_fit_clearance_mm
        bounds.append(Bound("min", (bore + 2 * w) / (z2 - 2 * DEDENDUM),
                            f"stage_knobs.{axis}.diameter_mm {_f(knob.diameter_mm)} (bore {_f(bore)}) with "
                            f"{_f(w)} mm walls under the sleeve gear's teeth: root diameter >= {_f(bore + 2 * w)}"))
        # The sleeve gear and its pinion both turn within the free radius around the knob axis.
        reach = (z1 + z2) / 2 + (z1 + 2 * ADDENDUM) / 2
        bounds.append(Bound("max", (knob.clearance_radius_mm - clr - stretch) / reach,
                            f"stage_knobs.{axis}.clearance_radius_mm {_f(knob.clearance_radius_mm)}: the pinion "
                            f"reaches centre distance + pinion tip radius + {_f(clr)} mm clearance from the axis",
                            available_mm=knob.clearance_radius_mm, needed_per_module=reach,
                            needed_offset_mm=stretch + clr, what=f"stage_knobs.{axis}.clearance_radius_mm"))
    return bounds


@dataclass(frozen=True)
class ModuleChoice:
    module_mm: float
    lower_mm: float
    upper_mm: float
    binding: str
    why: str
    bounds: list[dict]


def choose_module(sheet: Sheet, conflicts: list[str]) -> ModuleChoice | None:
    """The smallest ISO 54 module meeting every bound (or the sheet's forced one), with the reason."""
    bounds = module_bounds(sheet)
    mins = [b for b in bounds if b.kind == "min"]
    maxs = [b for b in bounds if b.kind == "max"]
    lo = max(mins, key=lambda b: b.value)
    hi = min(maxs, key=lambda b: b.value)
    forced = sheet.drive.module_mm
    if forced is not None:
        m = forced
        bad = [b for b in mins if m < b.value - 1e-9]
        for b in bad:
            conflicts.append(f"drive.module_mm {_f(m)} is below {_f(b.value)} needed for {b.reason}")
        for b in maxs:
            if m > b.value + 1e-9:
                conflicts.append(f"drive.module_mm {_f(m)} needs {_f(b.needed_mm(m))} mm from the knob axis but "
                                 f"{b.what} is {_f(b.available_mm)}: {_f(b.needed_mm(m) - b.available_mm)} mm short")
        if bad or any(m > b.value + 1e-9 for b in maxs):
            return None
        why = f"module {_f(m)} forced by drive.module_mm"
    else:
        fitting = [s for s in STANDARD_MODULES_MM if s >= lo.value - 1e-9]
        if not fitting:
            conflicts.append(f"no standard module is large enough: {lo.reason} needs {_f(lo.value)} mm")
            return None
        m = fitting[0]
        if m > hi.value + 1e-9:
            conflicts.append(f"{lo.reason} needs module >= {_f(lo.value)}, so module {_f(m)} (sleeve tip diameter "
                             f"{_f(m * (sheet.drive.sleeve_teeth + 2))} mm, pinion reaching {_f(hi.needed_mm(m))} mm "
                             f"from the knob axis), but {hi.what} is {_f(hi.available_mm)} (allows module <= "
                             f"{_f(hi.value)}): {_f(hi.needed_mm(m) - hi.available_mm)} mm short")
            return None
        why = (f"module {_f(m)}: the smallest ISO 54 module >= {_f(lo.value)}, set by {lo.reason}; the largest "
               f"that fits is {_f(hi.value)}, set by {hi.reason}")
    return ModuleChoice(m, lo.value, hi.value, lo.reason, why,
                        [{"kind": b.kind, "module_mm": round(b.value, 4), "reason": b.reason} for b in bounds])


# --- the knob stack --------------------------------------------------------------------------------------

def stacked_knobs(sheet: Sheet) -> tuple[tuple[str, Knob], tuple[str, Knob]]:
    """(lower, upper) knobs by height, each as (axis, knob)."""
    kx, ky = ("x", sheet.stage_knobs.x), ("y", sheet.stage_knobs.y)
    return (kx, ky) if kx[1].z_bottom_mm <= ky[1].z_bottom_mm else (ky, kx)


def stage_positions(sheet: Sheet) -> list[tuple[float, float]]:
    """Offsets (dx, dy) of the stage from mid-travel that the interference checks visit: the centre, the
    middles of the edges and the corners of the travel."""
    hx, hy = sheet.stage.travel_x_mm / 2, sheet.stage.travel_y_mm / 2
    grid = [(0.0, 0.0)] + [(sx * hx, sy * hy) for sx in (-1, 0, 1) for sy in (-1, 0, 1) if (sx, sy) != (0, 0)]
    return list(dict.fromkeys(grid))  # a zero travel collapses positions


def knob_offset(sheet: Sheet, dx: float, dy: float) -> tuple[float, float]:
    """Where the knob axis goes when the stage moves by (dx, dy)."""
    k = sheet.stage_knobs
    return (dx if k.moves_with_x else 0.0, dy if k.moves_with_y else 0.0)


# --- the whole layout -------------------------------------------------------------------------------------

@dataclass
class AxisDrive:
    axis: str
    module_mm: float
    pinion: Gear
    sleeve: Gear
    centre_distance_mm: float
    standard_centre_distance_mm: float
    reduction: float  # motor turns per knob turn
    um_per_step: float
    azimuth_deg: float
    sleeve_bore_mm: float
    sleeve_z: tuple[float, float]  # sleeve gear from..to (table frame)
    pinion_z: tuple[float, float]  # pinion body from..to
    pinion_teeth_z: tuple[float, float]  # toothed part from..to
    pinion_hub_diameter_mm: float
    is_upper: bool


@dataclass
class Derived:
    module: ModuleChoice
    axes: dict[str, AxisDrive]
    shaft_bore_mm: float  # pinion D-bore: shaft + press fit
    shaft_flats_bore_mm: float
    gearbox_plate_mm: float
    gearbox_plate_top_z: float
    clamp_ring_z: tuple[float, float]
    clamp_ring_bore_mm: float
    spine_radius_mm: float
    spine_azimuth_deg: float
    focus_um_per_step: float
    coupler_bore_mm: float
    coupler_x: tuple[float, float]  # coupler from..to along x
    coupler_web_x: tuple[float, float]
    coupler_outer_mm: float
    coupler_swept_radius_mm: float
    focus_plate_x: float  # inner (-x) face of the focus motor plate
    focus_plate_y: tuple[float, float]
    focus_plate_top_z: float
    feet_bracket_mm: float
    feet_pad_mm: float  # under the focus tower, off the base
    feet_bracket_feet: list[int]
    camera: dict
    endstop: dict
    design_rules: dict = field(default_factory=dict)


def derive(sheet: Sheet) -> Derived:
    """Every derived dimension; raises SheetConflict listing every conflict found."""
    conflicts: list[str] = []
    p, d, mot = sheet.print, sheet.drive, sheet.drive.motor
    w, clr = p.wall_thickness_mm, p.obstacle_clearance_mm
    if w < 2 * p.nozzle_mm:
        conflicts.append(f"print.wall_thickness_mm {_f(w)} is below 2 x print.nozzle_mm {_f(p.nozzle_mm)} = "
                         f"{_f(2 * p.nozzle_mm)}: {_f(2 * p.nozzle_mm - w)} mm short")

    # Knob stack: the pinion of the lower knob must end below the upper sleeve gear.
    (la, lk), (ua, uk) = stacked_knobs(sheet)
    gap = uk.z_bottom_mm - (lk.z_bottom_mm + lk.length_mm)
    if gap < 2 * RUNNING_GAP_MM:
        conflicts.append(f"stage_knobs.{ua}.z_bottom_mm {_f(uk.z_bottom_mm)} leaves {_f(gap)} mm above the "
                         f"{la} knob's top (stage_knobs.{la}.z_bottom_mm + length_mm = "
                         f"{_f(lk.z_bottom_mm + lk.length_mm)}); the pinions need {_f(2 * RUNNING_GAP_MM)}: "
                         f"{_f(2 * RUNNING_GAP_MM - gap)} mm short")
    k = sheet.stage_knobs
    housing_top = uk.z_bottom_mm + uk.length_mm + k.housing_length_mm
    if housing_top > sheet.stage.underside_z_mm + 1e-9:
        conflicts.append(f"the knob housing's top (stage_knobs.{ua} top {_f(uk.z_bottom_mm + uk.length_mm)} + "
                         f"housing_length_mm {_f(k.housing_length_mm)} = {_f(housing_top)}) is above "
                         f"stage.underside_z_mm {_f(sheet.stage.underside_z_mm)} by {_f(housing_top - sheet.stage.underside_z_mm)} mm")
    ring_z = (uk.z_bottom_mm + uk.length_mm + RUNNING_GAP_MM * 2, housing_top - RUNNING_GAP_MM)
    if ring_z[1] - ring_z[0] < CLAMP_RING_MIN_HEIGHT_MM:
        conflicts.append(f"stage_knobs.housing_length_mm {_f(k.housing_length_mm)} leaves "
                         f"{_f(ring_z[1] - ring_z[0])} mm for the gearbox clamp ring, which needs "
                         f"{_f(CLAMP_RING_MIN_HEIGHT_MM)} (+ {_f(3 * RUNNING_GAP_MM)} gaps): "
                         f"{_f(CLAMP_RING_MIN_HEIGHT_MM - (ring_z[1] - ring_z[0]))} mm short")

    choice = choose_module(sheet, conflicts)
    m = choice.module_mm if choice else 1.0
    shaft_bore = mot.shaft_diameter_mm + p.press_fit_clearance_mm
    flats_bore = mot.shaft_flats_mm + p.press_fit_clearance_mm

    # Gearbox plate below the lower knob; the motors hang under it, shafts up through it.
    plate_t = max(GEARBOX_PLATE_MIN_MM, w)
    plate_top = lk.z_bottom_mm - 2 * RUNNING_GAP_MM
    engagement = mot.shaft_length_mm - plate_t - RUNNING_GAP_MM
    if engagement < PINION_MIN_ENGAGEMENT_MM:
        conflicts.append(f"drive.motor.shaft_length_mm {_f(mot.shaft_length_mm)} leaves {_f(engagement)} mm of "
                         f"shaft above the {_f(plate_t)} mm gearbox plate; a pinion needs "
                         f"{_f(PINION_MIN_ENGAGEMENT_MM)}: {_f(PINION_MIN_ENGAGEMENT_MM - engagement)} mm short")
    needed = 2 * RUNNING_GAP_MM + plate_t + mot.body_height_mm + clr
    below = _obstacle_below_knobs(sheet, m)
    if lk.z_bottom_mm - needed < below[0]:
        conflicts.append(f"the XY gearbox needs {_f(needed)} mm below the lower knob (gap {_f(2 * RUNNING_GAP_MM)} "
                         f"+ plate {_f(plate_t)} + drive.motor.body_height_mm {_f(mot.body_height_mm)} + clearance "
                         f"{_f(clr)}) but stage_knobs.{la}.z_bottom_mm {_f(lk.z_bottom_mm)} is only "
                         f"{_f(lk.z_bottom_mm - below[0])} mm above {below[1]}: "
                         f"{_f(needed - (lk.z_bottom_mm - below[0]))} mm short")

    axes: dict[str, AxisDrive] = {}
    stretch_cd = 0.0
    for axis, knob in (("x", k.x), ("y", k.y)):
        pin = Gear(d.pinion_teeth, m, d.pressure_angle_deg)
        slv = Gear(d.sleeve_teeth, m, d.pressure_angle_deg)
        a = centre_distance_mm(pin, slv, d.gear_backlash_mm)
        stretch_cd = a - (pin.pitch_diameter_mm + slv.pitch_diameter_mm) / 2
        reduction = slv.teeth / pin.teeth
        um_per_step = knob.travel_per_turn_mm * 1000 / (mot.steps_per_revolution * reduction)
        is_upper = axis == ua
        sz = (knob.z_bottom_mm, knob.z_bottom_mm + knob.length_mm)
        teeth_z = (sz[0] - RUNNING_GAP_MM, sz[1] + RUNNING_GAP_MM)
        pz = (plate_top + RUNNING_GAP_MM, teeth_z[1])
        if not is_upper:  # the lower pinion's teeth start right above the plate
            teeth_z = (pz[0], teeth_z[1])
        hub = min(pin.root_diameter_mm, shaft_bore + 2 * w + 2.0)
        azimuth = d.x_motor_azimuth_deg if axis == "x" else d.y_motor_azimuth_deg
        axes[axis] = AxisDrive(axis, m, pin, slv, a, (pin.pitch_diameter_mm + slv.pitch_diameter_mm) / 2,
                               reduction, um_per_step, azimuth, knob.diameter_mm + p.press_fit_clearance_mm,
                               sz, pz, teeth_z, hub, is_upper)
    if abs(((d.x_motor_azimuth_deg - d.y_motor_azimuth_deg) + 180) % 360 - 180) < 60:
        diff = abs(((d.x_motor_azimuth_deg - d.y_motor_azimuth_deg) + 180) % 360 - 180)
        conflicts.append(f"drive.x_motor_azimuth_deg {_f(d.x_motor_azimuth_deg)} and y_motor_azimuth_deg "
                         f"{_f(d.y_motor_azimuth_deg)} are {_f(diff)} degrees apart; the two motors need >= 60: "
                         f"{_f(60 - diff)} degrees short")
    # The bracket's spine runs down outside every turning gear, on the side away from both motors.
    tips = max(ax.sleeve.tip_diameter_mm for ax in axes.values()) / 2
    spine_r = tips + clr + 4.0
    ux = math.cos(math.radians(d.x_motor_azimuth_deg)) + math.cos(math.radians(d.y_motor_azimuth_deg))
    uy = math.sin(math.radians(d.x_motor_azimuth_deg)) + math.sin(math.radians(d.y_motor_azimuth_deg))
    spine_az = math.degrees(math.atan2(-uy, -ux)) if math.hypot(ux, uy) > 1e-6 else d.x_motor_azimuth_deg + 90

    # Fine focus: coupler over the knob, a web, the D-bore; the motor plate right after it.
    ff = sheet.fine_focus
    coupler_bore = ff.knob_diameter_mm + p.sliding_clearance_mm
    coupler_in = ff.knob_face_x_mm - ff.knob_length_mm
    if coupler_in < ff.coarse_knob_face_x_mm + clr - 1e-9:
        conflicts.append(f"fine_focus.knob_length_mm {_f(ff.knob_length_mm)} reaches x {_f(coupler_in)}, but the "
                         f"coarse knob's face is at fine_focus.coarse_knob_face_x_mm {_f(ff.coarse_knob_face_x_mm)} "
                         f"(+ {_f(clr)} clearance): {_f(ff.coarse_knob_face_x_mm + clr - coupler_in)} mm too long")
    web = (ff.knob_face_x_mm + RUNNING_GAP_MM, ff.knob_face_x_mm + RUNNING_GAP_MM + w)
    d_len = mot.shaft_length_mm - FOCUS_PLATE_MM
    coupler_x = (coupler_in, web[1] + d_len)
    plate_x = coupler_x[1] + RUNNING_GAP_MM
    coupler_outer = coupler_bore + 2 * w
    swept = coupler_bore / 2 + SET_SCREW_BOSS_MM
    if swept + clr > ff.clearance_radius_mm:
        conflicts.append(f"the focus coupler turns through radius {_f(swept)} (fine_focus.knob_diameter_mm "
                         f"{_f(ff.knob_diameter_mm)} + sliding fit, + {_f(SET_SCREW_BOSS_MM)} set-screw boss) + "
                         f"{_f(clr)} clearance, but fine_focus.clearance_radius_mm is {_f(ff.clearance_radius_mm)}: "
                         f"{_f(swept + clr - ff.clearance_radius_mm)} mm short")
    base_edge = sheet.base.width_mm / 2 + clr
    if plate_x < base_edge:
        conflicts.append(f"the focus motor bracket stands at x {_f(plate_x)} (fine_focus.knob_face_x_mm "
                         f"{_f(ff.knob_face_x_mm)} + coupler {_f(plate_x - ff.knob_face_x_mm)}), over the base "
                         f"(base.width_mm {_f(sheet.base.width_mm)}: edge + clearance at x {_f(base_edge)}); it must "
                         f"stand on the table: {_f(base_edge - plate_x)} mm short")
    feet_t = min(FEET_BRACKET_MAX_MM, sheet.feet_height_mm - clr)
    if feet_t < w:
        conflicts.append(f"feet height_mm {_f(sheet.feet_height_mm)} leaves {_f(sheet.feet_height_mm - clr)} mm "
                         f"under the base (clearance {_f(clr)}); the feet bracket plate needs "
                         f"print.wall_thickness_mm {_f(w)}: {_f(w - feet_t)} mm short")
    pad_t = max(feet_t, NUT_POCKET_MM + w)  # the tower's pad is off the base: thick enough for nut traps
    motor_low = ff.axle_height_mm - mot.shaft_offset_mm - mot.body_diameter_mm / 2
    if motor_low < pad_t + clr:
        conflicts.append(f"fine_focus.axle_height_mm {_f(ff.axle_height_mm)} puts the focus motor's can down to "
                         f"z {_f(motor_low)}, below the feet bracket's pad ({_f(pad_t)}) + clearance {_f(clr)}: "
                         f"{_f(pad_t + clr - motor_low)} mm short")
    # The plate spans the motor ears and the endstop bracket's tab.
    ze = sheet.z_endstop
    half = mot.ear_spacing_mm / 2 + mot.screw_clearance_mm / 2 + w + 1.0
    lo_y, hi_y = ff.axle_y_mm - half, ff.axle_y_mm + half
    lo_y, hi_y = min(lo_y, ze.switch_y_mm - 8), max(hi_y, ze.switch_y_mm + 8)
    focus_top = ff.axle_height_mm + max(mot.body_diameter_mm / 2 - mot.shaft_offset_mm, mot.boss_diameter_mm / 2) + w + 2
    arm_top = ze.trigger_z_mm - SWITCH_LEVER_MM / 2 - SWITCH_BODY_MM[2]
    feet = sorted(range(len(sheet.feet)), key=lambda i: -sheet.feet[i].x_mm)[:2]

    mount = CAMERA_MOUNTS[sheet.camera.mount]
    cam = sheet.camera
    shoulder_z = cam.phototube_top_z_mm + RUNNING_GAP_MM + w + cam.extension_mm
    camera = {"mount": cam.mount, "thread_major_mm": mount[0], "thread_pitch_mm": round(mount[1], 5),
              "thread_length_mm": mount[2], "flange_focal_distance_mm": mount[3],
              "bore_mm": cam.phototube_diameter_mm + p.sliding_clearance_mm,
              "tube_bottom_z_mm": cam.phototube_top_z_mm - cam.insertion_mm, "shoulder_z_mm": shoulder_z,
              "sensor_z_mm": shoulder_z + mount[3],
              "sensor_above_phototube_top_mm": shoulder_z + mount[3] - cam.phototube_top_z_mm}
    endstop = {"arm_top_z_mm": arm_top, "switch_x_mm": ze.switch_x_mm, "switch_y_mm": ze.switch_y_mm,
               "lever_top_z_mm": ze.trigger_z_mm + SWITCH_LEVER_MM / 2}
    if arm_top - w < pad_t + clr:
        conflicts.append(f"z_endstop.trigger_z_mm {_f(ze.trigger_z_mm)} puts the switch arm below the table")
    if conflicts:
        raise SheetConflict(conflicts)
    return Derived(
        module=choice, axes=axes, shaft_bore_mm=shaft_bore, shaft_flats_bore_mm=flats_bore,
        gearbox_plate_mm=plate_t, gearbox_plate_top_z=plate_top,
        clamp_ring_z=ring_z, clamp_ring_bore_mm=k.housing_diameter_mm + p.sliding_clearance_mm,
        spine_radius_mm=spine_r, spine_azimuth_deg=spine_az,
        focus_um_per_step=ff.travel_per_turn_um / mot.steps_per_revolution,
        coupler_bore_mm=coupler_bore, coupler_x=coupler_x, coupler_web_x=web, coupler_outer_mm=coupler_outer,
        coupler_swept_radius_mm=swept, focus_plate_x=plate_x, focus_plate_y=(lo_y, hi_y),
        focus_plate_top_z=focus_top, feet_bracket_mm=feet_t, feet_pad_mm=pad_t, feet_bracket_feet=feet, camera=camera,
        endstop=endstop,
        design_rules={"running_gap_mm": RUNNING_GAP_MM, "gearbox_plate_mm": plate_t,
                      "focus_plate_mm": FOCUS_PLATE_MM, "set_screw_boss_mm": SET_SCREW_BOSS_MM,
                      "gear_centre_distance_stretch_mm": round(stretch_cd, 4),
                      "m3_tap_mm": M3_TAP_MM, "m3_clearance_mm": M3_CLEAR_MM},
    )


def _obstacle_below_knobs(sheet: Sheet, m: float) -> tuple[float, str]:
    """Height of what lies under the gearbox anywhere in the stage travel: the base top, or the table."""
    k, mot = sheet.stage_knobs, sheet.drive.motor
    reach = m * (sheet.drive.pinion_teeth + sheet.drive.sleeve_teeth) / 2 + mot.shaft_offset_mm + mot.body_diameter_mm / 2
    xs = [k.axis_x_mm + knob_offset(sheet, dx, dy)[0] for dx, dy in stage_positions(sheet)]
    ys = [k.axis_y_mm + knob_offset(sheet, dx, dy)[1] for dx, dy in stage_positions(sheet)]
    over_base = (min(xs) - reach < sheet.base.width_mm / 2 and max(xs) + reach > -sheet.base.width_mm / 2
                 and min(ys) - reach < sheet.base.depth_mm / 2 and max(ys) + reach > -sheet.base.depth_mm / 2)
    if over_base:
        return sheet.base_top_z_mm, (f"the base top at z {_f(sheet.base_top_z_mm)} (feet height_mm "
                                     f"{_f(sheet.feet_height_mm)} + base.height_mm {_f(sheet.base.height_mm)})")
    return 0.0, "the table"

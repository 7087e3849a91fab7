"""The measurement sheet: what a person measures on the microscope, plus the drive and print settings.

Units: every length in mm, angles in degrees. The frame is the microscope's, seen from the user's seat:
x to the right, y away from the user (to the back), z up; the origin is on the table, below the centre of
the base's footprint. The fine-focus motor goes on the right-hand (+x) focus knob. The stacked XY stage
knobs hang below the stage with a vertical axis.

Loading is strict: an unknown key, a missing key without a default or an out-of-range value stops with
one message naming each key and what is allowed.
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

Mm = Annotated[float, Field(gt=0)]


class SheetError(ValueError):
    """The sheet cannot be read or does not validate; the message names every bad key."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, strict=True)


class Base(_Strict):
    """The base casting, modelled as a box standing on its feet."""

    width_mm: Mm = Field(description="Footprint along x (left-right), mm.")
    depth_mm: Mm = Field(description="Footprint along y (front-back), mm.")
    height_mm: Mm = Field(description="Height of the casting from its underside to its top face, mm.")


class Foot(_Strict):
    x_mm: float = Field(description="Centre of the foot, x, mm.")
    y_mm: float = Field(description="Centre of the foot, y, mm.")
    diameter_mm: Mm = Field(description="Foot diameter where it meets the table, mm.")
    height_mm: Mm = Field(description="Foot height: the gap between the table and the base's underside, mm.")


class Stand(_Strict):
    """The limb/pillar that carries the focus block and the head, modelled as a box from the base up."""

    centre_x_mm: float = Field(0.0, description="Centre of the pillar's footprint, x, mm.")
    centre_y_mm: float = Field(description="Centre of the pillar's footprint, y, mm.")
    width_mm: Mm = Field(description="Pillar size along x, mm.")
    depth_mm: Mm = Field(description="Pillar size along y, mm.")
    top_z_mm: Mm = Field(description="Height of the pillar's top above the table, mm.")


class FineFocus(_Strict):
    """The right-hand (+x) fine-focus knob, coaxial with and outboard of the coarse knob."""

    knob_diameter_mm: Mm = Field(description="Fine-focus knob diameter, mm.")
    knob_length_mm: Mm = Field(description="Usable length of the fine knob, from its outer face inwards (the "
                               "coupler slides over this much), mm.")
    knob_face_x_mm: Mm = Field(description="x of the fine knob's outer end face, mm.")
    axle_height_mm: Mm = Field(description="Height of the focus axle above the table, mm.")
    axle_y_mm: float = Field(description="y of the focus axle, mm.")
    coarse_knob_diameter_mm: Mm = Field(description="Coarse-focus knob diameter (an obstacle inboard of the fine "
                                        "knob), mm.")
    coarse_knob_face_x_mm: Mm = Field(description="x of the coarse knob's outer face (where the fine knob comes "
                                      "out of it), mm.")
    clearance_radius_mm: Mm = Field(description="Free radius around the focus axle over the fine knob and the "
                                    "coupler: distance to the nearest obstacle, mm.")
    travel_per_turn_um: Mm = Field(description="Focus travel per turn of the fine knob, µm.")


class Stage(_Strict):
    """The mechanical stage plate; it moves in x and y over its travel."""

    width_mm: Mm = Field(description="Stage plate size along x, mm.")
    depth_mm: Mm = Field(description="Stage plate size along y, mm.")
    thickness_mm: Mm = Field(description="Stage plate thickness, mm.")
    underside_z_mm: Mm = Field(description="Height of the stage's underside above the table, at the working "
                               "focus, mm.")
    centre_x_mm: float = Field(0.0, description="Centre of the stage plate at mid-travel, x, mm.")
    centre_y_mm: float = Field(description="Centre of the stage plate at mid-travel, y, mm.")
    travel_x_mm: float = Field(ge=0, description="Full stage travel along x, mm.")
    travel_y_mm: float = Field(ge=0, description="Full stage travel along y, mm.")


class Knob(_Strict):
    """One of the stacked coaxial XY knobs."""

    diameter_mm: Mm = Field(description="Knob diameter, mm.")
    z_bottom_mm: Mm = Field(description="Height of the knob's lower end above the table, mm.")
    length_mm: Mm = Field(description="Usable axial length of the knob (the sleeve gear covers it), mm.")
    clearance_radius_mm: Mm = Field(description="Free radius around the knob axis at this knob's height: "
                                    "distance from the axis to the nearest obstacle, mm.")
    travel_per_turn_mm: Mm = Field(description="Stage travel per turn of this knob, mm.")


class StageKnobs(_Strict):
    """The stacked XY knobs: a vertical axis below the stage, a fixed housing above the upper knob."""

    axis_x_mm: float = Field(description="Knob axis position at mid-travel, x, mm.")
    axis_y_mm: float = Field(description="Knob axis position at mid-travel, y, mm.")
    moves_with_x: bool = Field(description="true if the knob axis travels with the stage along x.")
    moves_with_y: bool = Field(description="true if the knob axis travels with the stage along y.")
    housing_diameter_mm: Mm = Field(description="Diameter of the fixed (non-turning) housing between the upper "
                                    "knob and the stage; the gearbox bracket clamps on it, mm.")
    housing_length_mm: Mm = Field(description="Length of that housing above the upper knob, mm.")
    x: Knob = Field(description="The knob that drives the stage along x.")
    y: Knob = Field(description="The knob that drives the stage along y.")


MountKind = Literal["c-mount", "t2", "dslr-t2"]


class Camera(_Strict):
    phototube_diameter_mm: Mm = Field(description="Outer diameter of the phototube the adapter slides over, mm.")
    phototube_x_mm: float = Field(0.0, description="Phototube axis, x, mm.")
    phototube_y_mm: float = Field(description="Phototube axis, y, mm.")
    phototube_top_z_mm: Mm = Field(description="Height of the phototube's top above the table, mm.")
    insertion_mm: Mm = Field(description="How far the adapter slides down over the phototube, mm.")
    mount: MountKind = Field(description="Camera side: 'c-mount' (1\"-32 UN male thread, flange distance "
                             "17.526 mm), 't2' (M42x0.75 male thread, 55 mm), 'dslr-t2' (T2 thread for a DSLR's "
                             "T2 ring, 55 mm).")
    extension_mm: float = Field(0.0, ge=0, description="Extra tube length between the phototube top and the "
                                "camera's thread shoulder (moves the sensor up), mm.")


class Motor(_Strict):
    """Stepper motor dimensions; the defaults are the 28BYJ-48."""

    name: str = Field("28BYJ-48", description="Motor name for the bill of materials.")
    body_diameter_mm: Mm = Field(28.0, description="Can diameter, mm.")
    body_height_mm: Mm = Field(19.0, description="Can height below the mounting face, mm.")
    shaft_offset_mm: Mm = Field(8.0, description="Distance from the can's axis to the output shaft, mm.")
    shaft_diameter_mm: Mm = Field(5.0, description="Output shaft diameter, mm.")
    shaft_flats_mm: Mm = Field(3.0, description="Shaft width across its two flats (the D/double-D), mm.")
    shaft_length_mm: Mm = Field(10.0, description="Shaft length above the mounting face, boss included, mm.")
    boss_diameter_mm: Mm = Field(9.0, description="Diameter of the boss around the shaft, mm.")
    boss_height_mm: Mm = Field(1.5, description="Boss height above the mounting face, mm.")
    ear_spacing_mm: Mm = Field(35.0, description="Centre distance of the two mounting-ear holes, mm.")
    ear_width_mm: Mm = Field(7.0, description="Width of a mounting ear, mm.")
    ear_thickness_mm: Mm = Field(0.8, description="Thickness of the mounting ears, mm.")
    screw_clearance_mm: Mm = Field(3.4, description="Hole diameter for the motor screws (M3), mm.")
    steps_per_revolution: Mm = Field(4075.7728, description="Steps per output-shaft turn: 64 half-steps per rotor "
                                     "turn x the 63.68395:1 gearbox (the Sangaboard drives half-steps).")


class Drive(_Strict):
    motor: Motor = Field(default_factory=Motor, description="The stepper motor ([drive.motor]).")
    pinion_teeth: int = Field(12, ge=8, le=60, description="Teeth of each motor pinion.")
    sleeve_teeth: int = Field(24, ge=12, le=200, description="Teeth of each knob sleeve gear.")
    pressure_angle_deg: float = Field(20.0, ge=14.5, le=25, description="Involute pressure angle, degrees.")
    gear_backlash_mm: float = Field(0.15, ge=0, le=1, description="Backlash allowance at the pitch circle; the "
                                    "centre distance grows by backlash / (2 tan(pressure angle)), mm.")
    module_mm: float | None = Field(None, gt=0, description="Force a gear module instead of choosing the "
                                    "smallest standard one that fits, mm.")
    x_motor_azimuth_deg: float = Field(0.0, description="Direction from the knob axis to the X motor's shaft, "
                                       "in plan, degrees counter-clockwise from +x.")
    y_motor_azimuth_deg: float = Field(-90.0, description="Direction from the knob axis to the Y motor's shaft, "
                                       "degrees counter-clockwise from +x.")


class ZEndstop(_Strict):
    """A microswitch that the focus-moving part presses at the low end of the focus travel."""

    switch_x_mm: float = Field(description="Switch lever position in plan, x, mm.")
    switch_y_mm: float = Field(description="Switch lever position in plan, y, mm.")
    trigger_z_mm: Mm = Field(description="Height where the lever must be pressed (the underside of the "
                             "focus-moving part at the lowest allowed position), mm.")


class Print(_Strict):
    nozzle_mm: float = Field(0.4, gt=0, le=1.2, description="Nozzle diameter, mm.")
    layer_height_mm: float = Field(0.2, gt=0, le=0.6, description="Layer height, mm.")
    press_fit_clearance_mm: float = Field(0.15, ge=0, le=1, description="Diametral allowance added to a bore "
                                          "that must grip (sleeves on knobs, pinions on shafts): printed holes "
                                          "come out small, mm.")
    sliding_clearance_mm: float = Field(0.4, ge=0, le=2, description="Diametral allowance added to a bore that "
                                        "slides (coupler on the knob, clamps, camera tube, feet rings), mm.")
    wall_thickness_mm: float = Field(2.0, gt=0, le=10, description="Designed wall thickness; must be >= 2 x "
                                     "the nozzle, mm.")
    obstacle_clearance_mm: float = Field(1.0, ge=0, le=10, description="Least air gap the parts keep from "
                                         "the microscope and from each other where they move, mm.")
    material: str = Field("PETG", description="Filament, for the report.")
    infill_percent: float = Field(40, ge=0, le=100, description="Infill, for the report, %.")


class Sheet(_Strict):
    name: str = Field(description="The microscope, for the report.")
    base: Base
    feet: list[Foot] = Field(min_length=3, description="Every foot ([[feet]] tables).")
    stand: Stand
    fine_focus: FineFocus
    stage: Stage
    stage_knobs: StageKnobs
    camera: Camera
    drive: Drive = Field(default_factory=Drive)
    z_endstop: ZEndstop
    print: Print = Field(default_factory=Print)

    @model_validator(mode="after")
    def _feet_under_base(self) -> "Sheet":
        for i, f in enumerate(self.feet):
            if abs(f.x_mm) > self.base.width_mm / 2 or abs(f.y_mm) > self.base.depth_mm / 2:
                raise ValueError(f"feet[{i}] at ({f.x_mm}, {f.y_mm}) is outside the base footprint "
                                 f"(|x| <= {self.base.width_mm / 2}, |y| <= {self.base.depth_mm / 2})")
        heights = {f.height_mm for f in self.feet}
        if len(heights) != 1:
            raise ValueError(f"feet: all feet must have the same height_mm (got {sorted(heights)})")
        return self

    @property
    def feet_height_mm(self) -> float:
        return self.feet[0].height_mm

    @property
    def base_top_z_mm(self) -> float:
        return self.feet_height_mm + self.base.height_mm


def _format_errors(exc: ValidationError) -> str:
    lines = []
    for e in exc.errors():
        loc = ".".join(str(p) for p in e["loc"]) or "(sheet)"
        msg = e["msg"]
        if e["type"] == "extra_forbidden":
            msg = "unknown key"
        lines.append(f"  {loc}: {msg}")
    return "\n".join(lines)


def parse_sheet(data: dict, source: str = "(sheet)") -> Sheet:
    try:
        return Sheet.model_validate(data)
    except ValidationError as exc:
        raise SheetError(f"measurement sheet {source} is invalid:\n{_format_errors(exc)}") from None


def load_sheet(path: str | Path) -> Sheet:
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise SheetError(f"measurement sheet not found: {path}") from None
    except tomllib.TOMLDecodeError as exc:
        raise SheetError(f"measurement sheet {path} is not valid TOML: {exc}") from None
    return parse_sheet(data, str(path))

"""Nominal profiles: what a user can know about a stand before calibrating it.

A `StandDescription` holds what a person can type from the stand itself: each objective's engraved
magnification and NA, the camera's pixel pitch and the relay lens in front of it, per stage axis the travel
per knob turn (the stand's manual), the gear train between motor and knob (the CAD sheet) and the motor's
steps per turn (the datasheet), and a stated default backlash. From it come the nominal stage profile and
the nominal objective profiles (µm/px per camera mode; a camera↔stage matrix with no rotation and no flips).
The calibration chain then measures what the description only states.

The virtual microscope's description is a packaged file (`stands/virtual-optiphot.toml`); the hardware
configuration carries the same keys in its `[stand]` table. Nothing here reads the simulator.
"""

from __future__ import annotations

import functools
import tomllib
from importlib import resources
from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from retroscope.motion.profiles import AxisProfile, ObjectiveProfile, StageProfile

VIRTUAL_STAND = "virtual-optiphot.toml"
NOMINAL_SOURCE = "nominal: stand description (uncalibrated)"


class NominalError(ValueError):
    """A stand description is missing, not TOML, or has a bad value; the message names the key."""


class _Spec(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class ObjectiveSpec(_Spec):
    magnification: float = Field(gt=0, le=200, description="engraved magnification")
    na: float = Field(gt=0, lt=1.6, description="engraved numerical aperture")


class CameraSpec(_Spec):
    pixel_pitch_um: float = Field(gt=0, le=100, description="sensor width / width of the widest camera mode (µm)")
    relay_magnification: float = Field(1.0, gt=0, le=10, description="relay (projection) lens before the camera")


class AxisSpec(_Spec):
    um_per_knob_turn: float = Field(gt=0, description="travel per turn of the stand's knob (µm; its manual)")
    motor_turns_per_knob_turn: float = Field(1.0, gt=0, description="gear train: motor turns per knob turn")
    motor_steps_per_turn: int = Field(4096, gt=0, description="motor steps per turn (28BYJ-48: 4096 half-steps)")
    backlash_steps: float | None = Field(None, ge=0, description="stated backlash (default: the stage's)")

    @property
    def um_per_step(self) -> float:
        return self.um_per_knob_turn / (self.motor_turns_per_knob_turn * self.motor_steps_per_turn)


class StageSpec(_Spec):
    default_backlash_steps: float = Field(100.0, ge=0, description="backlash before it is calibrated (steps)")
    x: AxisSpec
    y: AxisSpec
    z: AxisSpec

    def backlash_steps(self, axis: str) -> float:
        b = getattr(self, axis).backlash_steps
        return self.default_backlash_steps if b is None else b


class StandDescription(_Spec):
    name: str = ""
    objectives: dict[str, ObjectiveSpec] = Field(min_length=1)
    camera: CameraSpec
    stage: StageSpec


def parse_stand(data: dict, source: str) -> StandDescription:
    try:
        return StandDescription.model_validate(data)
    except ValidationError as exc:
        bad = "; ".join(f"{'.'.join(str(p) for p in e['loc']) or '(top level)'}: "
                        f"{str(e['msg']).removeprefix('Value error, ')}" for e in exc.errors())
        raise NominalError(f"{source}: {bad}") from None


def load_stand(path: str | Path | None = None) -> StandDescription:
    """A stand description from a TOML file; None: the virtual microscope's (packaged)."""
    if path is None:
        text, source = resources.files("retroscope.motion").joinpath("stands", VIRTUAL_STAND).read_text("utf-8"), \
            f"stands/{VIRTUAL_STAND}"
    else:
        source = str(path)
        try:
            text = Path(path).read_text(encoding="utf-8")
        except FileNotFoundError:
            raise NominalError(f"{source}: no such file") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise NominalError(f"{source}: not valid TOML ({exc})") from None
    return parse_stand(data, source)


@functools.lru_cache(maxsize=1)
def packaged_stand() -> StandDescription:
    """The virtual microscope's description (read once)."""
    return load_stand(None)


def nominal_stage_profile(stand: StandDescription, base: StageProfile | None = None) -> StageProfile:
    """The stage profile a user starts from: nominal µm/step and the stated backlash per axis (limits and
    motion defaults from `base`, or the defaults)."""
    base = base or StageProfile()
    axes = {a: AxisProfile(um_per_step=getattr(stand.stage, a).um_per_step,
                           backlash_steps=stand.stage.backlash_steps(a)) for a in "xyz"}
    return base.model_copy(update=axes)


def nominal_objective_profiles(stand: StandDescription, mode_widths: dict[str, int]) -> dict[str, ObjectiveProfile]:
    """Per objective: µm/px in every camera mode (pitch / (magnification × relay), the pitch given for the
    widest mode) and A = I / µm/px (no rotation, no flips: the camera is assumed square to the stage)."""
    widest = max(mode_widths.values())
    out = {}
    for name, o in stand.objectives.items():
        upp = {mode: stand.camera.pixel_pitch_um * widest / w / (o.magnification * stand.camera.relay_magnification)
               for mode, w in mode_widths.items()}
        matrix = {mode: [[1.0 / u, 0.0], [0.0, 1.0 / u]] for mode, u in upp.items()}
        out[name] = ObjectiveProfile(name=name, magnification=o.magnification, na=o.na, um_per_px=upp,
                                     matrix=matrix, derived_from=NOMINAL_SOURCE)
    return out


def camera_mode_widths(camera) -> dict[str, int]:
    """{mode name: width} of a camera (the Camera protocol's modes)."""
    return {m.name: m.width for m in camera.modes}

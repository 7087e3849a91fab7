"""Configuration of the virtual microscope.

The defaults are the reference microscope, `reference.toml` beside this file (a copy of
`shared/sim-reference.toml`; a test keeps the two equal). A user file overrides any key; unknown keys and
out-of-range values stop loading with one message naming each key and what is allowed.
"""

from __future__ import annotations

import copy
import tomllib
from importlib import resources
from pathlib import Path
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

PositiveFloat = Annotated[float, Field(gt=0)]
NonNegFloat = Annotated[float, Field(ge=0)]


class SimConfigError(ValueError):
    """The sim config is invalid; the message names every bad key and the allowed values."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class SpecimenConfig(_Strict):
    kind: Literal["tissue", "micrometer", "grid", "image"]
    extent_mm: tuple[PositiveFloat, PositiveFloat]
    layers_um: list[float] = Field(min_length=1, max_length=8)
    tissue_fraction: float = Field(gt=0, le=1)
    # The simulator's own keys.
    image_path: str | None = None  # kind = "image": the picture laid on the slide, centred on the origin
    image_um_per_px: PositiveFloat = 1.0

    @model_validator(mode="after")
    def _image_needs_file(self) -> "SpecimenConfig":
        if self.kind == "image":
            if not self.image_path:
                raise ValueError("kind = 'image' needs image_path (a PNG/JPEG/TIFF file)")
            if not Path(self.image_path).expanduser().is_file():
                raise ValueError(f"image_path: no such file: {self.image_path}")
        return self


class FocusSurfaceConfig(_Strict):
    z0_um: float
    tilt_um_per_mm: tuple[float, float]
    curvature_um_per_mm2: float


class AxisConfig(_Strict):
    um_per_step: PositiveFloat
    backlash_steps: NonNegFloat
    backlash_jitter_steps: NonNegFloat
    compliance_steps: NonNegFloat
    scale_noise_frac: float = Field(ge=0, lt=0.5)
    missed_step_prob: float = Field(ge=0, le=1)
    travel_um: tuple[float, float]
    # The simulator's own key: position of a limit switch on the low end of travel (None: no switch).
    endstop_um: float | None = None

    @field_validator("travel_um")
    @classmethod
    def _ordered(cls, v: tuple[float, float]) -> tuple[float, float]:
        if not v[0] < v[1]:
            raise ValueError(f"travel_um must be [low, high] with low < high (got {list(v)})")
        return v

    @model_validator(mode="after")
    def _endstop_inside(self) -> "AxisConfig":
        if self.endstop_um is not None and not self.travel_um[0] <= self.endstop_um <= self.travel_um[1]:
            raise ValueError(f"endstop_um must lie within travel_um {list(self.travel_um)}")
        return self


class StageConfig(_Strict):
    step_delay_us: PositiveFloat
    parasitic_z_um_per_mm: NonNegFloat
    x: AxisConfig
    y: AxisConfig
    z: AxisConfig


class ObjectiveConfig(_Strict):
    na: float = Field(gt=0, lt=1.6)
    um_per_px: PositiveFloat
    parfocal_um: float
    parcentric_um: tuple[float, float]


class OpticsConfig(_Strict):
    wavelength_um: PositiveFloat
    camera_rotation_deg: float = Field(ge=-180, le=180)
    flip_x: bool
    flip_y: bool
    vignetting_corner: float = Field(ge=0, lt=1)
    # The simulator's own: colour of the lamp (a halogen bulb is warm), relative R, G, B.
    lamp_rgb: tuple[PositiveFloat, PositiveFloat, PositiveFloat] = (1.0, 0.95, 0.85)
    objectives: dict[str, ObjectiveConfig] = Field(min_length=1)


class CameraConfig(_Strict):
    width: int = Field(ge=16, le=8192)
    height: int = Field(ge=16, le=8192)
    fps: float = Field(gt=0, le=240)
    exposure_ms: PositiveFloat
    gain: PositiveFloat
    full_well_e: PositiveFloat
    read_noise_e: NonNegFloat
    jpeg_quality: int = Field(ge=0, le=100)
    # The simulator's own switches, for tests that need an ideal sensor; the reference keeps both on.
    noise: bool = True
    motion_blur: bool = True


class SimConfig(_Strict):
    seed: int
    specimen: SpecimenConfig
    focus_surface: FocusSurfaceConfig
    stage: StageConfig
    optics: OpticsConfig
    camera: CameraConfig

    def dof_um(self, objective: str) -> float:
        """Depth of field, the one rule used everywhere: wavelength / NA²."""
        return self.optics.wavelength_um / self.optics.objectives[objective].na ** 2

    def with_overrides(self, overrides: dict) -> "SimConfig":
        """A copy with some keys replaced (nested dicts, like a TOML file); validated like a file."""
        return _validate(_merge(self.model_dump(mode="python"), overrides), "overrides")


# Defaults of the simulator's own keys (beyond the reference); none changes a reference figure.
SIM_OWN_DEFAULTS: dict = {
    "stage": {"z": {"endstop_um": -950.0}},
    "optics": {"lamp_rgb": [1.0, 0.95, 0.85]},
    "camera": {"noise": True, "motion_blur": True},
}


def reference_dict() -> dict:
    """The packaged reference config as plain TOML data."""
    text = resources.files("retroscope.sim").joinpath("reference.toml").read_text(encoding="utf-8")
    return tomllib.loads(text)


def _merge(base: dict, over: dict) -> dict:
    out = copy.deepcopy(base)
    for key, value in over.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def _describe(err: dict) -> str:
    where = ".".join(str(p) for p in err["loc"]) or "(top level)"
    if err["type"] == "extra_forbidden":
        return f"{where}: unknown key"
    got = err.get("input")
    shown = "" if isinstance(got, dict) else f" (got {got!r})"
    return f"{where}: {err['msg']}{shown}"


def _validate(data: dict, source: str) -> SimConfig:
    try:
        return SimConfig.model_validate(data)
    except ValidationError as exc:
        lines = [_describe(e) for e in exc.errors()]
        raise SimConfigError(f"invalid sim config {source}:\n  " + "\n  ".join(lines)) from None


def load_sim_config(path: str | Path | None = None, overrides: dict | None = None) -> SimConfig:
    """The reference config, with the keys of the TOML file at `path` and then `overrides` laid over it."""
    data = _merge(reference_dict(), SIM_OWN_DEFAULTS)
    source = "(reference)"
    if path is not None:
        path = Path(path)
        source = str(path)
        try:
            user = tomllib.loads(path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise SimConfigError(f"sim config file not found: {path}") from None
        except tomllib.TOMLDecodeError as exc:
            raise SimConfigError(f"sim config {path} is not valid TOML: {exc}") from None
        data = _merge(data, user)
    if overrides:
        data = _merge(data, overrides)
    return _validate(data, source)

"""What a stored image says about itself: pixel size, stage positions, objective, slide, workflow.

These models are the storage layer's input. Calibration (µm per pixel, stage position in µm) comes from
the caller (the motion layer's profiles); storage never converts steps or guesses a scale.
"""

from __future__ import annotations

import math
import re
from datetime import datetime, timezone
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

CaptureType = Literal["snapshot", "stack", "scan", "timelapse", "video"]
CAPTURE_TYPES: tuple[str, ...] = ("snapshot", "stack", "scan", "timelapse", "video")


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid")


def _finite(name: str, v: float | None) -> float | None:
    if v is not None and not math.isfinite(v):
        raise ValueError(f"must be a finite number (got {v!r})")
    return v


class SlideInfo(_Model):
    """Who made what from which slide. All optional; kept in the file and the catalog."""

    slide_id: str | None = Field(None, max_length=200)  # the label on the slide (case / block / level)
    specimen: str | None = Field(None, max_length=200)  # what is on it: tissue, organ, organism
    stain: str | None = Field(None, max_length=200)
    operator: str | None = Field(None, max_length=200)
    notes: str | None = Field(None, max_length=10_000)

    def as_strings(self) -> dict[str, str]:
        return {k: v for k, v in self.model_dump().items() if v not in (None, "")}


class ObjectiveInfo(_Model):
    name: str = Field(..., min_length=1, max_length=100)
    magnification: float | None = Field(None, gt=0, le=1000)
    na: float | None = Field(None, gt=0, le=1.7)

    @classmethod
    def from_name(cls, name: str, na: float | None = None) -> "ObjectiveInfo":
        """`"40x"` → magnification 40 (None when the name does not say)."""
        m = re.fullmatch(r"\s*(\d+(?:\.\d+)?)\s*[xX]\s*", name)
        return cls(name=name, magnification=float(m[1]) if m else None, na=na)


class StagePosition(_Model):
    """Stage position in µm (the motion layer's calibrated frame)."""

    x_um: float
    y_um: float
    z_um: float | None = None

    @field_validator("x_um", "y_um", "z_um")
    @classmethod
    def _is_finite(cls, v, info):
        return _finite(info.field_name, v)


class PlaneInfo(_Model):
    """One plane (z slice) of an image: where the stage was, when, with which exposure."""

    position: StagePosition | None = None
    delta_t_s: float | None = Field(None, ge=0)  # since the acquisition time of the image
    exposure_ms: float | None = Field(None, gt=0)


def utc_now() -> datetime:
    return datetime.now(timezone.utc)


class ImageMeta(_Model):
    """Everything an OME-TIFF written by RetroScope records besides the pixels."""

    name: str = Field(..., min_length=1, max_length=500)
    um_per_px: float = Field(..., gt=0, le=1000)  # pixel size in x (image columns), µm
    um_per_px_y: float | None = Field(None, gt=0, le=1000)  # pixel size in y when not square
    z_step_um: float | None = Field(None, gt=0)  # PhysicalSizeZ of a stack
    objective: ObjectiveInfo | None = None
    acquired: datetime = Field(default_factory=utc_now)
    workflow: str = Field("snapshot", min_length=1, max_length=100)  # the job kind that made it
    workflow_params: dict[str, Any] = Field(default_factory=dict)
    slide: SlideInfo = Field(default_factory=SlideInfo)
    planes: list[PlaneInfo] = Field(default_factory=list)  # empty, or one per z plane
    camera: dict[str, Any] = Field(default_factory=dict)  # exposure_ms, gain, white_balance, mode, corrections
    annotations: dict[str, dict[str, str]] = Field(default_factory=dict)  # namespace → key/value map

    @field_validator("acquired")
    @classmethod
    def _aware(cls, v: datetime) -> datetime:
        return v.replace(tzinfo=timezone.utc) if v.tzinfo is None else v.astimezone(timezone.utc)

"""The capture pipeline: every stored frame (snapshot, stack plane, scan tile) passes through here.

    lock settings → snap → dark / flat-field correction (when a reference exists) → corrected + raw frame

- **Locking.** `with pipeline.locked(owner):` freezes exposure, gain and white balance for a multi-frame job
  (`camera.lock(owner)`), so every plane or tile is taken with the same settings; a job holding its own lock
  (`ctx.lock_camera()`) passes its `ctx.owner`.
- **References** are blank-field (flat) and dark captures per objective and camera mode, kept in a
  `ReferenceStore` (in the capture library: `<library>/references/<objective>/<mode>/{flat,dark}.npz`).
  A flat is an average of several frames of an empty field, lightly blurred; it is valid at any exposure
  (only its shape is used). A dark is valid only for the exposure and gain it was taken at.
- **White balance from a blank field**: `balance_white()` measures the blank field and sets the camera's
  white-balance multipliers so that it becomes neutral.
- The raw frame always comes back with the corrected one; the caller stores it when the user asks.

Taking a flat needs the stage on an empty part of the slide, and a dark needs the lamp off (the
`illumination` device, if the instrument has one); the pipeline does not move the stage itself.
"""

from __future__ import annotations

import io
import json
import re
from contextlib import contextmanager
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Iterator, Literal

import numpy as np

from retroscope.devices.protocols import Camera, CameraSettings, Frame, Illumination
from retroscope.imaging.correction import (
    average_frames,
    correct_frame,
    flat_field_gain,
    smooth_flat,
    white_balance_gains,
)
from retroscope.atomic import atomic_file

RefKind = Literal["flat", "dark"]
MAX_REFERENCE_FRAMES = 256
DARK_TOLERANCE = 0.01  # a dark is used when exposure and gain match within 1 %


class ReferenceError(ValueError):
    pass


@dataclass
class Reference:
    kind: RefKind
    objective: str
    mode: str
    image: np.ndarray  # float32 (rows, cols, 3)
    frames: int
    exposure_ms: float
    gain: float
    white_balance: tuple[float, float, float]
    created: datetime
    sigma_px: float = 0.0

    def info(self) -> dict[str, Any]:
        return {"kind": self.kind, "objective": self.objective, "mode": self.mode, "frames": self.frames,
                "exposure_ms": self.exposure_ms, "gain": self.gain, "white_balance": list(self.white_balance),
                "created": self.created.isoformat(), "sigma_px": self.sigma_px,
                "shape": list(self.image.shape)}


def _safe(name: str) -> str:
    if not name or not re.fullmatch(r"[A-Za-z0-9._+-]+", name) or name in (".", ".."):
        raise ReferenceError(f"objective/mode name {name!r}: only letters, digits and . _ + - are allowed")
    return name


class ReferenceStore:
    """Blank-field and dark references per (objective, camera mode), one `.npz` file each, written atomically."""

    def __init__(self, folder: Path) -> None:
        self.folder = Path(folder)
        self._cache: dict[Path, tuple[float, Reference]] = {}

    def path(self, kind: RefKind, objective: str, mode: str) -> Path:
        if kind not in ("flat", "dark"):
            raise ReferenceError(f"kind: {kind!r} is not one of flat, dark")
        return self.folder / _safe(objective) / _safe(mode) / f"{kind}.npz"

    def save(self, ref: Reference) -> Path:
        p = self.path(ref.kind, ref.objective, ref.mode)
        p.parent.mkdir(parents=True, exist_ok=True)
        buf = io.BytesIO()
        np.savez_compressed(buf, image=ref.image.astype(np.float32), info=np.array(json.dumps(ref.info())))
        with atomic_file(p) as f:
            f.write(buf.getvalue())
        self._cache.pop(p, None)
        return p

    def load(self, kind: RefKind, objective: str, mode: str) -> Reference | None:
        p = self.path(kind, objective, mode)
        try:
            mtime = p.stat().st_mtime
        except FileNotFoundError:
            return None
        hit = self._cache.get(p)
        if hit is not None and hit[0] == mtime:
            return hit[1]
        with np.load(p) as z:
            image = z["image"].astype(np.float32)
            info = json.loads(str(z["info"]))
        ref = Reference(kind=info["kind"], objective=info["objective"], mode=info["mode"], image=image,
                        frames=info["frames"], exposure_ms=info["exposure_ms"], gain=info["gain"],
                        white_balance=tuple(info["white_balance"]),
                        created=datetime.fromisoformat(info["created"]), sigma_px=info.get("sigma_px", 0.0))
        self._cache[p] = (mtime, ref)
        return ref

    def delete(self, kind: RefKind, objective: str, mode: str) -> bool:
        p = self.path(kind, objective, mode)
        self._cache.pop(p, None)
        try:
            p.unlink()
            return True
        except FileNotFoundError:
            return False


@dataclass
class Captured:
    """One frame through the pipeline."""

    image: np.ndarray  # corrected RGB uint8 (the raw frame itself when no correction applied)
    raw: np.ndarray  # as the camera gave it
    frame: Frame
    settings: CameraSettings
    objective: str
    mode: str
    acquired: datetime  # wall clock, UTC
    corrections: list[str] = field(default_factory=list)  # applied: "dark", "flat"
    skipped: list[str] = field(default_factory=list)  # why a reference was not applied

    def camera_meta(self) -> dict[str, Any]:
        s = self.settings
        return {"exposure_ms": s.exposure_ms, "gain": s.gain, "white_balance": list(s.white_balance),
                "mode": self.mode, "frame_index": self.frame.index, "camera_time_s": self.frame.timestamp_s,
                "corrections": list(self.corrections), "corrections_skipped": list(self.skipped)}


def _check_frames(frames: int) -> int:
    if isinstance(frames, bool) or not isinstance(frames, int) or not 1 <= frames <= MAX_REFERENCE_FRAMES:
        raise ValueError(f"frames: must be an integer in [1, {MAX_REFERENCE_FRAMES}] (got {frames!r})")
    return frames


class CapturePipeline:
    def __init__(self, camera: Camera, *, objective: str, references: ReferenceStore | None = None,
                 correct: bool = True, illumination: Illumination | None = None) -> None:
        self.camera = camera
        self.objective = objective
        self.references = references
        self.correct = correct
        self.illumination = illumination

    # -- locking --------------------------------------------------------------------------------------

    @contextmanager
    def locked(self, owner: str) -> Iterator["CapturePipeline"]:
        """Hold the camera settings for `owner`; releases only a lock this call took."""
        already = self.camera.locked_by == owner
        self.camera.lock(owner)  # CameraLockedError if someone else holds it
        try:
            yield self
        finally:
            if not already:
                self.camera.unlock(owner)

    # -- capture --------------------------------------------------------------------------------------

    def snap(self) -> Captured:
        """A fresh frame, corrected with whatever valid references exist for this objective and mode."""
        settings = self.camera.settings
        frame = self.camera.snap()
        acquired = datetime.now(timezone.utc)
        mode = self.camera.mode.name
        raw = frame.image
        applied: list[str] = []
        skipped: list[str] = []
        dark_img = gain = None
        if self.correct and self.references is not None:
            dark = self.references.load("dark", self.objective, mode)
            flat = self.references.load("flat", self.objective, mode)
            if dark is not None:
                if dark.image.shape != raw.shape:
                    skipped.append(f"dark: taken at {dark.image.shape[1]}x{dark.image.shape[0]}, "
                                   f"frame is {raw.shape[1]}x{raw.shape[0]}")
                elif not (abs(dark.exposure_ms - settings.exposure_ms) <= DARK_TOLERANCE * settings.exposure_ms
                          and abs(dark.gain - settings.gain) <= DARK_TOLERANCE * settings.gain):
                    skipped.append(f"dark: taken at {dark.exposure_ms:g} ms, gain {dark.gain:g}; frame at "
                                   f"{settings.exposure_ms:g} ms, gain {settings.gain:g}")
                else:
                    dark_img = dark.image
                    applied.append("dark")
            if flat is not None:
                if flat.image.shape != raw.shape:
                    skipped.append(f"flat: taken at {flat.image.shape[1]}x{flat.image.shape[0]}, "
                                   f"frame is {raw.shape[1]}x{raw.shape[0]}")
                else:
                    gain = flat_field_gain(flat.image, dark_img)
                    applied.append("flat")
        image = correct_frame(raw, dark=dark_img, gain=gain)
        return Captured(image=image, raw=raw, frame=frame, settings=settings, objective=self.objective,
                        mode=mode, acquired=acquired, corrections=applied, skipped=skipped)

    def _average(self, frames: int) -> np.ndarray:
        return average_frames([self.camera.snap().image for _ in range(_check_frames(frames))])

    # -- references -----------------------------------------------------------------------------------

    def _reference(self, kind: RefKind, image: np.ndarray, frames: int, sigma_px: float = 0.0) -> Reference:
        s = self.camera.settings
        return Reference(kind=kind, objective=self.objective, mode=self.camera.mode.name, image=image,
                         frames=frames, exposure_ms=s.exposure_ms, gain=s.gain,
                         white_balance=tuple(s.white_balance), created=datetime.now(timezone.utc),
                         sigma_px=sigma_px)

    def acquire_flat(self, frames: int = 8, sigma_px: float = 8.0, save: bool = True) -> Reference:
        """Average `frames` of an empty field (the stage must be there) into this objective's flat."""
        avg = self._average(frames)
        if float(avg.mean()) < 10.0:
            raise ReferenceError(f"flat: the field is dark (mean {avg.mean():.1f} DN); is the lamp on?")
        if float((avg >= 254.5).mean()) > 0.01:
            raise ReferenceError("flat: more than 1 % of the field is saturated; lower the exposure or gain")
        ref = self._reference("flat", smooth_flat(avg, sigma_px), frames, sigma_px)
        if save and self.references is not None:
            self.references.save(ref)
        return ref

    def acquire_dark(self, frames: int = 8, save: bool = True) -> Reference:
        """Average `frames` with the lamp off (switched off and back on through `illumination`)."""
        if self.illumination is None:
            raise ReferenceError("dark: this instrument has no switchable illumination; cover the lamp and "
                                 "use acquire_dark_covered()")
        level = self.illumination.level
        self.illumination.set_level(0.0)
        try:
            avg = self._average(frames)
        finally:
            self.illumination.set_level(level)
        ref = self._reference("dark", avg, frames)
        if save and self.references is not None:
            self.references.save(ref)
        return ref

    def acquire_dark_covered(self, frames: int = 8, save: bool = True) -> Reference:
        """Average `frames` as they come: the user has blocked the light path."""
        avg = self._average(frames)
        if float(avg.mean()) > 40.0:
            raise ReferenceError(f"dark: the field is not dark (mean {avg.mean():.1f} DN); is the light blocked?")
        ref = self._reference("dark", avg, frames)
        if save and self.references is not None:
            self.references.save(ref)
        return ref

    def balance_white(self, frames: int = 4) -> tuple[float, float, float]:
        """Set the camera's white balance from an empty field (the stage must be there); returns the new
        multipliers. Refused (`CameraLockedError`) while a job holds the settings."""
        avg = self._average(frames)
        mode = self.camera.mode.name
        dark = self.references.load("dark", self.objective, mode) if self.references is not None else None
        dark_img = dark.image if dark is not None and dark.image.shape == avg.shape else None
        gains = white_balance_gains(avg, dark_img)
        old = self.camera.settings.white_balance
        new = tuple(float(o * g) for o, g in zip(old, gains))
        self.camera.set_settings(white_balance=new)  # type: ignore[arg-type]
        return new  # type: ignore[return-value]

"""Stage and objective profiles, and where they live.

- The **stage profile** holds the mechanics, shared by all objectives: µm per step and backlash width per
  axis, soft limits in µm (an xy rectangle; a z lower bound on the collision side), and the motion
  defaults (compensation mode, closed loop, tolerance).
- An **objective profile** (named by the user, e.g. "4x") holds µm/px per camera mode, the camera↔stage
  matrix `A` (`[dx_px, dy_px] = A · [dx_um, dy_um]`) per camera mode, NA and DOF (0.55 µm / NA²), parfocal
  and parcentric offsets, and autofocus/stack parameters. A profile derived from another is marked
  `derived_from` until it has been calibrated itself.
- The **stage state** (step counters, slack estimates, position) is kept beside them.

All are TOML files in the user config dir (`platformdirs.user_config_dir("retroscope")`, or
`$RETROSCOPE_CONFIG_DIR`, or a folder given explicitly — tests do that). Files are written atomically
(temp + rename). A corrupt file, or one written by a newer version, is reported (`ProfileError`) and left
as it is: saving over it is refused.
"""

from __future__ import annotations

import math
import os
import tomllib
from datetime import datetime, timezone
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from retroscope.atomic import write_bytes_atomic

FORMAT_VERSION = 1
WAVELENGTH_UM = 0.55  # DOF = 0.55 µm / NA² everywhere

Compensation = Literal["raw", "sign", "overshoot", "slack_state"]
COMPENSATIONS: tuple[str, ...] = ("raw", "sign", "overshoot", "slack_state")


class ProfileError(RuntimeError):
    """A profile file is corrupt, from a newer version, or cannot be written; the message names the file."""


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True)


class Calibrated(_Model):
    """Where a value came from: a calibration job's result with its confidence and report."""

    value_kind: str  # e.g. "stage_scale", "backlash", "pixel_scale", "camera_stage"
    when: str  # ISO 8601 UTC
    confidence: float = Field(ge=0, le=1)
    report: str = ""  # path of the report JSON
    detail: dict = Field(default_factory=dict)


class AxisProfile(_Model):
    um_per_step: float = Field(gt=0)
    um_per_step_sd: float = Field(0.0, ge=0)  # SD of one move's µm/step (the mechanics' repeatability)
    backlash_steps: float = Field(ge=0)
    backlash_sd_steps: float = Field(0.0, ge=0)  # SD of the lost motion from one reversal to the next
    calibration: dict[str, Calibrated] = Field(default_factory=dict)


class Limits(_Model):
    x_um: tuple[float, float] = (-12000.0, 12000.0)
    y_um: tuple[float, float] = (-9000.0, 9000.0)
    z_min_um: float | None = -900.0  # collision side: +z moves the specimen away from the objective

    @field_validator("x_um", "y_um")
    @classmethod
    def _ordered(cls, v):
        if not v[0] < v[1]:
            raise ValueError(f"must be [low, high] with low < high (got {list(v)})")
        return v


class MotionDefaults(_Model):
    compensation: Compensation = "slack_state"
    closed_loop: bool = False
    tolerance_um: float = Field(1.0, gt=0)  # closed loop: stop when the residual is within this
    max_iterations: int = Field(8, ge=1, le=50)  # closed loop: correction rounds at most
    hop_fraction: float = Field(0.35, gt=0.05, le=0.6)  # closed loop: longest hop as a share of the field
    step_delay_us: int | None = Field(None, ge=500, le=100_000)  # controller's µs per step (speed); None: its own
    release_after_s: float = Field(120.0, ge=0, le=86_400)  # idle time before the coils are released (0: never)


def _nominal_axis(axis: str):
    """The default axis: the nominal value of the packaged virtual stand's description (motion.nominal), what a
    user of that stand could type; a configured stand's own description replaces it where one is given."""
    def make() -> AxisProfile:
        from retroscope.motion.nominal import packaged_stand

        stand = packaged_stand()
        return AxisProfile(um_per_step=getattr(stand.stage, axis).um_per_step,
                           backlash_steps=stand.stage.backlash_steps(axis))
    return make


class StageProfile(_Model):
    format_version: int = FORMAT_VERSION
    x: AxisProfile = Field(default_factory=_nominal_axis("x"))
    y: AxisProfile = Field(default_factory=_nominal_axis("y"))
    z: AxisProfile = Field(default_factory=_nominal_axis("z"))
    limits: Limits = Limits()
    motion: MotionDefaults = MotionDefaults()

    def axis(self, name: str) -> AxisProfile:
        if name not in ("x", "y", "z"):
            raise ValueError(f"axis must be one of x, y, z (got {name!r})")
        return getattr(self, name)


class AutofocusParams(_Model):
    range_dof: float = Field(6.0, gt=0)  # search range, in DOF
    step_dof: float = Field(0.5, gt=0)


class StackParams(_Model):
    step_dof: float = Field(0.5, gt=0)  # z step of a focus stack, in DOF


class ObjectiveProfile(_Model):
    format_version: int = FORMAT_VERSION
    name: str = Field(min_length=1)
    magnification: float = Field(gt=0)
    na: float = Field(gt=0, lt=1.6)
    um_per_px: dict[str, float] = Field(default_factory=dict)  # camera mode -> µm per pixel
    matrix: dict[str, list[list[float]]] = Field(default_factory=dict)  # camera mode -> A (px per µm)
    parfocal_um: float = 0.0  # focus z of this objective minus the reference objective's
    parcentric_um: tuple[float, float] = (0.0, 0.0)  # stage offset bringing the same spot to the centre
    offsets_reference: str = ""  # the objective the offsets are relative to
    derived_from: str = ""  # non-empty: values scaled from that objective, not calibrated here
    autofocus: AutofocusParams = AutofocusParams()
    stack: StackParams = StackParams()
    calibration: dict[str, Calibrated] = Field(default_factory=dict)

    @property
    def dof_um(self) -> float:
        return WAVELENGTH_UM / self.na ** 2

    @field_validator("matrix")
    @classmethod
    def _two_by_two(cls, v):
        for mode, m in v.items():
            if len(m) != 2 or any(len(r) != 2 for r in m) or not all(math.isfinite(c) for r in m for c in r):
                raise ValueError(f"matrix[{mode}] must be a finite 2×2 list (got {m!r})")
        return v


def default_objective(name: str, magnification: float | None = None, na: float | None = None) -> ObjectiveProfile:
    """An uncalibrated objective profile; NA guessed from the magnification if not given."""
    if magnification is None:
        digits = "".join(ch for ch in name if ch.isdigit() or ch == ".")
        try:
            magnification = float(digits)
        except ValueError:
            raise ValueError(f"objective {name!r}: give its magnification (the name has no number)") from None
    if na is None:
        na = {4: 0.10, 10: 0.25, 20: 0.40, 40: 0.65, 60: 0.80, 100: 1.25}.get(int(magnification), 0.1)
    return ObjectiveProfile(name=name, magnification=magnification, na=na)


# --- TOML -------------------------------------------------------------------------------------------------

def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            raise ProfileError(f"cannot store a non-finite number ({v}) in a profile")
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n") + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{_toml_key(k)} = {_toml_value(x)}" for k, x in v.items()) + "}"
    raise ProfileError(f"cannot store {type(v).__name__} in a profile")


def _toml_key(k: str) -> str:
    return k if k.replace("_", "").replace("-", "").isalnum() and k.isascii() else _toml_value(k)


def to_toml(data: dict, header: str = "") -> str:
    """A small TOML writer for profile data: scalars, arrays, nested tables (as [a.b] sections)."""
    lines = [f"# {line}" for line in header.splitlines()]

    def emit(table: dict, path: list[str]) -> None:
        scalars = {k: v for k, v in table.items() if not (isinstance(v, dict) and v and
                                                          all(isinstance(x, dict) for x in v.values())
                                                          or isinstance(v, dict) and not _inline(v))}
        subs = {k: v for k, v in table.items() if k not in scalars}
        if path and (scalars or not subs):
            lines.append("")
            lines.append("[" + ".".join(_toml_key(p) for p in path) + "]")
        for k, v in scalars.items():
            if v is None:
                continue
            lines.append(f"{_toml_key(k)} = {_toml_value(v)}")
        for k, v in subs.items():
            emit(v, path + [k])

    emit(data, [])
    return "\n".join(lines).lstrip("\n") + "\n"


def _inline(v: dict) -> bool:
    """Small flat dicts (e.g. a calibration's detail) are written inline."""
    return all(not isinstance(x, dict) for x in v.values()) and len(v) <= 12 and \
        not any(isinstance(x, (list, tuple)) and len(x) > 16 for x in v.values())


def write_text_atomic(path: Path, text: str) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_bytes_atomic(path, text.encode("utf-8"))


def _strip_none(d):
    if isinstance(d, dict):
        return {k: _strip_none(v) for k, v in d.items() if v is not None}
    if isinstance(d, list):
        return [_strip_none(v) for v in d]
    return d


# --- the store --------------------------------------------------------------------------------------------

def default_config_dir() -> Path:
    env = os.environ.get("RETROSCOPE_CONFIG_DIR")
    if env:
        return Path(env).expanduser()
    from platformdirs import user_config_dir

    return Path(user_config_dir("retroscope"))


def now_iso() -> str:
    return datetime.now(timezone.utc).replace(microsecond=0).isoformat()


class ProfileStore:
    """Profiles in a folder: `stage.toml`, `objectives/<name>.toml`, `stage-state.toml`, `reports/`."""

    def __init__(self, root: str | Path | None = None) -> None:
        self.root = Path(root).expanduser() if root is not None else default_config_dir()

    # paths
    @property
    def stage_path(self) -> Path:
        return self.root / "stage.toml"

    @property
    def state_path(self) -> Path:
        return self.root / "stage-state.toml"

    @property
    def reports_dir(self) -> Path:
        return self.root / "reports"

    def objective_path(self, name: str) -> Path:
        if not name or "/" in name or "\\" in name or name.startswith("."):
            raise ValueError(f"objective name {name!r} cannot be used as a file name")
        return self.root / "objectives" / f"{name}.toml"

    # reading
    def _read(self, path: Path) -> dict | None:
        if not path.exists():
            return None
        try:
            data = tomllib.loads(path.read_text(encoding="utf-8"))
        except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
            raise ProfileError(f"profile {path} is corrupt ({exc}); it is kept as it is — fix or move it away")
        version = data.get("format_version", FORMAT_VERSION)
        if not isinstance(version, int) or version > FORMAT_VERSION:
            raise ProfileError(f"profile {path} has format_version {version!r}, newer than this RetroScope "
                               f"understands ({FORMAT_VERSION}); it is kept as it is — update RetroScope")
        return data

    def _load(self, path: Path, model):
        data = self._read(path)
        if data is None:
            return None
        try:
            return model.model_validate(data)
        except ValidationError as exc:
            bad = "; ".join(f"{'.'.join(str(p) for p in e['loc'])}: {e['msg']}" for e in exc.errors())
            raise ProfileError(f"profile {path} is invalid ({bad}); it is kept as it is — fix or move it away")

    def load_stage(self) -> StageProfile:
        """The stage profile (defaults when there is no file yet)."""
        return self._load(self.stage_path, StageProfile) or StageProfile()

    def has_objective(self, name: str) -> bool:
        return self.objective_path(name).exists()

    def load_objective(self, name: str) -> ObjectiveProfile:
        """The objective profile (a new uncalibrated one when there is no file yet)."""
        p = self._load(self.objective_path(name), ObjectiveProfile)
        return p if p is not None else default_objective(name)

    def objective_names(self) -> list[str]:
        d = self.root / "objectives"
        return sorted(p.stem for p in d.glob("*.toml")) if d.is_dir() else []

    # writing (refuses to replace a file it cannot read: that one is reported and kept)
    def _save(self, path: Path, model: BaseModel, header: str) -> None:
        if path.exists():
            self._load(path, type(model))  # raises ProfileError for corrupt/newer/invalid files: kept
        data = _strip_none(model.model_dump(mode="json"))
        write_text_atomic(path, to_toml(data, header))

    def save_stage(self, profile: StageProfile) -> None:
        self._save(self.stage_path, profile, "RetroScope stage profile: µm/step, backlash (steps), soft limits (µm), "
                   "motion defaults.\nWritten by RetroScope; calibration jobs update it.")

    def save_objective(self, profile: ObjectiveProfile) -> None:
        self._save(self.objective_path(profile.name), profile,
                   f"RetroScope objective profile {profile.name!r}: µm/px and camera↔stage matrix A (px per µm) "
                   "per camera mode,\nNA, offsets (µm), autofocus and stack parameters.")

    def load_state(self) -> dict | None:
        try:
            return self._read(self.state_path)
        except ProfileError:
            return None  # a state file is advisory: an unreadable one means "unknown"

    def save_state(self, state: dict) -> None:
        write_text_atomic(self.state_path, to_toml({"format_version": FORMAT_VERSION, **state},
                                                   "RetroScope stage state: counters (steps), slack (steps), "
                                                   "position (µm)."))

"""Shared pieces of the calibration jobs: setup from the profile store, measuring shifts, reports."""

from __future__ import annotations

import json
import math
from datetime import datetime, timezone
from pathlib import Path
from typing import Callable

import numpy as np
from pydantic import Field, field_validator

from retroscope.jobs import JobContext, JobParams
from retroscope.imaging.registration import Registration, RegistrationError, register
from retroscope.motion.controller import matrix_for_mode
from retroscope.motion.profiles import ObjectiveProfile, ProfileStore, StageProfile, write_text_atomic


# Raw steps that take up the backlash of any plausible stand while its own is not calibrated yet (the chain
# measures the scales before the backlash): a 28BYJ-48 train's lost motion reaches ~250 steps, and its smooth
# take-up a tail of a few times a compliance of up to ~50 steps; the stated default (100) would leave a
# 250-step band partly untaken, and the first move after it short (−35% seen on a drawn stand's y).
UNCALIBRATED_TAKEUP_STEPS = 500


def takeup_steps(axis) -> int:
    """Raw steps that surely take an axis's backlash up before a measured move: twice its width (at least
    width + 100) and, while the width is only the stated default, UNCALIBRATED_TAKEUP_STEPS at least."""
    b = float(axis.backlash_steps)
    take = max(2 * b, b + 100)
    if not axis.calibration.get("backlash"):
        take = max(take, UNCALIBRATED_TAKEUP_STEPS)
    return int(math.ceil(take))


class CalibrationError(RuntimeError):
    """A calibration cannot succeed; the message says why. Nothing was written to the profiles."""


class NoFocusPeak(CalibrationError):
    """A focus sweep at an objective saw no peak: its (smaller) field is blank glass, or focus is far off."""


class CalibrationParams(JobParams):
    objective: str | None = Field(None, description="objective profile name (default: the one in use)")
    config_dir: Path | None = Field(None, description="profile folder (default: the user config dir)")
    camera_mode: str | None = Field(None, description="camera mode to calibrate in (default: the current one)")
    write_profile: bool = Field(True, description="store the result in the profile (False: report only)")

    @field_validator("config_dir")
    @classmethod
    def _expand(cls, v):
        try:
            return None if v is None else v.expanduser().absolute()
        except RuntimeError as exc:  # "~someone" with no such user
            raise ValueError(f"cannot expand {str(v)[:80]!r}: {exc}") from None


def _put_back_if_it_fails(ctx: JobContext, motion) -> None:
    """Once per job, before it changes anything: a calibration that fails or is cancelled puts the nosepiece, the
    camera mode and the stage back as they were when it started, and says so in its error (the next wizard then
    starts where the user left the microscope). Never after an emergency stop: nothing moves until a person says so."""
    if getattr(ctx, "_put_back_registered", False):
        return
    ctx._put_back_registered = True  # type: ignore[attr-defined]
    inst = ctx.instrument
    objective, mode, where = inst.nosepiece.active, inst.camera.mode.name, motion.position_um()

    def put_back(exc_type, exc, tb) -> bool:
        if exc is None:
            return False
        done = []
        try:
            if inst.nosepiece.active != objective:
                inst.nosepiece.set_active(objective)
                done.append(f"the {objective} objective")
            if inst.camera.mode.name != mode:
                inst.camera.set_mode(mode)
                done.append(f"the camera mode {mode}")
            if motion.stop_latch.latched:
                done.append("(the stage stays where the emergency stop left it)")
            elif max(abs(a - b) for a, b in zip(motion.position_um(), where)) > 0.5:
                motion.move_to_um(*where)
                done.append(f"the stage at x {where[0]:.0f}, y {where[1]:.0f}, z {where[2]:.1f} µm")
        except Exception as e:  # noqa: BLE001 - said in the job's error, which is already on its way
            done.append(f"(could not put everything back: {e})")
        if done and hasattr(exc, "add_note"):
            exc.add_note("Put back: " + ", ".join(done) + ".")
        return False

    ctx._exits.push(put_back)  # noqa: SLF001 - the job's own exit stack, left however it ends


class Session:
    """What a calibration job works with: the store, the profiles, the camera mode, and the instrument
    session's one Motion (driven by the job, on the profiles as stored, until the job ends)."""

    def __init__(self, ctx: JobContext, params: CalibrationParams) -> None:
        inst = ctx.instrument
        self.ctx = ctx
        self.params = params
        self.store = ProfileStore(params.config_dir)
        self.stage_profile: StageProfile = self.store.load_stage()  # ProfileError for corrupt/newer: job fails
        name = params.objective or inst.nosepiece.active
        if name not in inst.nosepiece.names:
            raise CalibrationError(f"objective: {name!r} is not one of {inst.nosepiece.names}")
        _put_back_if_it_fails(ctx, ctx.session(params.config_dir).motion)
        if inst.nosepiece.active != name:
            inst.nosepiece.set_active(name)  # on hardware the user has turned the nosepiece (the CLI asks)
        self.objective_name = name
        self.objective: ObjectiveProfile = self.store.load_objective(name)
        cam = inst.camera
        if params.camera_mode is not None:
            cam.set_mode(params.camera_mode)
        self.mode = cam.mode.name
        self.camera = cam
        self.motion = ctx.drive(ctx.session(params.config_dir), profile=self.stage_profile,
                                objective=self.objective)

    @property
    def modes(self) -> dict[str, tuple[int, int]]:
        return {m.name: (m.width, m.height) for m in self.camera.modes}

    def matrix(self) -> np.ndarray | None:
        return matrix_for_mode(self.objective, self.mode, self.modes)

    def require_matrix(self, what: str) -> np.ndarray:
        A = self.matrix()
        if A is None:
            raise CalibrationError(f"{what}: objective {self.objective_name!r} has no camera↔stage matrix: run "
                                   "'retroscope calibrate camera-stage' first")
        return A

    def snap(self) -> np.ndarray:
        self.ctx.check_cancelled()
        return self.camera.snap().image

    def reload_and_save_stage(self, update: Callable[[StageProfile], None]) -> StageProfile:
        """Apply `update` to the stage profile as stored now (another job may have changed it) and save."""
        prof = self.store.load_stage()
        update(prof)
        if self.params.write_profile:
            self.store.save_stage(prof)
        return prof

    def reload_and_save_objective(self, update: Callable[[ObjectiveProfile], None]) -> ObjectiveProfile:
        prof = self.store.load_objective(self.objective_name)
        update(prof)
        if self.params.write_profile:
            self.store.save_objective(prof)
        return prof


def measure(a: np.ndarray, b: np.ndarray, prior=None, min_check_quality: float | None = None,
            agree_px: float = 1.0) -> Registration | None:
    """Registration A→B, or None when it fails or its two measurements disagree by more than `agree_px` (a
    rejected trial); `min_check_quality` as in `Registration.ok`."""
    try:
        r = register(a, b, prior=prior, agree_px=agree_px)
    except RegistrationError:
        return None
    return r if r.ok(min_check_quality=min_check_quality) else None


def require_axes(what: str, axes: list[str], allowed: str) -> None:
    for a in axes:
        if a not in allowed:
            why = " (z has no image shift)" if allowed == "xy" else ""
            names = ", ".join(allowed[:-1]) + " or " + allowed[-1]
            raise CalibrationError(f"{what}: axis {a!r} must be {names}{why}")


class AxisShift:
    """A stage axis seen by the camera: how far (µm along the axis) the stage moved between two images,
    through the camera↔stage matrix A, with the commanded move as the registration's prior."""

    def __init__(self, A: np.ndarray, axis: str, um_per_step: float) -> None:
        self.A, self.A_inv = A, np.linalg.inv(A)
        self.i = "xy".index(axis)
        self.um_per_step = um_per_step
        along = A @ np.eye(2)[self.i]
        self.px_per_step = float(np.hypot(*along) * um_per_step)
        self._along_columns = abs(along[0]) >= abs(along[1])

    def field_px(self, resolution: tuple[int, int]) -> int:
        """The image's extent in the direction this axis moves the content."""
        return resolution[0] if self._along_columns else resolution[1]

    def check_move(self, what: str, steps: int, resolution: tuple[int, int], max_frac: float) -> None:
        """A measured move must leave the two images overlapping well."""
        px = abs(steps) * self.px_per_step
        if px > max_frac * self.field_px(resolution):
            raise CalibrationError(f"{what}: {abs(steps)} steps move the image about {px:.0f} px, more than "
                                   f"{max_frac:.0%} of the field; use fewer steps")

    def measure_um(self, ref: np.ndarray, img: np.ndarray, steps: float | None = None) -> float | None:
        """µm along the axis from `ref` to `img` (None: rejected); `steps`, when given, is the expected move."""
        prior = None
        if steps is not None:
            p = self.A @ (np.eye(2)[self.i] * steps * self.um_per_step)
            prior = (float(p[0]), float(p[1]))
        r = measure(ref, img, prior=prior)
        return None if r is None else float((self.A_inv @ r.vector)[self.i])

    def image_px(self, um: float) -> float:
        """About how far the image moves for `um` along the axis."""
        return abs(um) / self.um_per_step * self.px_per_step


def now_iso() -> str:
    return datetime.now(timezone.utc).replace(microsecond=0).isoformat()


def _jsonable(v):
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if isinstance(v, np.ndarray):
        return _jsonable(v.tolist())
    if isinstance(v, (np.floating, float)):
        f = float(v)
        return f if math.isfinite(f) else None
    if isinstance(v, (np.integer,)):
        return int(v)
    if isinstance(v, Path):
        return str(v)
    return v


def write_report(store: ProfileStore, kind: str, objective: str, data: dict,
                 plots: dict[str, Callable] | None = None) -> Path:
    """Write `reports/<kind>-<objective>-<time>/report.json` and a PNG per plot; returns the JSON path.

    Each plot is a function drawing on a matplotlib Axes."""
    stamp = datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%S%fZ")
    folder = store.reports_dir / f"{kind}-{objective}-{stamp}"
    folder.mkdir(parents=True, exist_ok=True)
    files = []
    if plots:
        import matplotlib

        matplotlib.use("Agg", force=False)
        from matplotlib.figure import Figure

        for name, draw in plots.items():
            fig = Figure(figsize=(6.4, 4.2), dpi=100)
            ax = fig.add_subplot(1, 1, 1)
            draw(ax)
            ax.grid(True, alpha=0.3)
            fig.tight_layout()
            path = folder / f"{name}.png"
            tmp = folder / f".{name}.png.tmp"
            fig.savefig(tmp, format="png")
            tmp.replace(path)
            files.append(path.name)
    out = folder / "report.json"
    write_text_atomic(out, json.dumps(_jsonable({"kind": kind, "objective": objective, "when": now_iso(),
                                                 "plots": files, **data}), indent=2))
    return out

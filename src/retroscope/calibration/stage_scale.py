"""Stage scale per axis (µm/step): n repeated moves with the backlash taken up, measured by the camera.

Moves go in blocks (5 forward, take-up, 5 back, ...) so the stage stays near where it started; before each
block an unmeasured move in the block's direction takes up the backlash. Each trial: image, d steps,
image; the shift through A⁻¹ (µm), its component along the axis, divided by d. Trials whose registration
fails or disagrees are rejected (counted) and replaced, up to twice n attempts.
"""

from __future__ import annotations

import numpy as np
from pydantic import BaseModel, Field, model_validator

from retroscope.acquisition.jobs import Job, JobContext, register_job
from retroscope.calibration.common import (AxisShift, CalibrationError, CalibrationParams, Session, now_iso,
                                          require_axes, write_report)
from retroscope.motion.profiles import Calibrated

BLOCK = 5


class StageScaleParams(CalibrationParams):
    axes: list[str] = Field(["x", "y"], description="axes to calibrate (x, y)")
    steps: int = Field(200, ge=1, le=100000, description="steps per trial move")
    n: int = Field(30, ge=2, le=1000, description="trials per axis")


class AxisScale(BaseModel):
    axis: str
    steps: int
    n: int
    mean_um_per_step: float
    sd_um_per_step: float
    rejected: int
    samples: list[float]


class StageScaleResult(BaseModel):
    axes: list[AxisScale]
    report: str
    # per axis in the API's short form: {"um_per_step", "sd", "n"} (filled from `axes`)
    x: dict | None = None
    y: dict | None = None

    @model_validator(mode="after")
    def _by_axis(self) -> "StageScaleResult":
        for a in self.axes:
            if a.axis in ("x", "y") and getattr(self, a.axis) is None:
                setattr(self, a.axis, {"um_per_step": a.mean_um_per_step, "sd": a.sd_um_per_step, "n": a.n})
        return self


@register_job
class StageScaleJob(Job):
    kind = "calibrate.stage_scale"
    Params = StageScaleParams
    Result = StageScaleResult

    def run(self, ctx: JobContext, params: StageScaleParams) -> StageScaleResult:
        require_axes("stage-scale", params.axes, "xy")
        ses = Session(ctx, params)
        A = ses.require_matrix("stage-scale")
        m = ses.motion
        out = []
        total = len(params.axes) * params.n
        for ai, axis in enumerate(params.axes):
            ax = ses.stage_profile.axis(axis)
            sensor = AxisShift(A, axis, ax.um_per_step)
            sensor.check_move("stage-scale", params.steps, ses.camera.resolution, 0.45)
            take = int(max(2 * ax.backlash_steps, ax.backlash_steps + 100))
            vals, rejected, attempts, direction = [], 0, 0, 1
            m.move_raw_steps(**{"d" + axis: -take})
            m.move_raw_steps(**{"d" + axis: take})
            while len(vals) < params.n and attempts < 2 * params.n:
                ref = ses.snap()
                for _ in range(BLOCK):
                    if len(vals) >= params.n or attempts >= 2 * params.n:
                        break
                    attempts += 1
                    d = direction * params.steps
                    m.move_raw_steps(**{"d" + axis: d})
                    img = ses.snap()
                    um = sensor.measure_um(ref, img, d)
                    if um is None:
                        rejected += 1
                    else:
                        vals.append(um / d)
                    ref = img
                    ctx.progress(min(1.0, (ai * params.n + len(vals)) / total) * 0.95,
                                 f"{axis}: {len(vals)}/{params.n}")
                direction = -direction
                m.move_raw_steps(**{"d" + axis: direction * take})
            if len(vals) < max(2, params.n // 2):
                raise CalibrationError(f"stage-scale: only {len(vals)} of {attempts} {axis} moves could be measured "
                                       f"({rejected} rejected): blank field, far out of focus, or no features? Focus on "
                                       "tissue first")
            v = np.array(vals)
            mean, sd = float(v.mean()), float(v.std(ddof=1))
            if mean <= 0 or sensor.image_px(mean * params.steps) < 2:
                raise CalibrationError(f"stage-scale: the {axis} stage does not seem to move ({mean:.4g} µm/step)")
            out.append(AxisScale(axis=axis, steps=params.steps, n=len(vals), mean_um_per_step=mean,
                                 sd_um_per_step=sd, rejected=rejected, samples=vals))

        def plot(axp):
            for a in out:
                axp.plot(range(1, a.n + 1), a.samples, "o-", label=f"{a.axis}: {a.mean_um_per_step:.4f} ± "
                         f"{a.sd_um_per_step:.4f} µm/step")
                axp.axhline(a.mean_um_per_step, ls="--", color="grey")
            axp.set_xlabel("trial")
            axp.set_ylabel("µm/step")
            axp.set_title(f"stage scale, {params.steps}-step moves")
            axp.legend()

        report = write_report(ses.store, "stage_scale", ses.objective_name,
                              {"camera_mode": ses.mode, "axes": [a.model_dump() for a in out]}, {"scale": plot})

        def update(p):
            for a in out:
                axp = p.axis(a.axis)
                axp.um_per_step = a.mean_um_per_step
                axp.um_per_step_sd = a.sd_um_per_step
                axp.calibration["stage_scale"] = Calibrated(
                    value_kind="stage_scale", when=now_iso(),
                    confidence=float(min(1.0, a.n / params.n) * max(0.0, 1 - a.sd_um_per_step / a.mean_um_per_step)),
                    report=str(report), detail={"steps": a.steps, "n": a.n, "rejected": a.rejected})

        ses.reload_and_save_stage(update)
        ctx.progress(1.0, "done")
        return StageScaleResult(axes=out, report=str(report))

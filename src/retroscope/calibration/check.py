"""Calibration health check (`calibrate.check`): is the stage still what its profile says?

A quick job, well under a minute: per axis (x, y), the backlash is taken up forwards, then raw moves of
`steps` go in blocks of five, alternating direction (so the stage stays near where it started), each
measured by the camera (the shift through `A⁻¹`, along the axis). The moves within a block give the scale:
their mean µm/step (`n` of them) against the profile's is the **scale drift**; the first move of each block
after the first is a reversal and falls short by the backlash, so `steps − measured/scale` is the
**backlash** now, against the profile's. Each is compared with its tolerance; an axis out of tolerance
proposes the recalibration that fixes it (`calibrate.stage_scale`, `calibrate.backlash`). Nothing is written
to the profiles: the check only reports (a report JSON with the numbers is kept beside the calibrations').

The stage ends within a block's travel of where it started.
"""

from __future__ import annotations

import statistics
import time

from pydantic import BaseModel, Field

from retroscope.acquisition.jobs import Job, JobContext, register_job
from retroscope.calibration.common import (AxisShift, CalibrationError, CalibrationParams, Session, require_axes,
                                          write_report)

BLOCK = 5  # moves per direction

class CheckParams(CalibrationParams):
    axes: list[str] = Field(default_factory=lambda: ["x", "y"])
    steps: int = Field(0, ge=0, le=20000, description="steps per scale move (0: about 15% of the field)")
    reversal_steps: int = Field(0, ge=0, le=20000, description="steps per reversal move (0: the backlash + 60)")
    # a move's length scatters by a few % (28BYJ-48 and printed gears): 30 moves put the mean within ~0.4%
    n: int = Field(30, ge=2, le=200, description="forward moves measured per axis")
    scale_tolerance_pct: float = Field(1.0, gt=0, le=50)
    backlash_tolerance_steps: float = Field(10.0, gt=0, le=10000)


class AxisCheck(BaseModel):
    axis: str
    steps: int
    reversal_steps: int
    um_per_step: float
    profile_um_per_step: float
    scale_drift_pct: float
    backlash_steps: float
    profile_backlash_steps: float
    backlash_drift_steps: float
    scale_ok: bool
    backlash_ok: bool
    samples_um_per_step: list[float]
    samples_backlash_steps: list[float]


class CheckResult(BaseModel):
    ok: bool
    axes: dict[str, AxisCheck]
    recalibrate: list[str]  # job kinds proposed
    message: str
    report: str
    time_s: float


def _robust_mean(v: list[float]) -> float:
    """Mean of the samples within 5 robust SDs of the median (a move measured against the wrong feature, or
    one that slipped, is left out)."""
    med = statistics.median(v)
    mad = 1.4826 * statistics.median(abs(x - med) for x in v)
    kept = [x for x in v if abs(x - med) <= 5 * max(mad, 1e-9 + 0.005 * abs(med))]
    return statistics.fmean(kept)


@register_job
class CheckJob(Job):
    kind = "calibrate.check"
    Params = CheckParams
    Result = CheckResult

    def run(self, ctx: JobContext, params: CheckParams) -> CheckResult:
        return run_check(ctx, params)


def run_check(ctx: JobContext, params: CheckParams, progress=None) -> CheckResult:
    """The check itself (also run by a scan before its tiles when asked: `ScanParams.health_check`)."""
    report_progress = progress or ctx.progress
    t0 = time.perf_counter()
    require_axes("calibrate.check", params.axes, "xy")
    ses = Session(ctx, params)
    A = ses.require_matrix("calibrate.check")
    res = ses.camera.resolution
    m = ses.motion
    out: dict[str, AxisCheck] = {}
    for ai, axis in enumerate(params.axes):
        prof = ses.stage_profile.axis(axis)
        sensor = AxisShift(A, axis, prof.um_per_step)
        steps = params.steps or max(1, int(0.15 * sensor.field_px(res) / max(sensor.px_per_step, 1e-9)))
        rev = params.reversal_steps or int(prof.backlash_steps + 60)
        sensor.check_move("calibrate.check", steps, res, 0.3)
        if rev <= prof.backlash_steps or (rev - prof.backlash_steps) * sensor.px_per_step > 0.3 * sensor.field_px(res):
            raise CalibrationError(f"calibrate.check: reversal_steps {rev} must exceed the {axis} backlash "
                                   f"({prof.backlash_steps} steps) and move the image less than 30% of the field")

        take = int(prof.backlash_steps + 50)
        m.move_raw_steps(**{"d" + axis: -take})
        m.move_raw_steps(**{"d" + axis: take})  # slack taken up forwards
        # blocks of BLOCK moves, alternating direction so the stage stays near where it started; the first
        # move of each block after the first is a reversal (it loses the backlash), the others measure scale
        scale, reversal_um = [], []
        ref = ses.snap()
        direction, k = 1, 0
        while len(scale) < params.n and k < 2 * params.n + 20:
            for j in range(BLOCK + (1 if k else 0)):
                reversal = k > 0 and j == 0
                d = direction * (rev if reversal else steps)
                m.move_raw_steps(**{"d" + axis: d})
                img = ses.snap()
                um = sensor.measure_um(ref, img, d - direction * prof.backlash_steps if reversal else d)
                if um is not None:
                    (reversal_um if reversal else scale).append(abs(um) if reversal else um / d)
                ref = img
                k += 1
                report_progress((ai + min(1.0, len(scale) / params.n)) / len(params.axes),
                             f"{axis}: {len(scale)}/{params.n} moves, {len(reversal_um)} reversals")
            direction = -direction
        if len(scale) < 2:
            raise CalibrationError(f"calibrate.check: the {axis} moves could not be measured (blank field or no "
                                   "features?); move to a textured area")
        ups = _robust_mean(scale)
        lost = [rev - um / ups for um in reversal_um]
        if not lost:
            raise CalibrationError(f"calibrate.check: no {axis} reversal could be measured")
        b = statistics.median(lost)
        drift = 100.0 * (ups / prof.um_per_step - 1.0)
        out[axis] = AxisCheck(axis=axis, steps=steps, reversal_steps=rev, um_per_step=ups, profile_um_per_step=prof.um_per_step,
                              scale_drift_pct=drift, backlash_steps=b, profile_backlash_steps=prof.backlash_steps,
                              backlash_drift_steps=b - prof.backlash_steps,
                              scale_ok=abs(drift) <= params.scale_tolerance_pct,
                              backlash_ok=abs(b - prof.backlash_steps) <= params.backlash_tolerance_steps,
                              samples_um_per_step=scale, samples_backlash_steps=lost)
    recal = []
    if not all(a.scale_ok for a in out.values()):
        recal.append("calibrate.stage_scale")
    if not all(a.backlash_ok for a in out.values()):
        recal.append("calibrate.backlash")
    notes = []
    for a in out.values():
        notes.append(f"{a.axis}: scale {a.scale_drift_pct:+.2f}% (tolerance ±{params.scale_tolerance_pct:g}%), "
                     f"backlash {a.backlash_steps:.1f} vs {a.profile_backlash_steps:g} steps "
                     f"(tolerance ±{params.backlash_tolerance_steps:g})")
    message = ("calibration healthy; " if not recal else f"recalibrate ({', '.join(recal)}); ") + "; ".join(notes)
    report = write_report(ses.store, "check", ses.objective_name,
                          {"camera_mode": ses.mode, "axes": {k: v.model_dump() for k, v in out.items()},
                           "recalibrate": recal, "message": message})
    report_progress(1.0, message)
    return CheckResult(ok=not recal, axes=out, recalibrate=recal, message=message, report=str(report),
                       time_s=time.perf_counter() - t0)

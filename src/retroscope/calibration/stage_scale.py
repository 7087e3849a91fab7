"""Stage scale per axis (µm/step): n repeated moves with the backlash taken up, measured by the camera.

Moves go in blocks (5 forward, take-up, 5 back, ...) so the stage stays near where it started; before each
block an unmeasured move in the block's direction takes up the backlash. Each trial: image, d steps,
image; the shift through A⁻¹ (µm), its component along the axis, divided by d. Trials whose registration
fails or disagrees are rejected (counted) and replaced, up to twice n attempts.

z has no image shift, and a plain stand has no length standard along z; what it does have is the objective's
engraved NA and the calibrated µm/px. Defocus widens the geometric blur disc by |Δz|·tan(asin NA) (its
Gaussian σ is about half the radius), so z is measured by defocus: focus, then three views D apart going up
(one direction: no reversal between them), and the blur σ (µm) that turns the middle view into each outer
one. With the middle view δ from focus, σ₋² + σ₊² = 2·k²·D² whatever δ (k = tan(asin NA)/2), so
D = √((σ₋² + σ₊²)/2)/k. On a real stand that needs the condenser aperture open to the objective's NA (the
blur disc follows the illumination's cone); a stopped-down condenser reads a z scale too large.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
from pydantic import BaseModel, Field, model_validator

from retroscope.acquisition.jobs import Job, JobContext, register_job
from retroscope.calibration.common import (AxisShift, CalibrationError, CalibrationParams, Session, now_iso,
                                          require_axes, takeup_steps, write_report)
from retroscope.motion.profiles import Calibrated

BLOCK = 5


class StageScaleParams(CalibrationParams):
    axes: list[str] = Field(["x", "y"], description="axes to calibrate (x, y, z)")
    steps: int = Field(200, ge=1, le=100000, description="steps per trial move")
    n: int = Field(30, ge=2, le=1000, description="trials per axis (at least)")
    se_target_pct: float = Field(0.3, gt=0, le=10, description="x, y: go on past n trials until the standard "
                                 "error of the mean is within this (% of the mean), up to max_n trials")
    max_n: int = Field(60, ge=2, le=1000, description="x, y: trials per axis at most")
    z_n: int = Field(4, ge=2, le=100, description="z: trials (three views each)")
    z_defocus_dof: float = Field(2.5, ge=1.0, le=8.0, description="z: the views' spacing D, in DOF")
    z_search_um: float = Field(40.0, gt=0, le=500, description="z: focus is searched within ± this (µm, at least "
                               "3 DOF) of where the stage is: the switch from the objective the user focused "
                               "with leaves it out by the parfocal offset, not yet calibrated")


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
        require_axes("stage-scale", params.axes, "xyz")
        ses = Session(ctx, params)
        xy = [a for a in params.axes if a != "z"]
        A = ses.require_matrix("stage-scale") if xy else None
        m = ses.motion
        out = []
        total = len(params.axes) * params.n
        for ai, axis in enumerate(params.axes):
            if axis == "z":
                out.append(z_scale(ses, params, lambda f, msg, ai=ai: ctx.progress(
                    min(1.0, (ai + f) / len(params.axes)) * 0.95, msg)))
                continue
            ax = ses.stage_profile.axis(axis)
            sensor = AxisShift(A, axis, ax.um_per_step)
            sensor.check_move("stage-scale", params.steps, ses.camera.resolution, 0.45)
            take = takeup_steps(ax)
            vals, rejected, attempts, direction = [], 0, 0, 1
            n_max = max(params.n, params.max_n)
            m.move_raw_steps(**{"d" + axis: -take})
            m.move_raw_steps(**{"d" + axis: take})
            net = 0  # steps from where the axis started (after its take-up)
            while not _enough(vals, params) and attempts < 2 * n_max:
                ref = ses.snap()
                for _ in range(BLOCK):
                    if _enough(vals, params) or attempts >= 2 * n_max:
                        break
                    attempts += 1
                    d = direction * params.steps
                    m.move_raw_steps(**{"d" + axis: d})
                    net += d
                    img = ses.snap()
                    um = sensor.measure_um(ref, img, d)
                    if um is None:
                        rejected += 1
                    else:
                        vals.append(um / d)
                    ref = img
                    ctx.progress(min(1.0, (ai * params.n + min(len(vals), params.n)) / total) * 0.95,
                                 f"{axis}: {len(vals)}/{params.n}" + (f" (to a standard error of "
                                 f"{params.se_target_pct:g}%)" if len(vals) > params.n else ""))
                direction = -direction
                m.move_raw_steps(**{"d" + axis: direction * take})
                net += direction * take
            # back to where the user centred the spot, approached from the same side (an odd number of blocks
            # had left it a block away: 1.7 mm in y on the reference, and the next wizard met other tissue)
            m.move_raw_steps(**{"d" + axis: -net - take})
            m.move_raw_steps(**{"d" + axis: take})
            if len(vals) < max(2, params.n // 2):
                raise CalibrationError(f"stage-scale: only {len(vals)} of {attempts} {axis} moves could be measured "
                                       f"({rejected} rejected): blank field, far out of focus, or no features? Focus on "
                                       "tissue first")
            keep = _inliers(vals)
            rejected += len(vals) - int(keep.sum())
            vals = [v for v, k in zip(vals, keep) if k]
            v = np.array(vals)
            mean, sd = float(v.mean()), float(v.std(ddof=1))
            if mean <= 0 or sensor.image_px(mean * params.steps) < 2:
                raise CalibrationError(f"stage-scale: the {axis} stage does not seem to move ({mean:.4g} µm/step)")
            out.append(AxisScale(axis=axis, steps=params.steps, n=len(vals), mean_um_per_step=mean,
                                 sd_um_per_step=sd, rejected=rejected, samples=vals))

        def plot(axp):
            for a in out:
                if a.axis == "z":
                    continue  # another scale: its samples are in the report
                axp.plot(range(1, a.n + 1), a.samples, "o-", label=f"{a.axis}: {a.mean_um_per_step:.4f} ± "
                         f"{a.sd_um_per_step:.4f} µm/step")
                axp.axhline(a.mean_um_per_step, ls="--", color="grey")
            axp.set_xlabel("trial")
            axp.set_ylabel("µm/step")
            axp.set_title(f"stage scale, {params.steps}-step moves")
            if any(a.axis != "z" for a in out):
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


def _enough(vals: list[float], params: StageScaleParams) -> bool:
    """n trials at least, then on until the mean's standard error is within `se_target_pct` or max_n: each move's
    length varies by a few % (a 28BYJ-48's gears), so ten trials leave the mean ±0.6%, not the 1% it needs."""
    n = len(vals)
    if n < params.n:
        return False
    if n >= max(params.n, params.max_n):
        return True
    v = np.asarray(vals)[_inliers(vals)]
    return len(v) >= 2 and bool(v.std(ddof=1) / math.sqrt(len(v)) <= params.se_target_pct / 100 * abs(v.mean()))


def _inliers(vals: list[float]) -> np.ndarray:
    """The trials within 5 robust SD (1.4826 MAD, at least 1% of the median) of the median: a move that met
    untaken slack or lost steps reads far short and would pull the mean (a 2% SD per move is the rest)."""
    v = np.asarray(vals, float)
    med = float(np.median(v))
    sd = max(1.4826 * float(np.median(np.abs(v - med))), 0.01 * abs(med))
    return np.abs(v - med) <= 5 * sd


def _luma(image: np.ndarray) -> np.ndarray:
    g = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image
    return g.astype(np.float32)


def _mean_view(ses: Session, frames: int) -> np.ndarray:
    """The luma of a few frames averaged (the sensor noise would otherwise bias the blur fit)."""
    return np.mean([_luma(ses.snap()) for _ in range(frames)], axis=0)


def relative_blur_px(sharp: np.ndarray, blurred: np.ndarray, max_px: float = 40.0) -> float:
    """σ (px) of the Gaussian that best turns `sharp` into `blurred` (least squares on the central half, both
    luma float32 of the same size), by a golden-section search on σ."""
    h, w = sharp.shape
    c = (slice(h // 4, 3 * h // 4), slice(w // 4, 3 * w // 4))
    target = blurred[c]
    gain = float(target.mean() / max(sharp[c].mean(), 1e-6))  # the lamp or the exposure may drift a little

    def cost(sigma: float) -> float:
        b = cv2.GaussianBlur(sharp, (0, 0), sigma) if sigma > 0.05 else sharp
        return float(np.mean((b[c] * gain - target) ** 2))

    lo, hi = 0.0, max_px
    g = (math.sqrt(5) - 1) / 2
    a, b = hi - g * (hi - lo), lo + g * (hi - lo)
    fa, fb = cost(a), cost(b)
    for _ in range(30):
        if fa < fb:
            hi, b, fb = b, a, fa
            a = hi - g * (hi - lo)
            fa = cost(a)
        else:
            lo, a, fa = a, b, fb
            b = lo + g * (hi - lo)
            fb = cost(b)
    return (lo + hi) / 2


def z_scale(ses: Session, params: StageScaleParams, progress) -> AxisScale:
    """µm/step of z by defocus (module doc): focus, then per trial three views D apart going up."""
    from retroscope.calibration.offsets import best_focus

    upp = ses.objective.um_per_px.get(ses.mode)
    if not upp:
        raise CalibrationError(f"stage-scale z: objective {ses.objective_name!r} has no pixel scale in mode "
                               f"{ses.mode!r}: run 'retroscope calibrate pixel-scale' first")
    na = ses.objective.na
    k = 0.5 * math.tan(math.asin(min(na, 0.99)))
    dof = ses.objective.dof_um
    ax = ses.stage_profile.z
    m = ses.motion
    d_steps = max(1, int(round(params.z_defocus_dof * dof / ax.um_per_step)))
    take = takeup_steps(ax)
    progress(0.0, f"z: focusing {ses.objective_name}")
    z_focus = best_focus(ses, m.position_um()[2], max(3 * dof, params.z_search_um), dof)
    vals, details = [], []
    for t in range(params.z_n):
        ses.ctx.check_cancelled()
        # below the lowest view, then up into it: the slack is taken up upwards for all three
        low = int(round((z_focus - m.position_um()[2]) / ax.um_per_step)) - d_steps
        m.move_raw_steps(dz=low - take)
        m.move_raw_steps(dz=take)
        views = []
        for i in range(3):
            if i:
                m.move_raw_steps(dz=d_steps)
            views.append(_mean_view(ses, 3))
        s_lo, s_hi = (relative_blur_px(views[1], v) * upp for v in (views[0], views[2]))
        d_um = math.sqrt((s_lo ** 2 + s_hi ** 2) / 2) / k
        details.append({"sigma_below_um": s_lo, "sigma_above_um": s_hi, "d_um": d_um})
        if max(s_lo, s_hi) < 0.5 * upp:
            continue  # no blur to measure (a blank field): rejected
        vals.append(d_um / d_steps)
        progress((t + 1) / params.z_n, f"z: {len(vals)}/{params.z_n}")
    # back to focus, from below (the way the views were taken): the next step starts from a sharp view
    m.move_raw_steps(dz=int(round((z_focus - m.position_um()[2]) / ax.um_per_step)) - take)
    m.move_raw_steps(dz=take)
    if len(vals) < 2:
        raise CalibrationError("stage-scale z: the views do not blur with defocus (a blank field?); centre tissue "
                               "and focus first")
    v = np.array(vals)
    mean, sd = float(v.mean()), float(v.std(ddof=1))
    return AxisScale(axis="z", steps=d_steps, n=len(vals), mean_um_per_step=mean, sd_um_per_step=sd,
                     rejected=params.z_n - len(vals), samples=vals)

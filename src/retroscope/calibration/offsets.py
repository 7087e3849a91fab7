"""Parfocal and parcentric offsets between objectives (the user confirms each nosepiece change).

At the reference objective: focus (a coarse z sweep up, a fine one down around its peak) and keep the
view. At the other objective: focus again; the reference view is resampled into this objective's pixels
through the two camera↔stage matrices and registered against the new view. The parfocal offset is the
difference of the two focus positions (µm); the parcentric offset is the stage move (µm) that brings the
reference's field centre back to the centre. Switching objective then keeps the same spot in view and in
focus. An objective without its own pixel scale or matrix gets them scaled from the reference by the
magnification ratio and is marked `derived_from` the reference until calibrated.
"""

from __future__ import annotations

import cv2
import numpy as np
from pydantic import BaseModel, Field

from retroscope.acquisition.jobs import Job, JobContext, register_job
from retroscope.calibration.common import (CalibrationError, CalibrationParams, NoFocusPeak, Session, measure, now_iso,
                                          takeup_steps, write_report)
from retroscope.imaging.focus import focus_score, gaussian_peak
from retroscope.motion.controller import matrix_for_mode
from retroscope.motion.profiles import Calibrated

PHASE_PEAK_MIN = 0.2  # below this phase-correlation peak a magnified reference's shift is the template match's


def focus_sweep(ses: Session, centre_um: float, half_range_um: float, step_um: float,
                samples: list | None = None, direction: int = 1) -> float:
    """Best-focus z (µm, position estimate) by a sweep in `direction` (+1 up, −1 down), approached from that
    side (the backlash taken up), then a Gaussian fit on the curve's top."""
    m = ses.motion
    ups = ses.stage_profile.z.um_per_step
    take = int(max(2 * ses.stage_profile.z.backlash_steps, 60))
    z_now = m.position_um()[2]
    start = centre_um - direction * half_range_um
    m.move_by_steps(dz=int(round((start - z_now) / ups)) - direction * take, mode="raw")
    m.move_by_steps(dz=direction * take, mode="raw")
    n = int(np.ceil(2 * half_range_um / step_um)) + 1
    step = direction * max(1, int(round(step_um / ups)))
    zs, ss = [], []
    for _ in range(n):
        ses.ctx.check_cancelled()
        zs.append(m.position_um()[2])
        ss.append(focus_score(ses.snap()))
        m.move_by_steps(dz=step, mode="raw")
    zs, ss = np.array(zs), np.array(ss)
    if samples is not None:
        samples.append({"z_um": zs.tolist(), "score": ss.tolist()})
    i = int(np.argmax(ss))
    if ss.max() <= 0 or ss.max() < 1.1 * np.median(ss) or i in (0, n - 1):
        raise NoFocusPeak(f"offsets: no focus peak within ±{half_range_um:.0f} µm of {centre_um:.1f} µm "
                          f"(objective {ses.objective_name}; blank field or far from focus)")
    # the fit spans the curve's top (≥ half the peak), not just the best sample's neighbours: a low-NA
    # objective's curve is flat-topped and its noisy best sample can sit a quarter DOF off the centre
    top = int(np.sum(ss >= 0.5 * ss.max()))
    return gaussian_peak(list(zip(zs.tolist(), ss.tolist())), step_um, half_width=max(1, top // 2))


def best_focus(ses: Session, centre_um: float, half_range_um: float, dof_um: float, samples=None) -> float:
    """A coarse sweep up, then a fine one down: each starts near where the last ended. Every long move between
    two focus measurements adds the motor's move-length error (about 1% of the move) to their difference,
    which is what the parfocal offset is."""
    half_range_um = max(half_range_um, 2 * dof_um)
    coarse = min(max(dof_um / 2, half_range_um / 10), half_range_um / 4)
    z = focus_sweep(ses, centre_um, half_range_um, coarse, samples, direction=1)
    return focus_sweep(ses, z, 2 * coarse, max(min(dof_um / 4, coarse / 3), ses.stage_profile.z.um_per_step),
                       samples, direction=-1)


def move_to_focus(ses: Session, z_um: float) -> None:
    """To z (µm, position estimate), approached from below with the backlash taken up: a sweep ends a DOF or
    more past the peak, and a view taken there has lost the texture a registration needs."""
    m = ses.motion
    ups, take = ses.stage_profile.z.um_per_step, takeup_steps(ses.stage_profile.z)
    m.move_raw_steps(dz=int(round((z_um - m.position_um()[2]) / ups)) - take)
    m.move_raw_steps(dz=take)


def _calibrated(objective, step: str) -> bool:
    """Whether a calibration of `step` (any camera mode) is on record for the objective."""
    return any(k == step or k.startswith(step + ".") for k in objective.calibration)


class OffsetsParams(CalibrationParams):
    reference: str = Field("4x", description="the objective the offsets are relative to")
    z_range_um: float = Field(40.0, gt=0, description="parfocal search range (± µm)")


class OffsetsResult(BaseModel):
    objective: str
    reference: str
    parfocal_um: float
    parcentric_um: tuple[float, float]
    derived: bool
    report: str


@register_job
class OffsetsJob(Job):
    kind = "calibrate.offsets"
    Params = OffsetsParams
    Result = OffsetsResult

    def run(self, ctx: JobContext, params: OffsetsParams) -> OffsetsResult:
        nose = ctx.instrument.nosepiece
        target = params.objective or nose.active
        if params.reference == target:
            raise CalibrationError(f"offsets: the objective and the reference are both {target!r}")
        if params.reference not in nose.names:
            raise CalibrationError(f"offsets: reference {params.reference!r} is not one of {nose.names}")
        ref = Session(ctx, params.model_copy(update={"objective": params.reference}))
        A_ref = ref.matrix()
        if A_ref is None:
            raise CalibrationError(f"offsets: the reference {params.reference!r} has no camera↔stage matrix: "
                                   "calibrate it first (pixel-scale, camera-stage)")
        samples: list = []
        ctx.progress(0.05, f"focusing {params.reference}")
        z0 = ref.motion.position_um()[2]
        z_ref = best_focus(ref, z0, params.z_range_um, ref.objective.dof_um, samples)
        move_to_focus(ref, z_ref)
        img_ref = ref.snap()
        ctx.progress(0.45, f"switching to {target}")
        ses = Session(ctx, params.model_copy(update={"objective": target}))  # sets the nosepiece
        ses.motion = ref.motion
        upp_t = ses.objective.um_per_px.get(ses.mode)
        # this objective's matrix, unless only the nominal optics' guess (no rotation, no flips: on a rotated stand
        # it would resample the reference view wrongly): then the reference's, scaled by the pixel scales (both
        # measured) or by the engraved magnifications; same camera, same stage, only the magnification differs
        derived = not _calibrated(ses.objective, "camera_stage")
        A_t = ses.matrix()
        if derived or A_t is None:
            upp_r = ref.objective.um_per_px.get(ref.mode)
            if upp_t and upp_r and _calibrated(ses.objective, "pixel_scale") and _calibrated(ref.objective, "pixel_scale"):
                ratio = upp_r / upp_t
            else:
                ratio = ses.objective.magnification / ref.objective.magnification
            A_t = A_ref * ratio
            derived = True
        ctx.progress(0.5, f"focusing {target}")
        z_t = best_focus(ses, z_ref, params.z_range_um, ses.objective.dof_um, samples)
        move_to_focus(ses, z_t)
        img_t = ses.snap()
        # the reference view in this objective's pixels: p_ref − c = A_ref · A_t⁻¹ · (p_t − c)
        h, w = img_t.shape[:2]
        M = A_ref @ np.linalg.inv(A_t)
        c = np.array([(w - 1) / 2, (h - 1) / 2])
        hr, wr = img_ref.shape[:2]
        cr = np.array([(wr - 1) / 2, (hr - 1) / 2])
        aff = np.hstack([M, (cr - M @ c)[:, None]])
        predicted = cv2.warpAffine(img_ref, aff, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                   borderMode=cv2.BORDER_REFLECT)
        # the prediction only holds the reference's detail: take this view down to the same resolution (and
        # back) so that the phase correlation compares like with like (the finer objective's own detail is
        # noise to it, and its peak then drowns though the two views match)
        s = float(np.sqrt(abs(np.linalg.det(M))))
        if s < 1.0:
            small = (max(16, int(round(w * s))), max(16, int(round(h * s))))
            img_t_lp = cv2.resize(cv2.resize(img_t, small, interpolation=cv2.INTER_AREA), (w, h),
                                  interpolation=cv2.INTER_LINEAR)
        else:
            img_t_lp = img_t
        # The prediction is the reference view magnified 1/s times (5x for 20x vs 4x): its detail is 1/s px
        # wide, the phase peak as broad and its sub-pixel place a few px off, so the two measurements agree
        # only to about a reference pixel (1/s px here; a 1 px limit refused every 20x and most 40x views).
        # Where the phase peak is flat, the template match (vouched for by its NCC) is the one used.
        r = measure(predicted, img_t_lp, min_check_quality=0.8, agree_px=max(1.0, 1.0 / s))
        if r is None:
            raise CalibrationError("offsets: the two objectives' views cannot be registered (too little overlap or "
                                   "texture: centre a textured spot, or calibrate the matrices)")
        shift = r.check.vector if (r.check is not None and r.quality < PHASE_PEAK_MIN) else r.vector
        parcentric = -(np.linalg.inv(A_t) @ shift)  # stage move bringing the reference centre back
        parfocal = z_t - z_ref

        def plot(ax):
            for s in samples:
                ax.plot(s["z_um"], np.array(s["score"]) / max(s["score"]), ".-")
            ax.axvline(z_ref, color="grey", ls="--")
            ax.axvline(z_t, color="k", ls="--")
            ax.set_xlabel("z (µm)")
            ax.set_ylabel("focus score (normalised)")
            ax.set_title(f"{target} vs {params.reference}: parfocal {parfocal:+.2f} µm")

        report = write_report(ses.store, "offsets", target,
                              {"reference": params.reference, "parfocal_um": parfocal,
                               "parcentric_um": parcentric, "z_ref_um": z_ref, "z_um": z_t, "derived": derived,
                               "registration_quality": r.quality, "sweeps": samples}, {"focus": plot})

        def update(p):
            p.parfocal_um = float(parfocal)
            p.parcentric_um = (float(parcentric[0]), float(parcentric[1]))
            p.offsets_reference = params.reference
            if derived:
                p.matrix[ses.mode] = A_t.tolist()
                # a pixel scale not measured here: the reference's measured one by the magnifications (it carries
                # the camera's and relay's true factor, which the nominal guess does not)
                if not _calibrated(p, "pixel_scale") and ref.objective.um_per_px.get(ses.mode):
                    p.um_per_px[ses.mode] = ref.objective.um_per_px[ses.mode] / (
                        ses.objective.magnification / ref.objective.magnification)
                p.derived_from = params.reference
            p.calibration["offsets"] = Calibrated(value_kind="offsets", when=now_iso(), confidence=float(
                min(1.0, r.quality * 3)), report=str(report), detail={"reference": params.reference})

        ses.reload_and_save_objective(update)
        ctx.progress(1.0, f"parfocal {parfocal:+.2f} µm, parcentric ({parcentric[0]:+.1f}, {parcentric[1]:+.1f}) µm")
        return OffsetsResult(objective=target, reference=params.reference, parfocal_um=float(parfocal),
                             parcentric_um=(float(parcentric[0]), float(parcentric[1])), derived=derived,
                             report=str(report))

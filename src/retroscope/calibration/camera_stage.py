"""Camera↔stage matrix per objective: `[dx_px, dy_px] = A · [dx_um, dy_um]`, rotation and flips included.

Moves along x and then y (slack taken up first) are measured by phase correlation with template matching
as a cross-check; trials whose two measurements disagree are rejected and counted. The column directions
give A's rotation and flips; its scale comes from the calibrated pixel scale (µm/px), so A does not
depend on the still uncalibrated µm/step. Both flips at once are the same as a 180° rotation and are
reported as that.
"""

from __future__ import annotations

import math

import numpy as np
from pydantic import BaseModel, Field

from retroscope.acquisition.jobs import Job, JobContext, register_job
from retroscope.calibration.common import (CalibrationError, CalibrationParams, Session, measure, now_iso, takeup_steps,
                                          write_report)
from retroscope.motion.profiles import Calibrated


def decompose(A: np.ndarray) -> dict:
    """Rotation (deg), flips and scale of A ≈ R(θ)·F / µm_per_px, choosing the smallest |θ|."""
    ux, uy = A[:, 0], A[:, 1]
    det = float(np.linalg.det(A))
    options = []
    for fx, fy in ((1, 1), (-1, 1), (1, -1), (-1, -1)):
        if (fx * fy > 0) != (det > 0):
            continue
        vx = ux * fx  # = R·e_x
        th = math.degrees(math.atan2(vx[1], vx[0]))
        if fx * fy > 0 and fx < 0:
            continue  # both flips = rotation by 180°: reported as a rotation
        options.append((abs(th), th, fx < 0, fy < 0))
    _, th, flip_x, flip_y = min(options)
    scale = math.sqrt(abs(det))
    ortho = math.degrees(math.acos(np.clip(abs(ux @ uy) / (np.linalg.norm(ux) * np.linalg.norm(uy)), 0, 1)))
    return {"rotation_deg": th, "flip_x": bool(flip_x), "flip_y": bool(flip_y), "px_per_um": scale,
            "axes_angle_deg": 180.0 - ortho if ux @ uy < 0 else ortho}


class CameraStageParams(CalibrationParams):
    steps: int | None = Field(None, ge=1, description="steps per move (default: about 15% of the field)")
    moves: int = Field(4, ge=1, le=50, description="measured moves per axis")
    um_per_px: float | None = Field(None, gt=0, description="override the pixel scale of the profile")


class CameraStageResult(BaseModel):
    objective: str
    camera_mode: str
    matrix: list[list[float]]
    rotation_deg: float
    flip_x: bool
    flip_y: bool
    px_per_step: dict[str, list[float]]
    accepted: dict[str, int]
    rejected: dict[str, int]
    report: str


@register_job
class CameraStageJob(Job):
    kind = "calibrate.camera_stage"
    Params = CameraStageParams
    Result = CameraStageResult

    def run(self, ctx: JobContext, params: CameraStageParams) -> CameraStageResult:
        ses = Session(ctx, params)
        upp = params.um_per_px or ses.objective.um_per_px.get(ses.mode)
        if upp is None:
            w0 = next((m for m in ses.objective.um_per_px), None)
            if w0 is not None:
                upp = ses.objective.um_per_px[w0] * ses.modes[w0][0] / ses.modes[ses.mode][0]
        if upp is None:
            raise CalibrationError(f"camera-stage: objective {ses.objective_name!r} has no pixel scale for mode "
                                   f"{ses.mode!r}: run 'retroscope calibrate pixel-scale' first (or give um_per_px)")
        w, h = ses.camera.resolution
        m = ses.motion
        cols, per_step, acc, rej = {}, {}, {}, {}
        samples = {}
        for i, axis in enumerate(("x", "y")):
            ax = ses.stage_profile.axis(axis)
            n = params.steps or max(1, int(round(0.15 * min(w, h) * upp / ax.um_per_step)))
            take = takeup_steps(ax)
            m.move_raw_steps(**{"d" + axis: -take})
            m.move_raw_steps(**{"d" + axis: take})
            vecs = []
            rej[axis] = 0
            ref = ses.snap()
            for k in range(params.moves):
                ctx.progress(0.05 + 0.9 * (i * params.moves + k) / (2 * params.moves), f"{axis} move {k + 1}")
                m.move_raw_steps(**{"d" + axis: n})
                img = ses.snap()
                r = measure(ref, img)
                if r is None:
                    rej[axis] += 1
                else:
                    vecs.append(r.vector / n)
                ref = img
            # back to where the user centred the spot (approached from the same side): the next calibration
            # asks for that spot too
            m.move_raw_steps(**{"d" + axis: -params.moves * n - take})
            m.move_raw_steps(**{"d" + axis: take})
            if len(vecs) < max(1, params.moves // 2):
                raise CalibrationError(f"camera-stage: only {len(vecs)} of {params.moves} {axis} moves could be "
                                       "measured (blank field, no features, or the stage does not move)")
            v = np.median(np.array(vecs), axis=0)
            if np.hypot(*v) * n < 2.0:
                raise CalibrationError(f"camera-stage: the image did not move when the stage moved {n} steps in "
                                       f"{axis} (stage not moving?)")
            cols[axis] = v / np.hypot(*v)
            per_step[axis] = v.tolist()
            samples[axis] = np.array(vecs).tolist()
            acc[axis] = len(vecs)
        A = np.column_stack([cols["x"], cols["y"]]) / upp
        dec = decompose(A)
        if abs(dec["axes_angle_deg"] - 90) > 10:
            raise CalibrationError(f"camera-stage: x and y moves are {dec['axes_angle_deg']:.1f}° apart in the image "
                                   "(expected about 90°); implausible")

        def plot(ax):
            for axis, c in (("x", "tab:red"), ("y", "tab:blue")):
                s = np.array(samples[axis])
                ax.scatter(s[:, 0], s[:, 1], color=c, label=f"{axis} moves (px/step)")
                ax.plot([0, per_step[axis][0]], [0, per_step[axis][1]], color=c)
            ax.set_aspect("equal")
            ax.invert_yaxis()
            ax.set_xlabel("dx (px/step)")
            ax.set_ylabel("dy (px/step)")
            ax.set_title(f"rotation {dec['rotation_deg']:.2f}°, flips x={dec['flip_x']} y={dec['flip_y']}")
            ax.legend()

        report = write_report(ses.store, "camera_stage", ses.objective_name,
                              {"camera_mode": ses.mode, "matrix": A, **dec, "px_per_step": per_step,
                               "samples": samples, "accepted": acc, "rejected": rej, "um_per_px": upp},
                              {"directions": plot})
        conf = float(min(1.0, sum(acc.values()) / (2 * params.moves)))
        cal = Calibrated(value_kind="camera_stage", when=now_iso(), confidence=conf, report=str(report),
                         detail={"camera_mode": ses.mode, "rotation_deg": dec["rotation_deg"],
                                 "rejected": sum(rej.values())})

        def update(p):
            p.matrix[ses.mode] = A.tolist()
            p.calibration[f"camera_stage.{ses.mode}"] = cal

        ses.reload_and_save_objective(update)
        ctx.progress(1.0, f"rotation {dec['rotation_deg']:.2f}°")
        return CameraStageResult(objective=ses.objective_name, camera_mode=ses.mode, matrix=A.tolist(),
                                 rotation_deg=dec["rotation_deg"], flip_x=dec["flip_x"], flip_y=dec["flip_y"],
                                 px_per_step=per_step, accepted=acc, rejected=rej, report=str(report))

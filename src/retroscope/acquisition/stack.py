"""The focus-stacking job: z planes around the current focus, aligned and fused, stored with their z.

Planes are taken bottom to top, so every step is made in the same direction and the z backlash is met
once (the first plane is approached from below). Each plane passes the capture pipeline (settings locked,
dark/flat references applied when they exist). The planes are aligned (translation, subpixel) and fused
(`retroscope.imaging.fusion`); with `store`, the fused image and the planes with their z go into the
capture library. The stage returns to the z it started at.
"""

from __future__ import annotations

import time

import numpy as np
from pydantic import BaseModel, Field, model_validator

from retroscope.jobs import Job, JobContext, JobParams, register_job
from retroscope.acquisition.snapshot import SnapshotStore

MAX_PLANES = 500


class StackParams(JobParams):
    planes: int = Field(10, ge=2, le=MAX_PLANES, description="number of z planes")
    step_um: float | None = Field(None, gt=0, le=1000, description="z step; default: DOF / 2 of the objective")
    store: SnapshotStore | None = None  # where to store (µm/px and position from the caller's profiles)

    @model_validator(mode="after")
    def _finite(self) -> "StackParams":
        if self.step_um is not None and not np.isfinite(self.step_um):
            raise ValueError("step_um must be a finite number")
        return self


class StackResult(BaseModel):
    planes: int
    z_um: list[float]
    step_um: float
    dof_um: float
    shifts_px: list[tuple[float, float]]
    unregistered: list[int]
    align_s: float  # wall time of the plane alignment
    fuse_s: float  # wall time of the fusion
    capture_id: str | None = None
    ome_path: str | None = None


def plane_positions(z_centre: float, planes: int, step: float) -> list[float]:
    """The planes' z, lowest first: a useq-schema z plan (ZRangeAround) centred on `z_centre`."""
    import useq

    offsets = list(useq.ZRangeAround(range=(planes - 1) * step, step=step))
    if len(offsets) != planes:  # useq counts range / step + 1: a rounding slip would change the stack
        raise ValueError(f"planes: the z plan gave {len(offsets)} planes for {planes} at step {step:g} µm")
    return [z_centre + dz for dz in offsets]


@register_job
class StackJob(Job):
    kind = "stack"
    Params = StackParams
    Result = StackResult

    def run(self, ctx: JobContext, params: StackParams) -> StackResult:
        from retroscope.acquisition.capture import CapturePipeline, ReferenceStore
        from retroscope.imaging.fusion import align_planes, fuse_stack

        inst = ctx.instrument
        motion = ctx.require_motion()
        dof = inst.nosepiece.dof_um()
        step = params.step_um if params.step_um is not None else dof / 2
        if step > dof * 1.0001:
            raise ValueError(f"step_um: {step:g} µm is more than the depth of field ({dof:.3g} µm) of "
                             f"{inst.nosepiece.active}; allowed: (0, {dof:.3g}]")
        z0 = motion.position_um()[2]
        zs = plane_positions(z0, params.planes, step)
        z_min = motion.profile.limits.z_min_um
        if z_min is not None and zs[0] < z_min:
            raise ValueError(f"planes/step_um: the stack would reach z = {zs[0]:.2f} µm, below the soft limit "
                             f"z_min_um = {z_min:g} µm; nothing was moved")
        library = None
        references = None
        if params.store is not None:
            from retroscope.storage import CaptureLibrary

            library = CaptureLibrary(params.store.library, reconcile=False)
            references = ReferenceStore(library.references_dir)
        try:
            pipeline = CapturePipeline(inst.camera, objective=inst.nosepiece.active, references=references,
                                       correct=params.store.correct if params.store else True,
                                       illumination=getattr(inst, "illumination", None))
            ctx.lock_camera()
            images, shots = [], []
            # z moves relative to the estimate (the same target): a stack is still possible while a hand move has
            # left the x/y position unverified
            motion.move_by_um(dz_um=zs[0] - motion.position_um()[2], mode="overshoot")  # from below
            for i, z in enumerate(zs):
                ctx.check_cancelled()
                if i:
                    motion.move_by_um(dz_um=step, mode="slack_state")  # upwards, the slack already taken up
                shot = pipeline.snap()
                shots.append(shot)
                images.append(shot.image)
                ctx.progress(0.8 * (i + 1) / len(zs), f"plane {i + 1}/{len(zs)} at z {z:.2f} µm")
            ctx.progress(0.85, "aligning and fusing")
            t0 = time.perf_counter()
            aligned = align_planes(images)
            t1 = time.perf_counter()
            fused = fuse_stack(aligned.planes)
            align_s, fuse_s = t1 - t0, time.perf_counter() - t1
            rec = None
            if library is not None:
                from retroscope.storage import ObjectiveInfo
                from retroscope.storage.metadata import StagePosition

                store = params.store
                x, y, _ = motion.position_um()
                positions = [StagePosition(x_um=x, y_um=y, z_um=z) for z in zs]
                na = store.objective_na or inst.nosepiece.na.get(inst.nosepiece.active)
                rec = library.save_stack(
                    np.stack(images), positions, um_per_px=store.um_per_px,
                    objective=ObjectiveInfo.from_name(inst.nosepiece.active, na), slide=store.slide,
                    name=store.name, tags=store.tags, job_id=ctx.job_id, params=params.model_dump(mode="json"),
                    exposure_ms=shots[0].settings.exposure_ms, fused=fused.image,
                    fused_position=StagePosition(x_um=x, y_um=y, z_um=z0))
        finally:
            if library is not None:
                library.close()
        motion.move_by_um(dz_um=z0 - motion.position_um()[2], mode="overshoot")
        ctx.progress(1.0, f"fused {len(zs)} planes")
        return StackResult(planes=len(zs), z_um=zs, step_um=step, dof_um=dof, shifts_px=aligned.shifts_px,
                           unregistered=aligned.unregistered, align_s=round(align_s, 4),
                           fuse_s=round(fuse_s, 4),
                           capture_id=rec.id if rec else None,
                           ome_path=str(library.root / rec.path) if rec and library else None)

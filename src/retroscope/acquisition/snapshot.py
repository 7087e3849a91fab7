"""The simplest job: take one fresh frame and, if asked, save it as a PNG (written atomically) and/or store
it in the capture library (OME-TIFF + catalog row) through the capture pipeline.

With `store`, the frame passes the capture pipeline (`retroscope.acquisition.capture`): the camera settings
are locked for the job, dark and flat-field references of the objective are applied when they exist, and
the raw frame is stored beside the corrected one when `store.keep_raw` is set. The calibration (µm per
pixel, the stage position in µm, the objective's NA) is given by the caller, who has the profiles.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import cv2
import numpy as np
from pydantic import BaseModel, Field, field_validator

from retroscope.jobs import Job, JobContext, JobParams, register_job
from retroscope.atomic import write_bytes_atomic
from retroscope.storage.metadata import SlideInfo, StagePosition


class SnapshotStore(JobParams):
    """Where and how to store the snapshot in the capture library."""

    library: Path | None = None  # library root; None: the user data dir (or $RETROSCOPE_DATA_DIR)
    um_per_px: float = Field(..., gt=0, le=1000)  # pixel size from the objective's calibrated profile
    position_um: StagePosition | None = None  # stage position (µm) as the motion layer knows it
    objective_na: float | None = Field(None, gt=0, le=1.7)
    magnification: float | None = Field(None, gt=0, le=1000)  # None: read from the objective's name ("40x")
    name: str | None = Field(None, min_length=1, max_length=500)
    tags: list[str] = Field(default_factory=list, max_length=100)
    slide: SlideInfo = Field(default_factory=SlideInfo)
    keep_raw: bool = False  # also store the uncorrected frame
    correct: bool = True  # apply the objective's dark / flat references when they exist

    @field_validator("library")
    @classmethod
    def _absolute(cls, v: Path | None) -> Path | None:
        return None if v is None else v.expanduser().absolute()


class SnapshotParams(JobParams):
    out: Path | None = None  # PNG file to write (~ expanded, made absolute at submit); None: only report the frame
    store: SnapshotStore | None = None  # also store it in the capture library (OME-TIFF + catalog)
    camera: Literal["live", "stills"] = "live"  # stills: the full-resolution camera (a DSLR) beside the live one

    @field_validator("out")
    @classmethod
    def _png_only(cls, v: Path | None) -> Path | None:
        if v is None:
            return v
        if v.suffix.lower() != ".png":
            raise ValueError("must be a path ending in .png")
        return v.expanduser().absolute()


class SnapshotResult(BaseModel):
    path: Path | None
    width: int
    height: int
    frame_index: int
    timestamp_s: float
    capture_id: str | None = None  # the catalog id when stored
    ome_path: Path | None = None  # the stored OME-TIFF
    raw_path: Path | None = None  # the stored raw frame (store.keep_raw)
    corrections: list[str] = []  # applied by the capture pipeline: "dark", "flat"


def write_png_atomic(path: Path, rgb: np.ndarray) -> None:
    """Write an RGB (or grey) image as PNG via a temp file in the same folder, then rename it over `path`.

    `path` is never half-written: on any failure the temp file is removed and an existing `path` is untouched.
    """
    path = Path(path)
    if not path.parent.is_dir():
        raise FileNotFoundError(f"out: folder {str(path.parent)!r} does not exist")
    if rgb.ndim == 3 and rgb.shape[2] == 3:
        image = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)  # OpenCV writes BGR
    elif rgb.ndim == 2:
        image = rgb
    else:
        raise ValueError(f"image must be (rows, cols) or (rows, cols, 3) (got shape {rgb.shape})")
    ok, buf = cv2.imencode(".png", image)
    if not ok:
        raise OSError(f"out: could not encode a PNG for {str(path)!r}")
    write_bytes_atomic(path, buf.tobytes())


def _camera(ctx: JobContext, params: SnapshotParams):
    if params.camera == "live":
        return ctx.instrument.camera
    stills = getattr(ctx.instrument, "stills", None)
    if stills is None:
        raise ValueError("camera: 'stills' asked for, but no stills camera is configured ([stills] in the "
                         "hardware configuration)")
    return stills


@register_job
class SnapshotJob(Job):
    kind = "snapshot"
    Params = SnapshotParams
    Result = SnapshotResult

    @classmethod
    def fill_store(cls, params: dict, env) -> None:
        if params.get("out") is None or "store" in params:  # a snapshot to a file of its own stays out of the gallery
            super().fill_store(params, env)

    def run(self, ctx: JobContext, params: SnapshotParams) -> SnapshotResult:
        ctx.progress(0.0, "snapping")
        if params.store is None:
            frame = _camera(ctx, params).snap()
            height, width = frame.image.shape[:2]
            if params.out is not None:
                ctx.progress(0.5, f"writing {params.out}")  # also the last point where a cancel is noticed
                write_png_atomic(params.out, frame.image)
            ctx.progress(1.0, f"saved {params.out}" if params.out is not None else "snapped")
            return SnapshotResult(path=params.out, width=width, height=height,
                                  frame_index=frame.index, timestamp_s=frame.timestamp_s)
        return self._run_stored(ctx, params, params.store)

    def _run_stored(self, ctx: JobContext, params: SnapshotParams, store: SnapshotStore) -> SnapshotResult:
        from retroscope.acquisition.capture import CapturePipeline, ReferenceStore
        from retroscope.storage import CaptureLibrary, ObjectiveInfo

        inst = ctx.instrument
        library = CaptureLibrary(store.library, reconcile=False)
        try:
            objective = inst.nosepiece.active
            cam = _camera(ctx, params)
            pipeline = CapturePipeline(cam, objective=objective,
                                       references=ReferenceStore(library.references_dir), correct=store.correct,
                                       illumination=getattr(inst, "illumination", None))
            if cam is inst.camera:
                ctx.lock_camera()  # settings frozen for the job; the runner releases the lock however it ends
                shot = pipeline.snap()
            else:
                with pipeline.locked(ctx.owner):
                    shot = pipeline.snap()
            height, width = shot.image.shape[:2]
            ctx.progress(0.4, f"storing in {library.root}")  # the last point where a cancel is noticed
            if params.out is not None:
                write_png_atomic(params.out, shot.image)
            obj = ObjectiveInfo.from_name(objective, store.objective_na)
            if store.magnification is not None:
                obj = obj.model_copy(update={"magnification": store.magnification})
            rec = library.save_snapshot(
                shot.image, um_per_px=store.um_per_px, position=store.position_um, objective=obj,
                slide=store.slide, name=store.name, tags=store.tags, job_id=ctx.job_id,
                params=params.model_dump(mode="json"), acquired=shot.acquired,
                exposure_ms=shot.settings.exposure_ms, camera=shot.camera_meta(),
                raw=shot.raw if store.keep_raw else None)
        finally:
            library.close()
        raw = next((f for f in rec.files if f.role == "raw"), None)
        ctx.progress(1.0, f"stored {rec.path}")
        return SnapshotResult(path=params.out, width=width, height=height, frame_index=shot.frame.index,
                              timestamp_s=shot.frame.timestamp_s, capture_id=rec.id,
                              ome_path=library.abspath(rec.path),
                              raw_path=library.abspath(raw.path) if raw is not None else None,
                              corrections=shot.corrections)

"""The simplest job: take one fresh frame and, if asked, save it as a PNG."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import cv2
import numpy as np
from pydantic import BaseModel, field_validator

from retroscope.acquisition.jobs import Job, JobContext, JobParams, register_job


class SnapshotParams(JobParams):
    out: Path | None = None  # PNG file to write; None: only report the frame

    @field_validator("out")
    @classmethod
    def _png_only(cls, v: Path | None) -> Path | None:
        if v is not None and v.suffix.lower() != ".png":
            raise ValueError("must be a path ending in .png")
        return v


class SnapshotResult(BaseModel):
    path: Path | None
    width: int
    height: int
    frame_index: int
    timestamp_s: float


def write_png_atomic(path: Path, rgb: np.ndarray) -> None:
    """Write an RGB image as PNG via a temp file in the same folder, so `path` is never half-written."""
    path = Path(path)
    if not path.parent.is_dir():
        raise FileNotFoundError(f"out: folder {str(path.parent)!r} does not exist")
    image = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR) if rgb.ndim == 3 else rgb  # OpenCV writes BGR
    ok, buf = cv2.imencode(".png", image)
    if not ok:
        raise OSError(f"out: could not encode a PNG for {str(path)!r}")
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(buf.tobytes())
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


@register_job
class SnapshotJob(Job):
    kind = "snapshot"
    Params = SnapshotParams
    Result = SnapshotResult

    def run(self, ctx: JobContext, params: SnapshotParams) -> SnapshotResult:
        ctx.progress(0.0, "snapping")
        frame = ctx.instrument.camera.snap()
        ctx.check_cancelled()
        height, width = frame.image.shape[:2]
        if params.out is not None:
            ctx.progress(0.5, f"writing {params.out}")
            write_png_atomic(params.out, frame.image)
        ctx.progress(1.0, f"saved {params.out}" if params.out is not None else "snapped")
        return SnapshotResult(path=params.out, width=width, height=height,
                              frame_index=frame.index, timestamp_s=frame.timestamp_s)

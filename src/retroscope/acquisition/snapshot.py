"""The simplest job: take one fresh frame and, if asked, save it as a PNG (written atomically)."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import cv2
import numpy as np
from pydantic import BaseModel, field_validator

from retroscope.acquisition.jobs import Job, JobContext, JobParams, register_job


class SnapshotParams(JobParams):
    out: Path | None = None  # PNG file to write (~ expanded, made absolute at submit); None: only report the frame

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


def _new_file_mode() -> int:
    """The mode a plain `open(path, "w")` would give: 0o666 less the umask (mkstemp alone gives 0o600)."""
    try:
        with open("/proc/self/status", encoding="ascii") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return 0o666 & ~int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    return 0o644  # no thread-safe way to read the umask here; the common default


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
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            os.fchmod(f.fileno(), _new_file_mode())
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
    try:  # make the rename itself durable; best effort (not every file system lets a folder be opened)
        dir_fd = os.open(path.parent, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(dir_fd)
    except OSError:
        pass
    finally:
        os.close(dir_fd)


@register_job
class SnapshotJob(Job):
    kind = "snapshot"
    Params = SnapshotParams
    Result = SnapshotResult

    def run(self, ctx: JobContext, params: SnapshotParams) -> SnapshotResult:
        ctx.progress(0.0, "snapping")
        frame = ctx.instrument.camera.snap()
        height, width = frame.image.shape[:2]
        if params.out is not None:
            ctx.progress(0.5, f"writing {params.out}")  # also the last point where a cancel is noticed
            write_png_atomic(params.out, frame.image)
        ctx.progress(1.0, f"saved {params.out}" if params.out is not None else "snapped")
        return SnapshotResult(path=params.out, width=width, height=height,
                              frame_index=frame.index, timestamp_s=frame.timestamp_s)

"""The `record` job: the live view to an H.264 MP4 (for teaching), stored in the capture library as a "video".

- **It does not hold the hardware**: a recording only reads the camera, so it releases the hardware at once
  (`ctx.release_hardware()`). Manual moves, jogs, focus and other jobs (a scan, an autofocus) go on while it
  records, which is what a teacher wants to film. It never locks the camera settings either; a change of
  exposure shows in the video. A change of camera mode (frame size) ends the recording early, as it is.
- Frame k is taken at k / fps on the wall clock (the newest frame then: a slow camera repeats a frame, a fast
  one skips some), so the video plays in real time whatever the simulator's speed. A recorder that falls behind
  (encoding on a loaded Pi) leaves the slots already past empty (`dropped`): the video keeps its real duration
  (29 frames written in 5.5 s used to play as 2.9 s).
- `duration_s` is the longest length: `runner.finish(id)` (the UI's stop button) ends the video early and keeps
  it; a cancel keeps nothing (a cancelled job's result is not trusted). Progress is the fraction recorded.
"""

from __future__ import annotations

import time
from pathlib import Path

import cv2
import numpy as np
from pydantic import BaseModel, Field

from retroscope.atomic import disk_full_error, is_disk_full
from retroscope.acquisition.jobs import Job, JobContext, JobParams, register_job
from retroscope.acquisition.snapshot import SnapshotStore

MAX_DURATION_S = 600.0  # 10 min: ~100 MB at 1280×720, 10 fps


class RecordParams(JobParams):
    duration_s: float = Field(10.0, gt=0, le=MAX_DURATION_S, description="length of the video")
    fps: float = Field(10.0, ge=1, le=30, description="frames per second of the video")
    max_width: int = Field(1280, ge=64, le=4096, description="wider frames are scaled down to this width")
    store: SnapshotStore | None = None  # the library and the calibration (the server fills them)


class RecordResult(BaseModel):
    capture_id: str
    path: Path
    frames: int
    fps: float
    width: int
    height: int
    duration_s: float
    repeated: int  # frames that repeat the previous camera frame (the camera was slower than fps)
    dropped: int = 0  # slots of 1 / fps left empty because the recorder fell behind (the video keeps real time)


def _scaled(img: np.ndarray, max_width: int) -> np.ndarray:
    h, w = img.shape[:2]
    if w <= max_width:
        return img
    return cv2.resize(img, (max_width, max(2, round(h * max_width / w))), interpolation=cv2.INTER_AREA)


@register_job
class RecordJob(Job):
    kind = "record"
    Params = RecordParams
    Result = RecordResult
    finishable = True

    def run(self, ctx: JobContext, params: RecordParams) -> RecordResult:
        from retroscope.storage import CaptureLibrary, ObjectiveInfo
        from retroscope.storage.metadata import ImageMeta, PlaneInfo, utc_now
        from retroscope.storage.video import Mp4Writer

        ctx.release_hardware()  # reading frames only: moves and other jobs go on meanwhile
        store = params.store
        if store is None:
            raise ValueError("store: give the library and um_per_px (the server fills them)")
        cam = ctx.instrument.camera
        n = max(1, round(params.duration_s * params.fps))
        library = CaptureLibrary(store.library, reconcile=False)
        tmp = library.video_temp_path()
        writer = None
        try:
            first = cam.latest_frame()
            img0 = _scaled(first.image, params.max_width)
            scale = img0.shape[1] / first.image.shape[1]
            writer = Mp4Writer(tmp, img0.shape[1], img0.shape[0], params.fps)
            acquired = utc_now()
            poster = img0
            t0 = time.monotonic()
            last_index, repeated, dropped, k, slots = None, 0, 0, 0, 0
            while k < n:
                left = t0 + k / params.fps - time.monotonic()
                while left > 0 and not ctx.finish_requested:  # in slices: a stop is noticed within 50 ms
                    ctx.wait_wall(min(left, 0.05))
                    left = t0 + k / params.fps - time.monotonic()
                if ctx.finish_requested and k > 0:
                    break
                f = first if k == 0 else cam.latest_frame()
                if f.image.shape[1] != first.image.shape[1]:
                    break  # the camera mode changed: the video ends here
                repeated += f.index == last_index
                last_index = f.index
                img = img0 if k == 0 else _scaled(f.image, params.max_width)
                writer.write(img, slot=k)
                dropped += k - slots  # slots left empty before this frame
                slots = k + 1
                if k <= n // 2:
                    poster = img  # the middle frame says more about the video than the first
                if writer.frames % max(1, round(params.fps / 2)) == 0 or k == n - 1:
                    ctx.progress((k + 1) / n, f"recording {(k + 1) / params.fps:.1f} / {params.duration_s:g} s")
                # behind schedule: the slots already past stay empty, the next frame goes where the clock is
                k = max(k + 1, min(n - 1, int((time.monotonic() - t0) * params.fps)))  # the last slot always taken
            writer.close()
            frames = writer.frames
            ctx.check_cancelled()
            obj = ObjectiveInfo.from_name(ctx.instrument.nosepiece.active, store.objective_na)
            meta = ImageMeta(name=store.name or f"video {acquired.astimezone():%Y-%m-%d %H:%M:%S}",
                             um_per_px=store.um_per_px / scale, objective=obj, acquired=acquired,
                             workflow="record", workflow_params=params.model_dump(mode="json", exclude={"store"}),
                             slide=store.slide, planes=[PlaneInfo(position=store.position_um, delta_t_s=0.0)])
            rec = library.save_video(tmp, poster, meta, frames=frames, fps=params.fps, tags=store.tags,
                                     job_id=ctx.job_id, duration_s=slots / params.fps)
        except BaseException as exc:
            frames_written = writer.frames if writer is not None else 0
            if writer is not None:
                writer.abort()
            Path(tmp).unlink(missing_ok=True)
            if is_disk_full(exc):
                raise disk_full_error(Path(tmp), exc, f"the recording is not stored ({frames_written} frames "
                                      "written before the disk filled were discarded)") from exc
            raise
        finally:
            library.close()
        ctx.progress(1.0, f"stored {frames} frames")
        return RecordResult(capture_id=rec.id, path=library.abspath(rec.path), frames=frames, fps=params.fps,
                            width=writer.width, height=writer.height, duration_s=slots / params.fps,
                            repeated=repeated, dropped=dropped)

"""Live view: one producer thread encodes each new camera frame to JPEG once; every client takes the newest.

A slow client never slows the others or the motion: nothing is queued per client, a client that is busy
simply skips the frames it missed (it gets the newest one when it asks again). The producer runs only while
someone watches, and takes a frame only when a client waits for one, or, once a client took the newest frame,
the next one as soon as it is due: it is ready when that client asks again (on a loaded machine each hand-over
between the producer and the event loop waits for the scheduler, so waiting to be asked halved the rate). At
most one frame is taken ahead of what a client took: a client that is busy sending asks for nothing.

The live view is the camera's live stream where it has one (`live_frame(max_width)`: the simulator's, like
picamera2's lores stream or a DSLR's live view), LIVE_VIEW_WIDTH_PX wide at most, else its frames; it is sent
at the size it was taken (scaling it up to the mode's size cost as much as rendering it). Each part says the
camera mode's full frame size it shows (`X-Full-Width`, `X-Full-Height`): taps, measurements and µm/px are in
pixels of that full frame (what `/stage/move_image` and the calibration take), so the UI maps a tap through
it, never through the JPEG's own size. `snapshot.jpg` is a still: the newest frame at full resolution.
`stream_router` holds the routes: the MJPEG stream and the snapshot.
"""

from __future__ import annotations

import asyncio
import logging
import threading
import time
from dataclasses import dataclass
from typing import Optional

import cv2
from fastapi import APIRouter, Query, Request, Response
from fastapi.responses import StreamingResponse

from retroscope.devices.protocols import DeviceError
from retroscope.imaging.focus import focus_score
from retroscope.server.errors import ServerError

log = logging.getLogger(__name__)

BOUNDARY = "retroscopeframe"
IDLE_AFTER_S = 1.0  # the producer stops this long after the last viewer went away
LIVE_VIEW_WIDTH_PX = 640  # widest live-view render: 1280×720 frames are taken at 640×360, 4× less work
JPEG_QUALITY = 80


@dataclass(frozen=True)
class JpegFrame:
    jpeg: bytes
    index: int  # the camera's frame counter
    camera_s: float  # capture timestamp on the camera's clock (end of exposure)
    wall_s: float  # capture timestamp on the wall clock (time.time()), what latency is measured against
    width: int  # the JPEG's own size
    height: int
    full_width: int  # the camera mode's full frame this one shows (at width/full_width of its scale)
    full_height: int


class FrameBroadcaster:
    def __init__(self, camera, clock=None, *, fps: float | None = None, quality: int = JPEG_QUALITY,
                 live_width_px: int = LIVE_VIEW_WIDTH_PX) -> None:
        self.camera = camera
        self.clock = clock
        self.fps = fps
        self.quality = int(quality)
        self.live_width_px = int(live_width_px)
        self._cond = threading.Condition()
        self._latest: JpegFrame | None = None
        self._waiters: list[tuple[asyncio.AbstractEventLoop, asyncio.Future]] = []
        self._blocked = 0  # latest() callers waiting for a frame (the async ones are in _waiters)
        self._taken = -1  # the index of the newest frame a client took
        self._viewers = 0
        self._last_wanted = 0.0
        self._closed = False
        self._thread: threading.Thread | None = None
        self.frames_encoded = 0
        if hasattr(camera, "live_frame"):  # warm its live stream (the simulator's coarser specimen level) now, at
            try:  # start-up, so the first viewer's first frame comes at once
                camera.live_frame(self.live_width_px)
            except Exception:  # noqa: BLE001  (the producer reports a camera that fails)
                log.warning("live view: warming the camera's live stream failed", exc_info=True)

    # --- viewers ------------------------------------------------------------------------------------------
    def add_viewer(self) -> None:
        with self._cond:
            self._viewers += 1
            self._wake_locked()

    def remove_viewer(self) -> None:
        with self._cond:
            self._viewers = max(0, self._viewers - 1)
            self._last_wanted = time.monotonic()

    @property
    def viewers(self) -> int:
        return self._viewers

    def _wanted(self) -> bool:
        return self._viewers > 0 or time.monotonic() - self._last_wanted < IDLE_AFTER_S

    def _newest_taken(self) -> bool:
        return self._viewers > 0 and self._latest is not None and self._taken >= self._latest.index

    def _wake_locked(self) -> None:
        self._last_wanted = time.monotonic()
        if self._thread is None or not self._thread.is_alive():
            if not self._closed:
                self._thread = threading.Thread(target=self._run, name="retroscope-stream", daemon=True)
                self._thread.start()
        self._cond.notify_all()

    # --- frames -------------------------------------------------------------------------------------------
    def latest(self, newer_than: int = -1, timeout_s: float = 5.0) -> JpegFrame:
        """Blocking: a live-view frame with index > `newer_than` (in-process viewers and tests)."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            self._blocked += 1
            try:
                self._wake_locked()
                while self._latest is None or self._latest.index <= newer_than:
                    left = deadline - time.monotonic()
                    if left <= 0:
                        raise TimeoutError("camera: no new frame within %.1f s" % timeout_s)
                    self._cond.wait(min(left, 0.2))
                    self._last_wanted = time.monotonic()
                self._taken = max(self._taken, self._latest.index)
                return self._latest
            finally:
                self._blocked -= 1

    async def next_frame(self, newer_than: int) -> JpegFrame:
        """Async: the newest frame with index > `newer_than` (waits without blocking the event loop)."""
        loop = asyncio.get_running_loop()
        while True:
            with self._cond:
                f = self._latest
                if f is not None and f.index > newer_than:
                    self._taken = max(self._taken, f.index)
                    self._wake_locked()  # the producer takes the next one
                    return f
                fut = loop.create_future()
                self._waiters.append((loop, fut))
                self._wake_locked()  # after the append: the producer sees someone waits
            try:
                await asyncio.wait_for(fut, timeout=1.0)
            except asyncio.TimeoutError:
                pass

    def _publish(self, frame: JpegFrame) -> None:
        with self._cond:
            self._latest = frame
            waiters, self._waiters = self._waiters, []
            self._cond.notify_all()
        for loop, fut in waiters:
            try:
                loop.call_soon_threadsafe(_resolve, fut)
            except RuntimeError:  # the loop is closed (a client of a stopped server)
                pass

    def _wall_time(self, camera_s: float) -> float:
        now = time.time()
        if self.clock is None:
            return now
        age = max(0.0, self.clock.now() - camera_s) / float(getattr(self.clock, "speed", 1.0))
        return now - age

    def _until_next(self, last_index: int, fps: float, t0: float) -> float:
        """Seconds to sleep before asking the camera again: until its next frame is due (when its clock says
        when), so each frame is taken once, as soon as it exists; else one period after the last ask."""
        period = 1.0 / max(fps, 0.1)
        fixed = max(0.0, period - (time.monotonic() - t0))
        if self.fps is not None or self.clock is None or self._latest is None or self._latest.index != last_index:
            return fixed
        try:
            cam_period = max(1.0 / self.camera.mode.fps, float(self.camera.settings.exposure_ms) / 1000.0)
            due = self._latest.camera_s + cam_period - self.clock.now()  # on the camera's clock
            wait = due / float(getattr(self.clock, "speed", 1.0)) + 0.001
        except Exception:  # a camera without a mode or settings: the fixed period
            return fixed
        return min(max(wait, 0.002), period * 2)

    def live_frame(self):
        """The camera's newest frame as the live view takes it: its live stream at most `live_width_px` wide
        where it has one, else the frame itself."""
        live = getattr(self.camera, "live_frame", None)
        return live(self.live_width_px) if live is not None else self.camera.latest_frame()

    def encode(self, f) -> JpegFrame:
        """A camera frame as a JPEG at the size it was taken, with the camera mode's full frame size."""
        wall = self._wall_time(f.timestamp_s)  # before the work below: latency counts it
        full_w, full_h = self.camera.resolution
        img = cv2.cvtColor(f.image, cv2.COLOR_RGB2BGR)
        ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, self.quality])
        if not ok:
            raise RuntimeError("JPEG encoding failed")
        h, w = img.shape[:2]
        return JpegFrame(buf.tobytes(), f.index, f.timestamp_s, wall, w, h, int(full_w), int(full_h))

    def focus(self) -> dict:
        """The focus score (`focus_score`, centre region) of the live view's newest frame: while someone watches,
        the one the producer took already (the camera's live stream keeps it), else one taken at the live
        view's size; never a full frame per poll. Always at that size, so polled scores compare with each
        other (the UI's meter shows a score against the best seen; a full frame's score has another scale)."""
        f = self.live_frame()
        return {"score": float(focus_score(f.image)), "frame_index": f.index, "width": int(f.image.shape[1])}

    def snapshot(self) -> JpegFrame:
        """A still: the camera's newest frame at full resolution (not the live view's), encoded now."""
        return self.encode(self.camera.latest_frame())

    def _run(self) -> None:
        last_index = -1
        # Not niced (retroscope.priority): it shares the server's GIL, and a niced thread holding the GIL on a
        # busy machine stalls every thread of the server. Niced +5 it took 14-15 frames/s during a scan at load
        # ~20 (other processes' work); at the server's priority 17-18.
        while True:
            with self._cond:
                # a frame only when someone waits for one (a client busy sending, or paced by ?fps=, is not),
                # or the next one once a client took the newest
                while not self._closed and self._wanted() and not (self._waiters or self._blocked
                                                                   or self._newest_taken()):
                    self._cond.wait(0.2)
                if self._closed or not self._wanted():
                    self._thread = None
                    return
            t0 = time.monotonic()
            fps = self.fps or self.camera.mode.fps
            try:
                f = self.live_frame()
                if f.index != last_index:
                    last_index = f.index
                    jf = self.encode(f)
                    self.frames_encoded += 1
                    self._publish(jf)
            except Exception:
                log.exception("live view: reading or encoding a frame failed")
                time.sleep(0.5)
            time.sleep(self._until_next(last_index, fps, t0))

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()
        t = self._thread
        if t is not None:
            t.join(2.0)


def _resolve(fut: asyncio.Future) -> None:
    if not fut.done():
        fut.set_result(None)


def stream_router(stream: FrameBroadcaster) -> APIRouter:
    api = APIRouter(prefix="/api/v1")

    @api.get("/camera/stream.mjpg")
    async def camera_stream(request: Request, fps: Optional[float] = Query(None, gt=0, le=60)):
        async def parts():
            stream.add_viewer()
            last, t_last = -1, 0.0
            try:
                while True:
                    f = await stream.next_frame(last)
                    last = f.index
                    head = (f"--{BOUNDARY}\r\nContent-Type: image/jpeg\r\nContent-Length: {len(f.jpeg)}\r\n"
                            f"X-Timestamp: {f.wall_s:.6f}\r\nX-Camera-Timestamp: {f.camera_s:.6f}\r\n"
                            f"X-Frame-Index: {f.index}\r\nX-Full-Width: {f.full_width}\r\n"
                            f"X-Full-Height: {f.full_height}\r\n\r\n").encode()
                    yield head + f.jpeg + b"\r\n"
                    if fps:
                        dt = 1.0 / fps - (time.monotonic() - t_last)
                        if dt > 0:
                            await asyncio.sleep(dt)
                        t_last = time.monotonic()
            finally:
                stream.remove_viewer()

        return StreamingResponse(parts(), media_type=f"multipart/x-mixed-replace; boundary={BOUNDARY}",
                                 headers={"Cache-Control": "no-store"})

    @api.get("/camera/snapshot.jpg")
    async def camera_snapshot():
        loop = asyncio.get_running_loop()
        try:
            f = await loop.run_in_executor(None, stream.snapshot)
        except (DeviceError, TimeoutError) as exc:
            raise ServerError(503, str(exc)) from None
        return Response(f.jpeg, media_type="image/jpeg",
                        headers={"X-Timestamp": f"{f.wall_s:.6f}", "X-Frame-Index": str(f.index),
                                 "Cache-Control": "no-store"})

    return api

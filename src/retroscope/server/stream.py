"""Live view: one producer thread encodes each new camera frame to JPEG once; every client takes the newest.

A slow client never slows the others or the motion: nothing is queued per client, a client that is busy
simply skips the frames it missed (it gets the newest one when it asks again). The producer runs only while
someone watches (a stream client, or a snapshot.jpg request in the last second). `stream_router` holds the
routes: the MJPEG stream and the newest frame as a JPEG.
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

from retroscope.server.errors import ServerError

from retroscope.priority import lower_thread_priority

log = logging.getLogger(__name__)

BOUNDARY = "retroscopeframe"
IDLE_AFTER_S = 1.0  # the producer stops this long after the last viewer went away
STREAM_NICE = 5  # the producer thread runs this much nicer than the rest of the server (motion and jobs first)


@dataclass(frozen=True)
class JpegFrame:
    jpeg: bytes
    index: int  # the camera's frame counter
    camera_s: float  # capture timestamp on the camera's clock (end of exposure)
    wall_s: float  # capture timestamp on the wall clock (time.time()), what latency is measured against
    width: int
    height: int


class FrameBroadcaster:
    def __init__(self, camera, clock=None, *, fps: float | None = None, quality: int = 80) -> None:
        self.camera = camera
        self.clock = clock
        self.fps = fps
        self.quality = int(quality)
        self._cond = threading.Condition()
        self._latest: JpegFrame | None = None
        self._waiters: list[tuple[asyncio.AbstractEventLoop, asyncio.Future]] = []
        self._viewers = 0
        self._last_wanted = 0.0
        self._closed = False
        self._thread: threading.Thread | None = None
        self.frames_encoded = 0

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

    def _wake_locked(self) -> None:
        self._last_wanted = time.monotonic()
        if self._thread is None or not self._thread.is_alive():
            if not self._closed:
                self._thread = threading.Thread(target=self._run, name="retroscope-stream", daemon=True)
                self._thread.start()
        self._cond.notify_all()

    # --- frames -------------------------------------------------------------------------------------------
    def latest(self, newer_than: int = -1, timeout_s: float = 5.0) -> JpegFrame:
        """Blocking: a frame with index > `newer_than` (for snapshot.jpg and tests)."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            self._wake_locked()
            while self._latest is None or self._latest.index <= newer_than:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise TimeoutError("camera: no new frame within %.1f s" % timeout_s)
                self._cond.wait(min(left, 0.2))
                self._last_wanted = time.monotonic()
            return self._latest

    async def next_frame(self, newer_than: int) -> JpegFrame:
        """Async: the newest frame with index > `newer_than` (waits without blocking the event loop)."""
        loop = asyncio.get_running_loop()
        while True:
            with self._cond:
                self._wake_locked()
                f = self._latest
                if f is not None and f.index > newer_than:
                    return f
                fut = loop.create_future()
                self._waiters.append((loop, fut))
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

    def _run(self) -> None:
        last_index = -1
        lower_thread_priority(STREAM_NICE)  # the live view yields the CPU to motion and jobs when they compete
        while True:
            with self._cond:
                if self._closed or not self._wanted():
                    self._thread = None
                    return
            t0 = time.monotonic()
            fps = self.fps or self.camera.mode.fps
            try:
                f = self.camera.latest_frame()
                if f.index != last_index:
                    last_index = f.index
                    wall = self._wall_time(f.timestamp_s)
                    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(f.image, cv2.COLOR_RGB2BGR),
                                           [cv2.IMWRITE_JPEG_QUALITY, self.quality])
                    if ok:
                        h, w = f.image.shape[:2]
                        self.frames_encoded += 1
                        self._publish(JpegFrame(buf.tobytes(), f.index, f.timestamp_s, wall, w, h))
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
                            f"X-Frame-Index: {f.index}\r\n\r\n").encode()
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
            f = await loop.run_in_executor(None, lambda: stream.latest(-1, 10.0))
        except TimeoutError as exc:
            raise ServerError(503, str(exc)) from None
        return Response(f.jpeg, media_type="image/jpeg",
                        headers={"X-Timestamp": f"{f.wall_s:.6f}", "X-Frame-Index": str(f.index),
                                 "Cache-Control": "no-store"})

    return api

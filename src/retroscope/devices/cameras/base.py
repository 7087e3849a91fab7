"""What every streaming camera backend shares: a reader thread, the latest frame, settings, lock and health.

A backend implements four hooks that run on the reader thread only (capture libraries are not thread-safe):
`_open(mode)`, `_read() -> RGB array | None`, `_apply(settings) -> {control: applied}`, `_close()`. The base
class owns the thread, frame counter and timestamps, the lost/reconnect cycle and the Camera protocol.

Lost and back: a read that fails, or no frame for `lost_after_s`, marks the camera `lost` (logged with the
reason); the reader closes the device and reopens it with a backoff doubling from `reconnect_min_s` to
`reconnect_max_s`; the first good frame after that marks it `ok` again (logged, `reconnects` + 1).
`latest_frame()` meanwhile returns the last frame it had and `health` says the camera is lost, so the live
view can say so; `snap()` raises `DeviceError` naming the camera after `snap_timeout_s`.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Callable

import numpy as np

from retroscope.devices.camera_settings import SettingsLock
from retroscope.devices.protocols import CameraHealth, CameraMode, CameraSettings, DeviceError, Frame

log = logging.getLogger(__name__)

EXPOSURE_MS_RANGE = (0.01, 30000.0)
GAIN_RANGE = (0.01, 1000.0)


class StreamingCamera(SettingsLock):
    exposure_ms_range = EXPOSURE_MS_RANGE
    gain_range = GAIN_RANGE

    def __init__(self, name: str, modes: list[CameraMode], settings: CameraSettings, *,
                 clock: Callable[[], float] = time.monotonic, lost_after_s: float = 2.0,
                 reconnect_min_s: float = 0.5, reconnect_max_s: float = 10.0, snap_timeout_s: float = 5.0,
                 pace_fps: bool = False) -> None:
        if not modes:
            raise ValueError(f"camera {name}: at least one mode")
        self.name = name
        self._modes = list(modes)
        self._mode = self._modes[0]
        self._settings = settings
        self._clock = clock
        self.lost_after_s = lost_after_s
        self.reconnect_min_s = reconnect_min_s
        self.reconnect_max_s = reconnect_max_s
        self.snap_timeout_s = snap_timeout_s
        self._pace = pace_fps  # sources that are not real time (a video file) are read at the mode's fps
        self._cond = threading.Condition()
        self._guard = self._cond
        self._owner: str | None = None
        self._latest: Frame | None = None
        self._index = 0
        self._epoch = 0  # bumped by each settings or mode change; a frame carries the epoch it was taken in
        self._applied_epoch = -1
        self._wanted_mode = self._mode
        self.controls: dict[str, bool] = {}  # which settings the device took (False: kept, not applied)
        self._health = CameraHealth("starting", f"camera {name}: opening", time.time())
        self._closed = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> "StreamingCamera":
        self._thread = threading.Thread(target=self._run, name=f"camera-{self.name}", daemon=True)
        self._thread.start()
        return self

    def wait_first_frame(self, timeout_s: float) -> None:
        """Block until a frame came; `DeviceError` with the reason the camera gave (for start-up checks)."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while self._latest is None:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise DeviceError(f"{self._health.message or f'camera {self.name}: no frame'} "
                                      f"(no frame within {timeout_s:g} s)")
                self._cond.wait(min(left, 0.1))

    def close(self) -> None:
        self._closed.set()
        with self._cond:
            self._cond.notify_all()
        if self._thread is not None:
            self._thread.join(5.0)
        self._set_health("closed", f"camera {self.name}: closed")

    # --- backend hooks (reader thread) --------------------------------------------------------------------
    def _open(self, mode: CameraMode) -> None:
        raise NotImplementedError

    def _read(self) -> np.ndarray | None:
        raise NotImplementedError

    def _apply(self, settings: CameraSettings) -> dict[str, bool]:
        return {}

    def _close(self) -> None:
        pass

    # --- protocol -----------------------------------------------------------------------------------------
    @property
    def modes(self) -> list[CameraMode]:
        return list(self._modes)

    @property
    def mode(self) -> CameraMode:
        return self._mode

    def set_mode(self, name: str) -> None:
        m = next((m for m in self._modes if m.name == name), None)
        if m is None:
            raise ValueError(f"camera mode {name!r} is not one of {[m.name for m in self._modes]}")
        with self._cond:
            self._check_unlocked()
            if m == self._mode:
                return
            self._wanted_mode = m
            self._epoch += 1
            epoch = self._epoch
            self._cond.notify_all()
        self._wait_epoch(epoch, self.snap_timeout_s + self.reconnect_max_s)

    def _settings_changed(self) -> None:
        self._epoch += 1  # the next frame is exposed with them
        self._cond.notify_all()

    def latest_frame(self) -> Frame:
        with self._cond:
            if self._latest is not None:
                return self._latest
        self.wait_first_frame(self.snap_timeout_s)
        return self._latest

    def snap(self) -> Frame:
        """The first frame exposed wholly after this call, taken with the current settings."""
        t_call = self._clock()
        with self._cond:
            epoch = self._epoch
            start_index = self._latest.index if self._latest is not None else 0
        exposure_s = self._settings.exposure_ms / 1000.0
        deadline = time.monotonic() + self.snap_timeout_s
        with self._cond:
            while True:
                f = self._latest
                # index + 2: the frame being read out at the call began before it
                if f is not None and f.index >= start_index + 2 and f.meta["epoch"] >= epoch \
                        and f.timestamp_s - exposure_s >= t_call - 1e-9:
                    return f
                left = deadline - time.monotonic()
                if left <= 0:
                    raise DeviceError(f"camera {self.name}: no fresh frame within {self.snap_timeout_s:g} s "
                                      f"({self._health.state}: {self._health.message})")
                self._cond.wait(min(left, 0.1))

    # --- the reader ---------------------------------------------------------------------------------------
    def _wait_epoch(self, epoch: int, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while self._latest is None or self._latest.meta["epoch"] < epoch:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise DeviceError(f"camera {self.name}: no frame in the new mode within {timeout_s:g} s "
                                      f"({self._health.message})")
                self._cond.wait(min(left, 0.1))

    def _set_health(self, state: str, message: str, reconnected: bool = False, retry_s: float | None = None) -> None:
        h = self._health
        if state != h.state or message != h.message:
            self._health = CameraHealth(state, message, time.time() if state != h.state else h.since_s,
                                        h.reconnects + int(reconnected), h.frames)
            if state == "lost":
                log.warning("%s; trying again every %g-%g s", message, retry_s or self.reconnect_min_s,
                            self.reconnect_max_s)
            elif state == "ok" and reconnected:
                log.info("camera %s: back (%s)", self.name, message)

    def _run(self) -> None:
        backoff = self.reconnect_min_s
        was_lost = False
        while not self._closed.is_set():
            mode = self._wanted_mode
            try:
                self._open(mode)
            except Exception as exc:
                self._close_quietly()
                self._set_health("lost", f"camera {self.name}: {exc}", retry_s=backoff)
                was_lost = True
                if self._closed.wait(backoff):
                    break
                backoff = min(backoff * 2, self.reconnect_max_s)
                continue
            with self._cond:
                self._mode = mode
            self._applied_epoch = -1
            reason = self._stream(mode, was_lost)
            self._close_quietly()
            if reason is None:  # closed, or a mode change: reopen at once
                continue
            self._set_health("lost", f"camera {self.name}: {reason}", retry_s=backoff)
            was_lost = True
            if self._closed.wait(backoff):
                break
            backoff = min(backoff * 2, self.reconnect_max_s)
        self._close_quietly()

    def _stream(self, mode: CameraMode, was_lost: bool) -> str | None:
        """Read frames until something fails (returns why) or the mode changes / the camera closes (None)."""
        last_frame_t = time.monotonic()
        period = 1.0 / mode.fps
        next_due = time.monotonic()
        while not self._closed.is_set():
            if self._wanted_mode != mode:
                return None
            epoch = self._epoch
            if epoch != self._applied_epoch:
                try:
                    self.controls = self._apply(self._settings)
                except Exception as exc:
                    return f"applying settings failed ({exc})"
                self._applied_epoch = epoch
            try:
                image = self._read()
            except Exception as exc:
                return f"read failed ({type(exc).__name__}: {exc})"
            now = time.monotonic()
            if image is None:
                if now - last_frame_t > self.lost_after_s:
                    return f"no frame for {now - last_frame_t:.1f} s"
                time.sleep(min(0.02, period))
                continue
            if image.shape[:2] != (mode.height, mode.width):
                return (f"delivers {image.shape[1]}×{image.shape[0]} frames but mode {mode.name!r} is "
                        f"{mode.width}×{mode.height} (set the source to that size, or the [camera] width/height)")
            if self._pace:
                if next_due > now:
                    time.sleep(next_due - now)
                next_due = max(next_due + period, time.monotonic() - period)
            wb = self._settings.white_balance
            if tuple(wb) != (1.0, 1.0, 1.0) and not self.controls.get("white_balance"):
                image = np.clip(image * np.asarray(wb, np.float32), 0, 255).astype(np.uint8)
            last_frame_t = time.monotonic()
            with self._cond:
                self._index += 1
                frame = Frame(image=image, timestamp_s=self._clock(), index=self._index,
                              meta={"mode": mode.name, "epoch": epoch, "exposure_ms": self._settings.exposure_ms,
                                    "gain": self._settings.gain, "camera": self.name})
                self._latest = frame
                h = self._health
                self._health = CameraHealth(h.state, h.message, h.since_s, h.reconnects, h.frames + 1)
                self._cond.notify_all()
            if self._health.state != "ok":
                self._set_health("ok", f"camera {self.name}: streaming {mode.width}×{mode.height}",
                                 reconnected=was_lost)
                was_lost = False
        return None

    def _close_quietly(self) -> None:
        try:
            self._close()
        except Exception:
            log.debug("camera %s: close failed", self.name, exc_info=True)

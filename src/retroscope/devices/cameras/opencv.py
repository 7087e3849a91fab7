"""UVC/V4L2 cameras through OpenCV: an HDMI capture device (Elgato Cam Link 4K), a USB microscope camera.

The source is a device index (`/dev/videoN`), a device path, or a video file (the tests' source: the same
code path, read at the mode's fps and opened again at its end, which is a "lost and back" cycle).

Settings (V4L2 through OpenCV's CAP_V4L2 backend): manual exposure is `CAP_PROP_AUTO_EXPOSURE = 1` then
`CAP_PROP_EXPOSURE` in 100 µs units (V4L2's exposure_time_absolute); gain is `CAP_PROP_GAIN` in the device's
own units. A device without the control (an HDMI capture device has none) refuses the `set`; the value is
kept and `controls` says it was not applied. White balance multipliers are applied to the pixels.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from retroscope.devices.cameras.base import StreamingCamera
from retroscope.devices.protocols import CameraMode, CameraSettings, DeviceError


def is_device(source: int | str) -> bool:
    return isinstance(source, int) or str(source).startswith("/dev/")


class OpenCVCamera(StreamingCamera):
    def __init__(self, source: int | str, modes: list[CameraMode], *, fourcc: str = "MJPG",
                 settings: CameraSettings | None = None, manual_exposure: bool = False, **kw) -> None:
        if fourcc not in ("MJPG", "YUYV"):
            raise ValueError(f"fourcc must be MJPG or YUYV (got {fourcc!r})")
        self.source = source
        self.fourcc = fourcc
        self.manual_exposure = manual_exposure
        name = f"/dev/video{source}" if isinstance(source, int) else str(source)
        kw.setdefault("pace_fps", not is_device(source))
        super().__init__(name, modes, settings or CameraSettings(exposure_ms=33.0, gain=1.0), **kw)
        self._cap: cv2.VideoCapture | None = None

    def _open(self, mode: CameraMode) -> None:
        src = self.source
        if not Path(self.name).exists():  # /dev/videoN for an index
            raise DeviceError("not found (is the camera plugged in?)")
        api = cv2.CAP_V4L2 if is_device(src) else cv2.CAP_ANY
        cap = cv2.VideoCapture(src, api)
        if not cap.isOpened():
            cap.release()
            raise DeviceError("cannot be opened (busy, not a video device, or unplugged)")
        if is_device(src):
            cap.set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter_fourcc(*self.fourcc))
            cap.set(cv2.CAP_PROP_FRAME_WIDTH, mode.width)
            cap.set(cv2.CAP_PROP_FRAME_HEIGHT, mode.height)
            cap.set(cv2.CAP_PROP_FPS, mode.fps)
            cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)  # the newest frame, not a queue of old ones
        self._cap = cap

    def _read(self) -> np.ndarray | None:
        ok, bgr = self._cap.read()
        if not ok or bgr is None:
            if not is_device(self.source):
                raise DeviceError("end of the video")  # the file is opened again: the same lost/back cycle
            return None
        if bgr.ndim == 2:
            return cv2.cvtColor(bgr, cv2.COLOR_GRAY2RGB)
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)

    def _apply(self, settings: CameraSettings) -> dict[str, bool]:
        cap = self._cap
        applied = {"white_balance": False}
        if self.manual_exposure:
            applied["exposure_ms"] = bool(cap.set(cv2.CAP_PROP_AUTO_EXPOSURE, 1)) and \
                bool(cap.set(cv2.CAP_PROP_EXPOSURE, settings.exposure_ms * 10.0))
            applied["gain"] = bool(cap.set(cv2.CAP_PROP_GAIN, settings.gain))
        else:
            applied["exposure_ms"] = applied["gain"] = False
        return applied

    def set_settings(self, **kw) -> None:
        if self.locked_by is None and (kw.get("exposure_ms") is not None or kw.get("gain") is not None):
            self.manual_exposure = True  # asking for an exposure means manual exposure from now on
        super().set_settings(**kw)

    def _close(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None

"""Raspberry Pi cameras (CSI) through picamera2, imported only when this backend is opened.

On Raspberry Pi OS picamera2 and libcamera come from apt (`python3-picamera2`); the venv is created with
`--system-site-packages` to see them (docs/raspberry-pi.md). The picamera2 calls this backend relies on
(and the tests' fake models):

- `Picamera2.global_camera_info()` → list of dicts (`Model`, `Num`, ...): is the camera there;
- `Picamera2(camera_num)`; `create_video_configuration(main={"size": (w, h), "format": "RGB888"},
  controls={"FrameRate": fps}, buffer_count=4)`; `configure(config)`; `start()`;
- `capture_request(wait=False)` → a job, `wait(job, timeout=s)` → a request (`TimeoutError` when no frame
  comes); `request.make_array("main")` → `(h, w, 3)` uint8 in **B, G, R** order (libcamera's RGB888 is
  BGR in memory); `request.get_metadata()` (`SensorTimestamp` ns, `ExposureTime` µs, `AnalogueGain`);
  `request.release()`;
- `set_controls({"AeEnable": False, "ExposureTime": µs, "AnalogueGain": gain})` once an exposure is set;
- `stop()`, `close()`.
"""

from __future__ import annotations

import importlib

import numpy as np

from retroscope.devices.cameras.base import StreamingCamera
from retroscope.devices.protocols import CameraMode, CameraSettings, DeviceError


def import_picamera2():
    try:
        return importlib.import_module("picamera2")
    except ImportError as exc:
        raise DeviceError("picamera2 is not importable (on Raspberry Pi OS: sudo apt install python3-picamera2, "
                          f"and create the venv with --system-site-packages) ({exc})") from None


class PiCamera(StreamingCamera):
    exposure_ms_range = (0.01, 10000.0)
    gain_range = (1.0, 64.0)

    def __init__(self, camera_num: int, modes: list[CameraMode], *, settings: CameraSettings | None = None,
                 manual_exposure: bool = False, **kw) -> None:
        self.camera_num = camera_num
        self.manual_exposure = manual_exposure
        super().__init__(f"picamera{camera_num}", modes, settings or CameraSettings(exposure_ms=20.0, gain=1.0),
                         **kw)
        self._cam = None
        self.last_metadata: dict = {}

    def _open(self, mode: CameraMode) -> None:
        mod = import_picamera2()
        info = mod.Picamera2.global_camera_info()
        if self.camera_num >= len(info):
            raise DeviceError(f"no Pi camera {self.camera_num} (libcamera lists {len(info)}: "
                              f"{[c.get('Model') for c in info]}); check the ribbon cable and camera_auto_detect")
        cam = mod.Picamera2(self.camera_num)
        try:
            config = cam.create_video_configuration(main={"size": (mode.width, mode.height), "format": "RGB888"},
                                                    controls={"FrameRate": float(mode.fps)}, buffer_count=4)
            cam.configure(config)
            cam.start()
        except Exception:
            cam.close()
            raise
        self._cam = cam

    def _read(self) -> np.ndarray | None:
        cam = self._cam
        job = cam.capture_request(wait=False)
        try:
            req = cam.wait(job, timeout=self.lost_after_s)
        except TimeoutError:
            return None
        try:
            bgr = req.make_array("main")
            self.last_metadata = dict(req.get_metadata())
        finally:
            req.release()
        return np.ascontiguousarray(bgr[:, :, 2::-1])  # B, G, R in memory -> RGB

    def _apply(self, settings: CameraSettings) -> dict[str, bool]:
        if not self.manual_exposure:
            return {"exposure_ms": False, "gain": False, "white_balance": False}
        self._cam.set_controls({"AeEnable": False, "ExposureTime": int(round(settings.exposure_ms * 1000)),
                                "AnalogueGain": float(settings.gain)})
        return {"exposure_ms": True, "gain": True, "white_balance": False}

    def set_settings(self, **kw) -> None:
        if self.locked_by is None and (kw.get("exposure_ms") is not None or kw.get("gain") is not None):
            self.manual_exposure = True
        super().set_settings(**kw)

    def _close(self) -> None:
        cam, self._cam = self._cam, None
        if cam is not None:
            try:
                cam.stop()
            finally:
                cam.close()

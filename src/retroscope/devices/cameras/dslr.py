"""Full-resolution DSLR stills over USB through python-gphoto2 (imported only when used).

The DSLR's HDMI output is the live view (an `OpenCVCamera` on the capture device); this backend takes the
stills. It implements the Camera protocol with one mode (the still size; its µm/px lives in the objective
profiles under the mode's name, e.g. `um_per_px.still`): `snap()` triggers a capture and downloads it,
`latest_frame()` is the last still. The camera must save JPEG (or RAW + JPEG: the JPEG is taken).

python-gphoto2 calls relied on (and modelled by the tests' fake):
- `gp.Camera()`, `camera.init()`, `camera.exit()`; `gp.Camera.autodetect()` → iterable of (model, port);
- `camera.capture(gp.GP_CAPTURE_IMAGE)` → a path with `.folder`, `.name`;
- `camera.file_get(folder, name, gp.GP_FILE_TYPE_NORMAL)` → a file with `get_data_and_size()` (bytes-like);
  `camera.file_delete(folder, name)` unless the stills are kept on the card;
- `camera.get_config()` → widget tree; `config.get_child_by_name("shutterspeed" | "iso")`; `child.get_choices()`
  (iterable of str); `child.set_value(str)`; `camera.set_config(config)`;
- errors are `gp.GPhoto2Error` with `.code` (`gp.GP_ERROR_MODEL_NOT_FOUND` when no camera is connected).
"""

from __future__ import annotations

import importlib
import logging
import threading
import time
from fractions import Fraction
from typing import Callable

import cv2
import numpy as np

from retroscope.devices.camera_settings import SettingsLock
from retroscope.devices.protocols import CameraHealth, CameraMode, CameraSettings, DeviceError, Frame

log = logging.getLogger(__name__)

EXPOSURE_MS_RANGE = (0.1, 30000.0)
GAIN_RANGE = (0.5, 1024.0)  # ISO / 100


def import_gphoto2():
    try:
        return importlib.import_module("gphoto2")
    except ImportError as exc:
        raise DeviceError("gphoto2 is not importable (on Raspberry Pi OS: sudo apt install python3-gphoto2, or "
                          f"pip install gphoto2) ({exc})") from None


def shutter_ms(choice: str) -> float | None:
    """A shutterspeed choice ("1/125", "0.5", "2", "30s") in ms; None for "bulb" and the like."""
    c = choice.strip().lower().removesuffix("s").strip()
    try:
        return float(Fraction(c)) * 1000.0
    except (ValueError, ZeroDivisionError):
        return None


def nearest_choice(choices: list[str], target: float, value: Callable[[str], float | None]) -> str | None:
    scored = [(abs(np.log(v / target)), c) for c in choices if (v := value(c)) is not None and v > 0]
    return min(scored)[1] if scored else None


class DslrCamera(SettingsLock):
    exposure_ms_range = EXPOSURE_MS_RANGE
    gain_range = GAIN_RANGE
    gain_unit = "ISO / 100"

    def __init__(self, mode: CameraMode, *, model: str | None = None, keep_on_card: bool = False,
                 settings: CameraSettings | None = None, clock: Callable[[], float] = time.monotonic) -> None:
        self._mode = mode
        self.model = model
        self.keep_on_card = keep_on_card
        self._settings = settings or CameraSettings(exposure_ms=8.0, gain=1.0)
        self._clock = clock
        self._lock = threading.RLock()
        self._guard = self._lock
        self._owner: str | None = None
        self._latest: Frame | None = None
        self._index = 0
        self._gp = None
        self._cam = None
        self._dirty = True
        self.applied: dict[str, str] = {}  # the camera's own values last set: shutterspeed, iso
        self._health = CameraHealth("starting", "DSLR: not connected yet", time.time())

    # --- connection ---------------------------------------------------------------------------------------
    def open(self) -> "DslrCamera":
        gp = self._gp = import_gphoto2()
        with self._lock:
            try:
                cams = list(gp.Camera.autodetect())
                if not cams:
                    raise DeviceError("no camera found by gphoto2 (is it on, in PTP mode, and not mounted by the "
                                      "desktop?)")
                cam = gp.Camera()
                if self.model is not None:
                    match = [c for c in cams if c[0] == self.model]
                    if not match:
                        raise DeviceError(f"no camera {self.model!r} (gphoto2 sees {[c[0] for c in cams]})")
                    abilities = gp.CameraAbilitiesList()
                    abilities.load()
                    cam.set_abilities(abilities[abilities.lookup_model(self.model)])
                cam.init()
            except gp.GPhoto2Error as exc:
                self._set_health("lost", f"DSLR: {exc}")
                raise DeviceError(f"DSLR: {exc}") from None
            except DeviceError as exc:
                self._set_health("lost", f"DSLR: {exc}")
                raise DeviceError(f"DSLR: {exc}") from None
            self._cam = cam
            self._dirty = True
            self._set_health("ok", f"DSLR: {cams[0][0]} on {cams[0][1]}")
        return self

    def _disconnect(self) -> None:
        if self._cam is not None:
            try:
                self._cam.exit()
            except Exception:
                pass
        self._cam = None

    def close(self) -> None:
        with self._lock:
            self._disconnect()
            self._set_health("closed", "DSLR: closed")

    def _set_health(self, state: str, message: str) -> None:
        h = self._health
        if state != h.state and state == "lost":
            log.warning("%s", message)
        self._health = CameraHealth(state, message, time.time() if state != h.state else h.since_s,
                                    h.reconnects + int(h.state == "lost" and state == "ok"), h.frames)

    # --- protocol -----------------------------------------------------------------------------------------
    @property
    def modes(self) -> list[CameraMode]:
        return [self._mode]

    @property
    def mode(self) -> CameraMode:
        return self._mode

    def set_mode(self, name: str) -> None:
        if name != self._mode.name:
            raise ValueError(f"camera mode {name!r} is not one of {[self._mode.name]}")

    def _settings_changed(self) -> None:
        self._dirty = True  # sent to the camera before the next capture

    def latest_frame(self) -> Frame:
        with self._lock:
            return self._latest if self._latest is not None else self.snap()

    def snap(self) -> Frame:
        with self._lock:
            if self._cam is None:
                self.open()
            try:
                return self._capture()
            except self._gp.GPhoto2Error as exc:  # unplugged or switched off: reconnect once, then report
                self._set_health("lost", f"DSLR: capture failed ({exc}); reconnecting")
                self._disconnect()
                self.open()
                try:
                    return self._capture()
                except self._gp.GPhoto2Error as exc2:
                    self._set_health("lost", f"DSLR: capture failed again ({exc2})")
                    raise DeviceError(f"DSLR: capture failed ({exc2})") from None

    # --- internals ----------------------------------------------------------------------------------------
    def _apply_settings(self) -> None:
        gp, cam = self._gp, self._cam
        config = cam.get_config()
        s = self._settings
        for key, target, value in (("shutterspeed", s.exposure_ms, shutter_ms),
                                   ("iso", s.gain * 100.0, lambda c: float(c) if c.isdigit() else None)):
            try:
                child = config.get_child_by_name(key)
            except gp.GPhoto2Error:
                continue  # this camera has no such setting (a compact in auto mode)
            choice = nearest_choice(list(child.get_choices()), target, value)
            if choice is not None:
                child.set_value(choice)
                self.applied[key] = choice
        cam.set_config(config)
        self._dirty = False

    def _capture(self) -> Frame:
        gp, cam = self._gp, self._cam
        if self._dirty:
            self._apply_settings()
        path = cam.capture(gp.GP_CAPTURE_IMAGE)
        f = cam.file_get(path.folder, path.name, gp.GP_FILE_TYPE_NORMAL)
        data = memoryview(f.get_data_and_size())
        if not self.keep_on_card:
            cam.file_delete(path.folder, path.name)
        bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        if bgr is None:
            raise DeviceError(f"DSLR: {path.name} is not a JPEG (set the camera to save JPEG or RAW + JPEG)")
        rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        if rgb.shape[:2] != (self._mode.height, self._mode.width):
            raise DeviceError(f"DSLR: the still is {rgb.shape[1]}×{rgb.shape[0]} but [stills] says "
                              f"{self._mode.width}×{self._mode.height} (set the camera's image size or the config)")
        wb = self._settings.white_balance
        if tuple(wb) != (1.0, 1.0, 1.0):
            rgb = np.clip(rgb * np.asarray(wb, np.float32), 0, 255).astype(np.uint8)
        t = self._clock()
        if self._latest is not None and t <= self._latest.timestamp_s:
            t = self._latest.timestamp_s + 1e-6
        self._index += 1
        frame = Frame(rgb, t, self._index, meta={"mode": self._mode.name, "file": path.name,
                                                 "exposure_ms": self._settings.exposure_ms,
                                                 "gain": self._settings.gain, **self.applied})
        self._latest = frame
        h = self._health
        self._health = CameraHealth("ok", h.message if h.state == "ok" else "DSLR: capturing", h.since_s
                                    if h.state == "ok" else time.time(), h.reconnects + int(h.state == "lost"),
                                    h.frames + 1)
        return frame

"""The virtual microscope: specimen, stage mechanics, optics and sensor on one clock, behind the protocols.

`VirtualMicroscope.stage`, `.camera`, `.endstop` and `.illumination` implement the device protocols. The
`truth_*` methods are ground truth for tests and benchmarks only; nothing in the instrument may call them.
"""

from __future__ import annotations

import threading
import time
from collections import deque

import cv2
import numpy as np

from retroscope.devices.camera_settings import SettingsLock
from retroscope.devices.protocols import CameraHealth, CameraMode, CameraSettings, Frame
from retroscope.sim.clock import Clock, RealClock
from retroscope.sim.config import SimConfig
from retroscope.sim.mechanics import SimEndstop, SimStage
from retroscope.sim.optics import Optics
from retroscope.sim.renderer import Renderer, motion_blur
from retroscope.sim.sensor import Sensor
from retroscope.sim.specimen import TileCache, make_specimen

EXPOSURE_MS_RANGE = (0.01, 2000.0)
GAIN_RANGE = (0.1, 64.0)


class SimIllumination:
    def __init__(self) -> None:
        self._level = 1.0

    @property
    def level(self) -> float:
        return self._level

    def set_level(self, level: float) -> None:
        if not 0.0 <= level <= 1.0:
            raise ValueError(f"illumination level must be in [0, 1] (got {level})")
        self._level = float(level)


class SimCamera(SettingsLock):
    """Frames are rendered on demand for the moment they were exposed; the clock decides which frame is due.

    Frame n ends its exposure at n × period (period = max(1/fps, exposure)); `timestamp_s` is that moment.
    `live_frame(max_width)` is frame n as a live view sees it, the way picamera2's lores stream or a DSLR's live
    view gives it: the same exposure rendered at 1/k of the mode's size, with its own noise.
    """
    exposure_ms_range = EXPOSURE_MS_RANGE
    gain_range = GAIN_RANGE

    def __init__(self, vm: "VirtualMicroscope") -> None:
        self._vm = vm
        cam = vm.cfg.camera
        self._modes = [CameraMode("full", cam.width, cam.height, cam.fps),
                       CameraMode("half", cam.width // 2, cam.height // 2, cam.fps)]
        self._mode = self._modes[0]
        self._settings = CameraSettings(exposure_ms=cam.exposure_ms, gain=cam.gain)
        self._owner: str | None = None
        self._lock = threading.RLock()
        self._guard = self._lock
        self._last: dict[int, tuple[Frame, tuple]] = {}  # per reduction k (1: the frames themselves): frame, key
        self.jpeg_quality = cam.jpeg_quality  # 0: no JPEG round trip
        self._health = CameraHealth("ok", "virtual camera", time.time())

    # --- protocol -----------------------------------------------------------------------------------
    @property
    def modes(self) -> list[CameraMode]:
        return list(self._modes)

    @property
    def mode(self) -> CameraMode:
        return self._mode

    def set_mode(self, name: str) -> None:
        for m in self._modes:
            if m.name == name:
                with self._lock:
                    self._mode = m
                return
        raise ValueError(f"camera mode {name!r} is not one of {[m.name for m in self._modes]}")

    @property
    def binning(self) -> int:
        return 1 if self._mode.name == "full" else 2

    def latest_frame(self) -> Frame:
        with self._lock:
            n = int(np.floor(self._vm.clock.now() / self._period() + 1e-9))
            got = self._plan(n, 1)
        return self._rendered(1, got)

    def live_frame(self, max_width: int) -> Frame:
        """The newest frame rendered at 1/k of the mode's size, k the smallest integer that makes it at most
        `max_width` wide: k² times less work than the frame itself. Its index and timestamp are the frame's;
        its noise is drawn for it (per frame, the same variance per pixel as a full frame's)."""
        w = self._mode.width
        k = max(1, -(-w // max(1, int(max_width))))
        with self._lock:
            n = int(np.floor(self._vm.clock.now() / self._period() + 1e-9))
            got = self._plan(n, k)
        return self._rendered(k, got)

    def snap(self) -> Frame:
        clock = self._vm.clock
        with self._lock:
            period = self._period()
            exp_s = self._settings.exposure_ms / 1000.0
            n = int(np.ceil((clock.now() + exp_s) / period - 1e-9))  # first frame exposed wholly after now
            last = self._last.get(1)
            if last is not None and n <= last[0].index:
                n = last[0].index + 1
        wait = n * period - clock.now()
        if wait > 0:
            clock.sleep(wait)
        with self._lock:
            got = self._plan(n, 1)
        return self._rendered(1, got)

    # --- internals ----------------------------------------------------------------------------------
    def _period(self) -> float:
        return max(1.0 / self._mode.fps, self._settings.exposure_ms / 1000.0)

    def _rendered(self, k: int, got: Frame | tuple) -> Frame:
        """What `_plan` gave: the cached frame, or the frame rendered now. Rendered outside the lock: a snap of
        a job never waits for the live view, nor the live view (at a lower priority, so slower to get the CPU
        back) for a full frame of a job's snap. Two callers may render the same frame: the same pixels (its
        noise is seeded by its index), the newest one kept."""
        if isinstance(got, Frame):
            return got
        frame = self._render(*got)
        with self._lock:
            last = self._last.get(k)
            if last is None or last[0].index <= frame.index:
                self._last[k] = (frame, got[0])
        return frame

    def _plan(self, n: int, k: int) -> Frame | tuple:
        """Under the lock: frame n at 1/k of the mode's size from the cache, or what rendering it takes."""
        s = self.settings  # a copy: the render may run outside the lock
        key = (n, self._mode.name, self._vm.objective, s.exposure_ms, s.gain, tuple(s.white_balance),
               self._vm.illumination.level, self.jpeg_quality, self._vm.state_version)
        last = self._last.get(k)
        if last is not None and last[1] == key:
            return last[0]
        if last is not None and n < last[0].index:
            n = last[0].index  # frames never go back, even when a setting changed mid-period
        w, h = self.resolution
        return key, n, n * self._period(), s, self.binning * k, (w // k, h // k), k, self._mode.name

    def _render(self, key, n, t_end, s, binning, size, k, mode) -> Frame:
        image = self._vm.expose_frame(t_end - s.exposure_ms / 1000.0, t_end, binning, size, s, n, self.jpeg_quality,
                                      stream=k - 1)
        return Frame(image=image, timestamp_s=t_end, index=n,
                     meta={"exposure_ms": s.exposure_ms, "gain": s.gain, "mode": mode})


FRAMES_REMEMBERED = 20_000  # a 50 × 50 scan's tiles and its focus map's frames


class VirtualMicroscope:
    def __init__(self, cfg: SimConfig, clock: Clock | None = None, objective: str | None = None) -> None:
        self.cfg = cfg
        self.clock = clock if clock is not None else RealClock()
        objectives = list(cfg.optics.objectives)
        if objective is not None and objective not in objectives:
            raise ValueError(f"objective {objective!r} is not one of {objectives}")
        self.objective = objective or objectives[0]
        self._objective_version = 0
        self.stage = SimStage(cfg.stage, self.clock, np.random.default_rng([cfg.seed, 1]))
        self.endstop = SimEndstop(self.stage)
        self.illumination = SimIllumination()
        self.specimen = make_specimen(cfg.specimen, cfg.seed)
        self.tiles = TileCache(self.specimen)
        self.optics = Optics(cfg)
        self.renderer = Renderer(self.optics, self.tiles)
        self.sensor = Sensor(cfg, cfg.seed)
        self.camera = SimCamera(self)
        # (end of exposure, true stage x, y, z at mid-exposure) of the last frames (live-view copies aside), so
        # a scorer outside the server can say where a scan's tiles truly were (the /sim/frames route)
        self.frames_truth: deque[tuple[float, float, float, float]] = deque(maxlen=FRAMES_REMEMBERED)

    def set_objective(self, name: str) -> None:
        if name not in self.cfg.optics.objectives:
            raise ValueError(f"objective {name!r} is not one of {list(self.cfg.optics.objectives)}")
        self.objective = name
        self._objective_version += 1

    @property
    def state_version(self) -> tuple[int, int]:
        """Changes a cached frame would not see: an objective change, a hand move (or a benchmark's placing)."""
        return self._objective_version, self.stage.placed_version

    def load_slide(self, specimen: dict) -> None:
        """Another slide on the stage (e.g. `{"kind": "micrometer"}`, keys of `[specimen]`): the stage, optics and
        camera stay as they are. What a user does between the pixel scale and the rest of the chain."""
        self.cfg = self.cfg.with_overrides({"specimen": specimen})
        self.specimen = make_specimen(self.cfg.specimen, self.cfg.seed)
        self.tiles = TileCache(self.specimen)
        self.renderer = Renderer(self.optics, self.tiles)
        self._objective_version += 1  # the next frame shows the new slide

    def expose_frame(self, t0: float, t1: float, binning: int, size: tuple[int, int],
                     settings: CameraSettings, index: int, jpeg_quality: int, stream: int = 0) -> np.ndarray:
        """The frame exposed over simulated time [t0, t1]: optics at mid-exposure, smear, sensor, JPEG.
        `stream` > 0: a live-view copy of frame `index` (its own noise, `Sensor.expose`)."""
        p0 = np.array(self.stage.true_position_um(t0))
        p1 = np.array(self.stage.true_position_um(t1))
        mid = tuple((p0 + p1) / 2)
        if stream == 0:
            self.frames_truth.append((t1, *(float(v) for v in mid)))
        image = self.renderer.render(mid, self.objective, binning, size, scratch=True)
        if self.cfg.camera.motion_blur:
            image = motion_blur(image, self.optics.matrix(self.objective, binning) @ (p1[:2] - p0[:2]))
        image = self.sensor.expose(image, index, settings.exposure_ms, settings.gain, settings.white_balance,
                                   self.illumination.level, stream)
        if jpeg_quality > 0:
            image = jpeg_round_trip(image, jpeg_quality)
        return image

    # --- ground truth (tests and benchmarks only) -------------------------------------------------------
    def truth_report(self) -> dict:
        """The truth a scorer reads (the `/sim/truth` route): the stage's true position and slack, the focus
        there, and the config. For scoring only: never read into a profile, a default or a starting value."""
        x, y, z = self.truth_stage_um()
        sx, sy, sz = self.truth_slack_steps()
        return {"stage_um": {"x": x, "y": y, "z": z}, "slack_steps": {"x": sx, "y": sy, "z": sz},
                "focus_z_um": self.truth_focus_z_um(x, y), "config": self.cfg.model_dump(mode="json")}

    def truth_stage_um(self) -> tuple[float, float, float]:
        return self.stage.true_position_um()

    def truth_slack_steps(self) -> tuple[float, float, float]:
        return self.stage.true_slack_steps()

    def truth_matrix(self, objective: str | None = None, mode: str = "full") -> np.ndarray:
        """True A (px per µm) for an objective and camera mode."""
        return self.optics.matrix(objective or self.objective, 1 if mode == "full" else 2)

    def truth_focus_z_um(self, x_um: float, y_um: float, objective: str | None = None) -> float:
        """Stage z that focuses the section mid-plane at the field centre with the stage at (x, y)."""
        return self.optics.focus_z_um(x_um, y_um, objective or self.objective)

    def truth_render(self, x_um: float, y_um: float, objective: str | None = None, mode: str = "full",
                     z_um: float | None = None) -> np.ndarray:
        """Noise-free render of the field with the stage at (x, y): all in focus, or at stage z `z_um`.

        Transmittance only (no vignetting, lamp colour or sensor), RGB uint8.
        """
        obj = objective or self.objective
        binning = 1 if mode == "full" else 2
        size = self.camera.resolution if mode == self.camera.mode.name else \
            next((m.width, m.height) for m in self.camera.modes if m.name == mode)
        z = 0.0 if z_um is None else z_um
        return self.renderer.render((x_um, y_um, z), obj, binning, size, in_focus=z_um is None)


def jpeg_round_trip(rgb: np.ndarray, quality: int) -> np.ndarray:
    """What an HDMI capture device or MJPEG stream does to a frame."""
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return cv2.cvtColor(cv2.imdecode(buf, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)

"""Device protocols: what the rest of RetroScope may ask of the hardware.

Devices speak motor steps and pixels only. Micrometres, objectives and workflows live above this layer
(`retroscope.motion`, `retroscope.acquisition`). Real drivers and the virtual microscope implement the
same protocols; `tests/conformance.py` holds the checks every implementation must pass.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal, Protocol, runtime_checkable

import numpy as np

Axis = Literal["x", "y", "z"]
AXES: tuple[Axis, ...] = ("x", "y", "z")


class DeviceError(RuntimeError):
    """A device could not do what was asked; the message names the device and the reason."""


class StageTimeout(DeviceError):
    """A stage did not become idle within the allowed time."""


class StepLimitError(DeviceError, ValueError):
    """A move would leave the configured step range; nothing was moved."""


class CameraLockedError(DeviceError):
    """A camera setting was changed while the settings are locked by a running job."""


@dataclass(frozen=True)
class Frame:
    """One camera frame: RGB uint8 `(row, col, 3)`, capture time and a counter that grows by one per frame."""

    image: np.ndarray
    timestamp_s: float  # on the camera's clock: end of exposure
    index: int
    meta: dict = field(default_factory=dict)


@dataclass(frozen=True)
class CameraMode:
    """A sensor readout mode. The pixel scale is per mode, so a mode has a stable name."""

    name: str
    width: int
    height: int
    fps: float


CameraState = Literal["starting", "ok", "lost", "closed"]


@dataclass(frozen=True)
class CameraHealth:
    """Whether frames are coming. `lost`: none for a while (unplugged, the HDMI source off, a read error); the
    camera keeps trying to reconnect and `message` says why it is lost and what it tries."""

    state: CameraState
    message: str = ""
    since_s: float = 0.0  # when this state began (time.time())
    reconnects: int = 0  # times the stream came back after being lost
    frames: int = 0  # frames received since the camera was created


@dataclass
class CameraSettings:
    exposure_ms: float
    gain: float
    white_balance: tuple[float, float, float] = (1.0, 1.0, 1.0)  # multipliers for R, G, B


@runtime_checkable
class Stage(Protocol):
    """A three-axis stepper stage. Positions are the controller's step counters, not the true position."""

    def move_steps(self, dx: int = 0, dy: int = 0, dz: int = 0) -> None:
        """Start a relative move; returns at once. Raises `StepLimitError` before moving if out of range."""

    def position_steps(self) -> tuple[int, int, int]:
        """The controller's step counters (x, y, z)."""

    def is_moving(self) -> bool: ...

    def wait_until_idle(self, timeout_s: float) -> None:
        """Block until the move ends; `StageTimeout` after `timeout_s` (the move keeps going: call stop())."""

    def stop(self) -> None:
        """Abort any move at once; the step counters then say where the motors are."""

    def release(self) -> None:
        """De-energise the coils (the counters are kept; holding torque is lost)."""

    def zero(self) -> None:
        """Set the step counters to (0, 0, 0) without moving."""

    def set_step_range(self, axis: Axis, low: int | None, high: int | None) -> None:
        """The guard: moves that would end outside [low, high] steps are refused (None = unbounded)."""


@runtime_checkable
class Camera(Protocol):
    """A colour camera with a live stream. Frames are RGB uint8."""

    def latest_frame(self) -> Frame:
        """The newest frame available now, without waiting for a new one."""

    def snap(self) -> Frame:
        """A frame whose exposure started after this call (nothing stale)."""

    @property
    def modes(self) -> list[CameraMode]: ...

    @property
    def mode(self) -> CameraMode: ...

    def set_mode(self, name: str) -> None: ...

    @property
    def resolution(self) -> tuple[int, int]:
        """(width, height) of the current mode."""

    @property
    def settings(self) -> CameraSettings: ...

    def set_settings(self, *, exposure_ms: float | None = None, gain: float | None = None,
                     white_balance: tuple[float, float, float] | None = None) -> None:
        """Change settings; `CameraLockedError` while locked, `ValueError` naming the field if out of range."""

    def lock(self, owner: str) -> None:
        """Freeze exposure, gain and white balance for `owner` (a multi-frame job)."""

    def unlock(self, owner: str) -> None: ...

    @property
    def locked_by(self) -> str | None: ...

    @property
    def health(self) -> CameraHealth:
        """Whether frames are coming now; `latest_frame()` of a lost camera is the last one it had."""


@runtime_checkable
class Endstop(Protocol):
    """Limit switches. `triggered(axis)` is True while the switch for that axis is pressed."""

    @property
    def axes(self) -> tuple[Axis, ...]:
        """The axes that have a switch."""

    def triggered(self, axis: Axis) -> bool: ...


@runtime_checkable
class Illumination(Protocol):
    """A dimmable light source; level 0 (off) to 1 (full)."""

    @property
    def level(self) -> float: ...

    def set_level(self, level: float) -> None: ...

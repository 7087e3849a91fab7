"""What every camera does alike with its settings: a requested change checked against the camera's ranges,
the settings lock of the Camera protocol (a job freezes exposure, gain and white balance for a scan), and the
settings, resolution and health it reports."""

from __future__ import annotations

from retroscope.devices.protocols import CameraHealth, CameraLockedError, CameraSettings

WHITE_BALANCE_RANGE = (0.05, 8.0)


def check_settings(exposure_ms: float | None, gain: float | None, white_balance, *,
                   exposure_ms_range: tuple[float, float], gain_range: tuple[float, float],
                   gain_unit: str = "") -> tuple[float, float, float] | None:
    """Refuse values outside the ranges (ValueError naming the setting and its range); the white balance as a
    tuple of three floats (None if not given)."""
    lo, hi = exposure_ms_range
    if exposure_ms is not None and not lo <= exposure_ms <= hi:
        raise ValueError(f"exposure_ms must be in [{lo}, {hi}] (got {exposure_ms})")
    lo, hi = gain_range
    if gain is not None and not lo <= gain <= hi:
        unit = f"{gain_unit}; " if gain_unit else ""
        raise ValueError(f"gain must be in [{lo}, {hi}] ({unit}got {gain})")
    if white_balance is None:
        return None
    wb = tuple(float(v) for v in white_balance)
    lo, hi = WHITE_BALANCE_RANGE
    if len(wb) != 3 or not all(lo <= v <= hi for v in wb):
        raise ValueError(f"white_balance must be three multipliers in [{lo}, {hi}] (got {white_balance})")
    return wb  # type: ignore[return-value]


class SettingsLock:
    """The Camera protocol's settings side: `settings`, `set_settings`, `lock` / `unlock` / `locked_by`,
    `resolution` and `health`. The camera sets `_owner = None`, `_guard` (the lock that also guards its
    settings), `_settings`, `_mode` and `_health` in its `__init__`, declares its `exposure_ms_range` and
    `gain_range`, and reacts to a change in `_settings_changed` (called under `_guard`)."""

    _owner: str | None
    _guard: object
    _settings: object
    _mode: object
    _health: CameraHealth
    exposure_ms_range: tuple[float, float]
    gain_range: tuple[float, float]
    gain_unit: str = ""

    @property
    def resolution(self) -> tuple[int, int]:
        return self._mode.width, self._mode.height  # type: ignore[attr-defined]

    @property
    def settings(self) -> CameraSettings:
        s = self._settings
        return CameraSettings(s.exposure_ms, s.gain, tuple(s.white_balance))  # type: ignore[attr-defined]

    @property
    def health(self) -> CameraHealth:
        return self._health

    def set_settings(self, *, exposure_ms: float | None = None, gain: float | None = None,
                     white_balance: tuple[float, float, float] | None = None) -> None:
        wb = check_settings(exposure_ms, gain, white_balance, exposure_ms_range=self.exposure_ms_range,
                            gain_range=self.gain_range, gain_unit=self.gain_unit)
        with self._guard:  # type: ignore[attr-defined]
            self._check_unlocked()
            s = self._settings
            if exposure_ms is not None:
                s.exposure_ms = float(exposure_ms)  # type: ignore[attr-defined]
            if gain is not None:
                s.gain = float(gain)  # type: ignore[attr-defined]
            if wb is not None:
                s.white_balance = wb  # type: ignore[attr-defined]
            self._settings_changed()

    def _settings_changed(self) -> None:
        """Under `_guard`, after a change: what the camera must do for the next frame to have it."""

    def lock(self, owner: str) -> None:
        with self._guard:  # type: ignore[attr-defined]
            self._check_unlocked(owner)
            self._owner = owner

    def unlock(self, owner: str) -> None:
        with self._guard:  # type: ignore[attr-defined]
            if self._owner == owner:
                self._owner = None

    @property
    def locked_by(self) -> str | None:
        return self._owner

    def _check_unlocked(self, owner: str | None = None) -> None:
        """Call under `_guard` before changing a setting: only the lock's holder (none: nobody) may."""
        if self._owner is not None and self._owner != owner:
            raise CameraLockedError(f"camera settings are locked by {self._owner!r}")

"""What every camera does alike with its settings: a requested change checked against the camera's ranges,
and the settings lock of the Camera protocol (a job freezes exposure, gain and white balance for a scan)."""

from __future__ import annotations

from retroscope.devices.protocols import CameraLockedError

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
    """The Camera protocol's `lock` / `unlock` / `locked_by`. The camera sets `_owner = None` and `_guard`
    (the lock that also guards its settings) in its `__init__`."""

    _owner: str | None
    _guard: object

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

"""The joystick: ADC volts → deflection → jog velocity in µm/s.

- **Centre** per axis, measured at rest (`calibrate`) and persisted in the config dir (`joystick.toml`), so
  a worn potentiometer that rests off-centre does not creep. Deflection is relative to the span from the
  centre to the rail on that side, so an off-centre rest still reaches ±1 at the ends.
- **Deadzone with hysteresis**: a jog starts beyond `deadzone` and stops only below `deadzone_release`; a
  stick resting on the edge of the zone does not chatter between moving and stopped.
- **Curve**: linear, or exponential `(e^(k·u) − 1)/(e^k − 1)` for fine control near the centre.
- **Speed** scales with the objective's field of view: full deflection moves `max_speed_fov_per_s` fields
  per second (the view moves at the same apparent speed at 4x and 40x).
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field

from retroscope.devices.protocols import DeviceError
from retroscope.instrument_config import JoystickConfig
from retroscope.motion.profiles import FORMAT_VERSION, now_iso, to_toml, write_text_atomic

OUT_OF_RANGE_MARGIN_V = 0.15  # beyond the rails by more than this: a short or a floating input


class JoystickError(DeviceError):
    """A reading the joystick cannot give (wiring), or a centre too far off (it was not at rest)."""


class JoystickCalibration(BaseModel):
    model_config = ConfigDict(extra="forbid")
    format_version: int = FORMAT_VERSION
    centre_x_v: float
    centre_y_v: float
    supply_v: float = Field(gt=0)
    when: str = ""
    samples: int = 0


def calibration_path(config_dir: Path) -> Path:
    return Path(config_dir) / "joystick.toml"


def load_calibration(config_dir: Path) -> JoystickCalibration | None:
    p = calibration_path(config_dir)
    if not p.exists():
        return None
    try:
        return JoystickCalibration.model_validate(tomllib.loads(p.read_text(encoding="utf-8")))
    except Exception as exc:
        raise JoystickError(f"joystick calibration {p} is unreadable ({exc}); move it away and calibrate again "
                            "(retroscope inputs calibrate-joystick)") from None


def save_calibration(config_dir: Path, cal: JoystickCalibration) -> Path:
    p = calibration_path(config_dir)
    write_text_atomic(p, to_toml(cal.model_dump(mode="json"), "RetroScope joystick centre (V at rest), written by "
                                                               "`retroscope inputs calibrate-joystick`."))
    return p


def check_reading(axis: str, volts: float, supply_v: float) -> None:
    if not -OUT_OF_RANGE_MARGIN_V <= volts <= supply_v + OUT_OF_RANGE_MARGIN_V:
        raise JoystickError(f"joystick {axis}: reads {volts:.3f} V, outside 0..{supply_v:g} V (the supply): check "
                            "its wiring and [joystick] supply_v / channel_" + axis)


def calibrate_centre(readings: list[tuple[float, float]], cfg: JoystickConfig) -> JoystickCalibration:
    """The resting centre from readings taken with the stick released; refuses a stick that was held."""
    if not readings:
        raise ValueError("calibrate_centre needs readings")
    out = {}
    for i, axis in enumerate(("x", "y")):
        vals = [r[i] for r in readings]
        for v in vals:
            check_reading(axis, v, cfg.supply_v)
        if max(vals) - min(vals) > 0.02 * cfg.supply_v:
            raise JoystickError(f"joystick {axis}: the readings moved by {max(vals) - min(vals):.3f} V while "
                                "calibrating; leave the stick at rest and calibrate again")
        c = sum(vals) / len(vals)
        if abs(c - cfg.supply_v / 2) > cfg.centre_tolerance * cfg.supply_v:
            raise JoystickError(f"joystick {axis}: rests at {c:.3f} V, expected {cfg.supply_v / 2:.2f} V ± "
                                f"{cfg.centre_tolerance * cfg.supply_v:.2f} V (mid-supply); is the stick at rest and "
                                "wired to the right channel?")
        out[axis] = c
    return JoystickCalibration(centre_x_v=out["x"], centre_y_v=out["y"], supply_v=cfg.supply_v, when=now_iso(),
                               samples=len(readings))


def deflection(volts: float, centre_v: float, supply_v: float) -> float:
    """−1..1: relative to the span from the centre to the rail on that side."""
    span = (supply_v - centre_v) if volts >= centre_v else centre_v
    if span <= 0:
        return 0.0
    return max(-1.0, min(1.0, (volts - centre_v) / span))


def shape(u: float, curve: str, expo: float) -> float:
    """0..1 → 0..1 by the response curve."""
    if curve == "linear":
        return u
    return math.expm1(expo * u) / math.expm1(expo)


class AxisShaper:
    """Deadzone with hysteresis, then the curve. Keeps whether this axis is engaged."""

    def __init__(self, cfg: JoystickConfig) -> None:
        self.cfg = cfg
        self.engaged = False

    def __call__(self, d: float) -> float:
        cfg = self.cfg
        a = abs(d)
        if self.engaged and a < cfg.deadzone_release:
            self.engaged = False
        elif not self.engaged and a > cfg.deadzone:
            self.engaged = True
        if not self.engaged:
            return 0.0
        u = max(0.0, (a - cfg.deadzone_release) / (1.0 - cfg.deadzone_release))
        return math.copysign(shape(min(u, 1.0), cfg.curve, cfg.expo), d)


class JoystickMapper:
    """Volts of both axes → jog velocity (µm/s) for a field of view, with the persisted centre."""

    def __init__(self, cfg: JoystickConfig, cal: JoystickCalibration) -> None:
        self.cfg = cfg
        self.cal = cal
        self._sx = AxisShaper(cfg)
        self._sy = AxisShaper(cfg)

    def fractions(self, vx: float, vy: float) -> tuple[float, float]:
        cfg, cal = self.cfg, self.cal
        check_reading("x", vx, cfg.supply_v)
        check_reading("y", vy, cfg.supply_v)
        fx = self._sx(deflection(vx, cal.centre_x_v, cfg.supply_v))
        fy = self._sy(deflection(vy, cal.centre_y_v, cfg.supply_v))
        return (-fx if cfg.invert_x else fx), (-fy if cfg.invert_y else fy)

    def velocity_um_s(self, vx: float, vy: float, fov_um: float | None) -> tuple[float, float]:
        fx, fy = self.fractions(vx, vy)
        full = self.cfg.max_speed_fov_per_s * fov_um if fov_um else self.cfg.uncalibrated_speed_um_s
        return fx * full, fy * full


class AdcJoystick:
    """The two joystick channels of an ADS1115 (volts)."""

    def __init__(self, adc, cfg: JoystickConfig) -> None:
        self.adc = adc
        self.cfg = cfg

    def read_volts(self) -> tuple[float, float]:
        return self.adc.read_volts(self.cfg.channel_x), self.adc.read_volts(self.cfg.channel_y)

    def sample(self, n: int = 16) -> list[tuple[float, float]]:
        return [self.read_volts() for _ in range(n)]


def calibrate_from_config(config_file: Path, config_dir: Path, open_i2c=None) -> tuple[JoystickCalibration, Path]:
    """`retroscope inputs calibrate-joystick`: the ADS1115 of the config's [joystick], 32 readings at rest."""
    from retroscope.devices.ads1115 import ADS1115
    from retroscope.instrument_config import load_hardware_config

    hw = load_hardware_config(config_file)
    if hw.joystick is None:
        raise JoystickError(f"{config_file}: no [joystick] section")
    if open_i2c is None:
        from retroscope.devices.i2c import open_bus as open_i2c
    bus = open_i2c(hw.i2c.bus)
    try:
        j = hw.joystick
        cal = calibrate_centre(AdcJoystick(ADS1115(bus, j.address, pga_v=j.pga_v, data_rate_sps=j.data_rate_sps),
                                           j).sample(32), j)
    finally:
        bus.close()
    return cal, save_calibration(config_dir, cal)

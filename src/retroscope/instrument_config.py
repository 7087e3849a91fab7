"""The hardware configuration file (`retroscope serve --config FILE`, `retroscope doctor --config FILE`).

One TOML file says which devices are fitted and where: the Sangaboard's serial port, the camera, the DSLR,
the I2C bus and addresses of the ADS1115 (joystick) and INA219 (motor supply), the GPIO pins of the
encoder, the buttons and the Z endstop, and the objectives on the nosepiece. A section left out means that
device is not fitted; a section given with no keys takes the documented defaults (docs/raspberry-pi.md has
the wiring table). Validation is strict: an unknown key, a pin that is not a GPIO of the 40-pin header, a
pin used twice or one the I2C bus or the UART needs, an I2C address the chip cannot have — each is one line
naming the key and what is allowed.

Pins are BCM GPIO numbers (`GPIO17` is physical pin 11), as gpiozero numbers them.
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from retroscope.devices.sangaboard import SangaboardConfig
from retroscope.motion.nominal import StandDescription

HEADER_GPIOS = tuple(range(2, 28))  # BCM GPIO 2..27 are on the 40-pin header (0 and 1 are the HAT EEPROM bus)
I2C1_PINS = {2: "I2C1 SDA", 3: "I2C1 SCL"}
UART_PINS = {14: "UART TX", 15: "UART RX"}
ADS1115_ADDRESSES = (0x48, 0x49, 0x4A, 0x4B)  # ADDR pin to GND, VDD, SDA, SCL
INA219_ADDRESSES = tuple(range(0x40, 0x50))  # A0/A1 to GND, VS+, SDA, SCL
ADS1115_PGA_V = (6.144, 4.096, 2.048, 1.024, 0.512, 0.256)
ADS1115_RATES_SPS = (8, 16, 32, 64, 128, 250, 475, 860)
BUTTON_ACTIONS = ("snapshot", "autofocus", "emergency_stop", "objective_next")


class HardwareConfigError(ValueError):
    """The hardware configuration file is missing, not TOML, or has a bad value; the message names the key."""


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


def _gpio(v: int) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or v not in HEADER_GPIOS:
        raise ValueError(f"must be a BCM GPIO number of the 40-pin header, {HEADER_GPIOS[0]}..{HEADER_GPIOS[-1]} "
                         f"(got {v!r})")
    return v


class CameraModeConfig(_Section):
    name: str = Field(min_length=1)
    width: int = Field(gt=0, le=16384)
    height: int = Field(gt=0, le=16384)
    fps: float = Field(gt=0, le=240)


class CameraConfig(_Section):
    """The live camera: a UVC/V4L2 device through OpenCV (an HDMI capture device, a USB camera) or a Pi camera."""

    driver: Literal["opencv", "picamera2"]
    device: int | str = Field(0, description="opencv: /dev/videoN index or a device path (a video file works "
                                             "too: it is read at `fps` and played again at its end)")
    camera_num: int = Field(0, ge=0, description="picamera2: which camera (Picamera2.global_camera_info())")
    fourcc: Literal["MJPG", "YUYV"] = "MJPG"
    width: int = Field(1920, gt=0, le=16384)
    height: int = Field(1080, gt=0, le=16384)
    fps: float = Field(30.0, gt=0, le=240)
    mode_name: str = Field("full", min_length=1, description="the pixel scale is stored per mode name")
    modes: list[CameraModeConfig] = Field(default_factory=list,
                                          description="more modes to switch to (the first is width×height)")
    exposure_ms: float | None = Field(None, gt=0, description="start with manual exposure; None: the device's")
    gain: float | None = Field(None, gt=0, description="start with this gain (device units on UVC)")
    start_timeout_s: float = Field(5.0, gt=0, description="the first frame must come within this at start")
    lost_after_s: float = Field(2.0, gt=0, description="no frame for this long: the camera is reported lost")
    reconnect_min_s: float = Field(0.5, gt=0)
    reconnect_max_s: float = Field(10.0, gt=0)

    def all_modes(self) -> list[CameraModeConfig]:
        first = CameraModeConfig(name=self.mode_name, width=self.width, height=self.height, fps=self.fps)
        names = [first.name] + [m.name for m in self.modes]
        if len(set(names)) != len(names):
            raise ValueError(f"camera mode names must differ (got {names})")
        return [first, *self.modes]

    @model_validator(mode="after")
    def _check(self):
        self.all_modes()
        if self.reconnect_max_s < self.reconnect_min_s:
            raise ValueError("reconnect_max_s must be >= reconnect_min_s")
        return self


class StillsConfig(_Section):
    """Full-resolution stills from a DSLR over USB (gphoto2), beside the live view (its HDMI out)."""

    driver: Literal["gphoto2"] = "gphoto2"
    mode_name: str = Field("still", min_length=1, description="the objective profiles' µm/px key for stills")
    width: int = Field(6000, gt=0, le=20000, description="the still's size as the camera is set to take it")
    height: int = Field(4000, gt=0, le=20000)
    model: str | None = Field(None, description="pick this camera when several are connected")
    keep_on_card: bool = False


class I2CConfig(_Section):
    bus: int = Field(1, ge=0, le=31, description="/dev/i2c-N; 1 is the header's SDA/SCL (GPIO2/3)")


class JoystickConfig(_Section):
    """A two-axis analog joystick on an ADS1115. Deflection → jog velocity in µm/s (see retroscope.inputs)."""

    address: int = Field(0x48, description="ADS1115 I2C address (ADDR to GND: 0x48)")
    channel_x: int = Field(0, ge=0, le=3)
    channel_y: int = Field(1, ge=0, le=3)
    pga_v: float = Field(4.096, description="full-scale range of the ADC, V")
    data_rate_sps: int = 128
    supply_v: float = Field(3.3, gt=0, le=5.5, description="the joystick's potentiometers' supply")
    invert_x: bool = False
    invert_y: bool = False
    deadzone: float = Field(0.08, ge=0, lt=0.5, description="deflection (0..1) at which a jog starts")
    deadzone_release: float = Field(0.05, ge=0, lt=0.5, description="deflection below which it stops again")
    curve: Literal["linear", "exponential"] = "exponential"
    expo: float = Field(3.0, gt=0, le=10, description="exponential curve: v ∝ (e^(k·u) − 1)/(e^k − 1)")
    max_speed_fov_per_s: float = Field(1.0, gt=0, le=10, description="full deflection: fields of view per second")
    uncalibrated_speed_um_s: float = Field(500.0, gt=0, description="full deflection when the objective has "
                                                                    "no pixel scale yet (no field of view)")
    poll_hz: float = Field(20.0, gt=0, le=200)
    centre_tolerance: float = Field(0.2, gt=0, le=0.5, description="the resting reading must lie within "
                                                                   "this share of the supply of its middle")

    @field_validator("address")
    @classmethod
    def _addr(cls, v):
        if v not in ADS1115_ADDRESSES:
            raise ValueError(f"an ADS1115 answers at 0x48, 0x49, 0x4a or 0x4b only (got {v:#04x})")
        return v

    @field_validator("pga_v")
    @classmethod
    def _pga(cls, v):
        if not any(abs(v - p) < 1e-9 for p in ADS1115_PGA_V):
            raise ValueError(f"must be one of the ADS1115's ranges {list(ADS1115_PGA_V)} V (got {v})")
        return v

    @field_validator("data_rate_sps")
    @classmethod
    def _rate(cls, v):
        if v not in ADS1115_RATES_SPS:
            raise ValueError(f"must be one of the ADS1115's rates {list(ADS1115_RATES_SPS)} (got {v})")
        return v

    @model_validator(mode="after")
    def _check(self):
        if self.channel_x == self.channel_y:
            raise ValueError(f"channel_x and channel_y must differ (both {self.channel_x})")
        if self.deadzone_release > self.deadzone:
            raise ValueError(f"deadzone_release ({self.deadzone_release}) must be <= deadzone ({self.deadzone}): "
                             "the hysteresis band lies below the start threshold")
        if self.supply_v > self.pga_v + 1e-9:
            raise ValueError(f"supply_v {self.supply_v} V exceeds the ADC range pga_v {self.pga_v} V: full "
                             "deflection would clip (choose a larger pga_v)")
        return self


class EncoderConfig(_Section):
    """A quadrature rotary encoder for focus: each detent moves z by `step_dof` depths of field."""

    pin_a: int = 5
    pin_b: int = 6
    step_dof: float = Field(0.5, gt=0, le=100)
    invert: bool = False

    @field_validator("pin_a", "pin_b")
    @classmethod
    def _pins(cls, v):
        return _gpio(v)

    @model_validator(mode="after")
    def _check(self):
        if self.pin_a == self.pin_b:
            raise ValueError(f"pin_a and pin_b must differ (both GPIO{self.pin_a})")
        return self


class ButtonsConfig(_Section):
    """Push buttons to ground (internal pull-up): action = GPIO pin. Leave an action out if it has no button."""

    snapshot: int | None = 17
    autofocus: int | None = 27
    emergency_stop: int | None = 22
    objective_next: int | None = 23
    bounce_ms: float = Field(20.0, ge=0, le=500)

    @field_validator(*BUTTON_ACTIONS)
    @classmethod
    def _pin(cls, v):
        return None if v is None else _gpio(v)

    def mapping(self) -> dict[str, int]:
        return {a: getattr(self, a) for a in BUTTON_ACTIONS if getattr(self, a) is not None}


class EndstopConfig(_Section):
    """The Z limit switch, normally closed to ground: pressed (or a broken wire) reads as triggered."""

    z_pin: int = 24
    normally_closed: bool = True

    @field_validator("z_pin")
    @classmethod
    def _pin(cls, v):
        return _gpio(v)


class PowerConfig(_Section):
    """An INA219 on the motor supply: voltage and current in the status; stalled/disconnected motors flagged."""

    address: int = 0x40
    shunt_ohms: float = Field(0.1, gt=0, le=10)
    max_current_a: float = Field(2.0, gt=0, le=20, description="sets the current LSB (max/32768)")
    bus_range_v: Literal[16, 32] = 16
    min_voltage_v: float = Field(4.5, ge=0, description="below this while powered: under-voltage")
    idle_current_ma: float = Field(40.0, ge=0, description="more than this while idle: motors energised")
    disconnected_below_ma: float = Field(60.0, ge=0, description="less than this while moving: a motor is "
                                                                 "disconnected (or the supply is off)")
    stalled_above_ma: float = Field(1200.0, gt=0, description="more than this while moving: stalled or jammed")
    poll_hz: float = Field(4.0, gt=0, le=100)

    @field_validator("address")
    @classmethod
    def _addr(cls, v):
        if v not in INA219_ADDRESSES:
            raise ValueError(f"an INA219 answers at 0x40..0x4f only (got {v:#04x})")
        return v

    @model_validator(mode="after")
    def _check(self):
        if not self.disconnected_below_ma < self.stalled_above_ma:
            raise ValueError("disconnected_below_ma must be < stalled_above_ma")
        if self.max_current_a * self.shunt_ohms > 0.32:
            raise ValueError(f"max_current_a × shunt_ohms = {self.max_current_a * self.shunt_ohms:.3f} V exceeds "
                             "the INA219's largest shunt range 0.32 V (use a smaller shunt or max_current_a)")
        return self


class NosepieceConfig(_Section):
    objectives: list[str] = Field(min_length=1, description="the objectives on the nosepiece, in turret order")
    active: str | None = Field(None, description="the one in use at start (default: the first)")
    detect_changes: bool = Field(True, description="watch the live image for a turned nosepiece (a brightness "
                                                   "dip, then another scale) and offer to switch the profile")

    @model_validator(mode="after")
    def _check(self):
        if len(set(self.objectives)) != len(self.objectives):
            raise ValueError(f"objectives must differ (got {self.objectives})")
        if self.active is not None and self.active not in self.objectives:
            raise ValueError(f"active {self.active!r} is not one of objectives {self.objectives}")
        return self


class HardwareConfig(_Section):
    sangaboard: SangaboardConfig
    camera: CameraConfig
    stills: StillsConfig | None = None
    i2c: I2CConfig = I2CConfig()
    joystick: JoystickConfig | None = None
    encoder: EncoderConfig | None = None
    buttons: ButtonsConfig | None = None
    endstop: EndstopConfig | None = None
    power: PowerConfig | None = None
    nosepiece: NosepieceConfig = NosepieceConfig(objectives=["4x", "10x", "40x"])
    stand: StandDescription | None = Field(None, description="what the stand says before calibrating (engraved "
                                           "objectives, camera pitch and relay, travel per knob turn, gears, motor "
                                           "steps per turn, a stated backlash): the nominal profiles "
                                           "(retroscope.motion.nominal)")

    @model_validator(mode="after")
    def _stand_objectives(self):
        if self.stand is not None:
            missing = [o for o in self.nosepiece.objectives if o not in self.stand.objectives]
            if missing:
                raise ValueError(f"stand.objectives: no engraved magnification/NA for {missing} (the nosepiece "
                                 f"has {self.nosepiece.objectives})")
        return self

    @model_validator(mode="after")
    def _pins_and_addresses(self):
        uses: dict[int, str] = {}
        i2c_used = self.joystick is not None or self.power is not None

        def claim(pin: int, who: str) -> None:
            if pin in uses:
                raise ValueError(f"GPIO{pin} is given to both {uses[pin]} and {who}")
            if i2c_used and self.i2c.bus == 1 and pin in I2C1_PINS:
                raise ValueError(f"{who}: GPIO{pin} is {I2C1_PINS[pin]}, needed by the I2C bus of the "
                                 "joystick/power sensor")
            if pin in UART_PINS and self.sangaboard.port in ("/dev/serial0", "/dev/ttyAMA0", "/dev/ttyS0"):
                raise ValueError(f"{who}: GPIO{pin} is {UART_PINS[pin]}, needed by the Sangaboard on "
                                 f"{self.sangaboard.port}")
            uses[pin] = who

        if self.encoder is not None:
            claim(self.encoder.pin_a, "encoder.pin_a")
            claim(self.encoder.pin_b, "encoder.pin_b")
        if self.buttons is not None:
            for action, pin in self.buttons.mapping().items():
                claim(pin, f"buttons.{action}")
        if self.endstop is not None:
            claim(self.endstop.z_pin, "endstop.z_pin")
        if self.joystick is not None and self.power is not None and self.joystick.address == self.power.address:
            raise ValueError(f"joystick.address and power.address are both {self.power.address:#04x}")
        return self

    def gpio_pins(self) -> dict[str, int]:
        """Every configured GPIO pin by what uses it (for doctor and the wiring check)."""
        out: dict[str, int] = {}
        if self.encoder is not None:
            out["encoder.pin_a"], out["encoder.pin_b"] = self.encoder.pin_a, self.encoder.pin_b
        if self.buttons is not None:
            out.update({f"buttons.{a}": p for a, p in self.buttons.mapping().items()})
        if self.endstop is not None:
            out["endstop.z_pin"] = self.endstop.z_pin
        return out


def format_validation_error(exc: ValidationError, source: str) -> str:
    lines = []
    for e in exc.errors():
        key = ".".join(str(p) for p in e["loc"]) or "(top level)"
        msg = str(e["msg"]).removeprefix("Value error, ")
        lines.append(f"{source}: {key}: {msg}")
    return "\n".join(lines)


def parse_hardware_config(data: dict, source: str = "config") -> HardwareConfig:
    try:
        return HardwareConfig.model_validate(data)
    except ValidationError as exc:
        raise HardwareConfigError(format_validation_error(exc, source)) from None


def load_hardware_config(path: str | Path) -> HardwareConfig:
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise HardwareConfigError(f"{path}: no such file") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise HardwareConfigError(f"{path}: not valid TOML ({exc})") from None
    return parse_hardware_config(data, str(path))

"""The hardware configuration: strict validation with one line per bad key, and the shipped example file
(deploy/hardware.example.toml) documents exactly the defaults."""

from __future__ import annotations

from pathlib import Path

import pytest

from retroscope.instrument_config import (
    ButtonsConfig, CameraConfig, EncoderConfig, EndstopConfig, HardwareConfigError, JoystickConfig, PowerConfig,
    load_hardware_config, parse_hardware_config,
)

ROOT = Path(__file__).resolve().parents[1]
BASE = {"sangaboard": {"port": "/dev/ttyACM0"}, "camera": {"driver": "opencv"}}


def cfg(**sections):
    return parse_hardware_config({**BASE, **sections}, "hw.toml")


def test_example_file_states_the_defaults():
    c = load_hardware_config(ROOT / "deploy" / "hardware.example.toml")
    assert c.joystick == JoystickConfig()
    assert c.encoder == EncoderConfig()
    assert c.buttons == ButtonsConfig()
    assert c.endstop == EndstopConfig()
    assert c.power == PowerConfig()
    assert c.camera == CameraConfig(driver="opencv")
    assert c.stills is None


@pytest.mark.parametrize("sections,message", [
    ({"encoder": {"pin_a": 28}}, "encoder.pin_a: must be a BCM GPIO number of the 40-pin header, 2..27 (got 28)"),
    ({"encoder": {"pin_a": 7, "pin_b": 7}}, "pin_a and pin_b must differ (both GPIO7)"),
    ({"buttons": {"snapshot": 24}, "endstop": {}}, "GPIO24 is given to both buttons.snapshot and endstop.z_pin"),
    ({"buttons": {"autofocus": 3}, "power": {}}, "buttons.autofocus: GPIO3 is I2C1 SCL"),
    ({"sangaboard": {"port": "/dev/serial0"}, "encoder": {"pin_a": 14}}, "GPIO14 is UART TX, needed by the Sangaboard"),
    ({"joystick": {"address": 0x40}}, "joystick.address: an ADS1115 answers at 0x48, 0x49, 0x4a or 0x4b only"),
    ({"power": {"address": 0x60}}, "power.address: an INA219 answers at 0x40..0x4f only (got 0x60)"),
    ({"joystick": {"address": 0x48}, "power": {"address": 0x48}}, "joystick.address and power.address are both 0x48"),
    ({"joystick": {"pga_v": 2.048}}, "supply_v 3.3 V exceeds the ADC range pga_v 2.048 V"),
    ({"joystick": {"channel_x": 1}}, "channel_x and channel_y must differ"),
    ({"joystick": {"deadzone": 0.05, "deadzone_release": 0.1}}, "deadzone_release (0.1) must be <= deadzone"),
    ({"power": {"shunt_ohms": 0.5}}, "exceeds the INA219's largest shunt range 0.32 V"),
    ({"camera": {"driver": "opencv", "fourcc": "H264"}}, "camera.fourcc"),
    ({"camera": {"driver": "opencv", "colour": 1}}, "camera.colour: Extra inputs are not permitted"),
    ({"nosepiece": {"objectives": ["4x"], "active": "10x"}}, "active '10x' is not one of objectives"),
])
def test_bad_values_are_named(sections, message):
    with pytest.raises(HardwareConfigError) as ei:
        cfg(**sections)
    assert message in str(ei.value)
    assert str(ei.value).startswith("hw.toml: ")


def test_missing_required_sections():
    with pytest.raises(HardwareConfigError, match="camera: Field required"):
        parse_hardware_config({"sangaboard": {"port": "/dev/ttyACM0"}}, "hw.toml")


def test_files(tmp_path):
    with pytest.raises(HardwareConfigError, match="no such file"):
        load_hardware_config(tmp_path / "none.toml")
    (tmp_path / "bad.toml").write_text("[camera\n", encoding="utf-8")
    with pytest.raises(HardwareConfigError, match="not valid TOML"):
        load_hardware_config(tmp_path / "bad.toml")

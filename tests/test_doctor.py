"""`retroscope doctor`: on this machine (no hardware) every device is "not found" with its reason; with the
emulator, a video file, the fake I2C chips and MockFactory pins every device is found."""

from __future__ import annotations

import re

import pytest
from typer.testing import CliRunner

from fake_i2c import FakeADS1115, FakeINA219, FakeSMBus
from retroscope.cli import app
from retroscope.doctor import format_report, run_checks
from sangaboard_fixtures import bench  # noqa: F401
from video_source import write_video

gpiozero = pytest.importorskip("gpiozero")
from gpiozero.pins.mock import MockFactory  # noqa: E402


def config(tmp_path, port, video, extra: str = "") -> str:
    path = tmp_path / "hardware.toml"
    path.write_text(f"""
[sangaboard]
port = "{port}"
[camera]
driver = "opencv"
device = "{video}"
width = 160
height = 120
[i2c]
bus = 31
[joystick]
[power]
[encoder]
[buttons]
[endstop]
{extra}
""", encoding="utf-8")
    return str(path)


def test_doctor_on_this_machine_reports_every_device_not_found(tmp_path):
    cfg = config(tmp_path, tmp_path / "ttyACM0", tmp_path / "video0")
    r = CliRunner().invoke(app, ["doctor", "--config", cfg, "--config-dir", str(tmp_path / "c"),
                                 "--data-dir", str(tmp_path / "d")])
    out = r.output
    assert r.exit_code == 1, out
    status = {m.group(2).strip(): m.group(1) for m in re.finditer(r"^(found|NOT FOUND)\s+(\S.*?)\s{2,}", out, re.M)}
    assert status["config"] == "found"
    assert status["disk space"] == "found"
    for item in ("serial port", "camera", "I2C bus", "joystick (ADS1115)", "power sensor (INA219)"):
        assert status[item] == "NOT FOUND", out
    assert "ttyACM0" in out and "no such device" in out
    assert "video0: not found" in out or "not found (is the camera plugged in?)" in out
    assert "/dev/i2c-31 does not exist" in out and "raspi-config nonint do_i2c 0" in out
    assert "GPIO" in status and status["GPIO"] == "NOT FOUND"  # not a Raspberry Pi: no pin factory loads
    assert "why:" in out and "fix:" in out
    assert re.search(r"\d+ of \d+ not found", out)


def test_doctor_without_a_config_checks_the_defaults(tmp_path):
    r = CliRunner().invoke(app, ["doctor", "--config-dir", str(tmp_path / "c"), "--data-dir", str(tmp_path / "d")])
    assert r.exit_code == 1
    assert re.search(r"NOT FOUND\s+config", r.output) and "hardware.example.toml" in r.output
    assert "/dev/ttyACM0" in r.output and "/dev/video0" in r.output


def test_doctor_names_bad_keys(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('[sangaboard]\nport = "/dev/x"\n[camera]\ndriver = "opencv"\n[joystick]\naddress = 0x50\n',
                   encoding="utf-8")
    checks = run_checks(bad, config_dir=tmp_path, data_dir=tmp_path)
    c = checks[0]
    assert c.item == "config" and not c.ok
    assert "joystick.address: an ADS1115 answers at 0x48, 0x49, 0x4a or 0x4b only (got 0x50)" in c.reason


def test_doctor_finds_everything_when_it_is_there(tmp_path, bench):  # noqa: F811
    em = bench.emulator(speed=20)
    video = tmp_path / "cam.avi"
    write_video(video, 60)
    bus = FakeSMBus(31)
    joy = bus.attach(0x48, FakeADS1115())
    joy.volts[:2] = [1.64, 1.66]
    ina = bus.attach(0x40, FakeINA219(0.1))
    ina.bus_voltage_v, ina.current_a = 5.1, 0.05
    pins = MockFactory()
    cfg = config(tmp_path, em.path, video)


    def open_i2c(n):  # a fresh handle on the same bus each time, as opening /dev/i2c-N gives
        b = FakeSMBus(n)
        b.chips = bus.chips
        return b

    # the NC switch holds its pin low: a mock pin that a wire pulls to ground whenever it is (re)configured
    pin24 = pins.pin(24)
    orig = pin24._set_pull
    pin24._set_pull = lambda value: (orig(value), pin24.drive_low())
    checks = run_checks(cfg, config_dir=tmp_path, data_dir=tmp_path, open_i2c=open_i2c, pin_factory=pins)
    report = format_report(checks)
    assert all(c.ok for c in checks), report
    by = {c.item: c for c in checks}
    assert "Sangaboard Firmware v1." in by["serial port"].found
    assert "160×120 frames" in by["camera"].found
    assert "x 1.640 V, y 1.660 V" in by["joystick (ADS1115)"].found
    assert "5.10 V" in by["power sensor (INA219)"].found
    assert by["GPIO endstop.z_pin"].found == "GPIO24: low"
    assert report.endswith("all found")
    # a broken endstop wire: nothing holds the pin low
    pin24._set_pull = orig
    checks = run_checks(cfg, config_dir=tmp_path, data_dir=tmp_path, open_i2c=open_i2c, pin_factory=pins)
    bad = [c for c in checks if not c.ok]
    assert [c.item for c in bad] == ["GPIO endstop.z_pin"] and "broken wire" in bad[0].reason
    # the ADS1115 unplugged
    del bus.chips[0x48]
    checks = run_checks(cfg, config_dir=tmp_path, data_dir=tmp_path, open_i2c=open_i2c, pin_factory=pins)
    j = next(c for c in checks if c.item == "joystick (ADS1115)")
    assert not j.ok and "ADS1115 at I2C address 0x48" in j.reason and "i2cdetect -y 31" in j.fix
    pins.close()

"""`retroscope doctor`: is every configured device there, and if not, why and what to do.

Each check opens the device the way `retroscope serve --config` does (the same drivers, so the same
messages) and lets it go again: the Sangaboard (port, firmware version), the live camera (a frame of the
configured size), the DSLR, the I2C bus and each chip at its address, the GPIO pins (and the endstop's
state), the disk, and the configuration file itself. Stop the server first (`sudo systemctl stop
retroscope`): a device the server holds is busy for the doctor.

Without `--config` the file is looked for in the usual places; if there is none, the documented defaults
(docs/raspberry-pi.md) are checked, so a fresh Pi still gets a full report.
"""

from __future__ import annotations

import logging
import os
import shutil
import tempfile
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

from retroscope.devices.protocols import DeviceError
from retroscope.instrument_config import HardwareConfig, HardwareConfigError, load_hardware_config

SYSTEM_CONFIG = Path("/etc/retroscope/hardware.toml")
MIN_FREE_GB = 2.0  # a 20x20 scan with its pyramid is ~1 GB


@dataclass
class Check:
    item: str
    ok: bool
    found: str  # what was found (ok) or what was looked for (not ok)
    reason: str = ""  # why it is not found
    fix: str = ""  # what to do about it


def default_config_paths(config_dir: Path) -> list[Path]:
    return [Path(config_dir) / "hardware.toml", SYSTEM_CONFIG]


def default_hardware_config() -> HardwareConfig:
    """Every device of the prototype at its documented default (docs/raspberry-pi.md's wiring table)."""
    return HardwareConfig.model_validate({"sangaboard": {"port": "/dev/ttyACM0"}, "camera": {"driver": "opencv"},
                                          "joystick": {}, "encoder": {}, "buttons": {}, "endstop": {}, "power": {}})


def check_config(config_file: Path | None, config_dir: Path) -> tuple[Check, HardwareConfig]:
    if config_file is None:
        found = next((p for p in default_config_paths(config_dir) if p.exists()), None)
        if found is None:
            where = " or ".join(str(p) for p in default_config_paths(config_dir))
            return (Check("config", False, where, "no hardware configuration file",
                          "copy deploy/hardware.example.toml to /etc/retroscope/hardware.toml and edit it "
                          "(the devices below are checked at their default pins and addresses)"),
                    default_hardware_config())
        config_file = found
    try:
        cfg = load_hardware_config(config_file)
    except HardwareConfigError as exc:
        return (Check("config", False, str(config_file), str(exc),
                      "fix the keys named (docs/raspberry-pi.md lists each key, its default and what it allows); "
                      "the devices below are checked at their defaults"), default_hardware_config())
    fitted = [k for k in ("stills", "joystick", "encoder", "buttons", "endstop", "power") if getattr(cfg, k)]
    return Check("config", True, f"{config_file}: valid (Sangaboard, {cfg.camera.driver} camera"
                 + "".join(f", {k}" for k in fitted) + ")"), cfg


def check_serial(cfg: HardwareConfig) -> Check:
    from retroscope.devices.sangaboard import SangaboardStage

    port = cfg.sangaboard.port
    if not Path(port).exists():
        fix = "plug the Sangaboard in (USB) and power it; `ls /dev/ttyACM* /dev/serial*` shows what is there"
        if port in ("/dev/serial0", "/dev/ttyAMA0", "/dev/ttyS0"):
            fix = "enable the UART: sudo raspi-config nonint do_serial_hw 0 && sudo raspi-config nonint " \
                  "do_serial_cons 1, then reboot"
        return Check("serial port", False, port, "no such device", fix)
    if not os.access(port, os.R_OK | os.W_OK):
        return Check("serial port", False, port, "no permission to open it",
                     "sudo adduser $USER dialout, then log in again")
    with tempfile.TemporaryDirectory() as tmp:  # the doctor must not touch the server's persisted position
        sb = cfg.sangaboard.model_copy(update={"state_path": Path(tmp) / "state.json",
                                               "connect_timeout_s": min(cfg.sangaboard.connect_timeout_s, 3.0)})
        try:
            stage = SangaboardStage(sb)
        except DeviceError as exc:
            return Check("serial port", False, port, str(exc),
                         "check the board runs Sangaboard firmware v1.0.x or v0.5.x, and that no other program "
                         "(retroscope serve: sudo systemctl stop retroscope) holds the port")
        try:
            fw = stage.firmware.text if stage.firmware else "?"
        finally:
            stage.close()
    return Check("serial port", True, f"{port}: {fw}")


def check_camera(cfg: HardwareConfig) -> Check:
    from retroscope.devices.protocols import CameraMode

    c = cfg.camera
    modes = [CameraMode(m.name, m.width, m.height, m.fps) for m in c.all_modes()]
    if c.driver == "opencv":
        from retroscope.devices.cameras.opencv import OpenCVCamera

        cam = OpenCVCamera(c.device, modes, fourcc=c.fourcc, reconnect_min_s=60, reconnect_max_s=60)
        what = cam.name
        fix = ("plug the capture device / camera in; `v4l2-ctl --list-devices` lists them; set [camera] device, "
               "and width/height to what the source sends (`v4l2-ctl -d DEV --list-formats-ext`)")
    else:
        from retroscope.devices.cameras.pi_camera import PiCamera

        cam = PiCamera(c.camera_num, modes, reconnect_min_s=60, reconnect_max_s=60)
        what = f"Pi camera {c.camera_num}"
        fix = "check the ribbon cable; `rpicam-hello --list-cameras` lists what libcamera sees"
    cam.start()
    try:
        deadline = time.monotonic() + min(c.start_timeout_s, 5.0)
        while cam.health.state == "starting" and time.monotonic() < deadline:
            time.sleep(0.02)
        if cam.health.state == "lost":  # the first attempt failed: that is the answer
            return Check("camera", False, what, cam.health.message.removeprefix(f"camera {cam.name}: "), fix)
        cam.wait_first_frame(max(0.1, deadline - time.monotonic()))
        f = cam.latest_frame()
        return Check("camera", True, f"{what}: {f.image.shape[1]}×{f.image.shape[0]} frames")
    except DeviceError as exc:
        return Check("camera", False, what, str(exc), fix)
    finally:
        cam.close()


def check_stills(cfg: HardwareConfig) -> Check:
    from retroscope.devices.cameras.dslr import DslrCamera
    from retroscope.devices.protocols import CameraMode

    st = cfg.stills
    cam = DslrCamera(CameraMode(st.mode_name, st.width, st.height, 0.2), model=st.model)
    try:
        cam.open()
        return Check("DSLR", True, cam.health.message)
    except DeviceError as exc:
        return Check("DSLR", False, st.model or "gphoto2 camera", str(exc),
                     "switch the camera on, USB in PTP mode; `gphoto2 --auto-detect` lists it; close any desktop "
                     "photo import that holds it")
    finally:
        cam.close()


def check_i2c(cfg: HardwareConfig, open_i2c) -> list[Check]:
    if cfg.joystick is None and cfg.power is None:
        return []
    try:
        bus = open_i2c(cfg.i2c.bus)
    except DeviceError as exc:
        reason = str(exc).removeprefix("I2C: ")
        out = [Check("I2C bus", False, f"/dev/i2c-{cfg.i2c.bus}", reason,
                     "sudo raspi-config nonint do_i2c 0, then reboot; the user in group i2c")]
        if cfg.joystick is not None:
            out.append(Check("joystick (ADS1115)", False, f"{cfg.joystick.address:#04x}", "no I2C bus",
                             "see the I2C bus above"))
        if cfg.power is not None:
            out.append(Check("power sensor (INA219)", False, f"{cfg.power.address:#04x}", "no I2C bus",
                             "see the I2C bus above"))
        return out
    out = [Check("I2C bus", True, f"/dev/i2c-{cfg.i2c.bus}")]
    fix_addr = "check SDA/SCL/VCC/GND and the address pins (`i2cdetect -y {bus}` shows who answers)"
    try:
        if cfg.joystick is not None:
            from retroscope.devices.ads1115 import ADS1115
            from retroscope.inputs.joystick import AdcJoystick, check_reading

            j = cfg.joystick
            where = f"{j.address:#04x} on /dev/i2c-{cfg.i2c.bus}"
            try:
                adc = ADS1115(bus, j.address, pga_v=j.pga_v, data_rate_sps=j.data_rate_sps)
                adc.probe()
                vx, vy = AdcJoystick(adc, j).read_volts()
                try:
                    check_reading("x", vx, j.supply_v)
                    check_reading("y", vy, j.supply_v)
                    out.append(Check("joystick (ADS1115)", True, f"{where}: x {vx:.3f} V, y {vy:.3f} V"))
                except DeviceError as exc:
                    out.append(Check("joystick (ADS1115)", False, where, str(exc),
                                     "check the joystick's wiring to AIN" f"{j.channel_x}/AIN{j.channel_y}"))
            except DeviceError as exc:
                out.append(Check("joystick (ADS1115)", False, where, str(exc), fix_addr.format(bus=cfg.i2c.bus)))
        if cfg.power is not None:
            from retroscope.devices.ina219 import INA219

            p = cfg.power
            where = f"{p.address:#04x} on /dev/i2c-{cfg.i2c.bus}"
            try:
                r = INA219(bus, p.address, shunt_ohms=p.shunt_ohms, max_current_a=p.max_current_a,
                           bus_range_v=p.bus_range_v).read()
                ok = r.bus_voltage_v >= p.min_voltage_v
                out.append(Check("power sensor (INA219)", ok, f"{where}: {r.bus_voltage_v:.2f} V, {r.current_ma:.0f} mA",
                                 "" if ok else f"motor supply below {p.min_voltage_v:g} V",
                                 "" if ok else "plug in / switch on the motor supply"))
            except DeviceError as exc:
                out.append(Check("power sensor (INA219)", False, where, str(exc), fix_addr.format(bus=cfg.i2c.bus)))
    finally:
        bus.close()
    return out


def check_gpio(cfg: HardwareConfig, pin_factory=None) -> list[Check]:
    pins = cfg.gpio_pins()
    if not pins:
        return []
    try:
        import gpiozero
    except ImportError:
        return [Check("GPIO", False, ", ".join(f"GPIO{p}" for p in pins.values()), "gpiozero is not installed",
                      "pip install 'retroscope[pi]' (or sudo apt install python3-gpiozero python3-lgpio)")]
    out = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # gpiozero warns about each pin factory it falls back from
        for who, pin in pins.items():
            try:
                dev = gpiozero.DigitalInputDevice(pin, pull_up=True, pin_factory=pin_factory)
            except gpiozero.BadPinFactory as exc:  # no GPIO at all: one line for every pin
                return [Check("GPIO", False, ", ".join(f"GPIO{p} ({w})" for w, p in pins.items()),
                              f"no GPIO access ({exc})", "on a Raspberry Pi: sudo apt install python3-lgpio and a "
                              "venv made with --system-site-packages; the user in group gpio")]
            except Exception as exc:
                out.append(Check(f"GPIO {who}", False, f"GPIO{pin}", f"{type(exc).__name__}: {exc}",
                                 "another program holds the pin, or it is not a GPIO of this board"))
                continue
            try:
                low = bool(dev.is_active)
            finally:
                dev.close()
            if who == "endstop.z_pin" and cfg.endstop.normally_closed and not low:
                out.append(Check(f"GPIO {who}", False, f"GPIO{pin}", "the normally-closed Z switch reads open: "
                                 "pressed, or a broken wire", "release the switch or check its wiring to ground"))
            else:
                state = "low" if low else "high"
                out.append(Check(f"GPIO {who}", True, f"GPIO{pin}: {state}"))
    return out


def check_disk(data_dir: Path, min_free_gb: float = MIN_FREE_GB) -> Check:
    p = Path(data_dir)
    while not p.exists() and p != p.parent:
        p = p.parent
    free = shutil.disk_usage(p).free / 1e9
    if free < min_free_gb:
        return Check("disk space", False, f"{data_dir}: {free:.1f} GB free", f"less than {min_free_gb:g} GB free",
                     "free space or point --data-dir at a larger disk")
    return Check("disk space", True, f"{data_dir}: {free:.1f} GB free")


def run_checks(config_file: Path | None, *, config_dir: Path, data_dir: Path, open_i2c=None,
               pin_factory=None) -> list[Check]:
    if open_i2c is None:
        from retroscope.devices.i2c import open_bus as open_i2c
    try:
        import cv2

        cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_ERROR)  # OpenCV's own V4L2 warnings
    except Exception:
        pass
    quiet = logging.getLogger("retroscope")
    level = quiet.level
    quiet.setLevel(logging.CRITICAL)  # the checks' results say it all; no driver warnings in between
    try:
        cfg_check, cfg = check_config(config_file, Path(config_dir))
        checks = [cfg_check, check_serial(cfg), check_camera(cfg)]
        if cfg.stills is not None:
            checks.append(check_stills(cfg))
        checks += check_i2c(cfg, open_i2c)
        checks += check_gpio(cfg, pin_factory)
        checks.append(check_disk(Path(data_dir)))
    finally:
        quiet.setLevel(level)
    return checks


def format_report(checks: list[Check]) -> str:
    lines = []
    width = max(len(c.item) for c in checks)
    for c in checks:
        status = "found    " if c.ok else "NOT FOUND"
        lines.append(f"{status}  {c.item:<{width}}  {c.found}")
        if not c.ok:
            if c.reason:
                for i, r in enumerate(c.reason.splitlines()):
                    lines.append(f"{'':9}  {'':<{width}}  {'why:' if i == 0 else '    '} {r}")
            if c.fix:
                lines.append(f"{'':9}  {'':<{width}}  fix: {c.fix}")
    bad = sum(not c.ok for c in checks)
    lines.append("")
    lines.append("all found" if not bad else f"{bad} of {len(checks)} not found")
    return "\n".join(lines)

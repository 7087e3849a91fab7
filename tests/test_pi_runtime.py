"""`retroscope serve --config FILE` builds the real instrument: the Sangaboard driver (on the firmware emulator's
pty), the OpenCV camera (a video file), the ADS1115 joystick and INA219 (fake I2C bus with the chips'
registers), encoder, buttons and the NC endstop (gpiozero's MockFactory). Missing or wrong hardware stops the
start with a message naming the device."""

from __future__ import annotations

import time

import pytest

from fake_i2c import FakeADS1115, FakeINA219, FakeSMBus
from retroscope.server.runtime import ServerError, build_runtime
from sangaboard_fixtures import bench  # noqa: F401
from test_cameras import fake_gphoto2  # noqa: F401
from video_source import write_video

gpiozero = pytest.importorskip("gpiozero")
from gpiozero.pins.mock import MockFactory  # noqa: E402


@pytest.fixture
def pins(monkeypatch):
    factory = MockFactory()
    monkeypatch.setattr(gpiozero.Device, "pin_factory", factory)
    yield factory
    factory.close()


@pytest.fixture
def i2c(monkeypatch):
    bus = FakeSMBus(1)
    joy = bus.attach(0x48, FakeADS1115())
    joy.volts[:2] = [1.65, 1.65]
    power = bus.attach(0x40, FakeINA219(0.1))
    power.bus_voltage_v, power.current_a = 5.05, 0.03
    import retroscope.devices.i2c as i2c_mod

    monkeypatch.setattr(i2c_mod, "open_bus", lambda n: bus if n == 1 else (_ for _ in ()).throw(OSError(n)))
    return bus, joy, power


def write_config(tmp_path, port, video, **sections) -> str:
    text = f"""
[sangaboard]
port = "{port}"
state_path = "{tmp_path / 'sb-state.json'}"
reply_timeout_s = 0.3
connect_timeout_s = 1.0

[camera]
driver = "opencv"
device = "{video}"
width = 160
height = 120
fps = 30
reconnect_min_s = 0.05
reconnect_max_s = 0.2

[joystick]
[encoder]
[buttons]
[endstop]
[power]

[nosepiece]
objectives = ["4x", "10x"]
"""
    for name, body in sections.items():
        text += f"\n[{name}]\n{body}\n"
    path = tmp_path / "hardware.toml"
    path.write_text(text, encoding="utf-8")
    return str(path)


def wait_for(cond, timeout=5.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.02)
    return False


def test_hardware_runtime_with_every_device(tmp_path, bench, pins, i2c):  # noqa: F811
    bus, joy, power = i2c
    em = bench.emulator(speed=20)
    video = tmp_path / "cam.avi"
    write_video(video, 300)
    cfg = write_config(tmp_path, em.path, video)
    rt = build_runtime(sim=False, config_file=cfg, config_dir=tmp_path / "cfg", data_dir=tmp_path / "data")
    try:
        assert rt.inst.endstop.triggered("z") is True  # nothing holds the pin low yet: as a broken wire
        pins.pin(24).drive_low()  # the NC Z switch closed at rest
        rt.motion.confirm_position()  # a first start: nothing persisted yet (on the Pi: home z)
        st = rt.status()
        assert st["mode"] == "hardware"
        assert st["camera"]["state"] == "ok"
        assert st["power"]["state"] == "ok" and st["power"]["voltage_v"] == pytest.approx(5.05, abs=0.005)
        assert set(st["inputs"]) >= {"joystick", "encoder", "buttons"}
        assert st["objective_suggestion"] is None and rt.settings.objective_watch is not None
        assert (tmp_path / "cfg" / "joystick.toml").exists()  # centre measured at start and persisted
        assert rt.inst.endstop.triggered("z") is False
        # the joystick jogs the stage through the server's jog (the panel is client "panel")
        x0 = rt.inst.stage.position_steps()[0]
        joy.volts[0] = 3.3
        assert wait_for(lambda: rt.inst.stage.position_steps()[0] > x0 + 20)
        joy.volts[0] = 1.65
        assert wait_for(lambda: rt.control.jogger.velocity_um_s == (0.0, 0.0, 0.0))
        rt.inst.stage.wait_until_idle(5)
        # one encoder detent: z moves by 0.5 DOF of the 4x objective (NA 0.10: 27.5 µm)
        z0 = rt.inst.stage.position_steps()[2]
        a, b = pins.pin(5), pins.pin(6)
        a.drive_low(); b.drive_low(); a.drive_high(); b.drive_high()
        dz_steps = round(27.5 / rt.stage_profile.z.um_per_step)
        assert wait_for(lambda: abs(rt.inst.stage.position_steps()[2] - z0) >= dz_steps * 0.9, timeout=10)
        # the objective button steps through the nosepiece
        pins.pin(23).drive_low(); pins.pin(23).drive_high()
        assert wait_for(lambda: rt.inst.nosepiece.active == "10x")
        # the e-stop button
        pins.pin(22).drive_low(); pins.pin(22).drive_high()
        assert rt.panel.last_action["action"] == "emergency_stop" and rt.panel.last_action["ok"]
    finally:
        rt.close()


def test_camera_lost_shows_in_the_status(tmp_path, bench, pins, i2c):  # noqa: F811
    em = bench.emulator(speed=20)
    video = tmp_path / "short.avi"
    write_video(video, 6)  # ends after 0.2 s: the camera is lost, then back when it is reopened
    cfg = write_config(tmp_path, em.path, video)
    rt = build_runtime(sim=False, config_file=cfg, config_dir=tmp_path / "cfg", data_dir=tmp_path / "data")
    try:
        states = set()
        wait_for(lambda: states.add(rt.status()["camera"]["state"]) or "lost" in states, timeout=5)
        assert "lost" in states
        assert wait_for(lambda: rt.status()["camera"]["reconnects"] >= 1)
    finally:
        rt.close()


def test_missing_camera_names_it_and_closes_the_stage(tmp_path, bench, pins, i2c):  # noqa: F811
    em = bench.emulator(speed=20)
    cfg = write_config(tmp_path, em.path, tmp_path / "video9")
    t0 = time.monotonic()
    with pytest.raises(ServerError, match=r"video9: not found.*not falling back to the virtual microscope"):
        build_runtime(sim=False, config_file=cfg, config_dir=tmp_path / "cfg", data_dir=tmp_path / "data")
    assert time.monotonic() - t0 < 15
    # the Sangaboard was let go: a new driver can open the port
    bench.driver(em).close()


def test_missing_i2c_chip_and_board(tmp_path, bench, pins, i2c):  # noqa: F811
    bus, joy, power = i2c
    del bus.chips[0x40]
    em = bench.emulator(speed=20)
    video = tmp_path / "cam.avi"
    write_video(video, 60)
    cfg = write_config(tmp_path, em.path, video)
    with pytest.raises(ServerError, match=r"INA219 at I2C address 0x40"):
        build_runtime(sim=False, config_file=cfg, config_dir=tmp_path / "cfg", data_dir=tmp_path / "data")
    cfg = write_config(tmp_path, tmp_path / "ttyACM7", video)
    with pytest.raises(ServerError, match=r"Sangaboard: serial device .*ttyACM7 not found"):
        build_runtime(sim=False, config_file=cfg, config_dir=tmp_path / "cfg", data_dir=tmp_path / "data")


def test_bad_config_is_one_clear_line(tmp_path):
    bad = tmp_path / "hw.toml"
    bad.write_text('[sangaboard]\nport = "/dev/ttyACM0"\n[camera]\ndriver = "opencv"\n[encoder]\npin_a = 41\n'
                   '[buttons]\nsnapshot = 6\n', encoding="utf-8")
    with pytest.raises(ServerError) as ei:
        build_runtime(sim=False, config_file=bad, config_dir=tmp_path / "cfg", data_dir=tmp_path / "data")
    assert "encoder.pin_a: must be a BCM GPIO number of the 40-pin header, 2..27 (got 41)" in ei.value.message
    with pytest.raises(ServerError, match="no such file"):
        build_runtime(sim=False, config_file=tmp_path / "nope.toml")


def test_dslr_stills_through_the_server(tmp_path, bench, pins, i2c, fake_gphoto2):  # noqa: F811
    em = bench.emulator(speed=20)
    video = tmp_path / "cam.avi"
    write_video(video, 300)
    cfg = write_config(tmp_path, em.path, video, stills="width = 120\nheight = 80")
    rt = build_runtime(sim=False, config_file=cfg, config_dir=tmp_path / "cfg", data_dir=tmp_path / "data")
    try:
        assert rt.status()["stills"]["state"] == "ok"
        with pytest.raises(ServerError, match=r"no um_per_px for the stills mode 'still'"):
            rt.jobs.submit("me", "snapshot", {"camera": "stills"})
        rt.settings.update_objective("me", "4x", {"um_per_px": {"full": 2.0, "still": 0.4}})
        job = rt.jobs.submit("me", "snapshot", {"camera": "stills"})
        info = rt.runner.wait(job, timeout_s=30)
        assert info.state.value == "completed", info.message
        assert info.result["width"] == 120 and info.result["capture_id"]
        assert rt.gallery.capture(info.result["capture_id"])["um_per_px"] == pytest.approx(0.4)
    finally:
        rt.close()

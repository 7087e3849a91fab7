"""The control panel above the devices: joystick mapping (centre persisted, hysteresis, curve, field-of-view
speed) read through the real ADS1115 driver from the fake chip; encoder detents → DOF-sized z moves and
buttons → actions on gpiozero's MockFactory, driving the virtual microscope's motion layer; motor power flags."""

from __future__ import annotations

import pytest

from fake_i2c import FakeADS1115, FakeINA219, FakeSMBus
from retroscope.devices.ads1115 import ADS1115
from retroscope.devices.ina219 import INA219
from retroscope.instrument import build_sim_instrument
from retroscope.instrument_config import EncoderConfig, JoystickConfig, PowerConfig
from retroscope.inputs.controller import InputController
from retroscope.inputs.joystick import (
    AdcJoystick, AxisShaper, JoystickError, JoystickMapper, calibrate_centre, deflection, load_calibration,
    save_calibration, shape,
)
from retroscope.inputs.power import PowerMonitor, assess
from retroscope.motion.controller import Motion
from retroscope.motion.jog import Jogger
from retroscope.motion.profiles import StageProfile
from retroscope.sim.clock import VirtualClock

gpiozero = pytest.importorskip("gpiozero")
from gpiozero.pins.mock import MockFactory  # noqa: E402


class Clock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t

    def sleep(self, dt):
        self.t += dt


@pytest.fixture
def stick():
    """An ADS1115 at 0x48 with a 3.3 V joystick on AIN0/AIN1, read by the real driver."""
    clock = Clock()
    bus = FakeSMBus(1)
    chip = bus.attach(0x48, FakeADS1115(clock))
    chip.volts[:2] = [1.62, 1.69]  # at rest, a little off mid-supply
    cfg = JoystickConfig()
    adc = ADS1115(bus, 0x48, pga_v=cfg.pga_v, data_rate_sps=cfg.data_rate_sps, sleep=clock.sleep, monotonic=clock)
    return chip, AdcJoystick(adc, cfg), cfg


def test_centre_is_calibrated_and_persisted(stick, tmp_path):
    chip, joy, cfg = stick
    cal = calibrate_centre(joy.sample(8), cfg)
    assert cal.centre_x_v == pytest.approx(1.62, abs=1e-3) and cal.centre_y_v == pytest.approx(1.69, abs=1e-3)
    path = save_calibration(tmp_path, cal)
    assert path.name == "joystick.toml"
    again = load_calibration(tmp_path)
    assert again.centre_x_v == pytest.approx(cal.centre_x_v) and again.samples == 8
    # at rest it does not creep, although the rest is 30 mV off mid-supply
    m = JoystickMapper(cfg, again)
    assert m.velocity_um_s(*joy.read_volts(), fov_um=2000.0) == (0.0, 0.0)


def test_calibration_refuses_a_held_stick_or_a_bad_wire(stick):
    chip, joy, cfg = stick
    chip.volts[0] = 3.1  # held to one side
    with pytest.raises(JoystickError, match="rests at 3.1"):
        calibrate_centre(joy.sample(4), cfg)
    chip.volts[0] = 4.0  # a short to 5 V: outside the 3.3 V supply
    with pytest.raises(JoystickError, match="outside 0..3.3 V"):
        calibrate_centre(joy.sample(2), cfg)


def test_deadzone_has_hysteresis():
    cfg = JoystickConfig(deadzone=0.1, deadzone_release=0.05, curve="linear")
    s = AxisShaper(cfg)
    assert s(0.08) == 0.0  # inside the start threshold
    assert s(0.12) > 0.0  # starts
    assert s(0.07) > 0.0  # between release and start: keeps moving (no chatter)
    assert s(0.04) == 0.0  # below release: stops
    assert s(0.07) == 0.0  # and does not start again until beyond the start threshold
    assert s(-1.0) == pytest.approx(-1.0)


def test_curves():
    assert shape(0.5, "linear", 3.0) == 0.5
    e = shape(0.5, "exponential", 3.0)
    assert 0 < e < 0.5 and shape(1.0, "exponential", 3.0) == pytest.approx(1.0)
    assert shape(0.1, "exponential", 5.0) < shape(0.1, "exponential", 1.0)  # larger expo: finer near the centre
    assert deflection(3.3, 1.6, 3.3) == 1.0 and deflection(0.0, 1.6, 3.3) == -1.0
    assert deflection(1.6 + 0.85, 1.6, 3.3) == pytest.approx(0.5)


def test_speed_scales_with_the_field_of_view(stick):
    chip, joy, cfg = stick
    cal = calibrate_centre(joy.sample(4), cfg)
    m = JoystickMapper(cfg.model_copy(update={"curve": "linear"}), cal)
    chip.volts[0] = 3.3  # full right
    vx4, vy4 = m.velocity_um_s(*joy.read_volts(), fov_um=2400.0)  # 4x: 2.4 mm field
    vx40, _ = m.velocity_um_s(*joy.read_volts(), fov_um=240.0)  # 40x
    assert vx4 == pytest.approx(2400.0 * cfg.max_speed_fov_per_s, rel=1e-3) and vy4 == 0.0
    assert vx40 == pytest.approx(vx4 / 10, rel=1e-3)
    vx_unknown, _ = m.velocity_um_s(*joy.read_volts(), fov_um=None)  # no pixel scale yet: the configured speed
    assert vx_unknown == pytest.approx(cfg.uncalibrated_speed_um_s, rel=1e-3)


@pytest.fixture
def rig():
    inst = build_sim_instrument(clock=VirtualClock(), objective="4x")
    motion = Motion(inst.stage, StageProfile(x=StageProfile().x.model_copy(update={"um_per_step": 2.0})))
    yield inst, motion
    inst.close()


def test_panel_jogs_focuses_and_runs_buttons(stick, rig):
    chip, joy, cfg = stick
    inst, motion = rig
    jogger = Jogger(motion, chunk_s=0.1)
    pins = MockFactory()
    from retroscope.devices.gpio import ButtonPanel, FocusEncoder

    enc = FocusEncoder(5, 6, pin_factory=pins)
    panel_buttons = ButtonPanel({"snapshot": 17, "emergency_stop": 22}, bounce_ms=0, pin_factory=pins)
    calls = []
    z_moves = []

    def jog(vx, vy, vz):
        jogger.set_velocity(vx, vy, vz)
        jogger.tick()

    def move_z(dz):
        if inst.stage.is_moving():
            return False
        z_moves.append(dz)
        motion.move_by_um(0, 0, dz, wait=True)
        return True

    def estop():
        calls.append("estop")
        jogger.stop()

    ctl = InputController(jog=jog, move_z=move_z, field_of_view_um=lambda: 2000.0, dof_um=lambda: 55.0,
                          actions={"snapshot": lambda: calls.append("snap"), "emergency_stop": estop},
                          joystick=joy, joystick_cfg=cfg, mapper=JoystickMapper(cfg, calibrate_centre(joy.sample(4), cfg)),
                          encoder=enc, encoder_cfg=EncoderConfig(step_dof=0.5), buttons=panel_buttons)
    ctl.poll()
    assert jogger.velocity_um_s == (0.0, 0.0, 0.0) and jogger.chunks == 0
    chip.volts[0] = 3.3  # push right
    x0 = inst.stage.position_steps()[0]
    ctl.poll()
    assert jogger.velocity_um_s[0] == pytest.approx(2000.0, rel=1e-2)
    inst.stage.wait_until_idle(5)
    assert inst.stage.position_steps()[0] > x0
    chip.volts[0] = 1.62  # let go: velocity zero at the next poll
    ctl.poll()
    assert jogger.velocity_um_s == (0.0, 0.0, 0.0)
    # two detents clockwise: one z move of 2 × 0.5 DOF
    a, b = pins.pin(5), pins.pin(6)
    for _ in range(2):
        a.drive_low(); b.drive_low(); a.drive_high(); b.drive_high()
    inst.stage.wait_until_idle(5)
    ctl.poll()
    assert z_moves == [pytest.approx(55.0)]
    # buttons: the emergency stop acts at once, the snapshot on the next poll
    pins.pin(17).drive_low(); pins.pin(17).drive_high()
    pins.pin(22).drive_low(); pins.pin(22).drive_high()
    assert calls == ["estop"]
    ctl.poll()
    assert calls == ["estop", "snap"]
    assert ctl.status()["buttons"]["presses"] == {"snapshot": 1, "emergency_stop": 1}
    # a wire comes loose: the joystick is reported and the rest keeps working
    chip.volts[1] = 5.0
    ctl.poll()
    assert "outside 0..3.3 V" in ctl.status()["joystick"]["error"]
    enc.close()
    panel_buttons.close()
    pins.close()


def test_power_flags(rig):
    inst, motion = rig
    clock = Clock()
    bus = FakeSMBus(1)
    chip = bus.attach(0x40, FakeINA219(0.1, clock))
    cfg = PowerConfig()
    mon = PowerMonitor(INA219(bus, 0x40, shunt_ohms=0.1, max_current_a=cfg.max_current_a), cfg,
                       is_moving=inst.stage.is_moving)
    chip.bus_voltage_v, chip.current_a = 5.1, 0.02
    st = mon.poll()
    assert st["state"] == "ok" and st["flags"] == [] and st["voltage_v"] == pytest.approx(5.1, abs=0.005)
    inst.stage.move_steps(4000, 0, 0)  # moving, but only 20 mA flow: a motor is disconnected
    st = mon.poll()
    assert st["moving"] and st["flags"] == ["motor_disconnected"]
    chip.current_a = 0.45
    assert mon.poll()["flags"] == []
    chip.current_a = 1.6  # far above the running draw
    assert "motor_stalled" in mon.poll()["flags"]
    inst.stage.stop()
    chip.bus_voltage_v, chip.current_a = 3.0, 0.0
    assert mon.poll()["flags"] == ["undervoltage"]
    del bus.chips[0x40]  # unplugged: reported, not raised
    st = mon.poll()
    assert st["state"] == "error" and "INA219" in st["message"]


def test_assess_is_pure():
    from retroscope.devices.ina219 import PowerReading

    cfg = PowerConfig()
    r = PowerReading(5.0, 30.0, 300.0, 1500.0, overflow=True)
    assert assess(r, moving=False, cfg=cfg) == ["motor_stalled"]

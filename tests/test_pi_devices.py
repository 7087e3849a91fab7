"""The I2C chip drivers against the fake bus's register models, and the GPIO devices on gpiozero's MockFactory."""

from __future__ import annotations

import pytest

from conformance import EndstopConformance
from fake_i2c import FakeADS1115, FakeINA219, FakeSMBus
from retroscope.devices.ads1115 import ADS1115
from retroscope.devices.homing import HomingParams, home_axis
from retroscope.devices.ina219 import INA219
from retroscope.devices.protocols import DeviceError

gpiozero = pytest.importorskip("gpiozero")
from gpiozero.pins.mock import MockFactory  # noqa: E402


class StepClock:
    """Time for the fake chips that passes when the driver sleeps (no real waiting in the tests)."""

    def __init__(self) -> None:
        self.t = 0.0
        self.sleeps: list[float] = []

    def __call__(self) -> float:
        return self.t

    def sleep(self, dt: float) -> None:
        self.sleeps.append(dt)
        self.t += dt


@pytest.fixture
def clock():
    return StepClock()


@pytest.fixture
def bus():
    return FakeSMBus(1)


# --- ADS1115 ------------------------------------------------------------------------------------------------

def test_ads1115_reads_each_channel_with_pga_scaling(bus, clock):
    chip = bus.attach(0x48, FakeADS1115(clock))
    chip.volts = [1.65, 0.5, 3.0, 0.0]
    adc = ADS1115(bus, 0x48, pga_v=4.096, data_rate_sps=128, sleep=clock.sleep, monotonic=clock)
    assert adc.read_volts(0) == pytest.approx(1.65, abs=4.096 / 32768)
    assert adc.read_volts(1) == pytest.approx(0.5, abs=4.096 / 32768)
    assert adc.read_raw(2) == round(3.0 / 4.096 * 32768)
    assert chip.conversions == 3
    # the driver waited one conversion time (1/128 s) before reading, each time
    assert all(s >= 1 / 128 - 1e-12 for s in clock.sleeps[::1] if s > 0.005)


def test_ads1115_clips_at_the_pga_range_and_reads_negative_counts(bus, clock):
    chip = bus.attach(0x49, FakeADS1115(clock))
    adc = ADS1115(bus, 0x49, pga_v=2.048, sleep=clock.sleep, monotonic=clock)
    chip.volts[0] = 3.0  # above ±2.048 V: the code saturates at 0x7FFF
    assert adc.read_raw(0) == 32767
    chip.volts[0] = -0.1  # a little below ground: two's complement
    assert adc.read_volts(0) == pytest.approx(-0.1, abs=2.048 / 32768)


def test_ads1115_never_returns_an_unfinished_conversion(bus, clock):
    """The chip's clock stands still, so its conversion never ends (OS stays 0): the driver gives up with a
    message instead of reading the stale conversion register."""
    import time

    chip = bus.attach(0x48, FakeADS1115(clock))
    adc = ADS1115(bus, 0x48, data_rate_sps=860, sleep=time.sleep, monotonic=time.monotonic)
    chip.volts[0] = 1.0
    with pytest.raises(DeviceError, match="did not finish"):
        adc.read_raw(0)
    assert chip.conversion == 0  # still the power-on value
    clock.t += 1 / 860
    assert bus.read_i2c_block_data(0x48, 1, 2)[0] & 0x80  # now idle, with the result
    assert chip.conversion == round(1.0 / 4.096 * 32768)


def test_ads1115_register_byte_order(bus, clock):
    """Power-on config 0x8583 reads MSB first; an SMBus word read gets it byte-swapped (why the driver uses
    block transfers)."""
    bus.attach(0x48, FakeADS1115(clock))
    adc = ADS1115(bus, 0x48)
    assert adc.probe() == 0x8583
    assert bus.read_word_data(0x48, 1) == 0x8385


def test_ads1115_missing_chip_names_the_address(bus):
    adc = ADS1115(bus, 0x4A)
    with pytest.raises(DeviceError, match=r"ADS1115 at I2C address 0x4a"):
        adc.read_raw(0)


def test_ads1115_bad_parameters():
    with pytest.raises(ValueError, match="pga_v"):
        ADS1115(FakeSMBus(), pga_v=5.0)
    with pytest.raises(ValueError, match="data_rate_sps"):
        ADS1115(FakeSMBus(), data_rate_sps=100)
    with pytest.raises(ValueError, match="channel"):
        ADS1115(FakeSMBus()).config_word(4)


# --- INA219 -------------------------------------------------------------------------------------------------

def test_ina219_voltage_current_power(bus, clock):
    chip = bus.attach(0x40, FakeINA219(shunt_ohms=0.1, clock=clock))
    chip.bus_voltage_v, chip.current_a = 5.02, 0.350
    ina = INA219(bus, 0x40, shunt_ohms=0.1, max_current_a=2.0)
    assert chip.calibration == ina.calibration and chip.calibration > 0
    assert chip.config >> 11 & 0x3 == 3  # 2 A × 0.1 Ω = 0.2 V: the 320 mV range
    r = ina.read()
    assert r.bus_voltage_v == pytest.approx(5.02, abs=0.004)
    assert r.shunt_voltage_mv == pytest.approx(35.0, abs=0.01)
    assert r.current_ma == pytest.approx(350.0, rel=2e-3)
    assert r.power_mw == pytest.approx(5.02 * 350.0, rel=1e-2)
    assert not r.overflow


def test_ina219_small_shunt_range_saturates_and_is_flagged(bus, clock):
    chip = bus.attach(0x41, FakeINA219(shunt_ohms=0.1, clock=clock))
    ina = INA219(bus, 0x41, shunt_ohms=0.1, max_current_a=0.4)  # 40 mV range
    assert chip.config >> 11 & 0x3 == 0
    chip.bus_voltage_v, chip.current_a = 5.0, 0.9  # 90 mV across the shunt: beyond ±40 mV
    r = ina.read()
    assert r.overflow
    assert r.shunt_voltage_mv == pytest.approx(40.0)


def test_ina219_recalibrates_after_a_power_cycle(bus, clock):
    chip = bus.attach(0x40, FakeINA219(shunt_ohms=0.1, clock=clock))
    chip.bus_voltage_v, chip.current_a = 5.0, 0.2
    ina = INA219(bus, 0x40)
    chip.power_cycle()  # calibration register back to 0: the chip would report 0 mA
    r = ina.read()
    assert chip.calibration == ina.calibration
    assert r.current_ma == pytest.approx(200.0, rel=2e-3)


def test_ina219_missing_chip(bus):
    with pytest.raises(DeviceError, match="INA219 at I2C address 0x40"):
        INA219(bus, 0x40)


# --- GPIO ---------------------------------------------------------------------------------------------------

@pytest.fixture
def pins():
    factory = MockFactory()
    yield factory
    factory.close()


class TestGpioEndstopConformance(EndstopConformance):
    @pytest.fixture
    def device(self, pins):
        from retroscope.devices.gpio import GpioEndstop

        pins.pin(24).drive_low()  # a closed NC switch holds the pin at ground
        es = GpioEndstop({"z": 24}, pin_factory=pins)
        yield es
        es.close()


def test_endstop_normally_closed_and_broken_wire(pins):
    from retroscope.devices.gpio import GpioEndstop

    es = GpioEndstop({"z": 24}, pin_factory=pins)
    pin = pins.pin(24)
    pin.drive_low()  # switch closed: at rest
    assert es.triggered("z") is False
    pin.drive_high()  # pressed: the switch opens and the pull-up wins
    assert es.triggered("z") is True
    pin.drive_low()
    assert es.triggered("z") is False
    es.close()
    # a broken wire: nothing drives the pin, the internal pull-up holds it high — triggered
    es2 = GpioEndstop({"z": 25}, pin_factory=pins)
    assert pins.pin(25).state == 1
    assert es2.triggered("z") is True
    with pytest.raises(ValueError, match="no switch on 'x'"):
        es2.triggered("x")


def test_homing_on_the_gpio_endstop(pins):
    """Homing drives a stage towards the switch through the GPIO endstop; the mock pin is wired to the virtual
    stage's switch (opens at the sim's z switch position)."""
    import numpy as np

    from retroscope.devices.gpio import GpioEndstop
    from retroscope.sim.clock import RealClock
    from retroscope.sim.config import load_sim_config
    from retroscope.sim.mechanics import SimEndstop, SimStage

    cfg = load_sim_config(None)
    stage = SimStage(cfg.stage, RealClock(200), np.random.default_rng(1))
    stage.move_by_hand(dz_um=-900.0)  # 50 µm above the switch
    sim_switch = SimEndstop(stage)
    es = GpioEndstop({"z": 24}, pin_factory=pins)
    pin = pins.pin(24)

    class Wire:
        """The switch contact: the pin is held low while the sim switch is closed (not pressed)."""

        axes = ("z",)

        def triggered(self, axis):
            pin.drive_high() if sim_switch.triggered("z") else pin.drive_low()
            return es.triggered(axis)

    try:
        res = home_axis(stage, Wire(), "z", HomingParams(poll_s=0.0001))
        assert stage.position_steps() == (0, 0, 0)
        assert res.first_hit_steps is not None and res.first_hit_steps < 0
        assert -950.0 - 8 * 0.0245 <= stage.true_position_um()[2] <= -950.0 + 1e-9
    finally:
        es.close()


def test_encoder_counts_detents_both_ways(pins):
    from retroscope.devices.gpio import FocusEncoder

    enc = FocusEncoder(5, 6, pin_factory=pins)
    a, b = pins.pin(5), pins.pin(6)
    seen = []
    enc.on_rotate = seen.append

    def detent(cw: bool):  # one full quadrature cycle; the pins idle high (pull-ups)
        first, second = (a, b) if cw else (b, a)
        first.drive_low(); second.drive_low(); first.drive_high(); second.drive_high()

    for _ in range(3):
        detent(True)
    assert enc.take() == 3
    detent(False)
    detent(False)
    assert enc.take() == -2
    assert enc.take() == 0
    assert sum(seen) == 1
    enc.close()
    inv = FocusEncoder(5, 6, invert=True, pin_factory=pins)
    detent(True)
    assert inv.take() == -1
    inv.close()


def test_buttons_call_their_action(pins):
    from retroscope.devices.gpio import ButtonPanel

    panel = ButtonPanel({"snapshot": 17, "emergency_stop": 22}, bounce_ms=0, pin_factory=pins)
    got = []
    panel.on_press = got.append
    pins.pin(22).drive_low()
    assert panel.is_pressed("emergency_stop")
    pins.pin(22).drive_high()
    pins.pin(17).drive_low()
    pins.pin(17).drive_high()
    assert got == ["emergency_stop", "snapshot"]
    panel.close()


def test_gpio_errors_name_the_pin(pins):
    from retroscope.devices.gpio import ButtonPanel, GpioEndstop

    with pytest.raises(DeviceError, match="snapshot button on GPIO99"):
        ButtonPanel({"snapshot": 99}, pin_factory=pins)
    es = GpioEndstop({"z": 24}, pin_factory=pins)
    with pytest.raises(DeviceError, match="GPIO24"):  # the pin is taken
        ButtonPanel({"autofocus": 24}, pin_factory=pins)
    es.close()

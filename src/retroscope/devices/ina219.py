"""INA219 current/power monitor (TI SBOS448): the motor supply's voltage and current.

Registers are 16-bit, MSB first. Bus voltage: bits 15:3 in 4 mV, bit 1 CNVR (a conversion finished since the
power register was last read), bit 0 OVF (the current or power computation overflowed). Shunt voltage:
signed, 10 µV per count, saturating at the PGA range. The chip computes current = shunt × calibration / 4096
only once the calibration register is set, so the driver writes it (cal = trunc(0.04096 / (I_lsb × R)) with
I_lsb = max current / 32768) and re-writes it when it reads back 0 (a chip that lost power in between).
"""

from __future__ import annotations

from dataclasses import dataclass

from retroscope.devices.i2c import I2CBus, Register16

REG_CONFIG = 0x00
REG_SHUNT = 0x01
REG_BUS = 0x02
REG_POWER = 0x03
REG_CURRENT = 0x04
REG_CALIBRATION = 0x05
POWER_ON_CONFIG = 0x399F
SHUNT_RANGES_V = {0.04: 0, 0.08: 1, 0.16: 2, 0.32: 3}  # PG bits 12:11
ADC_12BIT = 0x3  # BADC/SADC: one 12-bit sample, 532 µs
MODE_CONTINUOUS = 0x7  # shunt and bus, continuous


@dataclass(frozen=True)
class PowerReading:
    bus_voltage_v: float
    shunt_voltage_mv: float
    current_ma: float
    power_mw: float
    overflow: bool  # current out of range (more than max_current_a, or the shunt range saturated)


class INA219:
    def __init__(self, bus: I2CBus, address: int = 0x40, *, shunt_ohms: float = 0.1, max_current_a: float = 2.0,
                 bus_range_v: int = 16) -> None:
        if bus_range_v not in (16, 32):
            raise ValueError(f"bus_range_v must be 16 or 32 (got {bus_range_v})")
        shunt_max = max_current_a * shunt_ohms
        rng = next((r for r in sorted(SHUNT_RANGES_V) if r >= shunt_max - 1e-12), None)
        if rng is None:
            raise ValueError(f"max_current_a × shunt_ohms = {shunt_max:.3f} V exceeds the 0.32 V shunt range")
        self.regs = Register16(bus, address, "INA219")
        self.address = address
        self.shunt_ohms = shunt_ohms
        self.shunt_range_v = rng
        self.current_lsb_a = max_current_a / 32768.0
        self.calibration = int(0.04096 / (self.current_lsb_a * shunt_ohms)) & 0xFFFE  # bit 0 is not used
        if self.calibration == 0:
            raise ValueError("INA219: max_current_a × shunt_ohms too large for a calibration value")
        self.current_lsb_a = 0.04096 / (self.calibration * shunt_ohms)  # the LSB the truncated value implies
        self.config = ((1 if bus_range_v == 32 else 0) << 13 | SHUNT_RANGES_V[rng] << 11 | ADC_12BIT << 7
                       | ADC_12BIT << 3 | MODE_CONTINUOUS)
        self.configure()

    def configure(self) -> None:
        self.regs.write(REG_CONFIG, self.config)
        self.regs.write(REG_CALIBRATION, self.calibration)

    def read(self) -> PowerReading:
        if self.regs.read(REG_CALIBRATION) != self.calibration:  # reset or power-cycled: set it up again
            self.configure()
        bus = self.regs.read(REG_BUS)
        shunt = self.regs.read_signed(REG_SHUNT)
        current = self.regs.read_signed(REG_CURRENT)
        power = self.regs.read(REG_POWER)  # clears CNVR
        saturated = abs(shunt) >= round(self.shunt_range_v / 10e-6)
        return PowerReading(bus_voltage_v=(bus >> 3) * 0.004, shunt_voltage_mv=shunt * 0.01,
                            current_ma=current * self.current_lsb_a * 1000.0,
                            power_mw=power * 20.0 * self.current_lsb_a * 1000.0,
                            overflow=bool(bus & 0x1) or saturated)

    def probe(self) -> int:
        return self.regs.read(REG_CONFIG)

"""ADS1115 16-bit ADC (TI SBAS444): single-shot conversions of one input against ground.

A conversion is started by writing the config register with OS = 1 (single-shot mode); OS reads 0 while the
chip converts and 1 once the result is in the conversion register (two's complement, MSB first,
full scale ±FSR of the programmable gain amplifier = 32768 counts). The driver waits one conversion time,
then polls OS; it never reads a result the chip has not finished.
"""

from __future__ import annotations

import time

from retroscope.devices.i2c import I2CBus, Register16
from retroscope.devices.protocols import DeviceError

REG_CONVERSION = 0x00
REG_CONFIG = 0x01
OS_BIT = 0x8000  # write: start a conversion; read: 1 = idle (result ready)
MUX_SINGLE = {0: 0x4, 1: 0x5, 2: 0x6, 3: 0x7}  # AINx vs GND, bits 14:12
PGA_BITS = {6.144: 0, 4.096: 1, 2.048: 2, 1.024: 3, 0.512: 4, 0.256: 5}  # bits 11:9
MODE_SINGLE = 0x0100
RATE_BITS = {8: 0, 16: 1, 32: 2, 64: 3, 128: 4, 250: 5, 475: 6, 860: 7}  # bits 7:5
COMP_DISABLE = 0x0003  # comparator off (the ALERT pin stays high)
POWER_ON_CONFIG = 0x8583


class ADS1115:
    def __init__(self, bus: I2CBus, address: int = 0x48, *, pga_v: float = 4.096, data_rate_sps: int = 128,
                 sleep=time.sleep, monotonic=time.monotonic) -> None:
        pga = next((k for k in PGA_BITS if abs(k - pga_v) < 1e-9), None)
        if pga is None:
            raise ValueError(f"pga_v must be one of {list(PGA_BITS)} V (got {pga_v})")
        if data_rate_sps not in RATE_BITS:
            raise ValueError(f"data_rate_sps must be one of {list(RATE_BITS)} (got {data_rate_sps})")
        self.regs = Register16(bus, address, "ADS1115")
        self.address = address
        self.pga_v = pga
        self.data_rate_sps = data_rate_sps
        self._sleep = sleep
        self._monotonic = monotonic

    def config_word(self, channel: int) -> int:
        if channel not in MUX_SINGLE:
            raise ValueError(f"ADS1115 channel must be 0..3 (got {channel})")
        return (OS_BIT | MUX_SINGLE[channel] << 12 | PGA_BITS[self.pga_v] << 9 | MODE_SINGLE
                | RATE_BITS[self.data_rate_sps] << 5 | COMP_DISABLE)

    def read_raw(self, channel: int) -> int:
        """One single-shot conversion of AIN`channel`: signed counts (±32768 = ±pga_v)."""
        self.regs.write(REG_CONFIG, self.config_word(channel))
        period = 1.0 / self.data_rate_sps
        self._sleep(period)
        deadline = self._monotonic() + 4 * period + 0.01
        while not self.regs.read(REG_CONFIG) & OS_BIT:
            if self._monotonic() > deadline:
                raise DeviceError(f"ADS1115 at {self.address:#04x}: conversion of AIN{channel} did not finish "
                                  f"within {4 * period + 0.01:.3f} s")
            self._sleep(period / 8)
        return self.regs.read_signed(REG_CONVERSION)

    def read_volts(self, channel: int) -> float:
        return self.read_raw(channel) * self.pga_v / 32768.0

    def probe(self) -> int:
        """The config register (0x8583 after power-on): raises `DeviceError` when nothing answers."""
        return self.regs.read(REG_CONFIG)

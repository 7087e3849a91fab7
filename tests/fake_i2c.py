"""A fake I2C bus with the register behaviour of the ADS1115 and INA219, for the drivers' tests.

`FakeSMBus` has the methods of `smbus2.SMBus` the drivers may call (block and word transfers, byte
transfers) with the bus's semantics: a transfer to an address where no chip is fitted fails with
`OSError(EREMOTEIO)` like Linux's i2c-dev on a NACK; SMBus word transfers are little-endian, so a chip's
MSB-first register comes back byte-swapped through `read_word_data` (as on the real bus).

The chips model their datasheets: register pointer, power-on values, reset bits, the ADS1115's single-shot
conversion (OS bit low for one conversion time, then the result with PGA scaling and clipping), the INA219's
shunt/bus/current/power arithmetic from its calibration register, CNVR and OVF. Time comes from a clock the
test controls (or the real monotonic clock).
"""

from __future__ import annotations

import errno
import math
import time


class FakeChip:
    def read_register(self, reg: int) -> int:
        raise NotImplementedError

    def write_register(self, reg: int, value: int) -> None:
        raise NotImplementedError


class FakeSMBus:
    def __init__(self, bus: int = 1) -> None:
        self.bus = bus
        self.chips: dict[int, FakeChip] = {}
        self.transfers: list[tuple[str, int, int]] = []
        self.closed = False

    def attach(self, address: int, chip: FakeChip) -> FakeChip:
        self.chips[address] = chip
        return chip

    def _chip(self, addr: int) -> FakeChip:
        if self.closed:
            raise OSError(errno.EBADF, "Bad file descriptor")
        chip = self.chips.get(addr)
        if chip is None:
            raise OSError(errno.EREMOTEIO, "Remote I/O error")
        return chip

    # MSB-first register access, as the chips send it
    def read_i2c_block_data(self, i2c_addr: int, register: int, length: int, force=None) -> list[int]:
        chip = self._chip(i2c_addr)
        self.transfers.append(("read", i2c_addr, register))
        v = chip.read_register(register)
        out = [v >> 8 & 0xFF, v & 0xFF]
        return (out * ((length + 1) // 2))[:length]

    def write_i2c_block_data(self, i2c_addr: int, register: int, data, force=None) -> None:
        chip = self._chip(i2c_addr)
        data = list(data)
        if len(data) != 2:
            raise OSError(errno.EIO, "Input/output error")  # these chips take exactly one 16-bit word
        self.transfers.append(("write", i2c_addr, register))
        chip.write_register(register, data[0] << 8 | data[1])

    # SMBus word transfers are little-endian: the chip's first (most significant) byte is the low byte
    def read_word_data(self, i2c_addr: int, register: int, force=None) -> int:
        msb, lsb = self.read_i2c_block_data(i2c_addr, register, 2)
        return lsb << 8 | msb

    def write_word_data(self, i2c_addr: int, register: int, value: int, force=None) -> None:
        self.write_i2c_block_data(i2c_addr, register, [value & 0xFF, value >> 8 & 0xFF])

    def read_byte(self, i2c_addr: int, force=None) -> int:
        return self.read_i2c_block_data(i2c_addr, getattr(self._chip(i2c_addr), "pointer", 0), 1)[0]

    def write_quick(self, i2c_addr: int, force=None) -> None:
        self._chip(i2c_addr)

    def close(self) -> None:
        self.closed = True

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class FakeADS1115(FakeChip):
    """Inputs `volts[channel]` are what AIN0..3 see against ground."""

    RATES = (8, 16, 32, 64, 128, 250, 475, 860)
    FSR = (6.144, 4.096, 2.048, 1.024, 0.512, 0.256, 0.256, 0.256)

    def __init__(self, clock=time.monotonic) -> None:
        self.clock = clock
        self.volts = [0.0, 0.0, 0.0, 0.0]
        self.config = 0x8583
        self.conversion = 0
        self.lo_thresh, self.hi_thresh = 0x8000, 0x7FFF
        self.pointer = 0
        self._busy_until: float | None = None
        self._pending_mux = 0
        self.conversions = 0

    def _finish_if_due(self) -> None:
        if self._busy_until is not None and self.clock() >= self._busy_until:
            self._busy_until = None
            self.conversion = self._convert(self._pending_mux)
            self.conversions += 1

    def _convert(self, config: int) -> int:
        mux = config >> 12 & 0x7
        fsr = self.FSR[config >> 9 & 0x7]
        if mux >= 4:
            v = self.volts[mux - 4]
        else:  # differential pairs 0-1, 0-3, 1-3, 2-3
            a, b = [(0, 1), (0, 3), (1, 3), (2, 3)][mux]
            v = self.volts[a] - self.volts[b]
        code = int(math.floor(v / fsr * 32768.0 + 0.5))
        code = max(-32768, min(32767, code))
        return code & 0xFFFF

    def read_register(self, reg: int) -> int:
        self.pointer = reg
        self._finish_if_due()
        if reg == 0:
            return self.conversion
        if reg == 1:
            os_bit = 0 if self._busy_until is not None else 0x8000
            return (self.config & 0x7FFF) | os_bit
        if reg == 2:
            return self.lo_thresh
        if reg == 3:
            return self.hi_thresh
        raise OSError(errno.EIO, "Input/output error")  # a pointer value the chip does not have

    def write_register(self, reg: int, value: int) -> None:
        self.pointer = reg
        self._finish_if_due()
        if reg == 1:
            self.config = value & 0x7FFF
            single_shot = value & 0x0100
            if value & 0x8000 and single_shot and self._busy_until is None:
                rate = self.RATES[value >> 5 & 0x7]
                self._busy_until = self.clock() + 1.0 / rate
                self._pending_mux = value
        elif reg == 2:
            self.lo_thresh = value
        elif reg == 3:
            self.hi_thresh = value
        elif reg != 0:  # the conversion register is read-only; a write to it is ignored
            raise OSError(errno.EIO, "Input/output error")


class FakeINA219(FakeChip):
    """The true state is `bus_voltage_v` and `current_a` through a shunt of `shunt_ohms`."""

    SHUNT_FS_V = (0.04, 0.08, 0.16, 0.32)
    CONVERSION_S = 0.0011  # 12-bit shunt + 12-bit bus

    def __init__(self, shunt_ohms: float = 0.1, clock=time.monotonic) -> None:
        self.shunt_ohms = shunt_ohms
        self.clock = clock
        self.bus_voltage_v = 0.0
        self.current_a = 0.0
        self.pointer = 0
        self._reset()

    def _reset(self) -> None:
        self.config = 0x399F
        self.calibration = 0
        self._cnvr = False
        self._since = self.clock()

    def power_cycle(self) -> None:
        self._reset()

    def _sample(self):
        cfg = self.config
        fs = self.SHUNT_FS_V[cfg >> 11 & 0x3]
        bus_fs = 32.0 if cfg >> 13 & 1 else 16.0
        shunt_counts = round(self.current_a * self.shunt_ohms / 10e-6)
        lim = round(fs / 10e-6)
        shunt_counts = max(-lim, min(lim, shunt_counts))
        bus_counts = max(0, min(round(min(self.bus_voltage_v, bus_fs) / 0.004), 0x1FFF))
        current = math.trunc(shunt_counts * self.calibration / 4096)
        power = math.trunc(current * bus_counts / 5000)
        ovf = not -32768 <= current <= 32767 or not 0 <= abs(power) <= 0xFFFF
        current = max(-32768, min(32767, current))
        return shunt_counts, bus_counts, current, min(abs(power), 0xFFFF), ovf

    def read_register(self, reg: int) -> int:
        self.pointer = reg
        if self.clock() - self._since >= self.CONVERSION_S and self.config & 0x7:
            self._cnvr = True
        shunt, bus, current, power, ovf = self._sample()
        if reg == 0:
            return self.config
        if reg == 1:
            return shunt & 0xFFFF
        if reg == 2:
            return bus << 3 | int(self._cnvr) << 1 | int(ovf)
        if reg == 3:
            self._cnvr = False
            self._since = self.clock()
            return power if self.calibration else 0
        if reg == 4:
            return current & 0xFFFF if self.calibration else 0
        if reg == 5:
            return self.calibration
        raise OSError(errno.EIO, "Input/output error")

    def write_register(self, reg: int, value: int) -> None:
        self.pointer = reg
        if reg == 0:
            if value & 0x8000:  # RST: every register to its power-on value
                self._reset()
                return
            self.config = value
            self._since = self.clock()
        elif reg == 5:
            self.calibration = value & 0xFFFE
        # shunt, bus, power and current are read-only: the chip acknowledges and ignores a write

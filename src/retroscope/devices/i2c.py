"""The I2C bus the ADS1115 and INA219 sit on (smbus2), and 16-bit big-endian register access.

Both chips send the most significant byte first. SMBus "word" transfers are little-endian, so registers are
read and written as two-byte block transfers (pointer byte, then MSB, LSB), never with `read_word_data`.
"""

from __future__ import annotations

from typing import Protocol

from retroscope.devices.protocols import DeviceError


class I2CBus(Protocol):
    """The part of `smbus2.SMBus` the chip drivers use."""

    def read_i2c_block_data(self, i2c_addr: int, register: int, length: int) -> list[int]: ...

    def write_i2c_block_data(self, i2c_addr: int, register: int, data: list[int]) -> None: ...

    def close(self) -> None: ...


def open_bus(bus: int) -> I2CBus:
    """`/dev/i2c-<bus>` through smbus2; `DeviceError` naming the device and what to do when it is missing."""
    try:
        from smbus2 import SMBus
    except ImportError:  # pragma: no cover - smbus2 is in the `pi` extra
        raise DeviceError("I2C: smbus2 is not installed (pip install 'retroscope[pi]')") from None
    try:
        return SMBus(bus)
    except FileNotFoundError:
        raise DeviceError(f"I2C: /dev/i2c-{bus} does not exist (enable I2C: sudo raspi-config nonint do_i2c 0, "
                          "then reboot)") from None
    except PermissionError:
        raise DeviceError(f"I2C: no permission for /dev/i2c-{bus} (add the user to the i2c group: "
                          "sudo adduser $USER i2c, then log in again)") from None
    except OSError as exc:
        raise DeviceError(f"I2C: cannot open /dev/i2c-{bus} ({exc})") from None


class Register16:
    """Big-endian 16-bit registers of one chip at `address`; bus errors become `DeviceError` naming the chip."""

    def __init__(self, bus: I2CBus, address: int, chip: str) -> None:
        self.bus = bus
        self.address = address
        self.chip = chip

    def _fail(self, what: str, exc: OSError) -> DeviceError:
        return DeviceError(f"{self.chip} at I2C address {self.address:#04x}: {what} failed ({exc}); is it wired "
                           "and powered, and is the address right?")

    def read(self, register: int) -> int:
        try:
            msb, lsb = self.bus.read_i2c_block_data(self.address, register, 2)
        except OSError as exc:
            raise self._fail(f"reading register {register}", exc) from None
        return (msb << 8) | lsb

    def read_signed(self, register: int) -> int:
        v = self.read(register)
        return v - 0x10000 if v & 0x8000 else v

    def write(self, register: int, value: int) -> None:
        if not 0 <= value <= 0xFFFF:
            raise ValueError(f"{self.chip}: register value {value} does not fit 16 bits")
        try:
            self.bus.write_i2c_block_data(self.address, register, [value >> 8, value & 0xFF])
        except OSError as exc:
            raise self._fail(f"writing register {register}", exc) from None

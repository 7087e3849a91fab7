"""GPIO inputs through gpiozero: the Z endstop, the focus encoder and the buttons.

gpiozero picks the pin factory (lgpio on Raspberry Pi OS Bookworm); tests pass `MockFactory()`. Pins are
BCM numbers. These classes report switch states and encoder detents only; what a detent or a button does
(µm, jobs) is decided above this layer (`retroscope.inputs`).
"""

from __future__ import annotations

import threading
from typing import Callable

from retroscope.devices.protocols import Axis, DeviceError


def _gpiozero():
    try:
        import gpiozero
    except ImportError:  # pragma: no cover - gpiozero is in the `pi` extra
        raise DeviceError("GPIO: gpiozero is not installed (pip install 'retroscope[pi]')") from None
    return gpiozero


def _make(what: str, pin: int, factory: Callable):
    """Create a gpiozero device; its errors (no GPIO chip, a bad or busy pin) name the pin and the user."""
    try:
        return factory()
    except DeviceError:
        raise
    except Exception as exc:  # gpiozero raises its own hierarchy (BadPinFactory, PinInvalidPin, GPIOPinInUse…)
        raise DeviceError(f"{what} on GPIO{pin}: {type(exc).__name__}: {exc}") from None


class GpioEndstop:
    """Limit switches wired normally closed to ground, with the internal pull-up.

    At rest the switch holds the pin low; pressed, it opens and the pull-up takes the pin high. A broken wire
    or an unplugged switch also opens the circuit, so it reads as triggered: homing stops instead of driving
    into the hard stop. (`normally_closed=False`: a switch that closes to ground when pressed.)
    """

    def __init__(self, pins: dict[Axis, int], *, normally_closed: bool = True, pin_factory=None) -> None:
        gz = _gpiozero()
        if not pins:
            raise ValueError("GpioEndstop needs at least one axis")
        self.normally_closed = normally_closed
        self._inputs = {}
        try:
            for axis, pin in pins.items():
                self._inputs[axis] = _make(f"{axis} endstop", pin, lambda pin=pin: gz.DigitalInputDevice(
                    pin, pull_up=True, pin_factory=pin_factory))
        except DeviceError:
            self.close()
            raise
        self.pins = dict(pins)

    @property
    def axes(self) -> tuple[Axis, ...]:
        return tuple(self._inputs)

    def triggered(self, axis: Axis) -> bool:
        if axis not in self._inputs:
            raise ValueError(f"endstop: no switch on {axis!r} (switches on {list(self._inputs)})")
        low = bool(self._inputs[axis].is_active)  # pull_up: active = pin low = switch closed
        return not low if self.normally_closed else low

    def close(self) -> None:
        for d in self._inputs.values():
            d.close()


class FocusEncoder:
    """A quadrature rotary encoder: counts detents (+ clockwise) until they are taken with `take()`."""

    def __init__(self, pin_a: int, pin_b: int, *, invert: bool = False, pin_factory=None) -> None:
        gz = _gpiozero()
        self._lock = threading.Lock()
        self._pending = 0
        self._sign = -1 if invert else 1
        self._enc = _make("focus encoder", pin_a, lambda: gz.RotaryEncoder(
            pin_a, pin_b, max_steps=0, pin_factory=pin_factory))
        self._last = self._enc.steps
        self._enc.when_rotated = self._rotated
        self.on_rotate: Callable[[int], None] | None = None  # told of new detents (from gpiozero's thread)

    def _rotated(self) -> None:
        steps = self._enc.steps
        with self._lock:
            d = steps - self._last
            self._last = steps
            self._pending += self._sign * d
        if self.on_rotate is not None and d:
            self.on_rotate(self._sign * d)

    def take(self) -> int:
        """Detents turned since the last call (signed)."""
        with self._lock:
            d, self._pending = self._pending, 0
        return d

    def close(self) -> None:
        self._enc.close()


class ButtonPanel:
    """Push buttons to ground with the internal pull-up; `on_press(action)` is called (on gpiozero's thread)."""

    def __init__(self, mapping: dict[str, int], *, bounce_ms: float = 20.0, pin_factory=None) -> None:
        gz = _gpiozero()
        self.mapping = dict(mapping)
        self.on_press: Callable[[str], None] | None = None
        self.presses: dict[str, int] = {a: 0 for a in mapping}
        self._buttons = {}
        bounce = bounce_ms / 1000.0 if bounce_ms > 0 else None
        try:
            for action, pin in mapping.items():
                b = _make(f"{action} button", pin, lambda pin=pin: gz.Button(
                    pin, pull_up=True, bounce_time=bounce, pin_factory=pin_factory))
                b.when_pressed = lambda action=action: self._pressed(action)
                self._buttons[action] = b
        except DeviceError:
            self.close()
            raise

    def _pressed(self, action: str) -> None:
        self.presses[action] += 1
        if self.on_press is not None:
            self.on_press(action)

    def is_pressed(self, action: str) -> bool:
        return bool(self._buttons[action].is_pressed)

    def close(self) -> None:
        for b in self._buttons.values():
            b.close()

"""Clocks for the virtual microscope.

Moves, settling and frames take *simulated* time. A `VirtualClock` jumps ahead whenever someone waits, so
tests and benchmarks run much faster than real time; a `RealClock` follows the wall clock, optionally
`speed` times faster, for interactive use.
"""

from __future__ import annotations

import threading
import time
from typing import Protocol


class Clock(Protocol):
    def now(self) -> float:
        """Simulated seconds since the clock started."""

    def sleep(self, dt_s: float) -> None:
        """Let `dt_s` simulated seconds pass."""

    def wait(self, event: threading.Event, dt_s: float) -> bool:
        """Like `sleep`, but return early (True) once `event` is set."""


class VirtualClock:
    """Time moves only when someone waits. With several waiting threads their waits add up."""

    def __init__(self, start_s: float = 0.0) -> None:
        self._t = start_s
        self._lock = threading.Lock()

    def now(self) -> float:
        return self._t

    def sleep(self, dt_s: float) -> None:
        if dt_s > 0:
            with self._lock:
                self._t += dt_s

    def wait(self, event: threading.Event, dt_s: float) -> bool:
        if event.is_set():
            return True
        self.sleep(dt_s)
        return event.is_set()

    def advance_to(self, t_s: float) -> None:
        with self._lock:
            if t_s > self._t:
                self._t = t_s


class RealClock:
    """Wall-clock time, scaled: with `speed` = 10 a one-second move takes 0.1 s."""

    def __init__(self, speed: float = 1.0) -> None:
        if not speed > 0:
            raise ValueError(f"clock speed must be > 0 (got {speed})")
        self.speed = speed
        self._t0 = time.monotonic()

    def now(self) -> float:
        return (time.monotonic() - self._t0) * self.speed

    def sleep(self, dt_s: float) -> None:
        if dt_s > 0:
            time.sleep(dt_s / self.speed)

    def wait(self, event: threading.Event, dt_s: float) -> bool:
        return event.wait(max(dt_s, 0.0) / self.speed)

"""Continuous jog: a velocity command becomes coalesced moves without queuing lag.

The latest velocity wins. A new chunk of motion (velocity × `chunk_s`) is commanded only when the stage
is idle, so there is never more than one chunk in flight: letting go of a joystick stops the stage within
one chunk, and changing direction takes effect at the next chunk, with the chosen backlash compensation.
`tick()` is called periodically (from a UI loop or `run()` on a thread).
"""

from __future__ import annotations

import math
import threading

from retroscope.motion.controller import Motion, SoftLimitError


class Jogger:
    def __init__(self, motion: Motion, chunk_s: float = 0.1, mode: str | None = None) -> None:
        if not chunk_s > 0:
            raise ValueError(f"chunk_s must be > 0 (got {chunk_s})")
        self.motion = motion
        self.chunk_s = chunk_s
        self.mode = mode
        self._v = (0.0, 0.0, 0.0)
        self._lock = threading.Lock()
        self.chunks = 0
        self.last_error: str | None = None

    @property
    def velocity_um_s(self) -> tuple[float, float, float]:
        return self._v

    def set_velocity(self, vx_um_s: float = 0.0, vy_um_s: float = 0.0, vz_um_s: float = 0.0) -> None:
        v = (float(vx_um_s), float(vy_um_s), float(vz_um_s))
        if not all(math.isfinite(c) for c in v):
            raise ValueError(f"jog velocity must be finite (got {v})")
        with self._lock:
            self._v = v

    def stop(self) -> None:
        """Velocity zero and the stage stopped at once (the position estimate follows the counters)."""
        with self._lock:
            self._v = (0.0, 0.0, 0.0)
        self.motion.stage.stop()

    def tick(self) -> bool:
        """Command the next chunk if the stage is idle and a velocity is set; True if a chunk was sent."""
        with self._lock:
            v = self._v
        if v == (0.0, 0.0, 0.0) or self.motion.stage.is_moving():
            return False
        d = [c * self.chunk_s for c in v]
        try:
            r = self.motion.move_by_um(*d, mode=self.mode, closed_loop=False, wait=False)
        except SoftLimitError as exc:  # jogging into a soft limit stops there
            self.last_error = str(exc)
            with self._lock:
                self._v = (0.0, 0.0, 0.0)
            return False
        if r.commands:
            self.chunks += 1
        return bool(r.commands)

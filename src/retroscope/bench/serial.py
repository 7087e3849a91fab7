"""`retroscope bench serial`: the Sangaboard driver's three timing targets, over the firmware emulator's pty.

All figures are wall time, with the emulator's clock at speed 1 (a real-time board: 1000 steps/s):

- `estop_ms`: from `emergency_stop()` being called while a 5000-step move runs to the moment the emulated
  motors stop (the emulator's own record of when it applied `stop`; target <= 100 ms).
- `reconnect_s`: from the port coming back (after it disappeared) to the driver being reconnected and
  handshaken, version and position re-read and checked (target <= 2 s).
- `roundtrip_ms`: one `p?` through the driver (lock, write, reader thread, parse) (target <= 5 ms).

Prints `{"estop_ms": {"median", "max"}, "reconnect_s": {"median"}, "roundtrip_ms": {"median", "p95"}}`.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path
from typing import Callable

import numpy as np

from retroscope.devices.sangaboard import SangaboardConfig, SangaboardStage
from retroscope.sim.sangaboard_emulator import EmulatorConfig, make_emulator

ESTOP_MOVE_STEPS = 5000


def bench_serial(estop_trials: int = 10, reconnect_trials: int = 5, roundtrips: int = 300,
                 personality: str = "v1.0.4", progress: Callable[[str, int, int], None] | None = None) -> dict:
    for name, n in (("estop_trials", estop_trials), ("reconnect_trials", reconnect_trials),
                    ("roundtrips", roundtrips)):
        if n < 1:
            raise ValueError(f"{name} must be >= 1 (got {n})")
    report = progress or (lambda phase, i, n: None)
    with tempfile.TemporaryDirectory(prefix="retroscope-bench-serial-") as tmp:
        em = make_emulator(speed=1.0, link_path=Path(tmp) / "ttySANGA",
                           config=EmulatorConfig(personality=personality))  # type: ignore[arg-type]
        em.start()
        drv = None
        try:
            drv = SangaboardStage(SangaboardConfig(port=em.path))
            drv.zero()
            rng = np.random.default_rng(0)

            estop_ms = []
            for i in range(estop_trials):
                sign = 1 if i % 2 == 0 else -1
                drv.move_steps(sign * ESTOP_MOVE_STEPS, 0, 0)
                time.sleep(float(rng.uniform(0.05, 0.2)))  # well inside the 5 s move
                if not em.board_moving():
                    raise RuntimeError("bench serial: the 5000-step move was not running when the stop was sent")
                t0 = time.monotonic()
                drv.emergency_stop()
                t_stop = em.first_stop_after(t0)
                if t_stop is None or em.board_moving():
                    raise RuntimeError("bench serial: the emergency stop did not stop the emulated motors")
                estop_ms.append((t_stop - t0) * 1000)
                report("estop", i + 1, estop_trials)

            reconnect_s = []
            for i in range(reconnect_trials):
                em.drop_connection(None)
                t_end = time.monotonic() + 2.0
                while drv.link_state != "reconnecting" and time.monotonic() < t_end:
                    time.sleep(0.002)
                if drv.link_state != "reconnecting":
                    raise RuntimeError("bench serial: the driver did not notice the port disappearing")
                time.sleep(0.1)  # the port stays away a moment
                t0 = time.monotonic()
                em.restore_connection()
                drv.wait_connected(10.0)
                reconnect_s.append(time.monotonic() - t0)
                if drv.connection is None or drv.connection.counters != drv.position_steps():
                    raise RuntimeError("bench serial: the counters changed across a plain reconnect")
                report("reconnect", i + 1, reconnect_trials)

            rt_ms = []
            for i in range(roundtrips):
                t0 = time.perf_counter()
                drv.position_steps()
                rt_ms.append((time.perf_counter() - t0) * 1000)
                if (i + 1) % 50 == 0 or i + 1 == roundtrips:
                    report("roundtrip", i + 1, roundtrips)
        finally:
            if drv is not None:
                drv.close()
            em.close()
    return {
        "estop_ms": {"median": round(float(np.median(estop_ms)), 2), "max": round(float(np.max(estop_ms)), 2)},
        "reconnect_s": {"median": round(float(np.median(reconnect_s)), 3)},
        "roundtrip_ms": {"median": round(float(np.median(rt_ms)), 3),
                         "p95": round(float(np.percentile(rt_ms, 95)), 3)},
    }

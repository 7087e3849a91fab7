"""The motor supply as the INA219 sees it, and what it says about the motors.

28BYJ-48 coils draw a roughly constant current while energised, whether the shaft turns or not, so a
stall shows only as a current well above the running draw (a jammed gear train with the supply sagging,
or a shorted driver); a missing current while the stage is told to move means a motor (or the whole
supply) is disconnected. The thresholds are configuration (`[power]`), set from the first runs of a build.
"""

from __future__ import annotations

import logging
import threading
from typing import Callable

from retroscope.devices.ina219 import PowerReading
from retroscope.devices.protocols import DeviceError
from retroscope.instrument_config import PowerConfig

log = logging.getLogger(__name__)


def assess(reading: PowerReading, moving: bool, cfg: PowerConfig) -> list[str]:
    flags = []
    if reading.bus_voltage_v < cfg.min_voltage_v:
        flags.append("undervoltage")
    if moving and reading.current_ma < cfg.disconnected_below_ma:
        flags.append("motor_disconnected")
    if reading.overflow or reading.current_ma > cfg.stalled_above_ma:
        flags.append("motor_stalled")
    return flags


MESSAGES = {
    "undervoltage": "motor supply below {min:g} V: is the supply plugged in?",
    "motor_disconnected": "motor current {ma:.0f} mA while moving: a motor or its cable is disconnected",
    "motor_stalled": "motor current {ma:.0f} mA: a motor is stalled or jammed (or the driver is shorted)",
}


class PowerMonitor:
    """Polls the INA219 on a thread; `status()` is the latest reading with its flags (for the server status)."""

    def __init__(self, sensor, cfg: PowerConfig, is_moving: Callable[[], bool]) -> None:
        self.sensor = sensor
        self.cfg = cfg
        self.is_moving = is_moving
        self._status: dict = {"state": "starting"}
        self._flags: list[str] = []
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def poll(self) -> dict:
        try:
            moving = bool(self.is_moving())
            r = self.sensor.read()
        except DeviceError as exc:
            if self._status.get("state") != "error":
                log.warning("power sensor: %s", exc)
            self._status = {"state": "error", "message": str(exc)}
            return self._status
        flags = assess(r, moving, self.cfg)
        for f in set(flags) - set(self._flags):
            log.warning("power: %s", MESSAGES[f].format(min=self.cfg.min_voltage_v, ma=r.current_ma))
        self._flags = flags
        self._status = {"state": "ok", "voltage_v": round(r.bus_voltage_v, 3), "current_ma": round(r.current_ma, 1),
                        "power_mw": round(r.power_mw, 1), "moving": moving, "flags": flags,
                        "messages": [MESSAGES[f].format(min=self.cfg.min_voltage_v, ma=r.current_ma) for f in flags]}
        return self._status

    def status(self) -> dict:
        return dict(self._status)

    def start(self) -> "PowerMonitor":
        self._thread = threading.Thread(target=self._run, name="retroscope-power", daemon=True)
        self._thread.start()
        return self

    def _run(self) -> None:
        while not self._stop.wait(1.0 / self.cfg.poll_hz):
            self.poll()

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)

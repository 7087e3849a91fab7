"""Assemble the control panel and the power monitor from an instrument's input devices.

The joystick centre comes from `joystick.toml` in the config dir; when there is none yet it is measured at
start (the stick must be at rest then) and saved, and the log says so.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Callable

from retroscope.inputs.controller import InputController
from retroscope.inputs.joystick import JoystickMapper, calibrate_centre, calibration_path, load_calibration, \
    save_calibration
from retroscope.inputs.power import PowerMonitor

log = logging.getLogger(__name__)


def joystick_calibration(joystick, cfg, config_dir: Path):
    cal = load_calibration(config_dir)
    if cal is None or abs(cal.supply_v - cfg.supply_v) > 1e-6:
        cal = calibrate_centre(joystick.sample(16), cfg)
        path = save_calibration(config_dir, cal)
        log.info("joystick: centre measured at start (x %.3f V, y %.3f V) and saved to %s; recalibrate with "
                 "`retroscope inputs calibrate-joystick` if the stick was not at rest", cal.centre_x_v,
                 cal.centre_y_v, path)
    return cal


def build_panel(inst, config_dir: Path, *, jog: Callable, move_z: Callable, field_of_view_um: Callable,
                dof_um: Callable, actions: dict) -> InputController | None:
    hw = inst.hardware
    if hw is None or (inst.joystick is None and inst.encoder is None and inst.buttons is None):
        return None
    mapper = None
    if inst.joystick is not None:
        mapper = JoystickMapper(hw.joystick, joystick_calibration(inst.joystick, hw.joystick, config_dir))
    return InputController(jog=jog, move_z=move_z, field_of_view_um=field_of_view_um, dof_um=dof_um,
                           actions=actions, joystick=inst.joystick, joystick_cfg=hw.joystick, mapper=mapper,
                           encoder=inst.encoder, encoder_cfg=hw.encoder, buttons=inst.buttons,
                           poll_hz=hw.joystick.poll_hz if hw.joystick is not None else 20.0)


def build_power_monitor(inst) -> PowerMonitor | None:
    if inst.power_sensor is None:
        return None
    return PowerMonitor(inst.power_sensor, inst.hardware.power, is_moving=inst.stage.is_moving)


__all__ = ["build_panel", "build_power_monitor", "joystick_calibration", "calibration_path"]

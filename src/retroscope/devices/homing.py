"""Homing a stepper axis against a limit switch, in motor steps.

Two ways, chosen by what the hardware has:

- **The board's own endstops** (a Sangaboard whose `list_modules` reports `Endstops: min`): the firmware
  homes (`home_min <mask>`): approach, retreat, slow re-approach, retreat; the homed axes then count from the
  switch. `home()` uses it when no external endstop is given.
- **An external switch behind the Endstop protocol** (the prototype's Z switch on the Pi's GPIO; the virtual
  microscope's `SimEndstop`): `home_axis()` drives any Stage: a long move towards the switch, stopped as soon
  as it triggers; back off until it is released; re-approach in small steps (so the switch is met at the same
  speed and from the same side, with the backlash taken up the same way each time); then zero.

Switches sit at the low end of travel (DESIGN.md: the collision side of z is its low end), so homing moves
towards negative steps. The Sangaboard firmware can only zero all three counters at once: homing one axis
with `home_axis()` re-zeroes the others too, and the result says where they were (`other_axes_before_zero`)
so the motion layer can carry its frame over. Nothing is hidden: a switch not found, a switch that stays
pressed, a cancelled homing each raise a typed error with the stage stopped.
"""

from __future__ import annotations

import threading
import time
from typing import Callable, Literal

from pydantic import BaseModel, ConfigDict, Field

from retroscope.devices.protocols import AXES, Axis, DeviceError, Endstop, Stage, StageTimeout


class HomingError(DeviceError):
    """Homing failed; the stage is stopped and its counters are not zeroed."""


class HomingCancelled(HomingError):
    """Homing was cancelled; the stage is stopped."""


class HomingParams(BaseModel):
    """How to home one axis. Steps are motor steps; times in seconds."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    max_travel_steps: int = Field(default=100_000, gt=0,
                                  description="the approach gives up if the switch is not met within this")
    poll_s: float = Field(default=0.002, gt=0, description="how often the switch is read during the approach")
    max_overshoot_steps: int = Field(default=500, gt=0,
                                     description="the approach runs past the switch by at most this: it moves in "
                                     "pieces this long, the next one sent only after the switch was read, so its "
                                     "speed is bounded by the polling period actually achieved (a busy CPU slows "
                                     "it instead of driving it into the hard stop, where the motor slips)")
    backoff_steps: int = Field(default=600, gt=0,
                               description="first back-off; must exceed backlash + switch hysteresis + overshoot")
    max_backoff_steps: int = Field(default=5000, gt=0, description="back off at most this far to release the switch")
    slow_step_steps: int = Field(default=4, gt=0, description="increment of the slow re-approach (its resolution)")
    slow_margin_steps: int = Field(default=400, ge=0,
                                   description="the re-approach may run this far past the back-off distance")
    move_timeout_s: float = Field(default=120.0, gt=0, description="deadline for any single homing move")
    final_backoff_steps: int = Field(default=0, ge=0,
                                     description="after zeroing, move this far off the switch (0: stay on it)")


class HomingResult(BaseModel):
    """What homing found, in the counters as they were before zeroing."""

    axis: Axis
    method: Literal["external", "board"]
    first_hit_steps: int | None = None  # counter where the fast approach met the switch (before stopping)
    final_hit_steps: int | None = None  # counter where the slow re-approach met it: the new zero
    backoff_steps: int | None = None  # how far it backed off to release the switch
    other_axes_before_zero: dict[str, int] = Field(default_factory=dict)
    position_after_steps: tuple[int, int, int] | None = None
    duration_s: float = 0.0


def _check_cancel(stage: Stage, cancel: threading.Event | None, axis: Axis) -> None:
    if cancel is not None and cancel.is_set():
        _stop(stage)
        raise HomingCancelled(f"homing {axis}: cancelled; the stage is stopped")


PhaseCallback = Callable[[Axis, str], None]  # (axis, phase): "approach", "back off", "re-approach"


def _phase(stage: Stage, on_phase: PhaseCallback | None, axis: Axis, name: str) -> None:
    if on_phase is None:
        return
    try:
        on_phase(axis, name)
    except BaseException:  # the caller stops the homing (e.g. its job was cancelled): never leave it moving
        _stop(stage)
        raise


def _stop(stage: Stage) -> None:
    try:
        stage.stop()
    except DeviceError:
        pass


def _move_and_wait(stage: Stage, axis: Axis, steps: int, params: HomingParams, cancel: threading.Event | None) -> None:
    d = [0, 0, 0]
    d[AXES.index(axis)] = steps
    stage.move_steps(*d)
    t_end = time.monotonic() + params.move_timeout_s
    while True:
        _check_cancel(stage, cancel, axis)
        try:
            stage.wait_until_idle(timeout_s=min(0.1, max(t_end - time.monotonic(), 0.001)))
            return
        except StageTimeout as exc:
            # a plain timeout of this short wait: keep waiting; anything more (an overrun) is a failure
            if time.monotonic() >= t_end or type(exc) is not StageTimeout:
                _stop(stage)
                raise HomingError(f"homing {axis}: a {steps}-step move did not finish "
                                  f"within {params.move_timeout_s:.1f} s ({exc})") from exc


def _approach(stage: Stage, endstop: Endstop, axis: Axis, params: HomingParams, cancel: threading.Event | None
              ) -> None:
    """Towards the switch until it triggers, in pieces of at most `max_overshoot_steps`: each piece ends by itself,
    and the next goes out only after the switch was read, so however late a poll comes (a loaded CPU), the stage
    runs past the switch by one piece at most."""
    i = AXES.index(axis)
    travelled = 0
    t_end = time.monotonic() + params.move_timeout_s
    while travelled < params.max_travel_steps:
        piece = min(params.max_overshoot_steps, params.max_travel_steps - travelled)
        d = [0, 0, 0]
        d[i] = -piece
        stage.move_steps(*d)
        travelled += piece
        while True:
            if endstop.triggered(axis):
                stage.stop()
                return
            _check_cancel(stage, cancel, axis)
            if not stage.is_moving():
                if endstop.triggered(axis):
                    return
                break  # this piece is done: the next one
            if time.monotonic() > t_end:
                _stop(stage)
                raise HomingError(f"homing {axis}: the approach took longer than {params.move_timeout_s:.1f} s")
            time.sleep(params.poll_s)
    raise HomingError(f"homing {axis}: no switch within {params.max_travel_steps} steps "
                      "(check the switch and its wiring, or raise max_travel_steps)")


def home_axis(stage: Stage, endstop: Endstop, axis: Axis, params: HomingParams | None = None, *,
              cancel: threading.Event | None = None, on_phase: PhaseCallback | None = None) -> HomingResult:
    """Home `axis` against the low-end switch `endstop` reports: approach, back off, slow re-approach, zero.

    `on_phase(axis, phase)` is called as each phase starts (before the counters are zeroed, so a caller that
    raises from it leaves them untouched)."""
    params = params or HomingParams()
    if axis not in AXES:
        raise ValueError(f"homing: axis must be one of {AXES} (got {axis!r})")
    if axis not in endstop.axes:
        raise HomingError(f"homing {axis}: the endstop has no switch on {axis} (it has {list(endstop.axes)})")
    i = AXES.index(axis)
    t0 = time.monotonic()
    result = HomingResult(axis=axis, method="external")
    saved_range = None
    get_range = getattr(stage, "step_range", None)
    if callable(get_range):  # the guard is in the old frame: lift it for this axis, restore it in the new one
        saved_range = get_range(axis)
        stage.set_step_range(axis, None, None)
    try:
        # 1. Fast approach: one long move, stopped the moment the switch closes.
        if not endstop.triggered(axis):
            _phase(stage, on_phase, axis, "approach")
            _approach(stage, endstop, axis, params, cancel)
            result.first_hit_steps = stage.position_steps()[i]
        # 2. Back off until the switch is released.
        backed = 0
        _phase(stage, on_phase, axis, "back off")
        while endstop.triggered(axis):
            if backed >= params.max_backoff_steps:
                _stop(stage)
                raise HomingError(f"homing {axis}: the switch is still pressed after backing off {backed} steps "
                                  "(stuck switch?)")
            step = params.backoff_steps if backed == 0 else max(params.backoff_steps // 2, 1)
            _move_and_wait(stage, axis, step, params, cancel)
            backed += step
        result.backoff_steps = backed
        # 3. Slow re-approach in small increments.
        limit = backed + params.slow_margin_steps
        travelled = 0
        _phase(stage, on_phase, axis, "re-approach")
        while not endstop.triggered(axis):
            if travelled >= limit:
                _stop(stage)
                raise HomingError(f"homing {axis}: the switch was not met again within {limit} steps of the "
                                  "back-off point (it moved, or the switch is intermittent)")
            _move_and_wait(stage, axis, -params.slow_step_steps, params, cancel)
            travelled += params.slow_step_steps
        # 4. Zero.
        pos = stage.position_steps()
        result.final_hit_steps = pos[i]
        result.other_axes_before_zero = {a: pos[j] for j, a in enumerate(AXES) if j != i}
        stage.zero()
        if params.final_backoff_steps:
            _move_and_wait(stage, axis, params.final_backoff_steps, params, cancel)
        result.position_after_steps = stage.position_steps()
    except HomingError:
        raise
    except DeviceError as exc:
        _stop(stage)
        raise HomingError(f"homing {axis}: {exc}") from exc
    finally:
        if saved_range is not None:
            stage.set_step_range(axis, *saved_range)
    result.duration_s = time.monotonic() - t0
    return result


def home(stage: Stage, axes: tuple[Axis, ...] = ("z",), endstop: Endstop | None = None,
         params: HomingParams | None = None, *, cancel: threading.Event | None = None,
         on_phase: PhaseCallback | None = None) -> list[HomingResult]:
    """Home `axes`: on the board's own endstops when it has them and no external `endstop` is given, else
    one axis after another against `endstop`. `HomingError` if neither is available."""
    board_home = getattr(stage, "board_home_min", None)
    if endstop is None and callable(board_home) and getattr(stage, "has_board_endstops", False):
        t0 = time.monotonic()
        before = stage.position_steps()
        for a in axes:
            _phase(stage, on_phase, a, "board")  # the firmware runs all its phases in one command
        after = board_home(tuple(axes))
        return [HomingResult(axis=a, method="board", first_hit_steps=None, final_hit_steps=None,
                             other_axes_before_zero={b: before[j] for j, b in enumerate(AXES) if b not in axes},
                             position_after_steps=after, duration_s=time.monotonic() - t0) for a in axes]
    if endstop is None:
        raise HomingError(f"homing {list(axes)}: the stage has no endstops of its own and no external endstop "
                          "input is configured")
    return [home_axis(stage, endstop, a, params, cancel=cancel, on_phase=on_phase) for a in axes]

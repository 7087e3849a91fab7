"""The homing job: drive axes (default z) down to their limit switches and take the switch as their origin.

The switch is the instrument's external `endstop` (the Pi's GPIO Z switch, the virtual microscope's
`SimEndstop`), else the Sangaboard's own endstops module; with neither the job fails at once, naming both.
The motion layer does the homing and carries the frame over (`Motion.home`): afterwards a homed axis reads
0 µm at its switch (plus `final_backoff_um`), and the other axes keep their µm although the board re-zeroed
all counters; with `return_to_start` each axis then goes back to where it began (z near its focus again:
the way down and up adds the motor's ~1% move-length error). The job maps the homing's phases (approach, back off, slow re-approach) onto progress, and its
cancel reaches the homing's cancel event (the runner stops the stage too). A switch that is not found fails
the job with the stage stopped and the frame unchanged.
"""

from __future__ import annotations

import logging
import math
import time
from typing import Literal

from pydantic import BaseModel, Field, field_validator, model_validator

from retroscope.jobs import Job, JobContext, JobParams, register_job
from retroscope.devices.homing import HomingError, HomingParams

log = logging.getLogger(__name__)

# each axis' share of its progress sub-range at the start of a phase (the approach is the long one)
PHASE_START = {"approach": 0.0, "board": 0.0, "back off": 0.6, "re-approach": 0.7}
PHASE_TEXT = {"approach": "approaching the switch", "board": "homing on the board's endstops",
              "back off": "backing off the switch", "re-approach": "re-approaching the switch slowly"}


class HomeParams(JobParams):
    axes: list[Literal["x", "y", "z"]] = Field(default_factory=lambda: ["z"], min_length=1, max_length=3,
                                               description="axes to home, one after another")
    max_travel_um: float | None = Field(None, gt=0, description="give up if the switch is not met within this "
                                        "(default: the homing's 100000 steps)")
    backoff_um: float | None = Field(None, gt=0, description="first back-off off the switch; must exceed the "
                                     "backlash and the switch's hysteresis (default: 600 steps)")
    slow_step_um: float | None = Field(None, gt=0, description="increment of the slow re-approach: the "
                                       "homing's resolution (default: 4 steps)")
    final_backoff_um: float = Field(0.0, ge=0, le=10_000, description="after homing, move this far up off "
                                    "the switch (0: stay on it)")
    return_to_start: bool = Field(False, description="after homing, go back to where each axis started (the same "
                                  "place, now counted from the switch): z near its focus again")

    @model_validator(mode="after")
    def _one_way_back(self) -> "HomeParams":
        if self.return_to_start and self.final_backoff_um:
            raise ValueError("final_backoff_um and return_to_start: give one of them (both say where to end)")
        return self

    @field_validator("axes")
    @classmethod
    def _distinct(cls, v: list[str]) -> list[str]:
        if len(set(v)) != len(v):
            raise ValueError(f"each axis at most once (got {v})")
        return v

    @field_validator("max_travel_um", "backoff_um", "slow_step_um", "final_backoff_um")
    @classmethod
    def _finite(cls, v: float | None) -> float | None:
        if v is not None and not math.isfinite(v):
            raise ValueError("must be a finite number")
        return v


class AxisHoming(BaseModel):
    axis: str
    method: Literal["external", "board"]
    switch_before_um: float | None = None  # where the switch lay in the previous frame (how far the frame moved)
    backoff_steps: int | None = None
    first_hit_steps: int | None = None
    final_hit_steps: int | None = None


class HomeResult(BaseModel):
    axes: list[str]
    homed: list[AxisHoming]
    position_um: tuple[float, float, float]  # after homing (and the final back-off)
    position_verified: bool
    warnings: list[str] = Field(default_factory=list)
    duration_s: float


def _steps(name: str, um: float | None, ups: float, axis: str) -> int | None:
    if um is None:
        return None
    n = int(round(um / ups))
    if n < 1:
        raise ValueError(f"{name}: {um:g} µm is less than one {axis} step ({ups:g} µm/step); allowed: ≥ {ups:g} µm")
    return n


@register_job
class HomeJob(Job):
    kind = "home"
    Params = HomeParams
    Result = HomeResult

    @classmethod
    def on_completed(cls, result: dict, env) -> None:
        """The motion layer (the session's) has the new frame; z moved far: watch the view again from here."""
        env.position_set()
        env.publish({"type": "homed", "axes": result.get("axes", []),
                     "position_verified": bool(result.get("position_verified"))})

    def run(self, ctx: JobContext, params: HomeParams) -> HomeResult:
        inst = ctx.instrument
        motion = ctx.require_motion()
        axes = tuple(params.axes)
        endstop = getattr(inst, "endstop", None)
        board = endstop is None and bool(getattr(inst.stage, "has_board_endstops", False))
        if endstop is None and not board:
            raise HomingError("home: this instrument has no endstop: no external switch is configured (the hardware "
                              "configuration's [endstop] z_pin) and the stage controller has no endstops module")
        if endstop is not None:
            missing = [a for a in axes if a not in endstop.axes]
            if missing:
                raise HomingError(f"axes: the endstop has no switch on {', '.join(missing)} (it has "
                                  f"{', '.join(endstop.axes) or 'none'})")
        hp: dict[str, HomingParams] = {}
        for a in axes:
            ups = motion.profile.axis(a).um_per_step
            given = {"max_travel_steps": _steps("max_travel_um", params.max_travel_um, ups, a),
                     "backoff_steps": _steps("backoff_um", params.backoff_um, ups, a),
                     "slow_step_steps": _steps("slow_step_um", params.slow_step_um, ups, a)}
            given = {k: v for k, v in given.items() if v is not None}
            if board and given:
                raise ValueError(f"{', '.join(k.replace('_steps', '_um') for k in given)}: the board's own endstops "
                                 "home with the firmware's constants; these apply to an external switch only")
            try:
                hp[a] = HomingParams(**given)
            except ValueError as exc:  # e.g. a back-off longer than the most it may back off
                raise ValueError(f"home parameters for {a}: {exc}") from None

        n = len(axes)

        def on_phase(axis: str, phase: str) -> None:
            i = axes.index(axis)
            ctx.progress(round((i + PHASE_START.get(phase, 0.0)) * 0.95 / n, 4),
                         f"{axis}: {PHASE_TEXT.get(phase, phase)}", {"axis": axis, "phase": phase})

        t0 = time.monotonic()
        ctx.check_cancelled()
        start_um = motion.position_um()
        report = motion.home(endstop, axes, hp, final_backoff_um=params.final_backoff_um, cancel=ctx.cancel_event,
                             on_phase=on_phase)
        ctx.check_cancelled()
        warnings = []
        if params.return_to_start:
            back = {}
            for a in axes:
                switch = report.switch_before_um.get(a)
                if switch is None:  # the board's own homing does not say where its switch closed
                    warnings.append(f"{a}: not returned to its start: where the switch lay before is not known")
                    continue
                back["d" + a + "_um"] = start_um["xyz".index(a)] - switch - motion.position_um()["xyz".index(a)]
            if back:
                ctx.progress(0.96, "back to where it started")
                motion.move_by_um(**back, mode="overshoot")  # approached from below, like a focus move
        z_min = motion.profile.limits.z_min_um
        if "z" in axes and (z_min is None or z_min < 0):
            warnings.append(f"the soft limit z_min_um = {z_min} µm lies below the switch (z = 0 now): moves may "
                            "reach the switch and pass it; set z_min_um ≥ 0 in the motion settings")
            log.warning("home: %s", warnings[-1])
        pos = motion.position_um()
        homed = [AxisHoming(axis=r.axis, method=r.method, switch_before_um=report.switch_before_um.get(r.axis),
                            backoff_steps=r.backoff_steps, first_hit_steps=r.first_hit_steps,
                            final_hit_steps=r.final_hit_steps) for r in report.results]
        text = ", ".join(f"{a} = {pos['xyz'.index(a)]:.2f} µm" for a in axes)
        ctx.progress(1.0, f"homed: {text}" + ("" if motion.position_verified else " (x/y position still unverified)"))
        return HomeResult(axes=list(axes), homed=homed, position_um=pos, position_verified=motion.position_verified,
                          warnings=warnings, duration_s=round(time.monotonic() - t0, 3))

"""Autofocus: find the z of best focus from the focus measure, stepped or sweeping.

**Stepped**: a coarse pass climbs from the low end of the search window upwards (one direction, so the
backlash is met once), stopping once the score has clearly fallen past its peak; a peak at the window's
edge widens the window. A fine pass around the coarse peak, again upwards, is refined by a Gaussian fit
(a parabola through log scores) of the points around the best one. The stage finally approaches the peak
from below, the direction the fine pass took.

**Sweep**: one frame at the start and one a short hop up tell which way focus lies; then z moves
continuously that way while every frame is scored and placed at the z it was exposed at (from its
timestamp and the known speed); the move stops once the score has clearly fallen past its peak (hill
climbing: no blind full-range pass), and the peak is refined the same way; a peak still rising at the
window's far edge carries the sweep on by one more window (at most `max_widen` times). Every loop is
counted (a chain of chunks to absolute targets), so a move that rounds to no motor step cannot hold it.

A flat curve (blank glass, a lumen) is refused: the stage goes back to where it started. The confidence
is the peak's prominence over the curve's floor relative to the peak (1: a sharp, isolated peak).

Defaults per objective from its DOF (DOF = 0.55 µm / NA²): a window of 10 DOF, coarse steps of 1 DOF,
fine steps of DOF/3.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Literal, Protocol

import numpy as np
from pydantic import BaseModel, Field, model_validator

from retroscope.acquisition.jobs import Job, JobContext, JobParams, register_job
from retroscope.imaging.focus import centre_region, focus_score, gaussian_peak


class FocusAxis(Protocol):
    """What autofocus needs from the z axis (µm), implemented over the motion layer."""

    def z_um(self) -> float: ...

    def move_z_to(self, z_um: float) -> None:
        """Blocking, backlash-compensated; approaches `z_um` from one preferred side."""

    def take_up(self, direction: int) -> None:
        """Take the z slack up for moves in `direction` (+1/-1), so the next raw steps move the stage."""

    def step_raw(self, dz_um: float) -> None:
        """Blocking uncompensated relative move (the slack is already taken up that way)."""

    def stop(self) -> None: ...

    def z_limits_um(self) -> tuple[float | None, float | None]: ...


class AutofocusError(RuntimeError):
    """Autofocus could not find focus; the stage is back where it started."""


class AutofocusParams(JobParams):
    mode: Literal["stepped", "sweep"] = "stepped"
    range_dof: float = Field(10.0, gt=0, le=200, description="search window, in DOF (centred on the start)")
    coarse_step_dof: float = Field(1.0, gt=0, le=10)
    fine_step_dof: float = Field(1.0 / 3.0, gt=0, le=2)
    min_confidence: float = Field(0.3, ge=0, lt=1, description="below this the curve is called flat")
    max_widen: int = Field(2, ge=0, le=10, description="times the window may move when the peak is at its edge")
    fall_fraction: float = Field(0.6, gt=0, lt=1, description="a score below this share of the peak ends a pass")
    region_fraction: float = Field(0.5, gt=0, le=1, description="focus measure region: central share per side")
    # All tiles passing the contrast gate, not only the strongest: on a tilted slide the strongest tiles sit
    # where the section is in focus off-centre, which biases the peak away from the field centre.
    top_fraction: float = Field(1.0, gt=0, le=1, description="share of the gated tiles pooled into the score")

    @model_validator(mode="after")
    def _steps(self) -> "AutofocusParams":
        if self.fine_step_dof > self.coarse_step_dof:
            raise ValueError(f"fine_step_dof ({self.fine_step_dof}) must not exceed coarse_step_dof "
                             f"({self.coarse_step_dof})")
        if self.coarse_step_dof > self.range_dof / 2:
            raise ValueError(f"coarse_step_dof ({self.coarse_step_dof}) must be at most half of range_dof "
                             f"({self.range_dof})")
        return self


@dataclass
class AutofocusOutcome:
    z_um: float
    start_z_um: float
    confidence: float
    frames: int
    samples: list[tuple[float, float]]  # (z µm, score), in the order taken
    widened: int
    mode: str


Score = Callable[[np.ndarray], float]
SWEEP_CHUNK_DOF = 1 / 6  # the sweep is a chain of short moves: this long each, so it stops within one


class _Curve:
    def __init__(self, on_sample: Callable[[float, float], None] | None = None) -> None:
        self.samples: list[tuple[float, float]] = []
        self.on_sample = on_sample  # told of every measured sample (the UI draws the curve while it runs)

    def add(self, z: float, s: float) -> None:
        self.samples.append((float(z), float(s)))
        if self.on_sample is not None:
            self.on_sample(float(z), float(s))

    def best(self) -> tuple[float, float]:
        return max(self.samples, key=lambda p: p[1])

    def confidence(self) -> float:
        scores = np.array([s for _, s in self.samples])
        if scores.size < 3 or scores.max() <= 0:
            return 0.0
        floor = float(np.percentile(scores, 20))
        return float((scores.max() - floor) / scores.max())


def _within(z: float, limits: tuple[float | None, float | None]) -> float:
    lo, hi = limits
    if lo is not None and z < lo:
        return lo
    if hi is not None and z > hi:
        return hi
    return z


def run_autofocus(axis: FocusAxis, snap: Callable[[], "object"], dof_um: float, params: AutofocusParams, *,
                  latest: Callable[[], "object"] | None = None, now: Callable[[], float] | None = None,
                  exposure_s: float = 0.01, score: Score | None = None,
                  progress: Callable[[float, str], None] = lambda f, m: None,
                  check_cancelled: Callable[[], None] = lambda: None,
                  on_sample: Callable[[float, float], None] | None = None) -> AutofocusOutcome:
    """Find focus. `snap()` returns a fresh Frame; the sweep also needs `latest()` (the newest frame) and
    `now()` (the clock the frame timestamps are on). `on_sample(z_um, score)` hears of each measured sample."""
    if not dof_um > 0:
        raise ValueError(f"dof_um must be > 0 (got {dof_um})")
    report, done = progress, [0.0]
    if score is None:
        def score(image: np.ndarray) -> float:
            h, w = image.shape[:2]
            return focus_score(image, centre_region(w, h, params.region_fraction), top_fraction=params.top_fraction)

    def progress(fraction: float, message: str) -> None:  # never backwards, even when the window widens
        done[0] = max(done[0], min(fraction, 1.0))
        report(done[0], message)

    start = axis.z_um()
    try:
        if params.mode == "stepped":
            out = _stepped(axis, snap, dof_um, params, start, score, progress, check_cancelled, on_sample)
        else:
            if latest is None or now is None:
                raise ValueError("sweep mode needs latest() and now()")
            out = _sweep(axis, snap, latest, now, dof_um, params, start, score, exposure_s, progress,
                         check_cancelled, on_sample)
    except BaseException:
        axis.stop()
        axis.move_z_to(start)
        raise
    return out


def _measure(axis: FocusAxis, snap, score: Score, z: float, curve: _Curve) -> float:
    axis.move_z_to(z)
    s = score(snap().image)
    curve.add(z, s)
    return s


def _refuse_if_flat(axis: FocusAxis, curve: _Curve, start: float, params: AutofocusParams) -> float:
    conf = curve.confidence()
    if conf < params.min_confidence:
        axis.move_z_to(start)
        raise AutofocusError(f"no focus peak: the focus curve is flat (confidence {conf:.2f} < "
                             f"{params.min_confidence}); blank field or no features? Stage returned to "
                             f"z = {start:.2f} µm")
    return conf


def _stepped(axis, snap, dof, params, start, score, progress, check_cancelled, on_sample=None) -> AutofocusOutcome:
    limits = axis.z_limits_um()
    coarse = params.coarse_step_dof * dof
    fine = params.fine_step_dof * dof
    half = params.range_dof * dof / 2
    curve = _Curve(on_sample)
    lo, hi = start - half, start + half
    widened = 0
    frames = 0
    while True:
        check_cancelled()
        zs = [_within(z, limits) for z in np.arange(lo, hi + coarse / 2, coarse)]
        zs = sorted(set(zs))
        best_s, best_i, passed = -1.0, 0, False
        for i, z in enumerate(zs):
            check_cancelled()
            s = _measure(axis, snap, score, z, curve)
            frames += 1
            progress(min(0.6, 0.6 * (i + 1) / len(zs)), f"coarse {i + 1}/{len(zs)}: z {z:.2f} µm")
            if s > best_s:
                best_s, best_i = s, i
            elif best_s > 0 and s < params.fall_fraction * best_s and i >= best_i + 2:
                passed = True  # clearly past the peak: the rest of the window cannot hold a higher one
                break
        at_low_edge = best_i == 0 and zs[0] > (limits[0] if limits[0] is not None else -math.inf)
        at_high_edge = not passed and best_i == len(zs) - 1 and \
            zs[-1] < (limits[1] if limits[1] is not None else math.inf)
        if (at_low_edge or at_high_edge) and widened < params.max_widen and curve.confidence() >= \
                params.min_confidence:
            widened += 1
            shift = half * 2 - coarse
            lo, hi = (lo - shift, lo) if at_low_edge else (hi, hi + shift)
            continue
        break
    _refuse_if_flat(axis, curve, start, params)
    z_c = curve.best()[0]
    fine_curve = _Curve(on_sample)
    for k, z in enumerate(np.arange(z_c - coarse, z_c + coarse + fine / 2, fine)):
        check_cancelled()
        _measure(axis, snap, score, _within(float(z), limits), fine_curve)
        frames += 1
        progress(0.6 + 0.35 * (k + 1) / (2 * coarse / fine + 1), f"fine: z {z:.2f} µm")
    curve.samples.extend(fine_curve.samples)  # already told to on_sample
    z_best = _within(gaussian_peak(fine_curve.samples, fine), limits)
    axis.move_z_to(z_best)
    progress(1.0, f"focus at z {z_best:.2f} µm")
    return AutofocusOutcome(z_best, start, curve.confidence(), frames, curve.samples, widened, "stepped")


def _sweep(axis, snap, latest, now, dof, params, start, score, exposure_s, progress,
           check_cancelled, on_sample=None) -> AutofocusOutcome:
    limits = axis.z_limits_um()
    curve = _Curve(on_sample)
    frames = 0
    hop = 0.5 * dof
    # Which way is focus? The start and a short hop up.
    s0 = _measure(axis, snap, score, start, curve)
    s1 = _measure(axis, snap, score, _within(start + hop, limits), curve)
    frames += 2
    direction = 1 if s1 >= s0 else -1
    if direction < 0:
        axis.move_z_to(start)
    axis.take_up(direction)
    z_from = axis.z_um()
    half = params.range_dof * dof / 2
    chunk = SWEEP_CHUNK_DOF * dof
    # z of the stage over time, recorded at every chunk boundary; a frame is placed at its mid-exposure
    track_t, track_z = [now()], [z_from]
    best_s, best_z = -1.0, z_from
    seen = latest().index
    widened, passed = 0, False
    leg_from, leg_to = z_from, _within(start + direction * half, limits)
    while True:  # one leg per window: the first, then one more each time the peak is at its far edge
        # A counted chain of chunks to absolute targets: a last partial chunk shorter than half a motor step
        # rounds to no move, so "until the stage is at the end" would never end.
        n_chunks = int(math.ceil(abs(leg_to - leg_from) / chunk - 1e-9))
        for i in range(1, n_chunks + 1):
            check_cancelled()
            axis.step_raw(leg_from + (leg_to - leg_from) * i / n_chunks - axis.z_um())
            track_t.append(now())
            track_z.append(axis.z_um())
            f = latest()
            if f.index == seen:
                # the chunk took less than a frame period (high NA: a short DOF): wait for the next frame
                # rather than run ahead of the camera; the stage stands still during its exposure
                f = snap()
            seen = f.index
            t_mid = f.timestamp_s - exposure_s / 2
            if t_mid - exposure_s / 2 < track_t[0]:
                continue  # exposed before the sweep began
            z = float(np.interp(t_mid, track_t, track_z))
            s = score(f.image)
            curve.add(z, s)
            frames += 1
            progress(min(0.8, 0.8 * abs(z - z_from) / max(half * (1 + widened), 1e-9)), f"sweep: z {z:.2f} µm")
            if s > best_s:
                best_s, best_z = s, z
            elif best_s > 0 and s < params.fall_fraction * best_s and abs(z - best_z) > dof / 3:
                passed = True
                break  # past the peak: stop climbing
        rising_at_edge = not passed and abs(axis.z_um() - best_z) <= dof / 2
        next_to = _within(leg_to + direction * 2 * half, limits)
        if not rising_at_edge or widened >= params.max_widen or abs(next_to - leg_to) < chunk \
                or curve.confidence() < params.min_confidence:
            break
        widened += 1
        leg_from, leg_to = axis.z_um(), next_to
    _refuse_if_flat(axis, curve, start, params)
    z_best = _within(gaussian_peak(curve.samples, chunk), limits)
    axis.move_z_to(z_best)
    progress(1.0, f"focus at z {z_best:.2f} µm")
    return AutofocusOutcome(z_best, start, curve.confidence(), frames, curve.samples, widened, "sweep")


class MotionFocusAxis:
    """The z axis of the motion layer, as autofocus uses it."""

    def __init__(self, motion) -> None:
        self.motion = motion

    def z_um(self) -> float:
        return self.motion.position_um()[2]

    def move_z_to(self, z_um: float) -> None:
        # relative to the estimate (the same target): focusing needs no verified x/y position
        self.motion.move_by_um(dz_um=z_um - self.z_um(), mode="overshoot")

    def take_up(self, direction: int) -> None:
        self.motion.move_by_steps(dz=1 if direction > 0 else -1, mode="slack_state")

    def step_raw(self, dz_um: float) -> None:
        self.motion.move_by_um(dz_um=dz_um, mode="raw")

    def stop(self) -> None:
        self.motion.stage.stop()

    def z_limits_um(self) -> tuple[float | None, float | None]:
        return self.motion.profile.limits.z_min_um, None


class AutofocusJobParams(AutofocusParams):
    dof_um: float | None = Field(None, gt=0, description="depth of field; default: the active objective's")


class AutofocusResult(BaseModel):
    z_um: float
    start_z_um: float
    confidence: float
    frames: int
    mode: str
    widened: int
    dof_um: float
    samples: list[tuple[float, float]]  # (z µm, focus score)


@register_job
class AutofocusJob(Job):
    kind = "autofocus"
    Params = AutofocusJobParams
    Result = AutofocusResult

    def run(self, ctx: JobContext, params: AutofocusJobParams) -> AutofocusResult:
        inst = ctx.instrument
        ctx.require_motion()
        dof = params.dof_um or inst.nosepiece.dof_um()
        ctx.lock_camera()
        cam = inst.camera
        curve: list[list[float]] = []  # (z µm, score) so far: each progress event carries it for a live plot
        out = run_autofocus(MotionFocusAxis(inst.motion), cam.snap, dof, params, latest=cam.latest_frame,
                            now=inst.clock.now, exposure_s=cam.settings.exposure_ms / 1000.0,
                            progress=lambda f, m: ctx.progress(f, m, {"curve": list(curve)}),
                            check_cancelled=ctx.check_cancelled,
                            on_sample=lambda z, s: curve.append([round(z, 4), s]))
        return AutofocusResult(z_um=out.z_um, start_z_um=out.start_z_um, confidence=out.confidence,
                               frames=out.frames, mode=out.mode, widened=out.widened, dof_um=dof,
                               samples=out.samples)

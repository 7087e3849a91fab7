"""Calibrated motion: steps become µm, backlash is compensated, and moves can be closed through the camera.

`Motion` drives any `Stage` (the Sangaboard driver, the virtual stage). It keeps, per axis, a position
estimate `q` (steps) and the paper's slack estimate `s ∈ [−b/2, +b/2]` (+b/2: fully taken up for positive
moves). Every command `m` updates them the same way, whatever the mode:

    s' = clip(s + m, −b/2, +b/2)      q' = q + m − (s' − s)

so raw moves update the slack estimate too. The compensation modes choose the commands for a requested
displacement `d` (steps):

- `raw`: `m = d`;
- `sign`: `m = d + sign(d)·b` on a direction change (the full width), else `d`;
- `overshoot`: every target is approached from +: `d` if the slack is already taken up positively and
  `d > 0`, else `d + p − O` then `+O` with `O > b` and `p = b/2 − s` (OpenFlexure's way);
- `slack_state`: the paper's model, one command `m = d + p`, `p = sign(d)·b/2 − s`, then `s = sign(d)·b/2`.

`closed_loop` (xy only, on top of the mode): the view before the move is kept; the move aims a margin short
of the target (3 SD of the expected error: backlash jitter and scale noise, from the calibrations) so the
target is then approached from the direction already taken up; the displacement is measured by
registration against the view before (in hops of at most `hop_fraction` of the field when the move is
longer; then once more against the view before, where they still overlap, so the hops' errors do not add
up), and the residual to the requested µm (not the request rounded to steps) corrected — forward, so
corrections do not meet the backlash again; an overshoot of more than half a step is backed off past the
target and re-approached — until the residual is within `tolerance_um`, the next correction would be zero
steps (the half-step floor: ±half a step per axis is what a stepper without microstepping can reach), or
`max_iterations` corrections were made.

Soft limits (µm) are checked before anything moves — every leg, detours included — and are also given to
the driver as its step guard. A move that would cross one is refused (`SoftLimitError`), never clipped.

What resets the slack state: a counter mismatch at start-up or after a reconnection (a board reset, a move cut
short, another program driving the board: the counters are re-based and the position doubted), counters that
changed between moves behind Motion's back (taken as a raw move), `manual_motion()` (someone turned the knobs)
and a new position from `set_position_um()` (re-localization). `release()` keeps it: a
28BYJ-48's 64:1 gearbox holds its shaft with the coils off, and the board re-energises the phase it left,
so neither the position nor the slack changes unless someone turns a knob — which the camera watches for
(`retroscope.acquisition.watch`). The state is saved (`ProfileStore.state_path`, one file in the config dir)
once per move when a store is given; at start it is restored only if the stage's counters are the ones it was
saved with (`restore=False`: start afresh; the session gives a store only to real hardware, whose counters
outlive the run).

**Position verified** is Motion's alone. After manual motion, a start without a matching persisted state, or a
reconnection whose counters do not prove that nothing moved (the stage's `connection`: what each handshake of the
Sangaboard link found), the position estimate is no longer trusted (`mark_unverified`); absolute moves are then
refused (`PositionUnverifiedError`) until the position is set again (`set_position_um`, e.g. by re-localization
against an overview), defined (`zero`, homing all axes) or confirmed by the user (`confirm_position`). Relative
moves still work: they need no absolute position.

A move costs the stage what Motion does not know: a move while one is in flight is refused at once
(`StageBusyError`); the counters come from the stage without a query where it knows them
(`known_position_steps`); the soft limits are checked once per move, before anything moves.
"""

from __future__ import annotations

import logging
import math
import threading
import time
import weakref
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from retroscope.devices.protocols import AXES, DeviceError, Stage
from retroscope.motion.profiles import COMPENSATIONS, ObjectiveProfile, ProfileStore, StageProfile

log = logging.getLogger(__name__)

XY = ("x", "y")
REPLY_RETRIES = 2  # a move that lost a reply (a transient serial timeout) is resolved and retried this often


class MotionError(RuntimeError):
    """A move could not be made as asked; the message says why, `advice` what to do (a job's error ends with it)."""

    advice = ""

    def __init__(self, message: str = "", *, advice: str | None = None) -> None:
        super().__init__(message)
        if advice is not None:
            self.advice = advice


def _transient(exc: BaseException) -> DeviceError | None:
    """The device error (the exception or its cause) that says it may pass if asked again (a lost reply)."""
    for e in (exc, exc.__cause__):
        if isinstance(e, DeviceError) and getattr(e, "transient", False):
            return e
    return None


class SoftLimitError(MotionError, ValueError):
    """A move would cross a soft limit; nothing was moved."""


class ClosedLoopError(MotionError):
    """A closed-loop move could not measure its displacement (no texture, no calibration)."""


class PositionUnverifiedError(MotionError):
    """An absolute move was asked while the position is unverified; nothing was moved."""


class StageBusyError(MotionError):
    """A move was asked while the previous one is still in flight; it was refused at once, nothing was sent."""


class EmergencyStopLatched(MotionError):
    """The emergency stop is latched: no motor command goes out until a person moves or starts a job."""


class StopLatch:
    """What an emergency stop leaves behind: every motor command is refused until a person clears it (a manual
    move or jog, a job the user starts). A cancel handler that tries to drive back fails instead of moving.

    One latch per stage (`stop_latch(stage)`), so every `Motion` over that stage obeys the same stop."""

    def __init__(self) -> None:
        self._lock = threading.Lock()  # held from the check to the command sent: a stop cannot slip between
        self.latched = False
        self.by = ""
        self.since_s: float | None = None

    def latch(self, by: str) -> None:
        self.latched, self.by, self.since_s = True, by, time.time()  # first: commands after this are refused

    def clear(self, by: str) -> None:
        if self.latched:
            log.info("emergency stop cleared by %s", by)
        self.latched, self.by, self.since_s = False, "", None

    def check(self, what: str = "move") -> None:
        if self.latched:
            raise EmergencyStopLatched(f"{what} refused: emergency stop pressed by {self.by}; a manual move, a jog "
                                       "or a new job clears it")

    def status(self) -> dict:
        return {"latched": self.latched, "by": self.by or None, "since_s": self.since_s}


_LATCHES: "weakref.WeakKeyDictionary[object, StopLatch]" = weakref.WeakKeyDictionary()


def stop_latch(stage) -> StopLatch:
    """The stage's one emergency-stop latch (made on first use)."""
    latch = _LATCHES.get(stage)
    if latch is None:
        latch = _LATCHES.setdefault(stage, StopLatch())
    return latch


@dataclass
class MoveReport:
    requested_um: tuple[float, float, float]
    mode: str
    closed_loop: bool
    commands: list[tuple[int, int, int]] = field(default_factory=list)  # every command sent (steps)
    iterations: int = 0  # closed loop: correction rounds after the first approach
    measured_um: tuple[float, float] | None = None  # closed loop: displacement measured by the camera
    residual_um: tuple[float, float] | None = None  # closed loop: requested − measured
    converged: bool | None = None
    registrations: int = 0
    rejected_measurements: int = 0


@dataclass
class HomeReport:
    results: list = field(default_factory=list)  # retroscope.devices.homing.HomingResult, one per axis
    switch_before_um: dict[str, float] = field(default_factory=dict)  # each switch in the previous frame


class _LatchedStage:
    """The stage as homing drives it: its motor commands obey the emergency-stop latch like Motion's own."""

    def __init__(self, stage, latch: StopLatch) -> None:
        self._stage, self._latch = stage, latch

    def __getattr__(self, name: str):
        return getattr(self._stage, name)

    def move_steps(self, dx: int = 0, dy: int = 0, dz: int = 0) -> None:
        with self._latch._lock:  # noqa: SLF001
            self._latch.check(f"homing move ({dx}, {dy}, {dz})")
            self._stage.move_steps(dx, dy, dz)

    def board_home_min(self, axes):
        with self._latch._lock:  # noqa: SLF001
            self._latch.check("homing")
            return self._stage.board_home_min(axes)


def _sign(v: float) -> int:
    return 1 if v > 0 else -1 if v < 0 else 0


def matrix_for_mode(objective: ObjectiveProfile, mode: str, modes: dict[str, tuple[int, int]] | None = None
                    ) -> np.ndarray | None:
    """A (px per µm) of an objective in a camera mode: stored, or scaled from another mode's by µm/px or by
    the modes' widths (same field of view). None if nothing is known."""
    if mode in objective.matrix:
        return np.array(objective.matrix[mode], float)
    for other, m in objective.matrix.items():
        upp_o, upp_m = objective.um_per_px.get(other), objective.um_per_px.get(mode)
        if upp_o and upp_m:
            return np.array(m, float) * (upp_o / upp_m)
        if modes and other in modes and mode in modes:
            return np.array(m, float) * (modes[mode][0] / modes[other][0])
    return None


def objective_offset_change(old: ObjectiveProfile, new: ObjectiveProfile) -> tuple[float, float, float] | None:
    """(dx, dy, dz) µm from `old` to `new` by their calibrated offsets; None when they share no reference."""
    def offsets(p: ObjectiveProfile, ref: str) -> np.ndarray | None:
        if p.name == ref:
            return np.zeros(3)
        if p.offsets_reference == ref:
            return np.array([p.parcentric_um[0], p.parcentric_um[1], p.parfocal_um], float)
        return None

    for ref in {old.offsets_reference, new.offsets_reference, old.name, new.name} - {""}:
        a, b = offsets(old, ref), offsets(new, ref)
        if a is not None and b is not None:
            return tuple(float(v) for v in b - a)  # type: ignore[return-value]
    return None


@dataclass
class FrameChange:
    """The frame positions are counted in changed: a position stored in µm before it is `x × scale[a] −
    offset_um[a]` after it (axes not named: unchanged). `uncertain`: shifted by an unknown amount (a position
    kept after a hand move): what was stored before can only be flagged."""
    reason: str
    scale: dict[str, float] = field(default_factory=dict)
    offset_um: dict[str, float] = field(default_factory=dict)
    uncertain: bool = False


class Motion:
    def __init__(self, stage: Stage, profile: StageProfile, *, camera=None,
                 objective: ObjectiveProfile | None = None, wait: Callable[[], None] | None = None,
                 store: ProfileStore | None = None, timeout_s: float = 300.0,
                 check_cancelled: Callable[[], None] | None = None, restore: bool = True) -> None:
        self.stage = stage
        self.camera = camera
        self.objective = objective
        self.store = store
        self.timeout_s = timeout_s
        self._wait = wait
        self._check_cancelled = check_cancelled or (lambda: None)
        self.profile = profile
        self.stop_latch = stop_latch(stage)
        self._link_lock = threading.Lock()
        self.reply_retries = REPLY_RETRIES
        self.retries = 0  # lost replies resolved and retried (this session; a job reports its own share)
        # called with a FrameChange when the frame changes (zeroed, homed, a new µm/step, a position kept after a
        # hand move): what stored positions (the capture catalog) re-expresses them
        self.frame_listeners: list[Callable[[FrameChange], None]] = []
        self.restart()
        if store is not None and restore:
            self._restore(store.load_state())
        self.set_profile(profile)
        self.save_state()

    def restart(self) -> None:
        """Start afresh from the stage's counters, as a newly started instrument does: the estimate at the
        counters, the slack unknown, the position verified."""
        self._link_epoch = self._epoch_now()
        self._counter = dict(zip(AXES, self.stage.position_steps()))
        self._q = {a: float(c) for a, c in self._counter.items()}  # position estimate, steps
        self._s = {a: 0.0 for a in AXES}  # slack estimate, steps
        self._last_dir = {a: 0 for a in AXES}
        self.slack_known = {a: False for a in AXES}
        self._verified = True
        self.unverified_reason = ""
        self._apply_step_guard()

    @property
    def position_verified(self) -> bool:
        self._check_link()  # a reconnection the stage reported may have changed it (no I/O)
        return self._verified

    @position_verified.setter
    def position_verified(self, value: bool) -> None:
        self._verified = bool(value)

    # --- what the stage's link observed -------------------------------------------------------------
    def _epoch_now(self) -> int | None:
        obs = getattr(self.stage, "connection", None)
        return obs.epoch if obs is not None else None

    def _check_link(self) -> None:
        """A stage behind a link (the Sangaboard) reports each (re)connection: the counters it found, a board
        reset, a move it had to stop. The position stays verified only if the counters prove nothing moved."""
        obs = getattr(self.stage, "connection", None)
        if obs is None or obs.epoch == self._link_epoch:
            return
        with self._link_lock:
            if obs.epoch == self._link_epoch:
                return
            self._link_epoch = obs.epoch
            expected = tuple(self._counter[a] for a in AXES)
            if tuple(obs.counters) == expected:
                log.info("stage reconnected%s; counters %s as left: nothing moved", " after a board reset"
                         if obs.reset else "", list(expected))
                return
            # the counters no longer count in our frame: keep the estimate (the stage is where it was, give or
            # take the move cut short), re-base the counters, forget the slack, and doubt the position
            changed = [a for a, c, e in zip(AXES, obs.counters, expected) if c != e]
            for a, c in zip(AXES, obs.counters):
                self._counter[a] = int(c)
            self.forget_slack(changed)
            self._apply_step_guard()
            what = "the board reset" if obs.reset else \
                "a move was cut short" if obs.stopped_move else "the board was moved by another program"
            self.mark_unverified(f"after a reconnection the board reports {list(obs.counters)} but the last known "
                                 f"counters were {list(expected)} ({what})")

    @contextmanager
    def driven_by(self, *, wait: Callable[[], None] | None = None,
                  check_cancelled: Callable[[], None] | None = None, profile: StageProfile | None = None,
                  objective: ObjectiveProfile | None = None, frame_as_it_stands: bool = False):
        """For the duration of a job: its stage wait and cancel check, and (optionally) the profiles it
        works on. The position, slack and "verified" carry on unchanged through it: they are the session's.
        `frame_as_it_stands`: a job whose moves are all relative to where it starts (a scan around the current
        position) may run while the position is unverified; it stays unverified afterwards."""
        saved = (self._wait, self._check_cancelled, self.profile, self.objective)
        unverified = None if self.position_verified or not frame_as_it_stands else self.unverified_reason
        if unverified is not None:
            self.position_verified = True
        if wait is not None:
            self._wait = wait
        if check_cancelled is not None:
            self._check_cancelled = check_cancelled
        if profile is not None:
            self.set_profile(profile)
        if objective is not None:
            self.objective = objective
        try:
            yield self
        finally:
            if unverified is not None and self.position_verified:
                self.position_verified, self.unverified_reason = False, unverified
            self._wait, self._check_cancelled = saved[0], saved[1]
            if profile is not None:
                self.set_profile(saved[2])
            if objective is not None:
                self.objective = saved[3]

    # --- profile, limits, state ---------------------------------------------------------------------
    def set_profile(self, profile: StageProfile) -> None:
        """Use a (new) stage profile: each slack estimate keeps its place in the band (taken up stays taken up
        when a calibration changes the width), the guard is updated."""
        old = getattr(self, "profile", None)
        self.profile = profile
        for a in AXES:
            hb_old = old.axis(a).backlash_steps / 2.0 if old is not None else 0.0
            if hb_old > 0:
                self._s[a] *= self._half(a) / hb_old
            self._s[a] = self._slack_after(a, self._s[a], 0)
        self._apply_step_guard()

    def _half(self, a: str) -> float:
        return self.profile.axis(a).backlash_steps / 2.0

    def _slack_after(self, a: str, s: float, m: float) -> float:
        """The slack after a command of `m` steps from slack `s`: the model's clip into [−b/2, +b/2]."""
        hb = self._half(a)
        return min(max(s + m, -hb), hb)

    def _ups(self, a: str) -> float:
        return self.profile.axis(a).um_per_step

    def _apply_step_guard(self) -> None:
        """Translate the µm soft limits into the driver's step guard (a backstop a little wider than the
        limits: the counters run ahead of the stage by the slack, and detours take up to 2b more)."""
        lim = self.profile.limits
        setter = getattr(self.stage, "set_step_range", None)
        if setter is None:
            return
        for a, rng in (("x", lim.x_um), ("y", lim.y_um), ("z", (lim.z_min_um, None))):
            ups, b = self._ups(a), self.profile.axis(a).backlash_steps
            off = self._counter[a] - self._q[a]  # counter − position estimate
            lo = None if rng[0] is None else int(math.floor(rng[0] / ups + off - 2 * b - 10))
            hi = None if rng[1] is None else int(math.ceil(rng[1] / ups + off + 2 * b + 10))
            setter(a, lo, hi)

    def _restore(self, state: dict | None) -> None:
        """At start: the saved state counts only if the stage's counters are the ones it was saved with."""
        if not state:
            self.mark_unverified(f"no persisted position ({self.store.state_path if self.store else '?'}); home "
                                 "or confirm the position")
            return
        try:
            counters = [int(state["counters"][a]) for a in AXES]
            if counters != [self._counter[a] for a in AXES]:
                log.info("stage counters differ from the saved state: slack and position not restored")
                self.mark_unverified(f"the board reports {[self._counter[a] for a in AXES]} but the last known "
                                     f"position was {counters} (board reset or moved by another program)")
                return
            for a in AXES:
                self._q[a] = float(state["position_steps"][a])
                self._s[a] = float(state["slack_steps"][a])
                self._last_dir[a] = int(state["last_dir"][a])
                self.slack_known[a] = bool(state["slack_known"][a])
            self.position_verified = bool(state.get("position_verified", True))
            self.unverified_reason = str(state.get("unverified_reason", ""))
        except (KeyError, TypeError, ValueError):
            log.warning("stage state file unreadable; slack and position not restored")
            self.mark_unverified(f"the persisted position ({self.store.state_path if self.store else '?'}) is "
                                 "unreadable; home or confirm the position")

    def state(self) -> dict:
        return {"counters": dict(self._counter), "position_steps": dict(self._q), "slack_steps": dict(self._s),
                "last_dir": dict(self._last_dir), "slack_known": dict(self.slack_known),
                "position_um": {a: self._q[a] * self._ups(a) for a in AXES},
                "position_verified": self.position_verified, "unverified_reason": self.unverified_reason}

    def save_state(self) -> None:
        if self.store is not None:
            try:
                self.store.save_state(self.state())
            except OSError as exc:
                log.warning("could not save the stage state: %s", exc)

    def forget_slack(self, axes=AXES) -> None:
        for a in axes:
            self._s[a] = 0.0
            self._last_dir[a] = 0
            self.slack_known[a] = False

    def manual_motion(self, reason: str = "the stage was moved by hand") -> None:
        """Someone moved the stage by hand: the slack is unknown, and so is the position."""
        self.forget_slack()
        self.mark_unverified(reason)

    def mark_unverified(self, reason: str) -> None:
        self.position_verified = False
        self.unverified_reason = reason
        log.warning("position unverified: %s", reason)
        self.save_state()

    def confirm_position(self) -> None:
        """The user vouches for the position estimate as it stands."""
        self.position_verified = True
        self.unverified_reason = ""
        self.save_state()

    def keep_position(self) -> None:
        """The operator keeps the position as it stands after it was doubted: if the stage was moved by hand
        meanwhile, the frame is now shifted by that move, so what was stored before it is flagged."""
        doubted = None if self._verified else self.unverified_reason
        self.confirm_position()
        if doubted is not None:
            self._frame_changed(FrameChange(f"kept the position after: {doubted}", uncertain=True))

    def adopt_profile(self, profile: StageProfile) -> None:
        """The stored stage profile changed (a calibration, the settings): use it from now on. The position is
        counted in steps, so a new µm/step re-scales every µm position, the stored ones too."""
        old = {a: self._ups(a) for a in AXES}
        self.set_profile(profile)
        scale = {a: self._ups(a) / old[a] for a in AXES if self._ups(a) != old[a]}
        if scale:
            self._frame_changed(FrameChange("a new µm/step", scale=scale))

    def _frame_changed(self, change: FrameChange) -> None:
        for listener in list(self.frame_listeners):
            try:
                listener(change)
            except Exception:  # noqa: BLE001 - the motion goes on; the listener's owner logs what it lost
                log.exception("frame change (%s): a listener failed", change.reason)

    def zero(self) -> None:
        """Here is the origin: the stage's counters are zeroed and the position estimate with them (0 µm on every
        axis), the slack kept, the position verified."""
        self._sync()
        was_um = {a: self._q[a] * self._ups(a) for a in AXES}
        self.stage.zero()
        self._link_epoch = self._epoch_now()
        self._counter = {a: 0 for a in AXES}
        self._q = {a: 0.0 for a in AXES}
        self._apply_step_guard()
        self.confirm_position()
        self._frame_changed(FrameChange("zeroed here", offset_um=was_um))

    def set_position_um(self, x_um: float | None = None, y_um: float | None = None,
                        z_um: float | None = None, *, keep_slack: bool = False) -> None:
        """The stage is at this position (µm; None: that axis unchanged), as measured (re-localization):
        the estimate is set, the slack of those axes forgotten (`keep_slack`: kept, for a caller that took it
        up before measuring), the position verified."""
        self._sync()
        for a, v in zip(AXES, (x_um, y_um, z_um)):
            if v is None:
                continue
            if not math.isfinite(v):
                raise ValueError(f"{a}_um must be a finite number (got {v})")
            self._q[a] = v / self._ups(a)
            if not keep_slack:
                self.forget_slack((a,))
        self._apply_step_guard()
        self.confirm_position()

    def home(self, endstop=None, axes=("z",), params=None, *, final_backoff_um: float = 0.0,
             cancel=None, on_phase=None) -> "HomeReport":
        """Home `axes` on their low-end switches (`retroscope.devices.homing`: `endstop`, or the board's own when
        None) and carry the frame over: a homed axis counts µm from its switch (0 at the switch, met from above,
        so its slack is taken up negatively); the other axes keep their µm although the board re-zeroed their
        counters. Then `final_backoff_um` up off the switch, as a raw move. `params`: one `HomingParams`, or one
        per axis (their steps differ in µm). An unverified position stays so unless all three axes were homed (a
        hand move may have shifted x/y too); a verified one stays verified.

        A homing that fails or is cancelled raises with the stage stopped and the frame unchanged (the moves it
        made are then seen as raw moves, like any counter change)."""
        from retroscope.devices.homing import HomingParams, home

        axes = tuple(axes)
        if not axes or len(set(axes)) != len(axes) or any(a not in AXES for a in axes):
            raise ValueError(f"home: axes must be distinct axes out of {list(AXES)} (got {list(axes)})")
        if not (math.isfinite(final_backoff_um) and final_backoff_um >= 0):
            raise ValueError(f"final_backoff_um must be a finite number >= 0 (got {final_backoff_um})")
        # the final back-off is made here once the frame is set, so a cancel during it cannot strand zeroed counters
        per_axis = {a: ((params.get(a) if isinstance(params, dict) else params) or HomingParams())
                    .model_copy(update={"final_backoff_steps": 0}) for a in axes}
        # the board homes all its axes in one command; an external switch one axis at a time (each zeroes all)
        batches = [axes] if endstop is None else [(a,) for a in axes]
        report = HomeReport()
        for batch in batches:
            self._sync()
            res = home(_LatchedStage(self.stage, self.stop_latch), batch, endstop, per_axis[batch[0]], cancel=cancel, on_phase=on_phase)
            report.switch_before_um.update(self._rehomed(batch, res))
            report.results.extend(res)
        if set(axes) == set(AXES):
            self.confirm_position()
        self._apply_step_guard()  # the driver's guard was in the old counters: all axes move to the new ones
        self.save_state()
        if report.switch_before_um:
            self._frame_changed(FrameChange(f"homed {', '.join(sorted(report.switch_before_um))}",
                                            offset_um=dict(report.switch_before_um)))
        if final_backoff_um:
            self.move_raw_steps(**{f"d{a}": int(round(final_backoff_um / self._ups(a))) for a in axes})
        return report

    def _rehomed(self, homed: tuple[str, ...], results: list) -> dict[str, float]:
        """The counters were zeroed at the switch of each `homed` axis: set the frame from the homing results.
        Returns where each switch lay in the previous frame (µm), where the counter at the switch is known."""
        before = results[0].other_axes_before_zero
        now = dict(zip(AXES, self.stage.position_steps()))
        shifted = {}
        for a in AXES:
            if a in homed:
                hit = next((r.final_hit_steps for r in results if r.axis == a), None)
                if hit is not None:
                    self._account(a, hit - self._counter[a])
                    shifted[a] = self._q[a] * self._ups(a)
                self._q[a] = 0.0
                self._s[a] = -self._half(a)  # the switch is met from above
                self._last_dir[a] = -1
                self.slack_known[a] = True
                if now[a]:  # the firmware's retreat after its own homing: a raw move off the switch
                    self._account(a, now[a])
            elif a in before and before[a] != self._counter[a]:
                self._account(a, before[a] - self._counter[a])  # moved during the homing: a raw move
            # a re-zeroed counter that did not move keeps the axis' µm: only the counter changes
            self._counter[a] = now[a]
        return shifted

    def emergency_stop(self, by: str) -> None:
        """Latch the stop (every later motor command is refused), then stop the stage. Raises what the stage
        raises when the board did not acknowledge (the link is down: the stage may still be moving)."""
        lock = self.stop_latch._lock  # noqa: SLF001
        self.stop_latch.latch(by)
        in_flight = not lock.acquire(blocking=False)  # a command that passed the check before the latch
        if not in_flight:
            lock.release()
        self.stage.stop()
        if in_flight and lock.acquire(timeout=2.0):  # it has gone out by now: stop what it started
            try:
                self.stage.stop()
            finally:
                lock.release()

    def clear_stop(self, by: str) -> None:
        """A person acts (a manual move or jog, a job they start): motor commands may go out again."""
        self.stop_latch.clear(by)

    def release(self) -> None:
        """De-energise the motors (28BYJ-48s get hot holding); position and slack are kept (see above)."""
        self.stage.release()
        self.save_state()

    # --- readings -----------------------------------------------------------------------------------
    def position_um(self) -> tuple[float, float, float]:
        self._sync()
        return tuple(self._q[a] * self._ups(a) for a in AXES)  # type: ignore[return-value]

    def slack_steps(self) -> dict[str, float]:
        return dict(self._s)

    def _counters_now(self) -> tuple[int, int, int]:
        """The stage's counters, without asking where the stage already knows them (`known_position_steps`)."""
        known = getattr(self.stage, "known_position_steps", None)
        counters = known() if known is not None else None
        return counters if counters is not None else self.stage.position_steps()

    def _sync(self) -> None:
        """Counters that changed behind our back are taken as a raw move (a reconnection is judged first)."""
        while True:
            self._check_link()
            epoch = self._link_epoch
            counters = self._counters_now()
            self._check_link()
            if self._link_epoch == epoch:  # no reconnection between the two looks
                break
        now = dict(zip(AXES, counters))
        for a in AXES:
            delta = now[a] - self._counter[a]
            if delta:
                self._account(a, delta)
                self._counter[a] = now[a]

    def _account(self, a: str, m: int) -> None:
        s_new = self._slack_after(a, self._s[a], m)
        self._q[a] += m - (s_new - self._s[a])
        if abs(m) >= 2 * self._half(a):
            self.slack_known[a] = True
        self._s[a] = s_new
        self._last_dir[a] = _sign(m)

    def _predict(self, m: dict[str, int]) -> dict[str, float]:
        """Expected stage displacement (steps) of a command, by the slack model."""
        return {a: m.get(a, 0) - (self._slack_after(a, self._s[a], m.get(a, 0)) - self._s[a]) for a in AXES}

    # --- commands -----------------------------------------------------------------------------------
    def _check_limits(self, legs: list[dict[str, int]], target: dict[str, int] | None = None) -> None:
        """Every leg's end (by the slack model) and the requested end point `target` (a displacement) must lie
        within the soft limits: one check per move, before anything moves."""
        if target is not None:
            self._check_within_limits({a: self._q[a] + target.get(a, 0) for a in AXES})
        q = dict(self._q)
        s = dict(self._s)
        for leg in legs:
            for a in AXES:
                m = leg.get(a, 0)
                s_new = self._slack_after(a, s[a], m)
                q[a] += m - (s_new - s[a])
                s[a] = s_new
            self._check_within_limits(q)

    def _check_within_limits(self, q: dict[str, float]) -> None:
        """`SoftLimitError` if the position estimate `q` (steps) lies outside a soft limit."""
        lim = self.profile.limits
        for a, rng in (("x", lim.x_um), ("y", lim.y_um)):
            pos = q[a] * self._ups(a)
            if not rng[0] - 1e-6 <= pos <= rng[1] + 1e-6:
                raise SoftLimitError(f"move refused: {a} would reach {pos:.1f} µm, outside the soft limit "
                                     f"{a}_um = [{rng[0]:g}, {rng[1]:g}] µm; nothing was moved")
        if lim.z_min_um is not None:
            pos = q["z"] * self._ups("z")
            if pos < lim.z_min_um - 1e-6:
                raise SoftLimitError(f"move refused: z would reach {pos:.1f} µm, below the soft limit "
                                     f"z_min_um = {lim.z_min_um:g} µm (collision side); nothing was moved")

    def _command(self, m: dict[str, int], report: MoveReport | None, wait: bool = True) -> None:
        """Send one move (and wait for it). A lost reply (`transient` device error: the serial link dropped a
        line) leaves the move's state unknown: the board's counters resolve it (`_resolve_lost_move`), then the
        move is accepted, finished, or failed with advice; at most `reply_retries` times per move."""
        steps = {a: int(m.get(a, 0)) for a in AXES}
        if not any(steps.values()):
            return
        self._check_cancelled()
        sent: tuple | None = None  # the counters the move ends at, the model before it, the link's epoch
        for attempt in range(self.reply_retries + 1):
            try:
                if sent is None:
                    self._refuse_if_moving(f"move {steps}")
                    self._sync()
                    before, epoch = self._model(), self._link_epoch
                    target = {a: self._counter[a] + steps[a] for a in AXES}
                    sent = (target, before, epoch)  # before sending: a lost `mr` reply leaves it unknown
                    self._send(steps)
                else:
                    left = self._resolve_lost_move(steps, *sent)
                    if any(left.values()):
                        self._send(left)
                if wait:
                    self.wait_idle()
                break
            except Exception as exc:  # noqa: BLE001  (only a transient device error is retried; the rest raises)
                lost = _transient(exc)
                if lost is None:
                    raise
                if attempt >= self.reply_retries:
                    self._give_up(steps, lost)
                self.retries += 1
                log.warning("move %s: %s; retry %d of %d (the board's counters say where the move got to)",
                            steps, lost, attempt + 1, self.reply_retries)
                if sent is not None:
                    self._restore_model(sent[1])  # the counters, read next, say what the move did
                self._check_cancelled()
        if report is not None:
            report.commands.append((steps["x"], steps["y"], steps["z"]))

    def _send(self, steps: dict[str, int]) -> None:
        """One motor command, under the e-stop latch, and its accounting (as if it ends at its target)."""
        with self.stop_latch._lock:  # noqa: SLF001  (the check and the command are one step for the e-stop)
            self.stop_latch.check(f"move {steps}")
            try:
                self.stage.move_steps(steps["x"], steps["y"], steps["z"])
            except DeviceError as exc:
                if type(exc).__name__ == "MoveInProgressError":  # another caller's move started meanwhile
                    raise StageBusyError(f"move {steps} refused: {exc}") from exc
                raise MotionError(f"stage refused the move {steps}: {exc}",
                                  advice=getattr(exc, "advice", None)) from exc
        for a in AXES:
            if steps[a]:
                self._account(a, steps[a])
                self._counter[a] += steps[a]

    def _model(self) -> tuple:
        return (dict(self._counter), dict(self._q), dict(self._s), dict(self._last_dir), dict(self.slack_known))

    def _restore_model(self, model: tuple) -> None:
        c, q, s, d, k = model
        self._counter, self._q, self._s, self._last_dir, self.slack_known = \
            dict(c), dict(q), dict(s), dict(d), dict(k)

    def _resolve_lost_move(self, steps: dict[str, int], target: dict[str, int], before: tuple,
                           epoch: int | None) -> dict[str, int]:
        """After a lost reply: wait for a move still running (the board took it), then read the counters. At the
        target: done; between the start and the target (the driver stopped it on the error, or it never
        arrived): the steps left, in the move's own direction; anywhere else: `MotionError`."""
        if self.stage.is_moving():
            self.wait_idle()
        self._sync()  # what the move did, accounted from the model before it
        if self._link_epoch != epoch:  # the board reconnected meanwhile: its counters say nothing of this move
            raise MotionError(f"move {steps}: the Sangaboard reconnected while the move's reply was lost; the "
                              "position is unverified", advice="re-localize (Find position) before moving on")
        start = before[0]
        left = {a: target[a] - self._counter[a] for a in AXES}
        for a in AXES:
            lo, hi = sorted((start[a], target[a]))
            if not lo <= self._counter[a] <= hi:
                self.mark_unverified(f"after a lost reply the board's {a} counter is {self._counter[a]}, outside "
                                     f"the move {steps} from {start[a]}")
                raise MotionError(f"move {steps}: after a lost reply the board's {a} counter reads "
                                  f"{self._counter[a]}, not between the move's start {start[a]} and its end "
                                  f"{target[a]}; the stage was left there",
                                  advice="re-localize (Find position) before moving on")
        log.info("move %s after a lost reply: the counters say %s", steps,
                 "done" if not any(left.values()) else f"{left} steps left: finishing it")
        return left

    def _give_up(self, steps: dict[str, int], exc: DeviceError) -> None:
        """Retries spent: stop the stage (best effort), doubt the position, one clear error with advice."""
        try:
            self.stage.stop()
        except Exception as stop_exc:  # noqa: BLE001  (the board that does not answer may not stop either)
            log.warning("move %s: could not stop the stage after the lost replies: %s", steps, stop_exc)
        self.mark_unverified(f"the stage stopped answering during the move {steps}")
        raise MotionError(f"move {steps}: the stage did not answer ({self.reply_retries} retries): {exc}; "
                          "the stage was stopped", advice=getattr(exc, "advice", None)) from exc

    def _refuse_if_moving(self, what: str) -> None:
        """A move while one is in flight is refused at once, never queued behind it."""
        try:
            moving = self.stage.is_moving()
        except DeviceError as exc:
            raise MotionError(f"{what} refused: {exc}") from exc
        if moving:
            raise StageBusyError(f"{what} refused: the stage is still moving; wait for it or stop it "
                                 "(nothing was sent)")

    def wait_idle(self) -> None:
        if self._wait is not None:
            self._wait()
        else:
            self.stage.wait_until_idle(self.timeout_s)
        self._check_cancelled()

    def _legs(self, d: dict[str, int], mode: str, state: tuple[dict, dict] | None = None
              ) -> list[dict[str, int]]:
        """Commands (steps) for a requested displacement per axis, in a compensation mode, from the current
        slack state or from `state` = (slack, last_dir)."""
        if mode not in COMPENSATIONS:
            raise ValueError(f"mode must be one of {', '.join(COMPENSATIONS)} (got {mode!r})")
        slack, last_dir = state if state is not None else (self._s, self._last_dir)
        legs: list[dict[str, int]] = [{}, {}]
        for a in AXES:
            n = int(d.get(a, 0))
            if n == 0:
                continue
            b, hb, s = self.profile.axis(a).backlash_steps, self._half(a), slack[a]
            if mode == "raw":
                legs[0][a] = n
            elif mode == "sign":
                rev = last_dir[a] != 0 and _sign(n) != last_dir[a]
                legs[0][a] = n + (_sign(n) * int(round(b)) if rev else 0)
            elif mode == "slack_state":
                legs[0][a] = int(round(n + _sign(n) * hb - s))
            else:  # overshoot: finish every move with a positive approach longer than the backlash
                if n > 0 and s >= hb - 0.5:
                    legs[0][a] = n
                else:
                    # counter change that leaves the stage n further with the slack at +b/2: n + (b/2 − s)
                    o = int(math.ceil(b + max(10.0, 0.25 * b)))
                    total = int(round(n + hb - s))
                    legs[0][a], legs[1][a] = total - o, o
        return [leg for leg in legs if any(leg.values())]

    def _plan(self, parts: list[dict[str, int]], mode: str) -> list[dict[str, int]]:
        """Commands for several displacements in a row, each planned from the slack state the previous
        ones will leave."""
        slack, last_dir = dict(self._s), dict(self._last_dir)
        out = []
        for part in parts:
            for leg in self._legs(part, mode, (slack, last_dir)):
                out.append(leg)
                for a, m in leg.items():
                    if m:
                        slack[a] = self._slack_after(a, slack[a], m)
                        last_dir[a] = _sign(m)
        return out

    # --- public moves -------------------------------------------------------------------------------
    def move_raw_steps(self, dx: int = 0, dy: int = 0, dz: int = 0, wait: bool = True) -> MoveReport:
        """Exactly these counter steps, no compensation (the slack estimate is still updated)."""
        d = {"x": int(dx), "y": int(dy), "z": int(dz)}
        report = MoveReport(tuple(d[a] * self._ups(a) for a in AXES), "raw", False)  # type: ignore[arg-type]
        self._check_limits([d])
        self._command(d, report, wait)
        self.save_state()
        return report

    def move_by_steps(self, dx: int = 0, dy: int = 0, dz: int = 0, *, mode: str | None = None,
                      closed_loop: bool | None = None, wait: bool = True,
                      target_um: tuple[float, float] | None = None) -> MoveReport:
        """Move the stage by this many steps' worth of travel per axis, compensated by `mode`. `target_um`: the
        xy displacement (µm) the closed loop aims at when it is finer than whole steps (the µm moves give it:
        the camera then corrects to the request, not to the request rounded to steps)."""
        mode = mode or self.profile.motion.compensation
        closed = self.profile.motion.closed_loop if closed_loop is None else closed_loop
        d = {"x": int(dx), "y": int(dy), "z": int(dz)}
        report = MoveReport(tuple(d[a] * self._ups(a) for a in AXES), mode, closed)  # type: ignore[arg-type]
        if closed and (d["x"] or d["y"]):
            if target_um is not None:
                report.requested_um = (float(target_um[0]), float(target_um[1]), report.requested_um[2])
            self._closed_loop(d, mode, report, target_um)
        else:
            legs = self._legs(d, mode)
            self._check_limits(legs, d)
            for i, leg in enumerate(legs):
                self._command(leg, report, wait or i < len(legs) - 1)
        self.save_state()
        return report

    def move_by_um(self, dx_um: float = 0.0, dy_um: float = 0.0, dz_um: float = 0.0, **kw) -> MoveReport:
        for name, v in (("dx_um", dx_um), ("dy_um", dy_um), ("dz_um", dz_um)):
            if not math.isfinite(v):
                raise ValueError(f"{name} must be a finite number (got {v})")
        steps = [int(round(v / self._ups(a))) for a, v in zip(AXES, (dx_um, dy_um, dz_um))]
        return self.move_by_steps(*steps, target_um=(dx_um, dy_um), **kw)

    def change_objective(self, profile: ObjectiveProfile | None) -> MoveReport | None:
        """The nosepiece now holds `profile`: use its matrix, and move by the difference of the two objectives'
        parcentric and parfocal offsets so the same spot stays centred and in focus. Offsets count from a
        reference objective (`offsets_reference`; the reference itself has none); when the two objectives do
        not share one, nothing moves. A relative move, so it works while the position is unverified."""
        old, self.objective = self.objective, profile
        if old is None or profile is None or old.name == profile.name:
            return None
        d = objective_offset_change(old, profile)
        if d is None or not any(d):
            return None
        return self.move_by_um(*d)

    def move_to_um(self, x_um: float | None = None, y_um: float | None = None, z_um: float | None = None,
                   **kw) -> MoveReport:
        """Absolute move to the position estimate given (None: leave that axis)."""
        if not self.position_verified:
            raise PositionUnverifiedError(
                f"absolute move refused: the position is unverified ({self.unverified_reason}); re-localize "
                "against an overview (job 'relocalize'), confirm the position, or move relatively")
        self._refuse_if_moving(f"move to x_um={x_um}, y_um={y_um}, z_um={z_um}")  # first: it sees the last move end
        self._sync()
        steps, want_um = [], []
        for a, v in zip(AXES, (x_um, y_um, z_um)):
            if v is not None and not math.isfinite(v):
                raise ValueError(f"{a}_um must be a finite number (got {v})")
            d = 0.0 if v is None else v / self._ups(a) - self._q[a]
            # Within a step of the target, against the last direction: stay. The reversal's take-up lands on
            # the other direction's grid, a fraction of a step off this one (the backlash is no whole number
            # of steps), so the same target asked again reversed again: a scan's rows at one y toggled y by
            # 86 steps at every tile, each reversal with its lost-motion jitter (±75 µm on the rough stand)
            if abs(d) < 1.0 and self._last_dir[a] != 0 and _sign(d) != self._last_dir[a]:
                d = 0.0
            steps.append(int(round(d)))
            want_um.append(d * self._ups(a))
        return self.move_by_steps(*steps, target_um=(want_um[0], want_um[1]), **kw)

    def matrix(self) -> np.ndarray:
        """A (px per µm) for the current objective and camera mode."""
        if self.objective is None:
            raise ClosedLoopError("no objective profile: pixel moves and closed loop need one")
        mode = self.camera.mode.name if self.camera is not None else "full"
        modes = {m.name: (m.width, m.height) for m in self.camera.modes} if self.camera is not None else None
        a = matrix_for_mode(self.objective, mode, modes)
        if a is None:
            raise ClosedLoopError(f"objective {self.objective.name!r} has no camera↔stage matrix (run "
                                  f"'retroscope calibrate camera-stage --objective {self.objective.name}')")
        return a

    def move_by_px(self, dx_px: float, dy_px: float, **kw) -> MoveReport:
        """Move so the image content moves by (dx_px, dy_px)."""
        d_um = np.linalg.solve(self.matrix(), np.array([dx_px, dy_px], float))
        return self.move_by_um(float(d_um[0]), float(d_um[1]), 0.0, **kw)

    def tap_to_move(self, x_px: float, y_px: float, **kw) -> MoveReport:
        """Bring the tapped pixel to the image centre."""
        if self.camera is None:
            raise MotionError("tap-to-move needs a camera")
        w, h = self.camera.resolution
        if not (0 <= x_px < w and 0 <= y_px < h):
            raise ValueError(f"tap ({x_px}, {y_px}) is outside the {w}×{h} image")
        return self.move_by_px((w - 1) / 2 - x_px, (h - 1) / 2 - y_px, **kw)

    # --- closed loop --------------------------------------------------------------------------------
    def _margin(self, a: str, n: int) -> int:
        ax = self.profile.axis(a)
        sd_b = ax.backlash_sd_steps if ax.backlash_sd_steps > 0 else 0.1 * ax.backlash_steps
        frac = ax.um_per_step_sd / ax.um_per_step if ax.um_per_step_sd > 0 else 0.03
        unknown = 0.0 if self.slack_known[a] else ax.backlash_steps / 2  # the slack could be anywhere
        return int(math.ceil(3.0 * math.hypot(sd_b, frac * abs(n)) + 2 + unknown))

    def _snap(self) -> np.ndarray:
        if self.camera is None:
            raise ClosedLoopError("closed loop needs a camera")
        self._check_cancelled()
        return self.camera.snap().image

    def _closed_loop(self, d: dict[str, int], mode: str, report: MoveReport,
                     target_um: tuple[float, float] | None = None) -> None:
        from retroscope.imaging.registration import RegistrationError, register

        A = self.matrix()
        A_inv = np.linalg.inv(A)
        tol = self.profile.motion.tolerance_um
        w, h = self.camera.resolution
        hop_px = self.profile.motion.hop_fraction * min(w, h)
        target = np.array(target_um if target_um is not None else (d["x"] * self._ups("x"), d["y"] * self._ups("y")),
                          float)
        dirs, margins = {}, {}
        for a in XY:
            dirs[a] = _sign(d[a]) or _sign(self._s[a]) or 1
            margins[a] = self._margin(a, d[a])
        # Approach plan: stop a margin short of the target, coming from the target's direction.
        plan: list[dict[str, int]] = [{}, {}]
        for a in XY:
            n, m, k = d[a], margins[a], dirs[a]
            if n == 0:
                continue
            if abs(n) > m:
                plan[0][a] = n - k * m
            else:  # too short to aim short from here: go past the start the other way, then approach
                plan[0][a], plan[1][a] = n - k * 2 * m, k * m
        plan[0]["z"] = d["z"]
        plan = [p for p in plan if any(p.values())]
        # The legs of the plan in the chosen mode, split into hops the camera can follow.
        legs: list[dict[str, int]] = []
        for leg in self._plan(plan, mode):
            legs.extend(self._hops(leg, A, hop_px))
        self._check_limits(legs, d)
        ref = start = self._snap()
        measured = np.zeros(2)
        q_start = {a: self._q[a] for a in XY}

        def measure_after(leg: dict[str, int], ref_img: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            pred = self._predict(leg)
            prior = A @ np.array([pred["x"] * self._ups("x"), pred["y"] * self._ups("y")])
            self._command(leg, report)
            img = self._snap()
            try:
                r = register(ref_img, img, prior=(float(prior[0]), float(prior[1])))
            except RegistrationError as exc:
                raise ClosedLoopError(f"closed loop: cannot register the view ({exc})") from exc
            report.registrations += 1
            if not r.ok():
                report.rejected_measurements += 1
                raise ClosedLoopError(
                    f"closed loop: the view cannot be registered (quality {r.quality:.3f}, phase correlation and "
                    f"template matching differ by {r.disagreement_px:.1f} px): no texture in the field?")
            return A_inv @ r.vector, img

        def from_start(measured: np.ndarray, img: np.ndarray) -> np.ndarray:
            """The displacement registered against the view before the move where the two still overlap by
            half a field: the hops' registration errors add up (0.4 px after three), one registration's do not."""
            px = A @ measured
            if abs(px[0]) > 0.5 * w or abs(px[1]) > 0.5 * h:
                return measured
            try:
                r = register(start, img, prior=(float(px[0]), float(px[1])))
            except RegistrationError:
                return measured
            report.registrations += 1
            return A_inv @ r.vector if r.ok() else measured

        for leg in legs:
            dm, ref = measure_after(leg, ref)
            measured += dm
        if len(legs) > 1:
            measured = from_start(measured, ref)
        residual = target - measured
        for _ in range(self.profile.motion.max_iterations):
            corr = {a: int(round(residual[i] / self._ups(a))) for i, a in enumerate(XY)}
            if math.hypot(*residual) <= tol or not any(corr.values()):
                break
            fix: list[dict[str, int]] = [{}, {}]
            for a in XY:
                c, k = corr[a], dirs[a]
                if c == 0:
                    continue
                # past the target by more than half a step is corrected too: at 3.5-5 µm/step a step past
                # left up to 1.5 steps (7 µm), where a re-approach lands within half a step
                if _sign(c) == k:
                    fix[0][a] = c
                else:  # overshot: back off two margins before the target, re-approach to one margin short
                    m = margins[a]
                    fix[0][a], fix[1][a] = c - 2 * k * m, k * m
            fix = self._plan([f for f in fix if any(f.values())], "slack_state")
            self._check_limits(fix)
            for f in fix:
                dm, ref = measure_after(f, ref)
                measured += dm
            measured = from_start(measured, ref)
            residual = target - measured
            report.iterations += 1
        # the camera measured where the stage went: the estimate follows it, not the step accounting (which
        # carries the open-loop error the corrections removed: up to the whole backlash on an unknown slack)
        for i, a in enumerate(XY):
            self._q[a] = q_start[a] + measured[i] / self._ups(a)
        self._apply_step_guard()
        report.measured_um = (float(measured[0]), float(measured[1]))
        report.residual_um = (float(residual[0]), float(residual[1]))
        corr_left = any(int(round(residual[i] / self._ups(a))) for i, a in enumerate(XY))
        report.converged = bool(math.hypot(*residual) <= tol or not corr_left)

    def _hops(self, leg: dict[str, int], A: np.ndarray, hop_px: float) -> list[dict[str, int]]:
        """Split a command so no part moves the image by more than `hop_px` (by the slack model)."""
        pred = self._predict(leg)
        px = float(np.hypot(*(A @ np.array([pred["x"] * self._ups("x"), pred["y"] * self._ups("y")]))))
        n = max(1, int(math.ceil(px / hop_px)))
        if n == 1:
            return [leg]
        out = []
        done = {a: 0 for a in AXES}
        for i in range(1, n + 1):
            part = {a: int(round(leg.get(a, 0) * i / n)) - done[a] for a in AXES}
            for a in AXES:
                done[a] += part[a]
            out.append(part)
        return out

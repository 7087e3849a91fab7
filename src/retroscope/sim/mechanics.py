"""Mechanics of the virtual stage: stepper counters on one side, where the specimen really is on the other.

Per axis the motor turns a *drive* (its position in steps, noisy: move-length noise and missed steps); the
stage follows the drive through a backlash band. The gap `g = drive - stage` lies in the paper's slack frame
`[-b/2, +b/2]` (+b/2: fully taken up for positive moves). Inside the band the stage does not move; the last
`compliance_steps` of the band are taken up smoothly (the stage starts creeping before the gap closes, and
lags it exponentially afterwards), so the lost motion on a reversal is `b` on average, drawn afresh (and
independently) with SD `backlash_jitter_steps` at every reversal. The hard travel limits stop the stage; the motor then slips.
"""

from __future__ import annotations

import math
import threading
from collections import deque
from dataclasses import dataclass

import numpy as np

from retroscope.devices.protocols import AXES, Axis, DeviceError, StageTimeout, StepLimitError
from retroscope.sim.clock import Clock
from retroscope.sim.config import AxisConfig, StageConfig


def follow(gap: float, drive_delta: float, half_band: float, compliance: float) -> tuple[float, float]:
    """Carry the stage along a monotonic drive displacement. Returns (new gap, stage displacement), in steps."""
    if drive_delta == 0:
        return gap, 0.0
    sgn = 1.0 if drive_delta > 0 else -1.0
    g = sgn * gap  # work as if moving positively
    left = abs(drive_delta)
    c = min(compliance, 2 * half_band)
    knee = half_band - c
    if g < knee:  # free travel through the band: the stage stands still
        free = min(left, knee - g)
        g += free
        left -= free
    moved = 0.0
    if left > 0:
        if c <= 1e-9:  # a sharp corner: the stage follows rigidly once the gap is closed
            moved = left
        else:  # smooth take-up: the remaining gap decays over `c` steps of drive
            rem = half_band - g
            rem_after = rem * math.exp(-left / c)
            moved = left - (rem - rem_after)
            g = half_band - rem_after
    return sgn * g, sgn * moved


@dataclass
class _Plan:
    """One axis's part of a move: the commanded steps and what the drive will really do."""

    steps: int
    drive_delta: float  # steps the drive really turns (noise, missed steps)
    half_band: float
    start_gap: float
    start_stage: float
    start_drive: float


class AxisMechanics:
    """One axis: counter, drive, gap and stage (all in steps), with the reference's imperfections."""

    def __init__(self, name: Axis, cfg: AxisConfig, rng: np.random.Generator) -> None:
        self.name = name
        self.cfg = cfg
        self.rng = rng
        self.counter = 0
        self.stage = 0.0  # true stage position in nominal steps (µm = stage * um_per_step)
        self.half_band = cfg.backlash_steps / 2
        self.gap = float(rng.uniform(-self.half_band, self.half_band))  # unknown after a power-up
        self.drive = self.gap
        self.last_dir = 0

    @property
    def position_um(self) -> float:
        return self.stage * self.cfg.um_per_step

    def plan(self, steps: int) -> _Plan:
        cfg = self.cfg
        direction = 1 if steps > 0 else -1 if steps < 0 else 0
        half_band, gap, drive = self.half_band, self.gap, self.drive
        if direction and self.last_dir and direction != self.last_dir and cfg.backlash_jitter_steps:
            # This reversal's lost motion is drawn afresh: the band takes the new width and the gap keeps its
            # place in it (scaled), so a taken-up gap crosses exactly the new width. Redrawing only the far
            # edge would lose the mean of the old and new widths: SD jitter/√2, correlated reversal to reversal.
            half_band = max(cfg.backlash_steps + self.rng.normal(0.0, cfg.backlash_jitter_steps), 0.0) / 2
            gap = gap * half_band / self.half_band if self.half_band > 0 else 0.0
            drive = self.stage + gap  # the drive's hidden offset moves; the stage and the counter do not
        n = abs(steps)
        missed = 0
        if n and cfg.missed_step_prob and self.rng.random() < cfg.missed_step_prob:
            missed = min(n, int(self.rng.integers(1, 4)))
        scale = 1.0 + (self.rng.normal(0.0, cfg.scale_noise_frac) if cfg.scale_noise_frac and n else 0.0)
        drive_delta = direction * (n - missed) * max(scale, 0.0)
        return _Plan(steps, drive_delta, half_band, gap, self.stage, drive)

    def state_at(self, plan: _Plan, fraction: float) -> tuple[int, float, float, float]:
        """(steps done, drive, gap, stage) after `fraction` of the planned move, hard limits applied."""
        done = int(abs(plan.steps) * min(max(fraction, 0.0), 1.0))
        done = done if plan.steps >= 0 else -done
        part = plan.drive_delta * (done / plan.steps) if plan.steps else 0.0
        gap, moved = follow(plan.start_gap, part, plan.half_band, self.cfg.compliance_steps)
        stage = plan.start_stage + moved
        drive = plan.start_drive + part
        lo, hi = (t / self.cfg.um_per_step for t in self.cfg.travel_um)
        if stage < lo or stage > hi:  # the stage is at its stop; the motor slips, the gap stays closed
            stage = min(max(stage, lo), hi)
            drive = stage + gap
        return done, drive, gap, stage

    def commit(self, plan: _Plan, fraction: float) -> int:
        done, self.drive, self.gap, self.stage = self.state_at(plan, fraction)
        self.counter += done
        self.half_band = plan.half_band
        if done:
            self.last_dir = 1 if done > 0 else -1
        return done

    def slack_steps(self) -> float:
        """The true slack in the paper's frame, [-b/2, +b/2] of the configured width b."""
        half = self.cfg.backlash_steps / 2
        return min(max(self.gap, -half), half)


@dataclass
class _Move:
    t_start: float
    duration: float
    plans: dict[str, _Plan]
    z_drift_um: float


class SimStage:
    """The virtual stage behind the Stage protocol, on the simulator's clock."""

    def __init__(self, cfg: StageConfig, clock: Clock, rng: np.random.Generator) -> None:
        self.cfg = cfg
        self.clock = clock
        self._rng = rng
        self.axes = {a: AxisMechanics(a, getattr(cfg, a), rng) for a in AXES}
        self.z_drift_um = 0.0
        self._move: _Move | None = None
        # Finished moves (move, fraction done, z drift before it), for positions at past times.
        self._history: deque[tuple[_Move, float, float]] = deque(maxlen=256)
        self._lock = threading.RLock()
        self._idle = threading.Event()
        self._idle.set()
        self._range: dict[str, tuple[int | None, int | None]] = {a: (None, None) for a in AXES}
        self.released = False
        self.placed_version = 0  # bumped when the stage jumps without a move (by hand, `place_um`): frames re-render

    # --- the Stage protocol -------------------------------------------------------------------------
    def move_steps(self, dx: int = 0, dy: int = 0, dz: int = 0) -> None:
        steps = {"x": int(dx), "y": int(dy), "z": int(dz)}
        with self._lock:
            self._settle()
            if self._move is not None:
                raise DeviceError("virtual stage: a move is in progress; wait for it or stop it first")
            for a, d in steps.items():
                low, high = self._range[a]
                target = self.axes[a].counter + d
                if (low is not None and target < low) or (high is not None and target > high):
                    raise StepLimitError(
                        f"move refused: {a} would end at {target} steps, outside the allowed range "
                        f"[{low if low is not None else '-inf'}, {high if high is not None else '+inf'}]")
            n_max = max(abs(d) for d in steps.values())
            if n_max == 0:
                return
            self.released = False
            plans = {a: self.axes[a].plan(d) for a, d in steps.items()}
            xy_mm = math.hypot(dx * self.cfg.x.um_per_step, dy * self.cfg.y.um_per_step) / 1000
            drift = self.cfg.parasitic_z_um_per_mm * xy_mm * (1 if self._rng.random() < 0.5 else -1)
            self._move = _Move(self.clock.now(), n_max * self.cfg.step_delay_us * 1e-6, plans, drift)
            self._idle.clear()

    def position_steps(self) -> tuple[int, int, int]:
        with self._lock:
            self._settle()
            if self._move is None:
                return tuple(self.axes[a].counter for a in AXES)  # type: ignore[return-value]
            f = self._fraction(self.clock.now())
            return tuple(self.axes[a].counter + self.axes[a].state_at(self._move.plans[a], f)[0]
                         for a in AXES)  # type: ignore[return-value]

    def is_moving(self) -> bool:
        with self._lock:
            self._settle()
            return self._move is not None

    def wait_until_idle(self, timeout_s: float) -> None:
        deadline = self.clock.now() + timeout_s
        while True:
            with self._lock:
                self._settle()
                if self._move is None:
                    return
                end = self._move.t_start + self._move.duration
            now = self.clock.now()
            if now >= deadline:
                raise StageTimeout(f"virtual stage still moving after {timeout_s:.3f} s")
            self.clock.wait(self._idle, min(end, deadline) - now + 1e-9)

    def stop(self) -> None:
        with self._lock:
            if self._move is not None:
                self._finish(self._fraction(self.clock.now()))

    def release(self) -> None:
        with self._lock:
            self.stop()
            self.released = True

    def zero(self) -> None:
        with self._lock:
            self.stop()
            for ax in self.axes.values():
                ax.counter = 0

    def set_step_range(self, axis: Axis, low: int | None, high: int | None) -> None:
        if low is not None and high is not None and low > high:
            raise ValueError(f"step range for {axis}: low {low} > high {high}")
        self._range[axis] = (low, high)

    # --- simulator-only: ground truth and faults ----------------------------------------------------
    def true_position_um(self, t: float | None = None) -> tuple[float, float, float]:
        """Where the stage really is (µm) at simulated time `t` (default: now).

        A past `t` is answered from the recent moves (the camera renders a frame for the moment it was
        exposed, which may be before the last move ended)."""
        with self._lock:
            self._settle()
            now = self.clock.now()
            t = now if t is None else t
            move = self._move
            if move is not None and t >= move.t_start:
                return self._position_in(move, self._fraction(t), self.z_drift_um)
            for past, fraction, drift_before in reversed(self._history):
                if past.t_start <= t:
                    f = min(fraction, (t - past.t_start) / past.duration if past.duration > 0 else 1.0)
                    return self._position_in(past, f, drift_before)
            if self._history and move is None:  # before every remembered move: where the oldest began
                past, _, drift_before = self._history[0]
                return self._position_in(past, 0.0, drift_before)
            if move is not None:
                return self._position_in(move, 0.0, self.z_drift_um)
            pos = {a: self.axes[a].position_um for a in AXES}
            return pos["x"], pos["y"], pos["z"] + self.z_drift_um

    def _position_in(self, move: "_Move", fraction: float, drift_before: float) -> tuple[float, float, float]:
        pos = [self.axes[a].state_at(move.plans[a], fraction)[3] * self.axes[a].cfg.um_per_step for a in AXES]
        return pos[0], pos[1], pos[2] + drift_before + move.z_drift_um * fraction

    def true_slack_steps(self) -> tuple[float, float, float]:
        with self._lock:
            self._settle()
            return tuple(self.axes[a].slack_steps() for a in AXES)  # type: ignore[return-value]

    def move_by_hand(self, dx_um: float = 0.0, dy_um: float = 0.0, dz_um: float = 0.0) -> None:
        """Someone turns the knobs: the stage moves, the counters do not; the slack is left undefined."""
        with self._lock:
            self.stop()
            self._history.clear()  # what the motors did before no longer says where the stage is
            self.placed_version += 1
            for a, d in zip(AXES, (dx_um, dy_um, dz_um)):
                ax = self.axes[a]
                lo, hi = (t / ax.cfg.um_per_step for t in ax.cfg.travel_um)
                ax.stage = min(max(ax.stage + d / ax.cfg.um_per_step, lo), hi)
                ax.gap = float(self._rng.uniform(-ax.half_band, ax.half_band))
                ax.drive = ax.stage + ax.gap
                ax.last_dir = 0

    def place_um(self, x_um: float, y_um: float, z_um: float) -> None:
        """Put the stage at a true position (µm) with the slack taken up positively and the counters there.

        For snapshots and benchmarks that need a given field, not for anything that models a user."""
        with self._lock:
            self.stop()
            self._history.clear()
            self.placed_version += 1
            for a, v in zip(AXES, (x_um, y_um, z_um)):
                ax = self.axes[a]
                lo, hi = ax.cfg.travel_um
                if not lo <= v <= hi:
                    raise StepLimitError(f"{a}_um: {v} is outside the travel [{lo}, {hi}] µm")
                ax.stage = v / ax.cfg.um_per_step
                ax.half_band = ax.cfg.backlash_steps / 2
                ax.gap = ax.half_band
                ax.drive = ax.stage + ax.gap
                ax.counter = int(round(ax.stage))
                ax.last_dir = 1
            self.z_drift_um = 0.0

    def reset_counters(self) -> None:
        """A board reset: the motors stop and the counters restart at zero; the stage stays where it is."""
        self.zero()

    @property
    def moving_until(self) -> float | None:
        with self._lock:
            return None if self._move is None else self._move.t_start + self._move.duration

    # --- internals ----------------------------------------------------------------------------------
    def _fraction(self, t: float) -> float:
        move = self._move
        assert move is not None
        if move.duration <= 0:
            return 1.0
        return min(max((t - move.t_start) / move.duration, 0.0), 1.0)

    def _settle(self) -> None:
        if self._move is not None and self.clock.now() >= self._move.t_start + self._move.duration:
            self._finish(1.0)

    def _finish(self, fraction: float) -> None:
        move = self._move
        assert move is not None
        for a in AXES:
            self.axes[a].commit(move.plans[a], fraction)
        self._history.append((move, fraction, self.z_drift_um))
        self.z_drift_um += move.z_drift_um * fraction
        self._move = None
        self._idle.set()


class SimEndstop:
    """Limit switches on the low end of travel, where the config places them (`endstop_um`)."""

    def __init__(self, stage: SimStage) -> None:
        self._stage = stage
        self._at = {a: getattr(stage.cfg, a).endstop_um for a in AXES}

    @property
    def axes(self) -> tuple[Axis, ...]:
        return tuple(a for a in AXES if self._at[a] is not None)

    def triggered(self, axis: Axis) -> bool:
        at = self._at[axis]
        if at is None:
            raise DeviceError(f"virtual stage has no endstop on {axis} (configure stage.{axis}.endstop_um)")
        return self._stage.true_position_um()[AXES.index(axis)] <= at

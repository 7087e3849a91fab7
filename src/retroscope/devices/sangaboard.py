"""The Sangaboard stage: steps on a Sangaboard (firmware v1.0.x and v0.5) behind the Stage protocol.

The board is reached through its link (`sangaboard_link`: bytes, reader thread, request/reply matching,
reconnects, the firmware dialect); this module does steps: moves, counters, stop, step delay, endstops, the
step-range guard. On v1 moves do not block (`blocking_moves false`: `mr` answers `done.` at once and the board
keeps answering `moving?`, `p?` and `stop`). v0.5 moves block the board: `mr` answers when the move ends and
nothing else is read meanwhile, so on v0.5 a move in flight cannot be aborted (`stop()` says so).

A move costs what the stage does not already know: the counters are known without asking while nothing has
been sent since the board last reported them idle (a move seen to end is at its target: the firmware counts
every step unless stopped or an endstop cut it short), so a move after a finished one is one `mr`; a move
after one that was not waited for asks `moving?` once, and is refused at once (`MoveInProgressError`) while
that one runs. The step-level guard (`set_step_range`) refuses a move that would end outside the range.

The stage decides nothing about whether the counters can be trusted: it reports what the link observed
(`connection`: the counters at each (re)connection, a board reset, a lost move stopped) and the motion layer
(`retroscope.motion.Motion`) owns the position, "verified" and its persistence.

Errors are typed (`retroscope.devices.sangaboard_protocol`, all `DeviceError`s, re-exported here) and carry
the command and the reply. The stage is stopped on errors. There is no fallback: a missing board is an error
naming the port.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from typing import Any, Callable

from retroscope.devices.protocols import AXES, Axis, StageTimeout, StepLimitError
from retroscope.devices.sangaboard_link import (  # noqa: F401  (the public names of the driver)
    LinkEvent, LinkObservation, SangaboardConfig, SangaboardLink, _Request,
)
from retroscope.devices.sangaboard_protocol import (  # noqa: F401  (the public names of the driver)
    BoardResetError, CommandRejected, ConnectError, FirmwareVersion, LinkLostError, MoveInProgressError,
    MoveOverrunError, ProtocolError, ReplyTimeout, SangaboardError, UnsupportedFirmwareError, WaitCancelled,
    decode_line, parse_modules, parse_reply,
)

log = logging.getLogger(__name__)


def _from_link(name: str, doc: str = "") -> Any:
    """A read-only attribute of the stage that is its link's."""
    return property(lambda self: getattr(self.link, name), doc=doc or f"the link's `{name}`")


class SangaboardStage:
    """A Sangaboard behind the Stage protocol. Construct with a `SangaboardConfig`; it connects at once."""

    def __init__(self, config: SangaboardConfig, *, connect: bool = True) -> None:
        self.link = SangaboardLink(config)
        self.link.on_handshake = self._on_handshake
        self.link.subscribe(self._on_link_event)
        self._wake = threading.Condition()
        self._cancel_gen = 0
        self._range: dict[str, tuple[int | None, int | None]] = {a: (None, None) for a in AXES}
        self._last_pos: tuple[int, int, int] | None = None  # the counters as last reported or commanded
        self._counters_known = False  # `_last_pos` is what the board holds now (idle, nothing sent since)
        self._move_deadline: float | None = None  # monotonic; set while a move may be running
        self._move_target: tuple[int, int, int] | None = None
        self._endstop_hits = 0
        self._move_hits = 0  # `_endstop_hits` when the move in flight started
        if connect:
            self.connect()

    # --- what the link knows ------------------------------------------------------------------------
    config = _from_link("config", "the `SangaboardConfig` (the step delay set by `set_step_delay_us` included)")
    port = _from_link("port")
    firmware = _from_link("firmware", "the `FirmwareVersion` the board reported")
    board = _from_link("board")
    modules = _from_link("modules", "`list_modules` lines, `Type: model`")
    step_delay_us = _from_link("step_delay_us", "the board's minimum step delay (µs per step)")
    ramp_time_us = _from_link("ramp_time_us")
    protocol = _from_link("protocol", "the firmware dialect: `v1` or `v0.5`")
    link_state = _from_link("state", "`connected`, `reconnecting`, `lost`, ...")
    events = _from_link("events", "the last link events (`LinkEvent`)")

    @property
    def connection(self) -> LinkObservation | None:
        """What the last (re)connection found: its epoch, the counters, a reset, a lost move stopped."""
        return self.link.connection

    def subscribe(self, listener: Callable[[LinkEvent], None]) -> None:
        self.link.subscribe(listener)

    def link_status(self) -> dict:
        """What the link is doing (never asks the board): `connected`, `reconnecting` (a drop being retried) or
        `lost` (retried for longer than `reconnect_timeout_s`; still retried), since when, and the last position
        the board reported."""
        return {**self.link.status(),
                "last_position_steps": list(self._last_pos) if self._last_pos is not None else None}

    @property
    def has_board_endstops(self) -> bool:
        return any(m.startswith("Endstops") and "min" in m.split(":", 1)[1].split() for m in self.modules)

    @property
    def has_illumination(self) -> bool:
        return any(m.startswith("Illumination") for m in self.modules)

    def connect(self) -> None:
        """Open the port and handshake. `ConnectError` naming the port if there is no Sangaboard there."""
        self.link.connect()

    def wait_connected(self, timeout_s: float) -> None:
        self.link.wait_connected(timeout_s)

    def close(self) -> None:
        self.link.close()
        with self._wake:
            self._wake.notify_all()

    def __enter__(self) -> "SangaboardStage":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _on_handshake(self, obs: LinkObservation) -> None:
        """A (re)connection: whatever was in flight is over (the handshake stopped it); the counters are known."""
        self._move_deadline = None
        self._move_target = None
        self._last_pos = obs.counters
        self._counters_known = True

    def _on_link_event(self, ev: LinkEvent) -> None:
        if ev.kind in ("lost", "reset"):
            self._counters_known = False
        elif ev.kind == "endstop_hit":
            self._endstop_hits += 1  # the firmware cut a move short: its end is not its target

    # --- safe wrapper: errors leave the stage stopped ---------------------------------------------------
    def _stop_quietly(self) -> None:
        try:
            if self.firmware is not None and self.firmware.protocol == "v1" and self.link.ready:
                self.link.write_stop()
        except Exception as exc:
            log.warning("Sangaboard on %s: could not stop the stage after an error: %s", self.port, exc)

    def _guarded(self, fn: Callable[[], Any], *, stop_on_error: bool = True) -> Any:
        try:
            return fn()
        except (ProtocolError, ReplyTimeout, CommandRejected, BoardResetError):
            self._counters_known = False
            self._move_target = None  # a move in flight may be cut short (stopped below): only `p?` tells its end
            if stop_on_error:
                self._stop_quietly()
            raise

    def query(self, command: str, *, timeout_s: float | None = None) -> str:
        """Send any one-line command and return its reply line (errors still raise). For tools and tests."""
        self._counters_known = False  # it may move or re-zero the board
        return self._guarded(lambda: self.link.query(command, timeout_s=timeout_s, parse=False))

    def set_step_delay_us(self, us: int) -> int:
        """Set the board's minimum step delay (`dt`: µs per step, i.e. the motor speed) and keep it for
        reconnects; returns what the board then reports."""
        us = int(us)
        self._guarded(lambda: self.link.query(f"dt {us}"))
        self.link.config = self.link.config.model_copy(update={"step_delay_us": us})
        self.link.step_delay_us = self._guarded(lambda: self.link.query("dt?"))
        return self.link.step_delay_us

    # --- the Stage protocol -------------------------------------------------------------------------
    def known_position_steps(self) -> tuple[int, int, int] | None:
        """The counters without asking the board, when nothing has been sent since it last reported them idle;
        None when only asking can tell (a move not seen to end, an error, a raw command, the link down)."""
        if self.link.ready and self._counters_known and self._move_deadline is None \
                and self.link.blocking_move is None:
            return self._last_pos
        return None

    def move_steps(self, dx: int = 0, dy: int = 0, dz: int = 0) -> None:
        d = tuple(int(v) for v in (dx, dy, dz))
        if (dx, dy, dz) != d:
            raise ValueError(f"move_steps: steps must be integers (got {(dx, dy, dz)})")
        if not any(d):
            return
        self._guarded(lambda: self._move(d))  # type: ignore[arg-type]

    def move_to_steps(self, x: int, y: int, z: int) -> None:
        """Absolute move in counter steps (whether the counters can be trusted is the motion layer's call)."""
        with self.link.lock:
            pos = self.known_position_steps() or self.position_steps()
            self.move_steps(x - pos[0], y - pos[1], z - pos[2])

    def _move(self, d: tuple[int, int, int]) -> None:
        with self.link.lock:
            if self._move_in_flight():
                raise MoveInProgressError(f"Sangaboard on {self.port}: a move is in progress; wait for it or stop "
                                          "it first (nothing was sent)", command=f"mr {d[0]} {d[1]} {d[2]}",
                                          port=self.port)
            pos = self.known_position_steps() or self._read_counters()
            target = tuple(p + v for p, v in zip(pos, d))
            for a, delta, t in zip(AXES, d, target):
                low, high = self._range[a]
                if delta and ((low is not None and t < low) or (high is not None and t > high)):
                    raise StepLimitError(
                        f"move refused: {a} would end at {t} steps, outside the allowed range "
                        f"[{low if low is not None else '-inf'}, {high if high is not None else '+inf'}]")
            n = max(abs(v) for v in d)
            duration = n * self.step_delay_us * 1e-6 * (1 + self.config.move_margin_frac) \
                + 2 * self.ramp_time_us * 1e-6 + self.config.move_margin_s
            command = f"mr {d[0]} {d[1]} {d[2]}"
            self._counters_known = False  # until the move is seen to end
            self._move_hits = self._endstop_hits
            if self.protocol == "v1":
                self.link.query(command)
                self._move_deadline = time.monotonic() + duration
            else:
                req = self.link.start_blocking_move(command, time.monotonic() + duration
                                                    + self.config.reply_timeout_s)
                self._move_deadline = req.deadline
            self._move_target = target  # type: ignore[assignment]
            self._last_pos = target  # type: ignore[assignment]

    def _read_counters(self) -> tuple[int, int, int]:
        pos = self.link.query("p?")
        self._last_pos = pos
        self._counters_known = self._move_deadline is None and self.link.blocking_move is None
        return pos

    def _move_in_flight(self) -> bool:
        """Whether a move may still run (asks the board only when it might)."""
        if self.firmware is not None and self.firmware.protocol == "v0.5":
            return self._blocking_move_running()
        if self._move_deadline is None:
            return False
        moving = self.link.query("moving?")
        if not moving:
            self._move_finished()
        return moving

    def _blocking_move_running(self) -> bool:
        req = self.link.blocking_move
        if req is None:
            return False
        if req.done.is_set():
            self.link.blocking_move = None
            if req.error is not None:
                raise req.error
            reply = parse_reply(req.command, decode_line(req.lines[0], req.command), blocking=True)
            self._move_finished(cut_short=reply == "stopped")
            return False
        if time.monotonic() > req.deadline:
            self.link.abandon(req)
            self._move_deadline = None
            raise MoveOverrunError(f"Sangaboard on {self.port}: {req.command!r} did not finish by its deadline",
                                   command=req.command, port=self.port)
        return True

    def _move_finished(self, cut_short: bool = False) -> None:
        """The board says the move ended: at its target, unless something cut it short."""
        target, self._move_target, self._move_deadline = self._move_target, None, None
        if target is not None and not cut_short and self._endstop_hits == self._move_hits:
            self._last_pos, self._counters_known = target, True

    def position_steps(self) -> tuple[int, int, int]:
        return self._guarded(lambda: self._locked(self._read_counters), stop_on_error=False)

    def _locked(self, fn: Callable[[], Any]) -> Any:
        with self.link.lock:
            return fn()

    def is_moving(self) -> bool:
        def check() -> bool:
            with self.link.lock:
                if self.protocol == "v0.5":
                    return self._blocking_move_running()
                if self._move_deadline is None and self._counters_known:
                    return False  # nothing sent since the board was last seen idle
                moving = self.link.query("moving?")
                if not moving and self._move_deadline is not None:
                    self._move_finished()
                return moving
        return self._guarded(check)

    def wait_until_idle(self, timeout_s: float, cancel: threading.Event | None = None) -> None:
        """Poll `moving?` every `poll_interval_s` (sleeping between polls) until idle. `StageTimeout` after
        `timeout_s` (the move goes on); `MoveOverrunError` (and a stop) if the board moves well past the
        move's deadline; `WaitCancelled` if `cancel` is set or `cancel_waits()` is called."""
        t_end = time.monotonic() + timeout_s
        gen = self._cancel_gen
        while True:
            if not self.is_moving():
                return
            now = time.monotonic()
            if self._move_deadline is not None and now > self._move_deadline:
                self._stop_quietly()
                self._counters_known = False
                raise MoveOverrunError(f"Sangaboard on {self.port}: still moving past the move's deadline "
                                       "(step count x step delay + margin); stopped", port=self.port)
            if now >= t_end:
                raise StageTimeout(f"Sangaboard on {self.port}: still moving after {timeout_s:.3f} s")
            if cancel is not None and cancel.is_set() or gen != self._cancel_gen:
                raise WaitCancelled(f"Sangaboard on {self.port}: wait cancelled", port=self.port)
            with self._wake:
                self._wake.wait(min(self.config.poll_interval_s, max(t_end - now, 0.0)))
            if cancel is not None and cancel.is_set() or gen != self._cancel_gen:
                raise WaitCancelled(f"Sangaboard on {self.port}: wait cancelled", port=self.port)

    def cancel_waits(self) -> None:
        """Wake every `wait_until_idle` with `WaitCancelled` (the move itself goes on: call stop())."""
        self._cancel_gen += 1
        with self._wake:
            self._wake.notify_all()

    def stop(self) -> None:
        """Emergency stop: `stop` goes out at once (not queued behind a waiting command), then `p?`."""
        self.emergency_stop()

    def emergency_stop(self) -> tuple[int, int, int]:
        """Abort the move in flight at once and return the board's counters afterwards."""
        if self.firmware is not None and self.firmware.protocol == "v0.5":
            if self._blocking_move_running():
                raise SangaboardError(
                    f"Sangaboard on {self.port} runs firmware v0.5, which reads no command while it moves: "
                    f"the move in flight cannot be aborted (it ends within "
                    f"{max((self._move_deadline or 0) - time.monotonic(), 0):.1f} s)", command="stop",
                    port=self.port)
            return self.position_steps()
        self._counters_known = False
        try:
            self.link.write_stop()
        except SangaboardError:
            self.link.stop_owed = True  # not acknowledged: `stop` goes out first thing when the link is back
            raise
        self.link.stop_owed = False
        with self._wake:
            self._wake.notify_all()
        with self.link.lock:
            self._move_deadline = None
            self._move_target = None
            return self._read_counters()

    def _stop_before(self) -> None:
        """A command that must not run under a move (release, zero): the move in flight is stopped first."""
        if self._move_in_flight():
            self.link.write_stop()
            self._move_deadline = self._move_target = None
            self._counters_known = False

    def release(self) -> None:
        def do() -> None:
            with self.link.lock:
                self._stop_before()
                self.link.query("release")
        self._guarded(do)

    def zero(self) -> None:
        """Set the counters to (0, 0, 0) without moving."""
        def do() -> None:
            with self.link.lock:
                self._stop_before()
                self._counters_known = False
                self.link.query("zero")
                self._last_pos, self._counters_known = (0, 0, 0), True
        self._guarded(do)

    def set_step_range(self, axis: Axis, low: int | None, high: int | None) -> None:
        if axis not in AXES:
            raise ValueError(f"step range: axis must be one of {AXES} (got {axis!r})")
        if low is not None and high is not None and low > high:
            raise ValueError(f"step range for {axis}: low {low} > high {high}")
        self._range[axis] = (low, high)

    def step_range(self, axis: Axis) -> tuple[int | None, int | None]:
        return self._range[axis]

    # --- optional modules ---------------------------------------------------------------------------
    def endstops_status(self) -> tuple[int, int, int]:
        """Per axis -1 (min switch pressed), 0, +1 (max). Needs the board's endstops module."""
        self._require_module(self.has_board_endstops, "endstops?", "Endstops")
        return self._guarded(lambda: self.link.query("endstops?"), stop_on_error=False)

    def board_home_min(self, axes: tuple[Axis, ...]) -> tuple[int, int, int]:
        """The firmware's own homing (`home_min <mask>`, x=1 y=2 z=4): approach, retreat, slow re-approach,
        retreat. Blocks until `done.` (deadline `home_timeout_s`); then the homed axes count from the switch."""
        self._require_module(self.has_board_endstops, "home_min", "Endstops")
        mask = sum({"x": 1, "y": 2, "z": 4}[a] for a in axes)
        if not mask:
            raise ValueError("board_home_min: no axes given")

        def do() -> tuple[int, int, int]:
            with self.link.lock:
                self._counters_known = False
                self.link.query(f"home_min {mask}", timeout_s=self.config.home_timeout_s)
                return self._read_counters()
        return self._guarded(do)

    def led_channels(self) -> tuple[int, int]:
        self._require_module(self.has_illumination, "led_channels?", "Illumination")
        return self._guarded(lambda: self.link.query("led_channels?"), stop_on_error=False)

    def set_led_cc(self, level: float) -> float:
        self._require_module(self.has_illumination, "led_cc", "Illumination")
        if not (isinstance(level, (int, float)) and math.isfinite(level) and 0.0 <= level <= 1.0):
            raise ValueError(f"led_cc: level must be within [0, 1] (got {level!r})")
        return self._guarded(lambda: self.link.query(f"led_cc {float(level):.4f}"), stop_on_error=False)

    def set_led_pwm(self, channel: int, value: float) -> tuple[int, float]:
        self._require_module(self.has_illumination, "led_pwm", "Illumination")
        channels = self.led_channels()[1]
        if not 0 <= channel < channels:
            raise ValueError(f"led_pwm: channel must be within [0, {channels - 1}] (got {channel})")
        if not (math.isfinite(value) and 0.0 <= value <= 1.0):
            raise ValueError(f"led_pwm: value must be within [0, 1] (got {value!r})")
        return self._guarded(lambda: self.link.query(f"led_pwm {channel} {float(value):.4f}"), stop_on_error=False)

    def _require_module(self, present: bool, command: str, module: str) -> None:
        if not present:
            raise CommandRejected(f"Sangaboard on {self.port} has no {module} module (list_modules: "
                                  f"{self.modules or 'none'}); cannot send {command!r}", command=command,
                                  port=self.port)


class SangaboardEndstops:
    """The board's own min switches behind the Endstop protocol (`endstops?`)."""

    def __init__(self, stage: SangaboardStage) -> None:
        if not stage.has_board_endstops:
            raise CommandRejected(f"Sangaboard on {stage.port} reports no min endstops (list_modules: "
                                  f"{stage.modules or 'none'})", command="list_modules", port=stage.port)
        self._stage = stage

    @property
    def axes(self) -> tuple[Axis, ...]:
        return AXES

    def triggered(self, axis: Axis) -> bool:
        return self._stage.endstops_status()[AXES.index(axis)] == -1


class SangaboardIllumination:
    """The board's constant-current LED channel behind the Illumination protocol."""

    def __init__(self, stage: SangaboardStage) -> None:
        self._stage = stage
        self._level = 0.0

    @property
    def level(self) -> float:
        return self._level

    def set_level(self, level: float) -> None:
        self._level = self._stage.set_led_cc(level)

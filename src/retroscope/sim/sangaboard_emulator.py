"""A Sangaboard firmware emulator on a pseudo-terminal, driven by the virtual stage's mechanics and clock.

The real driver (`retroscope.devices.sangaboard`) and third-party clients (pysangaboard) talk to it over a real
serial port: the emulator owns the master side of a pty and publishes the slave side (`/dev/pts/N`) under a
stable symlink that it re-points whenever it re-creates the pty (a USB re-plug).

What it speaks follows the Sangaboard firmware (v1.0.x, and the older blocking v0.5): commands are matched by
prefix in the firmware's registration order, each command answers one `\\r\\n`-terminated line (`list_modules`
and `help` answer several, ending in `--END--`), moves are relative. In v1 mode the board keeps reading
commands while it moves (`moving?`, `stop`, `p?` answer at once); with `blocking_moves true` a move answers
`stopped` when it ends. The v0.5 personality blocks: it reads nothing while a move runs and answers `done.`
(`mr`) or `done` (`mrx`, `mry`, `mrz`) when the move ends.

The board's step counters are the firmware's; the stage's true position is the `SimStage`'s. Lost steps
(a stalled motor) make the two disagree, as on the real instrument.

Fault injection, for tests and benchmarks: `drop_connection`, `restore_connection`, `reset_board`,
`delay_replies`, `garble_replies`, `error_replies`, `silence_replies`, `lose_steps`.
"""

from __future__ import annotations

import errno
import logging
import math
import os
import random
import select
import threading
import time
import tty
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Literal

from pydantic import BaseModel, ConfigDict, Field

from retroscope.devices.protocols import AXES
from retroscope.sim.mechanics import SimEndstop, SimStage

log = logging.getLogger(__name__)

PersonalityName = Literal["v1.0.4", "v0.5"]


class Personality(BaseModel):
    """What one firmware build answers where builds differ."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    name: str
    version_string: str
    board_string: str | None  # None: the build has no `board` command
    protocol: Literal["v1", "v0.5"]
    release_reply: str
    ramp_reply_prefix: str  # "ramp_time " (v1) or "ramp time " (v0.5)
    unknown_reply: str  # with the help module: "Type 'help' for a list of commands."
    blocking_default: bool  # v1: the EEPROM's `blocking_moves` before anyone changes it


PERSONALITIES: dict[str, Personality] = {
    "v1.0.4": Personality(name="v1.0.4", version_string="Sangaboard Firmware v1.0.4",
                          board_string="Sangaboard v0.5.5", protocol="v1", release_reply="done",
                          ramp_reply_prefix="ramp_time ", unknown_reply="Type 'help' for a list of commands.",
                          blocking_default=True),
    "v0.5": Personality(name="v0.5", version_string="Sangaboard Firmware v0.5.1",
                        board_string="Sangaboard v0.4", protocol="v0.5", release_reply="motors released",
                        ramp_reply_prefix="ramp time ", unknown_reply="Type 'help' for a list of commands.",
                        blocking_default=True),
}


class EmulatorConfig(BaseModel):
    """The emulated board. Times are simulated (they run at the stage clock's speed) unless named `_wall_s`."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    personality: PersonalityName = "v1.0.4"
    version_string: str | None = None  # override: pretend to be some other firmware
    endstops: bool = False  # compiled with min endstops (needs a SimEndstop); `list_modules` reports them
    illumination: bool = False  # compiled with the LED module
    help_module: bool = True  # unknown commands answer "Type 'help'..." (else "Invalid command")
    step_delay_us: int | None = Field(default=None, gt=0)  # EEPROM `dt`; None: the stage config's value
    ramp_time_us: int = Field(default=0, ge=0)  # EEPROM `ramp_time` (stored and reported; moves do not ramp)
    boot_time_wall_s: float = Field(default=0.05, ge=0)  # a reset board is deaf this long, then prints its banner
    tick_wall_s: float = Field(default=0.0005, gt=0)  # how often the firmware loop runs while something moves
    # The firmware's homing constants (endstops module).
    home_move_steps: int = Field(default=100_000, gt=0)
    home_retreat_steps: int = Field(default=5000, gt=0)
    home_slow_step_delay_us: int = Field(default=4000, gt=0)


@dataclass
class _Fault:
    kind: Literal["delay", "garble", "error", "silence"]
    count: int
    on: str | None  # only replies to commands starting with this
    delay_wall_s: float = 0.0
    text: str = ""
    mode: str = "bytes"


@dataclass
class _Homing:
    mask: list[int]  # axis indices
    phase: str = "approach"  # approach, retreat, final, retreat2
    active: list[int] = field(default_factory=list)
    saved_step_delay_us: float = 0.0


class SangaboardEmulator:
    """The firmware on a pty. `start()` it, hand `link_path` (or `pty_path`) to a client, `close()` it."""

    def __init__(self, stage: SimStage, config: EmulatorConfig | None = None, *,
                 link_path: str | Path | None = None, endstop: SimEndstop | None = None,
                 seed: int = 0, command_log: str | Path | None = None) -> None:
        from retroscope.sim.clock import VirtualClock

        if isinstance(stage.clock, VirtualClock):
            raise ValueError("the Sangaboard emulator runs in wall time (its client polls a real port): give its "
                             "SimStage a RealClock(speed), not a VirtualClock")
        self.stage = stage
        self.config = config or EmulatorConfig()
        self.personality = PERSONALITIES[self.config.personality]
        if self.config.version_string is not None:
            self.personality = self.personality.model_copy(update={"version_string": self.config.version_string})
        if self.config.endstops and endstop is None:
            endstop = SimEndstop(stage)
        self.endstop = endstop
        self.link_path = Path(link_path) if link_path is not None else None
        self._rng = random.Random(seed)
        self._lock = threading.RLock()
        self._master: int | None = None
        self._slave: int | None = None
        self.pty_path: str | None = None
        self._thread: threading.Thread | None = None
        self._closing = threading.Event()
        self._wakeup_r, self._wakeup_w = os.pipe()
        self._inbuf = b""
        self._queued_lines: deque[str] = deque()  # read while deaf (blocking move, booting)
        self._out: deque[tuple[float, bytes]] = deque()  # (due wall time, bytes): FIFO, like a UART
        self._faults: list[_Fault] = []
        # Firmware state.
        self._offset = [0, 0, 0]  # board counter = stage counter + offset
        self._pending_loss = [0, 0, 0]
        self._blocking = self.personality.blocking_default
        self._eeprom_blocking = self._blocking
        if self.personality.protocol == "v0.5":
            self._blocking = True
        self._step_delay_us = float(self.config.step_delay_us or stage.cfg.step_delay_us)
        self._set_stage_step_delay(self._step_delay_us)
        self._ramp_time_us = self.config.ramp_time_us
        self._notify_on_stop = False
        self._blocking_reply: str | None = None  # v0.5/blocking v1: what to print when the move ends
        self._blocking_command = ""
        self._moving_flag = False  # the firmware's stage_moving
        self._homing: _Homing | None = None
        self._deaf_until = 0.0  # wall time: booting
        self._led_cc = 0.0
        self._led_pwm = [0.0, 0.0]
        self.connected = threading.Event()
        self.stops_applied_wall_s: list[float] = []  # when each `stop` reached the motors (time.monotonic)
        self.commands_seen: list[str] = []
        # every command as `<time.time()> <line>`: what a test or bench in another process counts (issue 16)
        self._command_log = open(command_log, "a", encoding="utf-8", buffering=1) if command_log else None

    # --- lifecycle ----------------------------------------------------------------------------------
    def start(self) -> "SangaboardEmulator":
        with self._lock:
            self._open_pty()
        self._thread = threading.Thread(target=self._run, name="sangaboard-emulator", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        self._closing.set()
        self._poke()
        if self._thread is not None:
            self._thread.join(timeout=2)
        with self._lock:
            self._close_pty()
            if self.link_path is not None and self.link_path.is_symlink():
                self.link_path.unlink()
        for fd in (self._wakeup_r, self._wakeup_w):
            try:
                os.close(fd)
            except OSError:
                pass
        if self._command_log is not None:
            self._command_log.close()
            self._command_log = None

    def __enter__(self) -> "SangaboardEmulator":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def path(self) -> str:
        """Where a client should connect: the stable symlink if there is one, else the pty itself."""
        if self.link_path is not None:
            return str(self.link_path)
        assert self.pty_path is not None, "emulator not started"
        return self.pty_path

    # --- fault injection ----------------------------------------------------------------------------
    def drop_connection(self, down_wall_s: float | None = None, *, reset: bool = False) -> None:
        """The cable is pulled: the pty vanishes (clients get I/O errors). It comes back after `down_wall_s`
        (None: only on `restore_connection()`). With `reset`, the board also loses power (a USB-powered board)."""
        with self._lock:
            self._close_pty()
            if self.link_path is not None and self.link_path.is_symlink():
                self.link_path.unlink()
            if reset:
                self._reset_state()
        if down_wall_s is not None:
            timer = threading.Timer(down_wall_s, self.restore_connection)
            timer.daemon = True
            timer.start()

    def restore_connection(self) -> None:
        with self._lock:
            if self._master is None and not self._closing.is_set():
                self._open_pty()
        self._poke()

    def reset_board(self) -> None:
        """The board reboots (brown-out, reset button): motors stop, counters restart at 0, the board is deaf
        for `boot_time_wall_s`, then prints its banner. The serial link stays up."""
        with self._lock:
            self._reset_state()
            self._deaf_until = time.monotonic() + self.config.boot_time_wall_s
            self._out.append((self._deaf_until, (self.personality.version_string + "\r\n").encode()))
        self._poke()

    def delay_replies(self, delay_wall_s: float, count: int = 1, on: str | None = None) -> None:
        """The next `count` replies (to commands starting with `on`) leave `delay_wall_s` late; later replies
        queue behind them, as on a UART."""
        self._add_fault(_Fault("delay", count, on, delay_wall_s=delay_wall_s))

    def garble_replies(self, count: int = 1, on: str | None = None,
                       mode: Literal["bytes", "noise", "partial"] = "bytes") -> None:
        """Corrupt the next replies: `bytes` (non-UTF-8 bytes), `noise` (printable junk), `partial` (the line is
        cut and never terminated)."""
        self._add_fault(_Fault("garble", count, on, mode=mode))

    def error_replies(self, text: str = "Error: injected fault", count: int = 1, on: str | None = None) -> None:
        """Answer `text` instead of the next replies (the command is not carried out)."""
        self._add_fault(_Fault("error", count, on, text=text))

    def silence_replies(self, count: int = 1, on: str | None = None) -> None:
        """Carry out the next commands but never answer them."""
        self._add_fault(_Fault("silence", count, on))

    def lose_steps(self, axis: str, steps: int) -> None:
        """The next move of `axis` loses `steps` motor steps (a stalled motor): the counter counts them, the
        stage does not move them."""
        if steps < 0:
            raise ValueError(f"lose_steps: steps must be >= 0 (got {steps})")
        with self._lock:
            self._pending_loss[AXES.index(axis)] += steps  # type: ignore[arg-type]

    # --- ground truth for tests -----------------------------------------------------------------------
    def board_position(self) -> tuple[int, int, int]:
        with self._lock:
            return self._board_pos()

    def first_stop_after(self, t_wall_s: float) -> float | None:
        """When the first `stop` after `t_wall_s` (time.monotonic) reached the motors."""
        with self._lock:
            return next((t for t in self.stops_applied_wall_s if t >= t_wall_s), None)

    def board_moving(self) -> bool:
        with self._lock:
            return self.stage.is_moving()

    # --- internals: pty -------------------------------------------------------------------------------
    def _open_pty(self) -> None:
        master, slave = os.openpty()
        tty.setraw(slave)  # no echo, no newline translation: bytes pass as the firmware wrote them
        os.set_blocking(master, False)
        self._master, self._slave = master, slave
        self.pty_path = os.ttyname(slave)
        self._inbuf = b""
        self._out.clear()  # bytes in flight are lost with the cable
        if self.link_path is not None:
            tmp = self.link_path.with_name(self.link_path.name + f".tmp{os.getpid()}")
            if tmp.is_symlink() or tmp.exists():
                tmp.unlink()
            self.link_path.parent.mkdir(parents=True, exist_ok=True)
            os.symlink(self.pty_path, tmp)
            os.replace(tmp, self.link_path)  # atomic re-point
        self.connected.set()

    def _close_pty(self) -> None:
        self.connected.clear()
        for fd in (self._master, self._slave):
            if fd is not None:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self._master = self._slave = None

    def _poke(self) -> None:
        try:
            os.write(self._wakeup_w, b"!")
        except OSError:
            pass

    def _add_fault(self, fault: _Fault) -> None:
        if fault.count < 1:
            raise ValueError(f"fault count must be >= 1 (got {fault.count})")
        with self._lock:
            self._faults.append(fault)

    # --- internals: the firmware loop -------------------------------------------------------------------
    def _run(self) -> None:
        while not self._closing.is_set():
            with self._lock:
                master = self._master
                busy = self.stage.is_moving() or self._homing is not None or self._moving_flag
                timeout = self.config.tick_wall_s if busy else 0.05
                if self._out:
                    timeout = min(timeout, max(self._out[0][0] - time.monotonic(), 0.0))
                if self._queued_lines and time.monotonic() >= self._deaf_until:
                    timeout = 0.0
            fds = [self._wakeup_r] + ([master] if master is not None else [])
            try:
                ready, _, _ = select.select(fds, [], [], timeout)
            except (OSError, ValueError):
                ready = []
            if self._wakeup_r in ready:
                try:
                    os.read(self._wakeup_r, 4096)
                except OSError:
                    pass
            with self._lock:
                if master is not None and master in ready and master == self._master:
                    try:
                        data = os.read(master, 4096)
                    except OSError as exc:
                        data = b""
                        if exc.errno not in (errno.EAGAIN, errno.EIO):
                            log.debug("emulator read: %s", exc)
                    self._inbuf += data
                self._loop_once()
                self._flush_out()

    def _loop_once(self) -> None:
        now = time.monotonic()
        while b"\n" in self._inbuf:
            raw, self._inbuf = self._inbuf.split(b"\n", 1)
            if now < self._deaf_until:
                continue  # the bootloader does not keep what arrives while the board boots
            line = raw.decode("latin-1").rstrip("\r")
            self._queued_lines.append(line)
        self._stage_loop()
        while self._queued_lines and now >= self._deaf_until and not self._deaf_to_input():
            self._handle(self._queued_lines.popleft())
            self._stage_loop()

    def _deaf_to_input(self) -> bool:
        # v0.5 reads nothing while its blocking move runs; v1 reads on (it is a cooperative loop).
        return self.personality.protocol == "v0.5" and self._moving_flag

    def _flush_out(self) -> None:
        now = time.monotonic()
        while self._out and self._out[0][0] <= now:
            _, data = self._out.popleft()
            if self._master is None:
                continue
            try:
                os.write(self._master, data)
            except OSError as exc:  # nobody reads and the buffer is full, or the pty is gone
                log.debug("emulator write dropped: %s", exc)

    def _emit(self, line: str, command: str | None = None) -> None:
        """Queue one reply line; faults apply to replies to commands."""
        due = max(time.monotonic(), self._out[-1][0] if self._out else 0.0)
        data = (line + "\r\n").encode()
        if command is not None:
            for fault in self._faults:
                if fault.on is not None and not command.startswith(fault.on):
                    continue
                fault.count -= 1
                if fault.count <= 0:
                    self._faults.remove(fault)
                if fault.kind == "silence":
                    return
                if fault.kind == "delay":
                    due += fault.delay_wall_s
                elif fault.kind == "error":
                    data = (fault.text + "\r\n").encode()
                elif fault.kind == "garble":
                    data = self._garble(data, fault.mode)
                break
        self._out.append((due, data))

    def _garble(self, data: bytes, mode: str) -> bytes:
        body = bytearray(data[:-2])
        if mode == "partial":
            return bytes(body[: max(1, len(body) // 2)])
        if mode == "noise":
            return bytes(self._rng.choice(b"#%&*+<>@^~qzjX") for _ in range(max(3, len(body)))) + b"\r\n"
        for _ in range(max(1, len(body) // 3)):
            pos = self._rng.randrange(len(body) + 1)
            body[pos:pos] = bytes([self._rng.choice([0xFF, 0xFE, 0xC3, 0x80, 0x9F])])
        return bytes(body) + b"\r\n"

    def _reset_state(self) -> None:
        self.stage.stop()
        self._homing = None
        self._moving_flag = False
        self._notify_on_stop = False
        self._blocking_reply = None
        self.stage.reset_counters()
        self._offset = [0, 0, 0]
        self._pending_loss = [0, 0, 0]
        self._queued_lines.clear()
        self._inbuf = b""
        self._out.clear()
        self._blocking = self._eeprom_blocking if self.personality.protocol == "v1" else True
        self.stage.released = True

    # --- firmware state helpers -------------------------------------------------------------------------
    def _board_pos(self) -> tuple[int, int, int]:
        pos = self.stage.position_steps()
        return tuple(int(p) + o for p, o in zip(pos, self._offset))  # type: ignore[return-value]

    def _set_stage_step_delay(self, dt_us: float) -> None:
        # The board's `dt` sets how fast the virtual motors turn.
        if self.stage.cfg.step_delay_us != dt_us:
            self.stage.cfg = self.stage.cfg.model_copy(update={"step_delay_us": float(dt_us)})

    def _start_move(self, displacement: list[int], reply_nonblocking: str, reply_blocking: str | None,
                    command: str) -> None:
        if self.stage.is_moving():  # a new move replaces the one in flight (firmware: start_move)
            self.stage.stop()
        actual = list(displacement)
        for i, d in enumerate(displacement):
            if d and self._pending_loss[i]:
                lost = min(abs(d), self._pending_loss[i])
                self._pending_loss[i] -= lost
                actual[i] = d - int(math.copysign(lost, d))
                self._offset[i] += int(math.copysign(lost, d))  # the counter counts the steps the motor missed
        self.stage.move_steps(*actual)
        self._moving_flag = True
        if self._blocking:
            self._blocking_reply = reply_blocking
            self._blocking_command = command
        else:
            self._emit(reply_nonblocking, command)

    def _stage_loop(self) -> None:
        if self.endstop is not None and self.config.endstops and self.stage.is_moving():
            self._check_endstops()
        if self._homing is not None:
            self._homing_loop()
            return
        if self._moving_flag and not self.stage.is_moving():
            self._moving_flag = False
            if self._blocking_reply is not None:
                self._emit(self._blocking_reply, self._blocking_command)
                self._blocking_reply = None
            if self._notify_on_stop:
                self._emit("stopped", "notify_on_stop")
                self._notify_on_stop = False

    def _check_endstops(self) -> None:
        move = self.stage._move  # noqa: SLF001 - the emulator is this stage's firmware
        if move is None:
            return
        for i, a in enumerate(AXES):
            if move.plans[a].steps < 0 and a in self.endstop.axes and self.endstop.triggered(a):
                start = [self.stage.axes[b].counter for b in AXES]  # committed at the move's start
                self.stage.stop()
                pos = self.stage.position_steps()
                remaining = [move.plans[b].steps - (pos[j] - start[j]) for j, b in enumerate(AXES)]
                remaining[i] = 0  # this axis is at its switch: its part of the move is aborted
                self._offset[i] = -pos[i]  # the switch is the zero
                self._emit(f"Endstop hit:{-(i + 1)}")
                if self._homing is not None and i in self._homing.active:
                    self._homing.active.remove(i)
                if any(remaining):
                    self.stage.move_steps(*remaining)
                return

    def _homing_loop(self) -> None:
        h = self._homing
        assert h is not None
        if self.stage.is_moving():
            return
        retreat = self.config.home_retreat_steps
        if h.phase == "approach":
            h.phase = "retreat"
            self._move_axes(h.mask, retreat)
        elif h.phase == "retreat":
            h.phase = "final"
            h.saved_step_delay_us = self._step_delay_us
            self._set_stage_step_delay(self.config.home_slow_step_delay_us)
            h.active = list(h.mask)
            self._move_axes(h.mask, -2 * retreat)
        elif h.phase == "final":
            h.phase = "retreat2"
            self._set_stage_step_delay(h.saved_step_delay_us)
            self._move_axes(h.mask, retreat)
        else:
            self._homing = None
            self._moving_flag = False
            self._emit("done.", "home_min")

    def _move_axes(self, axes: list[int], steps: int) -> None:
        d = [0, 0, 0]
        for i in axes:
            d[i] = steps
        self.stage.move_steps(*d)

    # --- the command table ------------------------------------------------------------------------------
    def _handle(self, line: str) -> None:
        self.commands_seen.append(line)
        if self._command_log is not None:
            self._command_log.write(f"{time.time():.6f} {line}\n")
        cmd = line
        if self.personality.protocol == "v0.5":
            return self._handle_v05(cmd)
        table: list[tuple[str, Callable[[str, str], None]]] = [
            ("version", lambda c, a: self._emit(self.personality.version_string, c)),
            ("list_modules", self._list_modules),
            ("help", self._help),
        ]
        if self.personality.board_string is not None:
            table.append(("board", lambda c, a: self._emit(self.personality.board_string or "", c)))
        table += [
            ("mrx", lambda c, a: self._mr_single(c, a, 0)),
            ("mry", lambda c, a: self._mr_single(c, a, 1)),
            ("mrz", lambda c, a: self._mr_single(c, a, 2)),
            ("mr", self._mr),
            ("release", self._release),
            ("p", lambda c, a: self._emit(" ".join(str(v) for v in self._board_pos()), c)),
            ("ramp_time", self._ramp_time),
            ("min_step_delay", self._dt),
            ("dt", self._dt),
            ("zero", self._zero),
            ("stop", self._stop),
            ("moving", lambda c, a: self._emit("true" if self._moving_flag or self.stage.is_moving() else "false", c)),
            ("notify_on_stop", self._notify),
            ("blocking_moves", self._blocking_moves),
        ]
        if self.config.endstops:
            table += [("endstops?", self._endstops_status), ("home_min", self._home_min),
                      ("home_max", lambda c, a: self._emit("Max endstops not installed", c)),
                      ("max_p?", lambda c, a: self._emit("0 0 0", c)), ("max", lambda c, a: None)]
        if self.config.illumination:
            table += [("led_channels?", lambda c, a: self._emit("CC:1 PWM:2", c)),
                      ("led_cc", self._led_cc_cmd), ("led_pwm", self._led_pwm_cmd),
                      ("led_frequency", lambda c, a: self._emit("PWM Frequency:64000Hz", c))]
        for prefix, fn in table:
            if cmd.startswith(prefix):
                fn(cmd, cmd[len(prefix):])
                return
        self._emit(self.personality.unknown_reply if self.config.help_module else "Invalid command", cmd)

    @staticmethod
    def _args(rest: str, n: int) -> list[str]:
        return rest.split()[:n]

    @staticmethod
    def _atol(text: str) -> int:
        """C's atol: leading whitespace, optional sign, digits; anything else ends the number (0 if none)."""
        text = text.lstrip()
        sign, i = 1, 0
        if text[:1] in "+-" and text[:1]:
            sign = -1 if text[0] == "-" else 1
            i = 1
        j = i
        while j < len(text) and text[j].isdigit():
            j += 1
        return sign * int(text[i:j]) if j > i else 0

    def _list_modules(self, c: str, a: str) -> None:
        if self.config.endstops:
            self._emit("Endstops: min", c)
        if self.config.illumination:
            self._emit("Illumination: default", c)
        self._emit("--END--", c)

    def _help(self, c: str, a: str) -> None:
        for text in ("", f"Board: {self.personality.board_string or 'unknown'}", "",
                     "Commands (terminated by a newline character):",
                     "mr <d> <d> <d>                 - relative move in all 3 axes", "--END--"):
            self._emit(text, c)

    def _mr(self, c: str, a: str) -> None:
        args = self._args(a, 3)
        if len(args) < 3:
            self._emit("Error: command is mr <int> <int> <int>", c)
            return
        self._start_move([self._atol(v) for v in args], "done.", "stopped", c)

    def _mr_single(self, c: str, a: str, axis: int) -> None:
        args = self._args(a, 1)
        if not args:
            self._emit("Bad command.", c)
            return
        d = [0, 0, 0]
        d[axis] = self._atol(args[0])
        self._start_move(d, "done.", "stopped", c)

    def _release(self, c: str, a: str) -> None:
        self.stage.release()
        self._moving_flag = False
        self._emit(self.personality.release_reply, c)

    def _ramp_time(self, c: str, a: str) -> None:
        args = self._args(a, 1)
        if not args:
            self._emit("Bad command.", c)
        elif args[0].startswith("?"):
            self._emit(f"{self.personality.ramp_reply_prefix}{self._ramp_time_us}", c)
        else:
            self._ramp_time_us = self._atol(args[0])
            self._emit("done.", c)

    def _dt(self, c: str, a: str) -> None:
        args = self._args(a, 1)
        if not args:
            self._emit("Bad command.", c)
        elif args[0].startswith("?"):
            self._emit(f"minimum step delay {int(self._step_delay_us)}", c)
        else:
            value = self._atol(args[0])
            if value <= 0:
                self._emit("Error: step delay must be > 0", c)
                return
            self._step_delay_us = float(value)
            self._set_stage_step_delay(self._step_delay_us)
            self._emit("done.", c)

    def _zero(self, c: str, a: str) -> None:
        pos = self.stage.position_steps()
        self._offset = [-int(p) for p in pos]
        self._emit("position reset to 0 0 0", c)

    def _stop(self, c: str, a: str) -> None:
        self.stage.stop()
        self.stops_applied_wall_s.append(time.monotonic())
        self._moving_flag = False
        self._homing = None
        self._blocking_reply = None
        self._notify_on_stop = False
        self._set_stage_step_delay(self._step_delay_us)
        self._emit("Move aborted", c)

    def _notify(self, c: str, a: str) -> None:
        if not (self._moving_flag or self.stage.is_moving()):
            self._emit("Error: stage is not moving", c)
        else:
            self._notify_on_stop = True

    def _blocking_moves(self, c: str, a: str) -> None:
        args = self._args(a, 1)
        if not args:
            self._emit("Bad command.", c)
        elif args[0].startswith("?"):
            self._emit(f"blocking_moves {'true' if self._blocking else 'false'}", c)
        else:
            self._blocking = args[0].startswith("t")
            self._eeprom_blocking = self._blocking
            self._emit("done.", c)

    def _endstops_status(self, c: str, a: str) -> None:
        vals = []
        for axis in AXES:
            hit = self.endstop is not None and axis in self.endstop.axes and self.endstop.triggered(axis)
            vals.append("-1" if hit else "0")
        self._emit(" ".join(vals), c)

    def _home_min(self, c: str, a: str) -> None:
        args = self._args(a, 1)
        mask = self._atol(args[0]) if args else 7
        axes = [i for i in range(3) if (mask >> i) & 1]
        missing = [AXES[i] for i in axes if self.endstop is None or AXES[i] not in self.endstop.axes]
        if missing or not axes:
            self._emit(f"Error: no min endstop on {' '.join(missing) or 'any axis'}", c)
            return
        if self.stage.is_moving():
            self.stage.stop()
        self._homing = _Homing(mask=axes, active=list(axes))
        self._moving_flag = True
        self._move_axes(axes, -self.config.home_move_steps)

    def _led_cc_cmd(self, c: str, a: str) -> None:
        args = self._args(a, 1)
        if args and not args[0].startswith("?"):
            try:
                self._led_cc = min(max(float(args[0]), 0.0), 1.0)
            except ValueError:
                self._emit("Bad command.", c)
                return
        self._emit(f"CC LED:{self._led_cc:.6f}", c)

    def _led_pwm_cmd(self, c: str, a: str) -> None:
        args = self._args(a, 2)
        if len(args) == 2:
            try:
                ch, value = int(args[0]), float(args[1])
                self._led_pwm[ch] = value
            except (ValueError, IndexError):
                self._emit("Bad command.", c)
                return
            self._emit(f"PWM:{ch}:{value:.6f}", c)
        else:
            self._emit("PWM:" + "".join(f"{v:.6f};" for v in self._led_pwm), c)

    # --- v0.5: one `if startswith` after another, moves block ---------------------------------------------
    def _handle_v05(self, c: str) -> None:
        p = self.personality
        for prefix, axis in (("mrx ", 0), ("mry ", 1), ("mrz ", 2)):
            if c.startswith(prefix):
                d = [0, 0, 0]
                d[axis] = self._atol(c[len(prefix):])
                self._start_move(d, "done", "done", c)
                return
        if c.startswith("list_modules"):
            return self._list_modules(c, "")
        if c.startswith("move_rel ") or c.startswith("mr "):
            args = c.split()[1:4]
            if len(args) < 3:
                self._emit("Error: command is mr <int> <int> <int>", c)
                return
            self._start_move([self._atol(v) for v in args], "done.", "done.", c)
            return
        if c.startswith("release"):
            return self._release(c, "")
        if c.startswith("p?") or c.startswith("position?"):
            return self._emit(" ".join(str(v) for v in self._board_pos()), c)
        if c.startswith("ramp_time "):
            return self._ramp_time(c, c[len("ramp_time"):])
        if c.startswith("ramp_time?"):
            return self._emit(f"{p.ramp_reply_prefix}{self._ramp_time_us}", c)
        if c.startswith("min_step_delay ") or c.startswith("dt "):
            return self._dt(c, c.split(" ", 1)[1])
        if c.startswith("min_step_delay?") or c.startswith("dt?"):
            return self._emit(f"minimum step delay {int(self._step_delay_us)}", c)
        if c.startswith("zero"):
            return self._zero(c, "")
        if c.startswith("version"):
            return self._emit(p.version_string, c)
        if c.startswith("board") and p.board_string is not None:
            return self._emit(p.board_string, c)
        if c.startswith("help"):
            return self._help(c, "")
        self._emit(p.unknown_reply, c)


def default_link_path() -> Path:
    """Where `retroscope sim sangaboard` publishes its port unless told otherwise."""
    import platformdirs

    return Path(platformdirs.user_runtime_dir("retroscope")) / "sangaboard"


def make_emulator(*, speed: float = 1.0, link_path: str | Path | None = None,
                  config: EmulatorConfig | None = None, sim_config_path: str | Path | None = None,
                  sim_overrides: dict | None = None, command_log: str | Path | None = None) -> SangaboardEmulator:
    """An emulator on the reference virtual stage, its clock running `speed` times faster than the wall."""
    import numpy as np

    from retroscope.sim.clock import RealClock
    from retroscope.sim.config import load_sim_config

    cfg = load_sim_config(sim_config_path, sim_overrides)
    stage = SimStage(cfg.stage, RealClock(speed), np.random.default_rng(cfg.seed))
    return SangaboardEmulator(stage, config, link_path=link_path, seed=cfg.seed, command_log=command_log)

"""The Sangaboard driver: the Stage protocol over a serial link (pyserial), firmware v1.0.x and v0.5.

Wire protocol: one `\\n`-terminated command, one `\\r\\n`-terminated reply line (`list_modules` answers several
lines ending in `--END--`). On v1 the driver switches the board to non-blocking moves (`blocking_moves false`:
`mr` answers `done.` at once and the move runs on while the board keeps answering `moving?`, `p?` and `stop`).
v0.5 moves block the board: `mr` answers when the move ends and nothing else is read meanwhile, so on v0.5 a
move in flight cannot be aborted (`stop()` says so instead of pretending).

How the link is run:

- A reader thread owns the input side and hands each complete line to the oldest outstanding request (FIFO,
  as the board answers in order). Lines that nobody asked for are classified: the firmware banner means the
  board reset; `Endstop hit:` is an event; anything else is stray input and is discarded (the driver's
  "flush before a query": the input is drained continuously, so a query never reads an old reply).
- Ordinary commands go one at a time (a lock); each reply has a deadline (`reply_timeout_s`, or for v0.5
  moves the move's step count x step delay plus margin). After a timeout or a malformed reply the driver
  re-synchronises (sends `version` and discards everything up to the banner) before the next command.
- The emergency stop does not queue: `stop()` writes `stop` at once, even while another thread waits for a
  reply, then reads back `p?` so the software's counters are the board's.
- Link lost (the port raises I/O errors: USB unplugged) and board reset (the banner arrives unasked, or the
  board answers like a fresh one) are told apart. After either, the driver re-reads version and position and
  compares the position with the persisted last position (a small JSON file, written atomically): if they
  agree it carries on; if not the position is *unverified* and moves that rely on absolute position (moves
  on a guarded axis, `move_to_steps`) are refused until `confirm_position()`, `zero()` or homing.
- The step-level guard (`set_step_range`) refuses any move that would end outside the range, before moving.

Errors are typed (`SangaboardError` and subclasses, all `DeviceError`s) and carry the command and the reply.
The stage is stopped on errors. There is no fallback: a missing board is an error naming the port.
"""

from __future__ import annotations

import json
import logging
import math
import re
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Literal

import serial
from pydantic import BaseModel, ConfigDict, Field

from retroscope.atomic import write_bytes_atomic
from retroscope.devices.protocols import AXES, Axis, DeviceError, StageTimeout, StepLimitError

log = logging.getLogger(__name__)

# --- errors ---------------------------------------------------------------------------------------------


class SangaboardError(DeviceError):
    """Something went wrong talking to a Sangaboard. `command` and `reply` say what was sent and received."""

    def __init__(self, message: str, *, command: str | None = None, reply: str | bytes | None = None,
                 port: str | None = None) -> None:
        super().__init__(message)
        self.command = command
        self.reply = reply
        self.port = port


class CommandRejected(SangaboardError):
    """The firmware answered with an error line (`Invalid command`, `Error: ...`, `Bad command.`, ...)."""


class ProtocolError(SangaboardError):
    """The reply is not what this command answers: unknown text, a partial line, non-UTF-8 bytes."""


class ReplyTimeout(SangaboardError):
    """No (complete) reply before the deadline."""


class LinkLostError(SangaboardError):
    """The serial link is gone (port vanished, I/O error); the driver is reconnecting or has given up."""


class BoardResetError(SangaboardError):
    """The board reset (it printed its banner unasked); commands in flight were lost."""


class ConnectError(SangaboardError):
    """The port could not be opened, or nothing that answers like a Sangaboard is on it."""


class UnsupportedFirmwareError(ConnectError):
    """Something answers on the port, but it is not a supported Sangaboard firmware."""


class PositionUnverifiedError(SangaboardError):
    """The board's counters may not be where the software left them; re-home or confirm first."""


class WaitCancelled(SangaboardError):
    """A wait was cancelled (`cancel_waits()` or the `cancel` event)."""


class MoveOverrunError(SangaboardError, StageTimeout):
    """The board was still moving well past the move's expected end (step count x step delay + margin)."""


# --- configuration --------------------------------------------------------------------------------------


class SangaboardConfig(BaseModel):
    """Where the board is and how long things may take. Every time is in seconds unless named `_us`."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    port: str = Field(min_length=1, description="serial device, e.g. /dev/ttyACM0, /dev/serial0")
    baud: int = Field(default=115_200, gt=0, description="Sangaboard firmware speaks 115200 baud")
    reply_timeout_s: float = Field(default=1.0, gt=0, description="deadline for an ordinary reply")
    connect_timeout_s: float = Field(default=3.0, gt=0,
                                     description="port open to a valid `version` reply (boards that reset on open)")
    estop_timeout_s: float = Field(default=0.5, gt=0, description="deadline for the `Move aborted` reply")
    move_margin_s: float = Field(default=0.5, ge=0, description="added to a move's expected duration")
    move_margin_frac: float = Field(default=0.2, ge=0, description="relative margin on a move's duration")
    poll_interval_s: float = Field(default=0.01, gt=0, description="`moving?` polling period while waiting")
    reconnect_interval_s: float = Field(default=0.05, gt=0, description="first pause between attempts to reopen "
                                        "the port (it doubles up to reconnect_max_interval_s)")
    reconnect_max_interval_s: float = Field(default=0.5, gt=0,
                                            description="longest pause between reconnect attempts (bounds the "
                                            "time from the port's return to the link's)")
    reconnect_timeout_s: float = Field(default=30.0, gt=0, description="after this the link is reported `lost`; "
                                       "the driver keeps reconnecting for as long as it runs")
    reader_poll_s: float = Field(default=0.05, gt=0, description="how often the reader thread checks for close")
    home_timeout_s: float = Field(default=300.0, gt=0, description="deadline for the board's own homing")
    step_delay_us: int | None = Field(default=None, gt=0,
                                      description="set the board's minimum step delay (`dt`) on connect; None: keep")
    ramp_time_us: int | None = Field(default=None, ge=0, description="set `ramp_time` on connect; None: keep")
    state_path: Path | None = Field(default=None,
                                    description="persisted last position (JSON); None: the user state dir")

    def resolved_state_path(self) -> Path:
        if self.state_path is not None:
            return Path(self.state_path)
        import platformdirs

        safe = re.sub(r"[^A-Za-z0-9._-]+", "_", self.port.strip("/")) or "port"
        return Path(platformdirs.user_state_dir("retroscope")) / f"sangaboard-{safe}.json"


# --- the reply parser (pure; fuzzed) ----------------------------------------------------------------------

ERROR_PATTERNS = (
    re.compile(r"^Type 'help' for a list of commands\.$"),
    re.compile(r"^Invalid command$"),
    re.compile(r"^Error: .*$"),
    re.compile(r"^Error$"),
    re.compile(r"^Bad command\.$"),
    re.compile(r"^(Min|Max) endstops not installed$"),
)
VERSION_RE = re.compile(r"^(Sangaboard Firmware|OpenFlexure Motor Board) v(\d+)\.(\d+)(?:\.(\d+))?([-+][\w.+-]*)?$")
_INT = r"([-+]?\d{1,11})"
_THREE_INTS = re.compile(rf"^{_INT} {_INT} {_INT}$")
_LONG = 2**31  # the firmware's counters are C longs
IDLE_POSITION_FRESH_S = 1.0  # a `p?` read while idle stands for the next move's start this long


@dataclass(frozen=True)
class FirmwareVersion:
    text: str
    major: int
    minor: int
    patch: int
    suffix: str

    @property
    def protocol(self) -> Literal["v1", "v0.5"] | None:
        if (self.major, self.minor) == (1, 0):
            return "v1"
        if (self.major, self.minor) == (0, 5):
            return "v0.5"
        return None


def decode_line(raw: bytes, command: str | None = None) -> str:
    """One reply line as text (terminator stripped). Non-UTF-8 or control bytes: `ProtocolError`."""
    body = raw[:-1] if raw.endswith(b"\n") else raw
    body = body[:-1] if body.endswith(b"\r") else body
    try:
        text = body.decode("utf-8")
    except UnicodeDecodeError:
        raise ProtocolError(f"reply to {command!r} is not UTF-8 text: {raw!r}", command=command,
                            reply=raw) from None
    if any(ord(ch) < 0x20 or ord(ch) == 0x7F for ch in text):
        raise ProtocolError(f"reply to {command!r} has control characters: {raw!r}", command=command, reply=raw)
    return text


def check_error(command: str, line: str) -> None:
    """Raise `CommandRejected` if `line` is one of the firmware's error answers."""
    for pattern in ERROR_PATTERNS:
        if pattern.match(line):
            raise CommandRejected(f"Sangaboard rejected {command!r}: {line!r}", command=command, reply=line)


def _bad(command: str, line: str, expected: str) -> ProtocolError:
    return ProtocolError(f"unexpected reply to {command!r}: {line!r} (expected {expected})",
                         command=command, reply=line)


def _ints(command: str, line: str, allowed: set[int] | None = None) -> tuple[int, int, int]:
    m = _THREE_INTS.match(line)
    if not m:
        raise _bad(command, line, "three integers 'x y z'")
    vals = tuple(int(g) for g in m.groups())
    if any(not -_LONG <= v < _LONG for v in vals):
        raise _bad(command, line, "step counters within the firmware's 32-bit range")
    if allowed is not None and any(v not in allowed for v in vals):
        raise _bad(command, line, f"values in {sorted(allowed)}")
    return vals  # type: ignore[return-value]


def _exact(command: str, line: str, *accepted: str) -> str:
    if line in accepted:
        return line
    raise _bad(command, line, " or ".join(repr(a) for a in accepted))


def _prefixed_int(command: str, line: str, *prefixes: str) -> int:
    for prefix in prefixes:
        if line.startswith(prefix):
            rest = line[len(prefix):]
            if re.fullmatch(r"-?\d{1,11}", rest):
                return int(rest)
    raise _bad(command, line, " or ".join(f"'{p}N'" for p in prefixes))


def parse_reply(command: str, line: str, *, blocking: bool = False) -> Any:
    """Check and convert the reply `line` to `command`. Raises `CommandRejected` for the firmware's error
    answers, `ProtocolError` for anything this command does not answer; never anything else."""
    check_error(command, line)
    verb = command.split(" ", 1)[0]
    has_arg = " " in command.strip()
    if verb in ("p?", "position?"):
        return _ints(command, line)
    if verb == "moving?":
        return _exact(command, line, "true", "false") == "true"
    if verb in ("mr", "mrx", "mry", "mrz", "move_rel"):
        accepted = ("done.", "done", "stopped") if blocking else ("done.", "done")
        return _exact(command, line, *accepted)
    if verb == "stop":
        return _exact(command, line, "Move aborted")
    if verb == "release":
        return _exact(command, line, "done", "done.", "motors released")
    if verb == "zero":
        return _exact(command, line, "position reset to 0 0 0")
    if verb in ("dt?", "min_step_delay?") or (verb in ("dt", "min_step_delay") and command.strip().endswith("?")):
        return _prefixed_int(command, line, "minimum step delay ")
    if verb == "ramp_time?" or (verb == "ramp_time" and command.strip().endswith("?")):
        return _prefixed_int(command, line, "ramp time ", "ramp_time ")
    if verb in ("dt", "min_step_delay", "ramp_time", "home_min", "home_max", "max") and has_arg:
        return _exact(command, line, "done.", "done")
    if verb in ("home_min", "home_max"):
        return _exact(command, line, "done.", "done")
    if verb == "blocking_moves?" or (verb == "blocking_moves" and command.strip().endswith("?")):
        return _exact(command, line, "blocking_moves true", "blocking_moves false") == "blocking_moves true"
    if verb == "blocking_moves":
        return _exact(command, line, "done.", "done")
    if verb == "version":
        m = VERSION_RE.match(line)
        if not m:
            raise _bad(command, line, "'Sangaboard Firmware vX.Y.Z'")
        return FirmwareVersion(line, int(m.group(2)), int(m.group(3)), int(m.group(4) or 0), m.group(5) or "")
    if verb == "board":
        if not line.strip():
            raise _bad(command, line, "a board name")
        return line
    if verb == "endstops?":
        return _ints(command, line, {-1, 0, 1})
    if verb == "max_p?":
        return _ints(command, line)
    if verb == "led_channels?":
        m = re.fullmatch(r"CC:(\d{1,3}) PWM:(\d{1,3})", line)
        if not m:
            raise _bad(command, line, "'CC:n PWM:m'")
        return int(m.group(1)), int(m.group(2))
    if verb in ("led_cc", "led_cc?"):
        m = re.fullmatch(r"CC LED:([-+]?\d{1,6}(?:\.\d{0,9})?)", line)
        if not m:
            raise _bad(command, line, "'CC LED:v'")
        return float(m.group(1))
    if verb == "led_pwm" and has_arg:
        m = re.fullmatch(r"PWM:(\d{1,3}):([-+]?\d{1,6}(?:\.\d{0,9})?)", line)
        if not m:
            raise _bad(command, line, "'PWM:ch:v'")
        return int(m.group(1)), float(m.group(2))
    if verb == "notify_on_stop":
        return _exact(command, line, "stopped")
    return line  # commands without a known reply shape: the text itself


def parse_modules(command: str, lines: list[str]) -> list[str]:
    """`list_modules` lines (without `--END--`) as `Type: model` strings."""
    out = []
    for line in lines:
        check_error(command, line)
        if ":" not in line:
            raise _bad(command, line, "'Module Type: model' lines ending in '--END--'")
        out.append(line)
    return out


# --- persisted state -----------------------------------------------------------------------------------


def write_json_atomic(path: Path, data: dict) -> None:
    """A reader sees the old or the new file, never half (see `retroscope.atomic`)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    write_bytes_atomic(path, json.dumps(data).encode("utf-8"))


def read_state(path: Path) -> dict | None:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        return None
    except (OSError, ValueError) as exc:
        log.warning("ignoring unreadable Sangaboard state file %s: %s", path, exc)
        return None
    pos = data.get("position_steps") if isinstance(data, dict) else None
    if not (isinstance(pos, list) and len(pos) == 3 and all(isinstance(v, int) for v in pos)):
        log.warning("ignoring malformed Sangaboard state file %s", path)
        return None
    return data


# --- the driver ----------------------------------------------------------------------------------------


@dataclass
class _Request:
    command: str
    deadline: float
    multiline: bool = False
    kind: Literal["normal", "stop", "sync"] = "normal"
    lines: list[bytes] = field(default_factory=list)
    done: threading.Event = field(default_factory=threading.Event)
    error: Exception | None = None
    sent_at: float = 0.0


@dataclass
class LinkEvent:
    """Something the link did: `connected`, `lost`, `reset`, `reconnected`, `still_lost`, `stop_sent`, `endstop_hit`, `stray`."""

    kind: str
    time_s: float
    detail: str = ""


class SangaboardStage:
    """A Sangaboard behind the Stage protocol. Construct with a `SangaboardConfig`; it connects at once."""

    def __init__(self, config: SangaboardConfig, *, connect: bool = True) -> None:
        self.config = config
        self.port = config.port
        self.state_path = config.resolved_state_path()
        self._cmd_lock = threading.RLock()  # one ordinary command at a time
        self._write_lock = threading.Lock()  # held only while bytes go out
        self._pending_lock = threading.Lock()
        self._pending: deque[_Request] = deque()
        self._ser: serial.Serial | None = None
        self._reader: threading.Thread | None = None
        self._partial = b""
        self._ready = threading.Event()
        self._closed = False
        self._state: Literal["disconnected", "connecting", "connected", "reconnecting", "lost", "closed"] = \
            "disconnected"
        self._state_since = time.time()
        self._need_sync = False
        self._wake = threading.Condition()
        self._cancel_gen = 0
        self._supervisor: threading.Thread | None = None
        self._link_gen = 0
        self.events: deque[LinkEvent] = deque(maxlen=200)
        self.on_event: Callable[[LinkEvent], None] | None = None
        # What the board told us.
        self.firmware: FirmwareVersion | None = None
        self.board: str | None = None
        self.modules: list[str] = []
        self.step_delay_us: int = 1000
        self.ramp_time_us: int = 0
        # Motion bookkeeping.
        self._range: dict[str, tuple[int | None, int | None]] = {a: (None, None) for a in AXES}
        self._last_pos: tuple[int, int, int] | None = None
        self._move_deadline: float | None = None  # monotonic; set while a move may be running
        self._move_target: tuple[int, int, int] | None = None
        self._blocking_move: _Request | None = None  # v0.5: the outstanding `mr`
        self._stop_owed = False  # an emergency stop that found the link down
        self._idle_pos: tuple[float, tuple[int, int, int]] | None = None  # (monotonic, counters) read while idle
        self.position_verified = False
        self.unverified_reason = "not connected yet"
        if connect:
            self.connect()

    # --- connection ---------------------------------------------------------------------------------
    @property
    def protocol(self) -> Literal["v1", "v0.5"]:
        if self.firmware is None or self.firmware.protocol is None:
            raise ConnectError(f"Sangaboard on {self.port}: not connected", port=self.port)
        return self.firmware.protocol

    @property
    def link_state(self) -> str:
        return self._state

    def _set_state(self, state: str) -> None:
        if state != self._state:
            self._state, self._state_since = state, time.time()  # type: ignore[assignment]

    def link_status(self) -> dict:
        """What the link is doing (never asks the board): `connected`, `reconnecting` (a drop being retried) or
        `lost` (retried for longer than `reconnect_timeout_s`; still retried), since when, and the last position
        the board reported."""
        return {"state": self._state, "since_s": self._state_since, "port": self.port,
                "last_position_steps": list(self._last_pos) if self._last_pos is not None else None}

    @property
    def has_board_endstops(self) -> bool:
        return any(m.startswith("Endstops") and "min" in m.split(":", 1)[1].split() for m in self.modules)

    @property
    def has_illumination(self) -> bool:
        return any(m.startswith("Illumination") for m in self.modules)

    def connect(self) -> None:
        """Open the port and handshake. `ConnectError` naming the port if there is no Sangaboard there."""
        if self._closed:
            raise ConnectError(f"Sangaboard on {self.port}: driver closed", port=self.port)
        self._set_state("connecting")
        try:
            self._open_and_handshake(self.config.connect_timeout_s)
        except SangaboardError:
            self._set_state("disconnected")
            raise
        self._set_state("connected")
        self._event("connected", f"{self.firmware.text if self.firmware else '?'} on {self.port}")

    def wait_connected(self, timeout_s: float) -> None:
        """Block until the link is up and handshaken (after a reconnect); `LinkLostError` after `timeout_s`."""
        if not self._ready.wait(timeout_s):
            raise LinkLostError(f"Sangaboard on {self.port}: not reconnected within {timeout_s:.2f} s "
                                f"(link state: {self._state})", port=self.port)

    def close(self) -> None:
        if self._closed:
            return
        try:
            if self._ready.is_set():
                with self._cmd_lock:
                    self._maybe_moving()  # a finished move clears its target
                    self._last_pos = self._query("p?")
                    self._persist()
        except Exception as exc:  # closing must not fail on a dying link
            log.debug("close: %s", exc)
        self._closed = True
        self._set_state("closed")
        self._ready.clear()
        self._teardown_link(LinkLostError(f"Sangaboard on {self.port}: driver closed", port=self.port))
        with self._wake:
            self._wake.notify_all()

    def __enter__(self) -> "SangaboardStage":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _open_port(self) -> serial.Serial:
        try:
            ser = serial.Serial(self.port, self.config.baud, timeout=self.config.reader_poll_s,
                                write_timeout=self.config.reply_timeout_s)
        except (serial.SerialException, OSError, ValueError) as exc:
            raise ConnectError(f"no Sangaboard at {self.port}: cannot open the port ({exc}); check the cable "
                               "and the configured port (sangaboard.port)", port=self.port) from None
        ser.reset_input_buffer()
        return ser

    def _open_and_handshake(self, timeout_s: float) -> None:
        ser = self._open_port()
        self._link_gen += 1
        self._ser = ser
        self._partial = b""
        reader = threading.Thread(target=self._read_loop, args=(ser, self._link_gen), name="sangaboard-reader",
                                  daemon=True)
        self._reader = reader
        reader.start()
        try:
            self._handshake(timeout_s)
        except BaseException:
            self._teardown_link(None)
            raise
        self._ready.set()

    def _handshake(self, timeout_s: float) -> None:
        """Identify the firmware, set the move mode, read timing and position, check it against the file."""
        deadline = time.monotonic() + timeout_s
        version: FirmwareVersion | None = None
        last: Exception | None = None
        odd: list[str] = []  # text answers that are not a Sangaboard banner
        while version is None:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise ConnectError(f"no Sangaboard answering on {self.port} within {timeout_s:.1f} s "
                                   f"(last problem: {last})", port=self.port)
            try:
                version = self._query("version", timeout_s=min(self.config.reply_timeout_s, remaining),
                                      during_handshake=True)
            except BoardResetError as exc:
                last = exc  # it is booting: ask again
            except (ReplyTimeout, ProtocolError, CommandRejected) as exc:
                self._need_sync = False
                last = exc
                if isinstance(exc.reply, str) and _looks_like_text(exc.reply):
                    odd.append(exc.reply)
                    if len(odd) >= 2:  # twice: not line noise, another firmware
                        raise UnsupportedFirmwareError(
                            f"the device on {self.port} is not a supported Sangaboard: it answered 'version' "
                            f"with {odd[-1]!r}", command="version", reply=odd[-1], port=self.port) from None
        if version.protocol is None:
            raise UnsupportedFirmwareError(
                f"Sangaboard on {self.port} runs firmware {version.text!r}; supported: v1.0.x (target) and v0.5.x",
                command="version", reply=version.text, port=self.port)
        self.firmware = version
        self._blocking_move = None
        if self._stop_owed and version.protocol == "v1":  # an emergency stop the board never acknowledged
            self._estop_write_and_wait()
            self._stop_owed = False
            self._event("stop_sent", "the emergency stop pressed while the link was down")
        try:
            self.board = self._query("board", during_handshake=True)
        except CommandRejected:
            self.board = None
        try:
            self.modules = self._query("list_modules", multiline=True, during_handshake=True)
        except CommandRejected:
            self.modules = []
        if version.protocol == "v1":
            self._query("blocking_moves false", during_handshake=True)
        if self.config.step_delay_us is not None:
            self._query(f"dt {int(self.config.step_delay_us)}", during_handshake=True)
        self.step_delay_us = self._query("dt?", during_handshake=True)
        if self.config.ramp_time_us is not None:
            self._query(f"ramp_time {int(self.config.ramp_time_us)}", during_handshake=True)
        try:
            self.ramp_time_us = self._query("ramp_time?", during_handshake=True)
        except CommandRejected:
            self.ramp_time_us = 0
        if version.protocol == "v1" and self._query("moving?", during_handshake=True):
            # A move the software lost track of (it ran across the outage): stop it, the position is unknown.
            self._estop_write_and_wait()
        pos = self._query("p?", during_handshake=True)
        self._last_pos = pos
        self._move_deadline = None
        self._move_target = None  # whatever was in flight is over (the file still says what it was)
        self._verify_against_state(pos)

    def _verify_against_state(self, pos: tuple[int, int, int]) -> None:
        state = read_state(self.state_path)
        if state is None:
            self.position_verified = False
            self.unverified_reason = f"no persisted position ({self.state_path}); home or confirm the position"
        else:
            known = [tuple(state["position_steps"])]
            if isinstance(state.get("target_steps"), list) and len(state["target_steps"]) == 3:
                # A move was in flight: only its end is a known position (a board that reports where the
                # move started has lost the steps it made: it reset).
                known = [tuple(state["target_steps"])]
            if not state.get("verified", False):
                self.position_verified = False
                self.unverified_reason = state.get("reason") or "the position was already unverified"
            elif pos in known:
                self.position_verified = True
                self.unverified_reason = ""
            else:
                self.position_verified = False
                self.unverified_reason = (f"the board reports {list(pos)} but the last known position was "
                                          f"{list(known[0])} (board reset or moved by another program)")
        self._persist(pos)
        if not self.position_verified:
            log.warning("Sangaboard on %s: position unverified: %s", self.port, self.unverified_reason)

    def _persist(self, pos: tuple[int, int, int] | None = None, target: tuple[int, int, int] | None = None) -> None:
        pos = pos if pos is not None else self._last_pos
        target = target if target is not None else self._move_target
        if pos is None:
            return
        write_json_atomic(self.state_path, {
            "port": self.port, "position_steps": list(pos),
            "target_steps": list(target) if target is not None else None,
            "verified": self.position_verified, "reason": self.unverified_reason,
            "firmware": self.firmware.text if self.firmware else None, "time_s": time.time(),
        })

    # --- link internals -------------------------------------------------------------------------------
    def _event(self, kind: str, detail: str = "") -> None:
        ev = LinkEvent(kind, time.time(), detail)
        self.events.append(ev)
        log.info("Sangaboard %s: %s %s", self.port, kind, detail)
        if self.on_event is not None:
            try:
                self.on_event(ev)
            except Exception:  # a listener must not break the link
                log.exception("Sangaboard event listener failed")

    def _teardown_link(self, error: Exception | None) -> None:
        self._ready.clear()
        self._idle_pos = None
        self._link_gen += 1
        ser, self._ser = self._ser, None
        if ser is not None:
            try:
                ser.close()
            except Exception:
                pass
        self._fail_pending(error or LinkLostError(f"Sangaboard on {self.port}: link closed", port=self.port))
        reader = self._reader
        if reader is not None and reader is not threading.current_thread():
            reader.join(timeout=1.0)

    def _fail_pending(self, error: Exception) -> None:
        with self._pending_lock:
            pending = list(self._pending)
            self._pending.clear()
        for req in pending:
            req.error = error
            req.done.set()
        self._blocking_move = None

    def _read_loop(self, ser: serial.Serial, gen: int) -> None:
        while gen == self._link_gen and not self._closed:
            try:
                chunk = ser.read(max(1, ser.in_waiting))
            except (serial.SerialException, OSError, TypeError, AttributeError) as exc:
                if gen == self._link_gen and not self._closed:
                    self._on_link_lost(exc)
                return
            if not chunk:
                continue
            self._feed(chunk)

    def _feed(self, chunk: bytes) -> None:
        with self._pending_lock:
            data = self._partial + chunk
            *lines, self._partial = data.split(b"\n")
        for raw in lines:
            self._dispatch(raw + b"\n")

    def _dispatch(self, raw: bytes) -> None:
        try:
            text: str | None = decode_line(raw)
        except ProtocolError:
            text = None
        with self._pending_lock:
            head = self._pending[0] if self._pending else None
            if text == "Move aborted":
                stop_req = next((r for r in self._pending if r.kind == "stop"), None)
                if stop_req is not None:
                    self._pending.remove(stop_req)
                    stop_req.lines.append(raw)
                    stop_req.done.set()
                    return
            if text is not None and VERSION_RE.match(text) and (head is None or head.command != "version"):
                reset = True
            else:
                reset = False
                if text is not None and text.startswith("Endstop hit:"):
                    self._event("endstop_hit", text)
                    return
                if text == "stopped" and (head is None or head.command != "notify_on_stop") and \
                        not (head is not None and head is self._blocking_move):
                    return
                if head is None:
                    self._event("stray", repr(raw))
                    return
                head.lines.append(raw)
                if not head.multiline or text == "--END--":
                    self._pending.popleft()
                    head.done.set()
                return
        if reset:
            self._on_board_reset(text or "")

    def _on_link_lost(self, exc: Exception) -> None:
        self._event("lost", str(exc))
        self._set_state("reconnecting")
        err = LinkLostError(f"serial link to the Sangaboard on {self.port} lost ({exc}); reconnecting",
                            port=self.port)
        self._teardown_link(err)
        self._start_supervisor(reopen=True)

    def _on_board_reset(self, banner: str) -> None:
        self._idle_pos = None
        self._event("reset", banner)
        self.position_verified = False
        self.unverified_reason = "the board reset"
        self._ready.clear()
        self._fail_pending(BoardResetError(f"the Sangaboard on {self.port} reset ({banner!r}); the command was lost",
                                           reply=banner, port=self.port))
        self._start_supervisor(reopen=False)

    def _start_supervisor(self, reopen: bool) -> None:
        if self._closed or (self._supervisor is not None and self._supervisor.is_alive()):
            return
        self._supervisor = threading.Thread(target=self._supervise, args=(reopen,), name="sangaboard-reconnect",
                                            daemon=True)
        self._supervisor.start()

    def _supervise(self, reopen: bool) -> None:
        """Reconnect for as long as the driver runs (a USB cable comes back after seconds or hours): attempts
        back off from `reconnect_interval_s` to `reconnect_max_interval_s`; after `reconnect_timeout_s` the link
        is reported `lost`, and still retried."""
        t0 = time.monotonic()
        pause = self.config.reconnect_interval_s
        while not self._closed:
            try:
                with self._cmd_lock:
                    if reopen or self._ser is None:
                        self._open_and_handshake(self.config.connect_timeout_s)
                    else:
                        self._handshake(self.config.connect_timeout_s)
                        self._ready.set()
                self._set_state("connected")
                self._event("reconnected", f"position {'verified' if self.position_verified else 'UNVERIFIED'} "
                                           f"after {time.monotonic() - t0:.1f} s")
                return
            except SangaboardError as exc:
                reopen = True
                if isinstance(exc, UnsupportedFirmwareError):
                    log.error("Sangaboard on %s: %s (retrying)", self.port, exc)
            if self._state != "lost" and time.monotonic() - t0 > self.config.reconnect_timeout_s:
                self._set_state("lost")
                self._event("still_lost", f"for {self.config.reconnect_timeout_s:.1f} s; still reconnecting")
            time.sleep(pause)
            pause = min(pause * 2, self.config.reconnect_max_interval_s)

    def _write_raw(self, command: str) -> None:
        ser = self._ser
        if ser is None:
            raise LinkLostError(f"Sangaboard on {self.port}: not connected", command=command, port=self.port)
        data = (command + "\n").encode("ascii")
        try:
            with self._write_lock:
                ser.write(data)
        except (serial.SerialException, OSError) as exc:
            raise LinkLostError(f"serial link to the Sangaboard on {self.port} lost while writing {command!r} "
                                f"({exc})", command=command, port=self.port) from None

    def _check_link(self, command: str, during_handshake: bool) -> None:
        if self._closed:
            raise LinkLostError(f"Sangaboard on {self.port}: driver closed", command=command, port=self.port)
        if during_handshake:
            return
        if not self._ready.is_set():
            if self._state == "connected" or (self._supervisor is not None and self._supervisor.is_alive()
                                              and self._ser is not None):
                # a board reset is being handled on an open port: it takes a handshake
                if self._ready.wait(self.config.connect_timeout_s):
                    return
            raise LinkLostError(f"Sangaboard on {self.port} is not connected (link {self._state}); "
                                "waiting for it to come back", command=command, port=self.port)

    def _resync(self) -> None:
        """After a timeout or garbage: ask `version` and drop every line up to its reply (the banner)."""
        self._need_sync = False
        deadline = time.monotonic() + max(self.config.reply_timeout_s, 0.05)
        while time.monotonic() < deadline:
            req = _Request("version", deadline, kind="sync")
            with self._pending_lock:
                self._pending.append(req)
            req.sent_at = time.monotonic()
            self._write_raw("version")
            if not req.done.wait(max(deadline - time.monotonic(), 0.0)):
                self._remove(req)
                break
            if req.error is not None:
                raise req.error
            try:
                if VERSION_RE.match(decode_line(req.lines[-1])):
                    return
            except ProtocolError:
                pass
        self._need_sync = True
        raise ReplyTimeout(f"Sangaboard on {self.port}: could not re-synchronise the link (no banner within "
                           f"{self.config.reply_timeout_s:.2f} s)", command="version", port=self.port)

    def _remove(self, req: _Request) -> None:
        with self._pending_lock:
            try:
                self._pending.remove(req)
            except ValueError:
                pass

    def _query(self, command: str, *, timeout_s: float | None = None, multiline: bool = False,
               during_handshake: bool = False, parse: bool = True) -> Any:
        """Send one command, wait for its reply, check and convert it."""
        if not command or any(ch in command for ch in "\r\n") or not command.isascii():
            raise ValueError(f"Sangaboard command must be one line of ASCII (got {command!r})")
        with self._cmd_lock:
            self._check_link(command, during_handshake)
            if self._need_sync:
                self._resync()
            timeout = self.config.reply_timeout_s if timeout_s is None else timeout_s
            move = self._blocking_move
            if move is not None and not move.done.is_set():
                timeout += max(move.deadline - time.monotonic(), 0.0)  # v0.5: it answers after the move
            req = _Request(command, time.monotonic() + timeout, multiline=multiline)
            with self._pending_lock:
                if not self._pending:
                    self._partial = b""  # a fragment nobody will complete (a cut-off line)
                self._pending.append(req)
            req.sent_at = time.monotonic()
            try:
                self._write_raw(command)
            except LinkLostError:
                self._remove(req)
                raise
            if not req.done.wait(timeout):
                self._remove(req)
                self._need_sync = True
                partial = self._partial
                raise ReplyTimeout(f"no reply from the Sangaboard on {self.port} to {command!r} within "
                                   f"{timeout:.3f} s" + (f" (partial line {partial!r})" if partial else ""),
                                   command=command, reply=partial or None, port=self.port)
            if req.error is not None:
                raise req.error
            return self._convert(req, parse)

    def _convert(self, req: _Request, parse: bool) -> Any:
        command = req.command
        try:
            lines = [decode_line(raw, command) for raw in req.lines]
            if req.multiline:
                return parse_modules(command, lines[:-1]) if lines and lines[-1] == "--END--" else \
                    parse_modules(command, lines)
            if not parse:
                check_error(command, lines[0])
                return lines[0]
            return parse_reply(command, lines[0], blocking=self._blocking_move is req)
        except ProtocolError:
            self._need_sync = True
            raise

    # --- safe wrapper: errors leave the stage stopped ---------------------------------------------------
    def _stop_quietly(self) -> None:
        try:
            if self.firmware is not None and self.firmware.protocol == "v1" and self._ser is not None:
                self._estop_write_and_wait()
        except Exception as exc:
            log.warning("Sangaboard on %s: could not stop the stage after an error: %s", self.port, exc)

    def _guarded(self, fn: Callable[[], Any], *, stop_on_error: bool = True) -> Any:
        try:
            return fn()
        except (ProtocolError, ReplyTimeout, CommandRejected, BoardResetError):
            if stop_on_error:
                self._stop_quietly()
            raise

    def query(self, command: str, *, timeout_s: float | None = None) -> str:
        """Send any one-line command and return its reply line (errors still raise). For tools and tests."""
        self._idle_pos = None  # it may move or re-zero the board
        return self._guarded(lambda: self._query(command, timeout_s=timeout_s, parse=False))

    def set_step_delay_us(self, us: int) -> int:
        """Set the board's minimum step delay (`dt`: µs per step, i.e. the motor speed) and keep it for
        reconnects; returns what the board then reports."""
        us = int(us)
        self._guarded(lambda: self._query(f"dt {us}"))
        self.config = self.config.model_copy(update={"step_delay_us": us})
        self.step_delay_us = self._guarded(lambda: self._query("dt?"))
        return self.step_delay_us

    # --- the Stage protocol -------------------------------------------------------------------------
    def move_steps(self, dx: int = 0, dy: int = 0, dz: int = 0) -> None:
        d = tuple(int(v) for v in (dx, dy, dz))
        if (dx, dy, dz) != d:
            raise ValueError(f"move_steps: steps must be integers (got {(dx, dy, dz)})")
        if not any(d):
            return
        self._guarded(lambda: self._move(d))  # type: ignore[arg-type]

    def move_to_steps(self, x: int, y: int, z: int) -> None:
        """Absolute move (relies on the counters: refused while the position is unverified)."""
        self._require_verified(f"move_to_steps({x}, {y}, {z})")
        pos = self.position_steps()
        self.move_steps(x - pos[0], y - pos[1], z - pos[2])

    def _require_verified(self, what: str) -> None:
        if not self.position_verified:
            raise PositionUnverifiedError(f"{what} refused: the Sangaboard position is unverified "
                                          f"({self.unverified_reason}); re-home or call confirm_position()",
                                          port=self.port)

    def _move(self, d: tuple[int, int, int]) -> None:
        with self._cmd_lock:
            if self._maybe_moving():
                raise DeviceError(f"Sangaboard on {self.port}: a move is in progress; wait for it or stop it first")
            idle, self._idle_pos = self._idle_pos, None
            if idle is not None and self.protocol == "v1" and self._move_deadline is None \
                    and time.monotonic() - idle[0] < IDLE_POSITION_FRESH_S:
                pos = idle[1]  # read just now while idle (Motion's sync before every command): no second `p?`
            else:
                pos = self._query("p?")
            self._last_pos = pos
            target = tuple(p + v for p, v in zip(pos, d))
            for a, delta, t in zip(AXES, d, target):
                low, high = self._range[a]
                if delta == 0 or (low is None and high is None):
                    continue
                if not self.position_verified:
                    raise PositionUnverifiedError(
                        f"move refused: {a} has a step range but the position is unverified "
                        f"({self.unverified_reason}); re-home or call confirm_position()", port=self.port)
                if (low is not None and t < low) or (high is not None and t > high):
                    raise StepLimitError(
                        f"move refused: {a} would end at {t} steps, outside the allowed range "
                        f"[{low if low is not None else '-inf'}, {high if high is not None else '+inf'}]")
            n = max(abs(v) for v in d)
            duration = n * self.step_delay_us * 1e-6 * (1 + self.config.move_margin_frac) \
                + 2 * self.ramp_time_us * 1e-6 + self.config.move_margin_s
            self._persist(pos, target)  # type: ignore[arg-type]
            command = f"mr {d[0]} {d[1]} {d[2]}"
            if self.protocol == "v1":
                self._query(command)
                self._move_deadline = time.monotonic() + duration
                self._move_target = target  # type: ignore[assignment]
            else:
                self._start_blocking_move(command, duration, target)  # type: ignore[arg-type]

    def _start_blocking_move(self, command: str, duration: float, target: tuple[int, int, int]) -> None:
        self._check_link(command, False)
        req = _Request(command, time.monotonic() + duration + self.config.reply_timeout_s)
        with self._pending_lock:
            self._pending.append(req)
        self._blocking_move = req
        self._move_deadline = req.deadline
        self._move_target = target
        try:
            self._write_raw(command)
        except LinkLostError:
            self._remove(req)
            self._blocking_move = None
            raise

    def _maybe_moving(self) -> bool:
        """Whether a move may still run (asks the board only when it might)."""
        if self.firmware is not None and self.firmware.protocol == "v0.5":
            return self._blocking_move_running()
        if self._move_deadline is None:
            return False
        moving = self._query("moving?")
        if not moving:
            self._move_finished()
        return moving

    def _blocking_move_running(self) -> bool:
        req = self._blocking_move
        if req is None:
            return False
        if req.done.is_set():
            self._blocking_move = None
            if req.error is not None:
                raise req.error
            parse_reply(req.command, decode_line(req.lines[0], req.command), blocking=True)
            self._move_finished()
            return False
        if time.monotonic() > req.deadline:
            self._remove(req)
            self._blocking_move = None
            self._need_sync = True
            raise MoveOverrunError(f"Sangaboard on {self.port}: {req.command!r} did not finish by its deadline",
                                   command=req.command, port=self.port)
        return True

    def _move_finished(self) -> None:
        self._move_deadline = None
        target = self._move_target
        self._move_target = None
        if target is not None:
            try:
                self._last_pos = self._query("p?")
                self._persist()
            except SangaboardError as exc:
                log.warning("Sangaboard on %s: could not read the position after a move: %s", self.port, exc)

    def position_steps(self) -> tuple[int, int, int]:
        pos = self._guarded(lambda: self._query("p?"), stop_on_error=False)
        self._last_pos = pos
        if self._move_deadline is None and self._blocking_move is None:  # idle: the counters stay until a move
            self._idle_pos = (time.monotonic(), pos)
        return pos

    def is_moving(self) -> bool:
        def check() -> bool:
            with self._cmd_lock:
                if self.protocol == "v0.5":
                    return self._blocking_move_running()
                moving = self._query("moving?")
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
        try:
            self._estop_write_and_wait()
        except SangaboardError:
            self._stop_owed = True  # not acknowledged: `stop` goes out first thing when the link is back
            raise
        self._stop_owed = False
        with self._wake:
            self._wake.notify_all()
        with self._cmd_lock:
            pos = self._query("p?")
            self._last_pos = pos
            self._move_deadline = None
            self._move_target = None
            self._persist()
        return pos

    def _estop_write_and_wait(self) -> None:
        if self._closed:
            raise LinkLostError(f"Sangaboard on {self.port}: driver closed", command="stop", port=self.port)
        req = _Request("stop", time.monotonic() + self.config.estop_timeout_s, kind="stop")
        with self._pending_lock:
            self._pending.append(req)
        try:
            self._write_raw("stop")
        except LinkLostError:
            self._remove(req)
            raise
        if not req.done.wait(self.config.estop_timeout_s):
            self._remove(req)
            self._need_sync = True
            raise ReplyTimeout(f"no 'Move aborted' from the Sangaboard on {self.port} within "
                               f"{self.config.estop_timeout_s:.3f} s", command="stop", port=self.port)
        if req.error is not None:
            raise req.error

    def release(self) -> None:
        def do() -> None:
            with self._cmd_lock:
                if self._maybe_moving():
                    self._estop_write_and_wait()
                self._query("release")
        self._guarded(do)

    def zero(self) -> None:
        """Set the counters to (0, 0, 0) without moving; this defines the origin, so the position is verified."""
        def do() -> None:
            with self._cmd_lock:
                if self._maybe_moving():
                    self._estop_write_and_wait()
                    self._move_deadline = None
                self._query("zero")
                self._idle_pos = None
                self._last_pos = (0, 0, 0)
                self.position_verified = True
                self.unverified_reason = ""
                self._persist()
        self._guarded(do)

    def confirm_position(self) -> None:
        """The user vouches that the counters are right (e.g. after checking a reference mark)."""
        pos = self.position_steps()
        self.position_verified = True
        self.unverified_reason = ""
        self._persist(pos)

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
        return self._guarded(lambda: self._query("endstops?"), stop_on_error=False)

    def board_home_min(self, axes: tuple[Axis, ...]) -> tuple[int, int, int]:
        """The firmware's own homing (`home_min <mask>`, x=1 y=2 z=4): approach, retreat, slow re-approach,
        retreat. Blocks until `done.` (deadline `home_timeout_s`); then the homed axes count from the switch."""
        self._require_module(self.has_board_endstops, "home_min", "Endstops")
        mask = sum({"x": 1, "y": 2, "z": 4}[a] for a in axes)
        if not mask:
            raise ValueError("board_home_min: no axes given")

        def do() -> tuple[int, int, int]:
            with self._cmd_lock:
                self._idle_pos = None
                self._query(f"home_min {mask}", timeout_s=self.config.home_timeout_s)
                pos = self._query("p?")
                self._last_pos = pos
                self.position_verified = True
                self.unverified_reason = ""
                self._persist()
                return pos
        return self._guarded(do)

    def led_channels(self) -> tuple[int, int]:
        self._require_module(self.has_illumination, "led_channels?", "Illumination")
        return self._guarded(lambda: self._query("led_channels?"), stop_on_error=False)

    def set_led_cc(self, level: float) -> float:
        self._require_module(self.has_illumination, "led_cc", "Illumination")
        if not (isinstance(level, (int, float)) and math.isfinite(level) and 0.0 <= level <= 1.0):
            raise ValueError(f"led_cc: level must be within [0, 1] (got {level!r})")
        return self._guarded(lambda: self._query(f"led_cc {float(level):.4f}"), stop_on_error=False)

    def set_led_pwm(self, channel: int, value: float) -> tuple[int, float]:
        self._require_module(self.has_illumination, "led_pwm", "Illumination")
        channels = self.led_channels()[1]
        if not 0 <= channel < channels:
            raise ValueError(f"led_pwm: channel must be within [0, {channels - 1}] (got {channel})")
        if not (math.isfinite(value) and 0.0 <= value <= 1.0):
            raise ValueError(f"led_pwm: value must be within [0, 1] (got {value!r})")
        return self._guarded(lambda: self._query(f"led_pwm {channel} {float(value):.4f}"), stop_on_error=False)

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


def _looks_like_text(s: str) -> bool:
    return bool(s) and all(ch.isprintable() for ch in s)

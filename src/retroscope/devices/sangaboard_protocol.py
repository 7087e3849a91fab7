"""The Sangaboard's wire protocol, pure: the typed errors, the firmware version, and the reply parser (fuzzed).

One `\\n`-terminated command, one `\\r\\n`-terminated reply line (`list_modules` answers several lines ending in
`--END--`). Firmware v1.0.x (the target) and v0.5.x are the two dialects; `FirmwareVersion.protocol` says which.
Nothing here does I/O: the link (`sangaboard_link`) sends and receives, the stage (`sangaboard`) moves.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Any, Literal

from retroscope.devices.protocols import DeviceError, StageTimeout

# --- errors ---------------------------------------------------------------------------------------------


class SangaboardError(DeviceError):
    """Something went wrong talking to a Sangaboard. `command` and `reply` say what was sent and received."""

    # what the person at the microscope can do about it (one sentence; a job's error ends with it)
    advice = "check the Sangaboard's USB cable and power, then start it again"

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

    transient = True  # a lost line: the motion layer resolves the move from the counters and retries it


class LinkLostError(SangaboardError):
    """The serial link is gone (port vanished, I/O error); the driver is reconnecting or has given up."""


class BoardResetError(SangaboardError):
    """The board reset (it printed its banner unasked); commands in flight were lost."""


class ConnectError(SangaboardError):
    """The port could not be opened, or nothing that answers like a Sangaboard is on it."""


class UnsupportedFirmwareError(ConnectError):
    """Something answers on the port, but it is not a supported Sangaboard firmware."""

    advice = "flash the Sangaboard with a supported firmware (v1.0.x or v0.5.x), or pick its port in the settings"



class WaitCancelled(SangaboardError):
    """A wait was cancelled (`cancel_waits()` or the `cancel` event)."""

    advice = ""


class MoveOverrunError(SangaboardError, StageTimeout):
    """The board was still moving well past the move's expected end (step count x step delay + margin)."""


class MoveInProgressError(SangaboardError):
    """A move was asked while the previous one still runs; nothing was sent (wait for it or stop it)."""

    advice = "wait for the stage to stop, then try again"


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



def looks_like_text(s: str) -> bool:
    return bool(s) and all(ch.isprintable() for ch in s)

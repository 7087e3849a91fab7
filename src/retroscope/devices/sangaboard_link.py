"""The Sangaboard link: bytes over a serial port (pyserial), request/reply matching, reconnects, firmware dialect.

- A reader thread owns the input side and hands each complete line to the oldest outstanding request (FIFO,
  as the board answers in order). Lines that nobody asked for are classified: the firmware banner means the
  board reset; `Endstop hit:` is an event; anything else is stray input and is discarded (the input is
  drained continuously, so a query never reads an old reply).
- Ordinary commands go one at a time (`lock`); each reply has a deadline (`reply_timeout_s`, or for a v0.5
  move the move's step count x step delay plus margin). After a timeout or a malformed reply the link
  re-synchronises (sends `version` and discards everything up to the banner) before the next command.
- The emergency stop does not queue: `write_stop()` writes `stop` at once, even while another thread waits
  for a reply. A stop that found the link down is owed: it goes out first thing when the link returns.
- Link lost (the port raises I/O errors: USB unplugged) and board reset (the banner arrives unasked) are told
  apart. After either, a supervisor reconnects for as long as the link runs (bounded back-off) and handshakes:
  version, the dialect (v1: `blocking_moves false`), step delay and ramp, a move the software lost track of
  stopped, then the counters. What it found is published as a `LinkObservation` (`connection`) and a
  `LinkEvent`; the link decides nothing about the position (`retroscope.motion.Motion` does).
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Literal

import serial
from pydantic import BaseModel, ConfigDict, Field

from retroscope.devices.sangaboard_protocol import (
    VERSION_RE, BoardResetError, CommandRejected, ConnectError, FirmwareVersion, LinkLostError, ProtocolError,
    ReplyTimeout, SangaboardError, UnsupportedFirmwareError, check_error, decode_line, looks_like_text,
    parse_modules, parse_reply,
)

log = logging.getLogger(__name__)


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
                                    description="unused (kept so older configs load): the position is persisted "
                                    "by the motion layer, `stage-state.toml` in the config dir")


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


@dataclass(frozen=True)
class LinkObservation:
    """What a handshake found. `epoch` grows by one per (re)connection; `counters` are the board's step counters
    then (after any stop); `reset`: the board printed its banner unasked since the previous handshake;
    `stopped_move`: it was still moving (a move the software lost track of) and was stopped."""

    epoch: int
    counters: tuple[int, int, int]
    reset: bool
    stopped_move: bool
    time_s: float


class SangaboardLink:
    """The serial link to one Sangaboard. `connect()` opens and handshakes; after that it keeps itself up."""

    def __init__(self, config: SangaboardConfig) -> None:
        self.config = config
        self.port = config.port
        self.lock = threading.RLock()  # one ordinary command (or command sequence) at a time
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
        self._supervisor: threading.Thread | None = None
        self._link_gen = 0
        self._reset_seen = False
        self.stop_owed = False  # an emergency stop that found the link down
        self.blocking_move: _Request | None = None  # v0.5: the outstanding `mr`
        self.events: deque[LinkEvent] = deque(maxlen=200)
        self._listeners: list[Callable[[LinkEvent], None]] = []
        self.on_handshake: Callable[[LinkObservation], None] | None = None  # the stage's bookkeeping, in the lock
        self.connection: LinkObservation | None = None
        # What the board told us.
        self.firmware: FirmwareVersion | None = None
        self.board: str | None = None
        self.modules: list[str] = []
        self.step_delay_us: int = 1000
        self.ramp_time_us: int = 0

    # --- state ----------------------------------------------------------------------------------------
    @property
    def protocol(self) -> Literal["v1", "v0.5"]:
        if self.firmware is None or self.firmware.protocol is None:
            raise ConnectError(f"Sangaboard on {self.port}: not connected", port=self.port)
        return self.firmware.protocol

    @property
    def state(self) -> str:
        return self._state

    @property
    def ready(self) -> bool:
        return self._ready.is_set()

    @property
    def closed(self) -> bool:
        return self._closed

    def _set_state(self, state: str) -> None:
        if state != self._state:
            self._state, self._state_since = state, time.time()  # type: ignore[assignment]

    def status(self) -> dict:
        return {"state": self._state, "since_s": self._state_since, "port": self.port}

    def subscribe(self, listener: Callable[[LinkEvent], None]) -> None:
        """`listener(event)` for every link event, on the thread that saw it (it must not block)."""
        self._listeners.append(listener)

    def _event(self, kind: str, detail: str = "") -> None:
        ev = LinkEvent(kind, time.time(), detail)
        self.events.append(ev)
        log.info("Sangaboard %s: %s %s", self.port, kind, detail)
        for listener in list(self._listeners):
            try:
                listener(ev)
            except Exception:  # a listener must not break the link
                log.exception("Sangaboard event listener failed")

    # --- connection ---------------------------------------------------------------------------------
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
        self._event("connected", f"{self.firmware.text if self.firmware else '?'} on {self.port}, counters "
                                 f"{list(self.connection.counters) if self.connection else '?'}")

    def wait_connected(self, timeout_s: float) -> None:
        """Block until the link is up and handshaken (after a reconnect); `LinkLostError` after `timeout_s`."""
        if not self._ready.wait(timeout_s):
            raise LinkLostError(f"Sangaboard on {self.port}: not reconnected within {timeout_s:.2f} s "
                                f"(link state: {self._state})", port=self.port)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._set_state("closed")
        self._ready.clear()
        self._teardown(LinkLostError(f"Sangaboard on {self.port}: driver closed", port=self.port))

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
            self._teardown(None)
            raise
        self._ready.set()

    def _handshake(self, timeout_s: float) -> None:
        """Identify the firmware, set the move mode and timing, stop a lost move, read the counters."""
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
                version = self.query("version", timeout_s=min(self.config.reply_timeout_s, remaining),
                                     during_handshake=True)
            except BoardResetError as exc:
                last = exc  # it is booting: ask again
            except (ReplyTimeout, ProtocolError, CommandRejected) as exc:
                self._need_sync = False
                last = exc
                if isinstance(exc.reply, str) and looks_like_text(exc.reply):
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
        self.blocking_move = None
        if self.stop_owed and version.protocol == "v1":  # an emergency stop the board never acknowledged
            self.write_stop()
            self.stop_owed = False
            self._event("stop_sent", "the emergency stop pressed while the link was down")
        try:
            self.board = self.query("board", during_handshake=True)
        except CommandRejected:
            self.board = None
        try:
            self.modules = self.query("list_modules", multiline=True, during_handshake=True)
        except CommandRejected:
            self.modules = []
        if version.protocol == "v1":
            self.query("blocking_moves false", during_handshake=True)
        if self.config.step_delay_us is not None:
            self.query(f"dt {int(self.config.step_delay_us)}", during_handshake=True)
        self.step_delay_us = self.query("dt?", during_handshake=True)
        if self.config.ramp_time_us is not None:
            self.query(f"ramp_time {int(self.config.ramp_time_us)}", during_handshake=True)
        try:
            self.ramp_time_us = self.query("ramp_time?", during_handshake=True)
        except CommandRejected:
            self.ramp_time_us = 0
        stopped = False
        if version.protocol == "v1" and self.query("moving?", during_handshake=True):
            self.write_stop()  # a move the software lost track of (it ran across the outage): the counters tell
            stopped = True
        pos = self.query("p?", during_handshake=True)
        epoch = self.connection.epoch + 1 if self.connection is not None else 1
        self.connection = LinkObservation(epoch, pos, self._reset_seen, stopped, time.time())
        self._reset_seen = False
        if self.on_handshake is not None:
            self.on_handshake(self.connection)

    # --- link internals -------------------------------------------------------------------------------
    def _teardown(self, error: Exception | None) -> None:
        self._ready.clear()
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
        self.blocking_move = None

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
            self.feed(chunk)

    def feed(self, chunk: bytes) -> None:
        """Bytes from the port: complete lines go to their requests (or are classified)."""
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
                        not (head is not None and head is self.blocking_move):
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
        self._teardown(err)
        self._start_supervisor(reopen=True)

    def _on_board_reset(self, banner: str) -> None:
        self._reset_seen = True
        self._event("reset", banner)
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
        """Reconnect for as long as the link runs (a USB cable comes back after seconds or hours): attempts
        back off from `reconnect_interval_s` to `reconnect_max_interval_s`; after `reconnect_timeout_s` the link
        is reported `lost`, and still retried."""
        t0 = time.monotonic()
        pause = self.config.reconnect_interval_s
        while not self._closed:
            try:
                with self.lock:
                    if reopen or self._ser is None:
                        self._open_and_handshake(self.config.connect_timeout_s)
                    else:
                        self._handshake(self.config.connect_timeout_s)
                        self._ready.set()
                self._set_state("connected")
                obs = self.connection
                self._event("reconnected", f"after {time.monotonic() - t0:.1f} s, counters "
                                           f"{list(obs.counters) if obs else '?'}"
                                           + (" (a move was still running: stopped)" if obs and obs.stopped_move
                                              else ""))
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

    # --- requests -----------------------------------------------------------------------------------
    def query(self, command: str, *, timeout_s: float | None = None, multiline: bool = False,
              during_handshake: bool = False, parse: bool = True) -> Any:
        """Send one command, wait for its reply, check and convert it."""
        if not command or any(ch in command for ch in "\r\n") or not command.isascii():
            raise ValueError(f"Sangaboard command must be one line of ASCII (got {command!r})")
        with self.lock:
            self._check_link(command, during_handshake)
            if self._need_sync:
                self._resync()
            timeout = self.config.reply_timeout_s if timeout_s is None else timeout_s
            move = self.blocking_move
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
            return self.convert(req, parse)

    def convert(self, req: _Request, parse: bool) -> Any:
        command = req.command
        try:
            lines = [decode_line(raw, command) for raw in req.lines]
            if req.multiline:
                return parse_modules(command, lines[:-1]) if lines and lines[-1] == "--END--" else \
                    parse_modules(command, lines)
            if not parse:
                check_error(command, lines[0])
                return lines[0]
            return parse_reply(command, lines[0], blocking=self.blocking_move is req)
        except ProtocolError:
            self._need_sync = True
            raise

    def start_blocking_move(self, command: str, deadline: float) -> _Request:
        """v0.5: send a move whose reply comes when it ends (`deadline`); other commands wait behind it."""
        self._check_link(command, False)
        req = _Request(command, deadline)
        with self._pending_lock:
            self._pending.append(req)
        self.blocking_move = req
        try:
            self._write_raw(command)
        except LinkLostError:
            self._remove(req)
            self.blocking_move = None
            raise
        return req

    def abandon(self, req: _Request) -> None:
        """A request whose reply is no longer awaited (a v0.5 move past its deadline): re-synchronise next."""
        self._remove(req)
        if self.blocking_move is req:
            self.blocking_move = None
        self._need_sync = True

    def write_stop(self) -> None:
        """`stop` at once (not queued behind a waiting command); returns on `Move aborted`."""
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


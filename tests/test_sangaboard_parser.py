"""The reply parser and the line reader, fuzzed with garbage bytes (hypothesis): typed errors, never a crash."""

from __future__ import annotations

import time

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from retroscope.devices.sangaboard import (
    CommandRejected, FirmwareVersion, ProtocolError, SangaboardConfig, SangaboardError, SangaboardStage,
    _Request, decode_line, parse_modules, parse_reply,
)

COMMANDS = ["p?", "moving?", "mr 1 2 3", "mrx 5", "stop", "release", "zero", "dt?", "dt 1000", "ramp_time?",
            "ramp_time 0", "version", "board", "endstops?", "max_p?", "home_min 4", "blocking_moves false",
            "blocking_moves?", "led_channels?", "led_cc 0.5", "led_pwm 1 0.2", "notify_on_stop", "help"]


@settings(max_examples=400, deadline=None)
@given(command=st.sampled_from(COMMANDS), raw=st.binary(max_size=80), blocking=st.booleans())
def test_garbage_bytes_give_typed_errors_only(command, raw, blocking):
    try:
        line = decode_line(raw, command)
        parse_reply(command, line, blocking=blocking)
    except SangaboardError as exc:
        assert exc.command == command
        assert exc.reply is not None


@settings(max_examples=300, deadline=None)
@given(command=st.sampled_from(COMMANDS), text=st.text(max_size=60))
def test_garbage_text_gives_typed_errors_only(command, text):
    try:
        parse_reply(command, text)
    except (ProtocolError, CommandRejected) as exc:
        assert command in str(exc)


@settings(max_examples=200, deadline=None)
@given(lines=st.lists(st.text(max_size=30), max_size=6))
def test_module_lists(lines):
    try:
        parse_modules("list_modules", lines)
    except SangaboardError:
        pass


@given(xyz=st.tuples(*[st.integers(-2**31, 2**31 - 1)] * 3))
def test_positions_round_trip(xyz):
    assert parse_reply("p?", " ".join(map(str, xyz))) == xyz


@given(v=st.integers(2**31, 10**11 - 1))
def test_counters_beyond_the_firmware_range_are_refused(v):
    with pytest.raises(ProtocolError, match="32-bit"):
        parse_reply("p?", f"{v} 0 0")


@pytest.mark.parametrize("line,expected", [
    ("Sangaboard Firmware v1.0.4", (1, 0, 4, "v1")), ("Sangaboard Firmware v0.5", (0, 5, 0, "v0.5")),
    ("Sangaboard Firmware v1.0.0-alpha1", (1, 0, 0, "v1")), ("OpenFlexure Motor Board v0.4", (0, 4, 0, None)),
])
def test_version_strings(line, expected):
    v = parse_reply("version", line)
    assert isinstance(v, FirmwareVersion) and (v.major, v.minor, v.patch, v.protocol) == expected


@pytest.mark.parametrize("command,line,value", [
    ("dt?", "minimum step delay 1000", 1000), ("ramp_time?", "ramp time 5", 5), ("ramp_time?", "ramp_time 5", 5),
    ("release", "motors released", "motors released"), ("release", "done", "done"), ("moving?", "false", False),
    ("endstops?", "-1 0 1", (-1, 0, 1)), ("mrx 5", "done", "done"), ("mr 1 2 3", "done.", "done."),
    ("led_channels?", "CC:1 PWM:2", (1, 2)), ("stop", "Move aborted", "Move aborted"),
])
def test_documented_replies(command, line, value):
    assert parse_reply(command, line) == value


@pytest.mark.parametrize("line", ["Type 'help' for a list of commands.", "Invalid command", "Error: x", "Bad command."])
def test_error_lines_are_rejections_carrying_command_and_reply(line):
    with pytest.raises(CommandRejected) as info:
        parse_reply("p?", line)
    assert info.value.command == "p?" and info.value.reply == line


def test_stopped_is_only_a_reply_in_blocking_mode():
    assert parse_reply("mr 1 0 0", "stopped", blocking=True) == "stopped"
    with pytest.raises(ProtocolError):
        parse_reply("mr 1 0 0", "stopped")


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(chunks=st.lists(st.binary(max_size=40), max_size=8))
def test_reader_survives_any_byte_stream(tmp_path, chunks):
    """Feed arbitrary bytes to the driver's line reader with a request waiting: it never raises, and whatever
    reaches the request converts to a value or a typed error."""
    drv = SangaboardStage(SangaboardConfig(port="/dev/null-test", state_path=tmp_path / "s.json"), connect=False)
    req = _Request("p?", time.monotonic() + 1)
    drv.link._pending.append(req)
    for chunk in chunks:
        drv.link.feed(chunk)
    if req.done.is_set() and req.error is None:
        try:
            drv.link.convert(req, True)
        except SangaboardError:
            pass

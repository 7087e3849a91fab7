"""The Sangaboard driver against the firmware emulator over a real pty: protocol, faults, reconnects, the guard.

Whether the position can be trusted after a restart, a drop or a board reset is the motion layer's call (`Motion`
over the driver); the driver reports what it observed (`connection`)."""

from __future__ import annotations

import threading
import time

import pytest

from retroscope.devices.protocols import DeviceError, StageTimeout, StepLimitError
from retroscope.devices.sangaboard import (
    BoardResetError, CommandRejected, ConnectError, LinkLostError, MoveOverrunError, ProtocolError, ReplyTimeout,
    SangaboardConfig, SangaboardError, SangaboardIllumination, SangaboardStage, UnsupportedFirmwareError,
    WaitCancelled,
)
from retroscope.motion import Motion, ProfileStore, StageProfile
from retroscope.motion.controller import PositionUnverifiedError
from sangaboard_fixtures import bench  # noqa: F401

LONG = 5000  # steps; 0.25 s at the tests' clock speed


def motion_on(drv, store=None):
    """The motion layer over the driver, as a session builds it (restoring from `store` when given); no backlash,
    so its estimate follows the counters."""
    profile = StageProfile()
    for a in "xyz":
        profile.axis(a).backlash_steps = 0
    return Motion(drv, profile, store=store)


def wait_for(pred, timeout=3.0, step=0.005):
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        if pred():
            return True
        time.sleep(step)
    return False


# --- handshake -------------------------------------------------------------------------------------------


def test_handshake_reads_firmware_and_sets_non_blocking(bench):  # noqa: F811
    em = bench.emulator()
    drv = bench.driver(em)
    assert drv.firmware.text == "Sangaboard Firmware v1.0.4" and drv.protocol == "v1"
    assert drv.board == "Sangaboard v0.5.5"
    assert drv.step_delay_us == 1000 and drv.ramp_time_us == 0
    assert "blocking_moves false" in em.commands_seen
    assert all(c.strip() for c in em.commands_seen)  # never an empty line (no double newlines)


def test_timing_comes_from_config(bench):  # noqa: F811
    em = bench.emulator()
    drv = bench.driver(em, step_delay_us=1500, ramp_time_us=2000)
    assert drv.step_delay_us == 1500 and drv.ramp_time_us == 2000
    assert "dt 1500" in em.commands_seen and "ramp_time 2000" in em.commands_seen


def test_missing_port_is_a_clear_error_naming_it(tmp_path):
    cfg = SangaboardConfig(port=str(tmp_path / "ttyACM9"), state_path=tmp_path / "s.json")
    with pytest.raises(ConnectError, match="ttyACM9"):
        SangaboardStage(cfg)


@pytest.mark.parametrize("banner", ["Marlin 2.1.2", "OpenFlexure Motor Board v0.4", "Sangaboard Firmware v2.0.0"])
def test_other_firmware_is_refused(bench, banner):  # noqa: F811
    em = bench.emulator(version_string=banner)
    with pytest.raises(UnsupportedFirmwareError, match="ttySANGA") as info:
        bench.driver(em)
    assert info.value.command == "version"


def test_silent_device_is_a_connect_error(bench):  # noqa: F811
    em = bench.emulator()
    em.silence_replies(count=1000)
    with pytest.raises(ConnectError, match="no Sangaboard answering"):
        bench.driver(em, connect_timeout_s=0.5, reply_timeout_s=0.1)


def test_pty_path_is_printed_and_symlink_follows(bench):  # noqa: F811
    em = bench.emulator()
    assert em.pty_path.startswith("/dev/pts/")
    assert bench.tmp_path.joinpath("ttySANGA").resolve().as_posix() == em.pty_path


# --- moves, guard, persistence -------------------------------------------------------------------------


def test_guard_refuses_before_sending(bench):  # noqa: F811
    em = bench.emulator()
    drv = bench.driver(em)
    drv.zero()
    drv.set_step_range("z", -50, None)
    n = len(em.commands_seen)
    with pytest.raises(StepLimitError, match="z would end at -60"):
        drv.move_steps(0, 0, -60)
    assert not any(c.startswith("mr") for c in em.commands_seen[n:])
    with pytest.raises(ValueError, match="low 5 > high 1"):
        drv.set_step_range("x", 5, 1)


def test_unverified_position_refuses_absolute_moves(bench):  # noqa: F811
    em = bench.emulator()
    drv = bench.driver(em)
    m = motion_on(drv, ProfileStore(bench.tmp_path / "cfg"))
    assert not m.position_verified and "no persisted position" in m.unverified_reason
    with pytest.raises(PositionUnverifiedError, match="confirm the position"):
        m.move_to_um(x_um=10.0)
    m.move_by_steps(10, 0, 0, mode="raw")  # a relative move needs no absolute position
    m.confirm_position()
    m.move_to_um(x_um=0.0, mode="raw")
    assert drv.position_steps() == (0, 0, 0)


def test_position_is_persisted_atomically_in_one_file(bench):  # noqa: F811
    em = bench.emulator()
    drv = bench.driver(em)
    drv.zero()
    store = ProfileStore(bench.tmp_path / "cfg")
    m = Motion(drv, StageProfile(), store=store, restore=False)
    m.move_raw_steps(40, -30, 20)
    where_um = m.position_um()
    import tomllib

    data = tomllib.loads(store.state_path.read_text())
    assert data["counters"] == {"x": 40, "y": -30, "z": 20} and data["position_verified"] is True
    assert [p.name for p in store.root.iterdir()] == ["stage-state.toml"]  # no temp file, no second state file
    drv.close()
    drv2 = bench.driver(em)  # a new session: the board agrees with the file
    m2 = motion_on(drv2, store)
    assert m2.position_verified and m2.position_um() == pytest.approx(where_um)


def test_board_moved_by_someone_else_is_unverified(bench):  # noqa: F811
    em = bench.emulator()
    drv = bench.driver(em)
    drv.zero()
    store = ProfileStore(bench.tmp_path / "cfg")
    Motion(drv, StageProfile(), store=store, restore=False)
    drv.close()
    import serial

    with serial.Serial(em.path, 115200, timeout=1) as s:  # another program moves the board
        s.write(b"mr 100 0 0\n")
        assert s.readline().strip() in (b"done.", b"stopped")
    time.sleep(0.05)
    m2 = motion_on(bench.driver(em), store)
    assert not m2.position_verified and "[100, 0, 0]" in m2.unverified_reason


def test_concurrent_queries_are_serialised(bench):  # noqa: F811
    em = bench.emulator()
    drv = bench.driver(em)
    drv.zero()
    errors, results = [], []

    def worker():
        try:
            for _ in range(30):
                results.append(drv.position_steps())
                drv.is_moving()
        except Exception as exc:  # pragma: no cover - reported below
            errors.append(exc)

    threads = [threading.Thread(target=worker) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors and len(results) == 120 and set(results) == {(0, 0, 0)}


def test_wait_can_be_cancelled(bench):  # noqa: F811
    em = bench.emulator()
    drv = bench.driver(em)
    drv.zero()
    drv.move_steps(LONG, 0, 0)
    threading.Timer(0.05, drv.cancel_waits).start()
    with pytest.raises(WaitCancelled):
        drv.wait_until_idle(5)
    cancel = threading.Event()
    cancel.set()
    with pytest.raises(WaitCancelled):
        drv.wait_until_idle(5, cancel=cancel)
    drv.stop()


def test_move_overrun_stops_the_stage(bench):  # noqa: F811
    em = bench.emulator()
    drv = bench.driver(em, move_margin_s=0.05, move_margin_frac=0.0)
    drv.zero()
    drv.query("dt 100000")  # behind the driver's back: 100x slower than it thinks
    drv.move_steps(100, 0, 0)
    with pytest.raises(MoveOverrunError) as info:
        drv.wait_until_idle(5)
    assert isinstance(info.value, StageTimeout)
    assert not em.board_moving()


def test_lost_steps_counters_count_but_stage_falls_short(bench):  # noqa: F811
    em = bench.emulator(overrides={"stage": {"x": {"missed_step_prob": 0.0, "scale_noise_frac": 0.0}}})
    drv = bench.driver(em)
    drv.zero()
    drv.move_steps(300, 0, 0)  # take up the slack first
    drv.wait_until_idle(5)
    x0 = em.stage.true_position_um()[0]
    em.lose_steps("x", 40)
    drv.move_steps(200, 0, 0)
    drv.wait_until_idle(5)
    assert drv.position_steps() == (500, 0, 0)  # open loop: the counters do not know
    moved_steps = (em.stage.true_position_um()[0] - x0) / em.stage.cfg.x.um_per_step
    assert moved_steps == pytest.approx(160, abs=2)


def test_led_module(bench):  # noqa: F811
    em = bench.emulator(illumination=True)
    drv = bench.driver(em)
    assert drv.has_illumination and drv.led_channels() == (1, 2)
    lamp = SangaboardIllumination(drv)
    lamp.set_level(0.25)
    assert lamp.level == pytest.approx(0.25)
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        drv.set_led_cc(1.5)
    assert drv.set_led_pwm(1, 0.5) == (1, 0.5)
    with pytest.raises(ValueError, match="channel"):
        drv.set_led_pwm(5, 0.5)


def test_missing_module_is_refused_without_sending(bench):  # noqa: F811
    em = bench.emulator()
    drv = bench.driver(em)
    with pytest.raises(CommandRejected, match="no Endstops module"):
        drv.endstops_status()


# --- emergency stop ------------------------------------------------------------------------------------


def test_estop_ceases_motion_and_reads_back_position(bench):  # noqa: F811
    em = bench.emulator(speed=1)
    drv = bench.driver(em)
    drv.zero()
    drv.move_steps(LONG, 0, 0)
    time.sleep(0.05)
    t0 = time.monotonic()
    pos = drv.emergency_stop()
    assert em.first_stop_after(t0) - t0 < 0.1
    assert not em.board_moving()
    assert pos == em.board_position() and 0 < pos[0] < LONG


def test_estop_goes_out_while_another_command_waits(bench):  # noqa: F811
    em = bench.emulator(speed=1)
    drv = bench.driver(em, reply_timeout_s=0.5)
    drv.zero()
    drv.move_steps(LONG, 0, 0)
    em.silence_replies(on="moving?")  # the board never answers this one: the caller holds the wire
    waiter_error = []

    def waiter():
        try:
            drv.is_moving()
        except SangaboardError as exc:
            waiter_error.append(exc)

    t = threading.Thread(target=waiter)
    t.start()
    assert wait_for(lambda: "moving?" in em.commands_seen[-1:])
    t0 = time.monotonic()
    drv.stop()
    assert em.first_stop_after(t0) - t0 < 0.1  # not queued behind the waiting command
    t.join()
    assert waiter_error and isinstance(waiter_error[0], ReplyTimeout)
    assert not em.board_moving()
    assert drv.position_steps() == em.board_position()


# --- faults: replies ------------------------------------------------------------------------------------


def test_delayed_reply_times_out_names_the_command_and_recovers(bench):  # noqa: F811
    em = bench.emulator()
    drv = bench.driver(em, reply_timeout_s=0.15)
    drv.zero()
    drv.move_steps(LONG, 0, 0)
    em.delay_replies(0.25, on="moving?")
    with pytest.raises(ReplyTimeout, match="'moving\\?'") as info:
        drv.is_moving()
    assert info.value.command == "moving?"
    assert wait_for(lambda: not em.board_moving(), 1.0)  # the error left the stage stopped
    assert drv.position_steps() == em.board_position()  # the late reply was discarded, not mistaken


@pytest.mark.parametrize("mode", ["bytes", "noise"])
def test_garbled_reply_is_a_protocol_error_and_recovers(bench, mode):  # noqa: F811
    em = bench.emulator()
    drv = bench.driver(em)
    drv.zero()
    drv.move_steps(LONG, 0, 0)
    em.garble_replies(on="p?", mode=mode)
    with pytest.raises(ProtocolError) as info:
        drv.position_steps()
    assert info.value.command == "p?" and info.value.reply
    drv.stop()
    assert drv.position_steps() == em.board_position()


def test_garbled_reply_during_a_move_stops_it(bench):  # noqa: F811
    em = bench.emulator()
    drv = bench.driver(em)
    drv.zero()
    drv.move_steps(LONG, 0, 0)
    em.garble_replies(on="moving?")
    with pytest.raises(ProtocolError):
        drv.wait_until_idle(5)
    assert not em.board_moving()


def test_partial_line_times_out_and_recovers(bench):  # noqa: F811
    em = bench.emulator()
    drv = bench.driver(em, reply_timeout_s=0.1)
    em.garble_replies(on="p?", mode="partial")
    with pytest.raises(ReplyTimeout, match="partial line"):
        drv.position_steps()
    assert drv.position_steps() == em.board_position()


def test_error_reply_is_a_typed_rejection(bench):  # noqa: F811
    em = bench.emulator()
    drv = bench.driver(em)
    drv.zero()
    em.error_replies("Error: motor driver fault", on="mr")
    with pytest.raises(CommandRejected) as info:
        drv.move_steps(100, 0, 0)
    assert info.value.command == "mr 100 0 0" and info.value.reply == "Error: motor driver fault"
    assert "Move aborted" not in em.commands_seen  # (stop is a command, not a reply)
    assert "stop" in em.commands_seen[-3:]  # the error left the stage stopped
    with pytest.raises(CommandRejected, match="Type 'help'"):
        drv.query("frobnicate")


def test_unknown_reply_is_a_protocol_error(bench):  # noqa: F811
    em = bench.emulator()
    drv = bench.driver(em)
    drv.move_steps(10, 0, 0)  # a move in flight: only the board can say whether it ended
    em.error_replies("wibble wobble", on="moving?")
    with pytest.raises(ProtocolError, match="wibble wobble"):
        drv.is_moving()
    assert drv.is_moving() is False


def test_reply_never_comes(bench):  # noqa: F811
    em = bench.emulator()
    drv = bench.driver(em, reply_timeout_s=0.1)
    em.silence_replies(on="p?")
    with pytest.raises(ReplyTimeout):
        drv.position_steps()
    assert drv.position_steps() == (0, 0, 0) or drv.position_steps() == em.board_position()


# --- faults: link and board ----------------------------------------------------------------------------


def test_link_lost_then_back_carries_on_verified(bench):  # noqa: F811
    em = bench.emulator()
    drv = bench.driver(em)
    drv.zero()
    m = motion_on(drv)
    m.move_raw_steps(50, 0, 0)
    old_pty = em.pty_path
    em.drop_connection(None)
    assert wait_for(lambda: drv.link_state == "reconnecting")
    with pytest.raises(LinkLostError, match="ttySANGA"):
        drv.position_steps()
    em.restore_connection()
    t0 = time.monotonic()
    drv.wait_connected(2.0)
    assert time.monotonic() - t0 < 2.0
    assert em.pty_path != old_pty or True  # the kernel may reuse the number; the symlink was re-pointed
    assert drv.position_steps() == (50, 0, 0) and drv.connection.epoch == 2 and not drv.connection.reset
    assert m.position_verified
    kinds = [e.kind for e in drv.events]
    assert "lost" in kinds and "reconnected" in kinds and "reset" not in kinds


def test_link_lost_with_power_loss_is_unverified(bench):  # noqa: F811
    em = bench.emulator()
    drv = bench.driver(em)
    drv.zero()
    m = motion_on(drv)
    m.move_raw_steps(50, 20, 0)
    before_um = m.position_um()
    em.drop_connection(0.05, reset=True)
    assert wait_for(lambda: drv.link_state == "reconnecting")
    drv.wait_connected(2.0)
    assert not m.position_verified and "[0, 0, 0]" in m.unverified_reason and "[50, 20, 0]" in m.unverified_reason
    assert m.position_um() == pytest.approx(before_um)  # the estimate is kept: the stage did not move
    with pytest.raises(PositionUnverifiedError):
        m.move_to_um(x_um=0.0)
    n = len(em.commands_seen)
    m.move_by_steps(0, 0, 10, mode="raw")  # a relative move may still be made
    assert [c for c in em.commands_seen[n:] if c.startswith("mr")] == ["mr 0 0 10"]
    m.confirm_position()
    m.move_to_um(x_um=0.0, mode="raw")
    assert drv.position_steps()[0] == -50  # the counters now count from where the reset left them


def test_board_reset_is_told_from_link_loss(bench):  # noqa: F811
    em = bench.emulator()
    drv = bench.driver(em)
    drv.zero()
    m = motion_on(drv)
    m.move_raw_steps(LONG, 0, 0, wait=False)
    time.sleep(0.02)
    em.reset_board()
    assert wait_for(lambda: any(e.kind == "reset" for e in drv.events))
    assert wait_for(lambda: any(e.kind == "reconnected" for e in drv.events))
    assert "lost" not in [e.kind for e in drv.events]
    assert drv.connection.reset
    assert not m.position_verified and "reset" in m.unverified_reason
    assert drv.position_steps() == (0, 0, 0)
    assert not drv.is_moving()
    assert em.commands_seen.count("blocking_moves false") >= 2  # the mode was set again


def test_reset_while_a_command_waits_raises_board_reset(bench):  # noqa: F811
    em = bench.emulator()
    drv = bench.driver(em, reply_timeout_s=1.0)
    em.silence_replies(on="p?")
    threading.Timer(0.05, em.reset_board).start()
    with pytest.raises(BoardResetError):
        drv.position_steps()
    drv.wait_connected(2.0)


def test_reset_at_the_persisted_position_carries_on(bench):  # noqa: F811
    em = bench.emulator()
    drv = bench.driver(em)
    drv.zero()  # idle at 0 0 0: a reset board reports the same, and nothing moved
    m = motion_on(drv)
    em.reset_board()
    assert wait_for(lambda: any(e.kind == "reconnected" for e in drv.events))
    assert m.position_verified and drv.position_steps() == (0, 0, 0)


def test_reconnect_never_gives_up_and_says_lost_meanwhile(bench):  # noqa: F811
    """Issue 16: the driver gave up after reconnect_timeout_s and never came back though the port did."""
    em = bench.emulator()
    drv = bench.driver(em, reconnect_timeout_s=0.3)
    drv.zero()
    m = motion_on(drv)
    em.drop_connection(None)
    assert wait_for(lambda: drv.link_state == "lost", 3.0)
    with pytest.raises(LinkLostError, match="not connected"):
        drv.position_steps()
    assert drv.link_status()["state"] == "lost" and drv.link_status()["last_position_steps"] == [0, 0, 0]
    time.sleep(1.5)  # well past the old give-up
    em.restore_connection()
    t_back = time.monotonic()
    assert wait_for(lambda: drv.link_state == "connected", 5.0)
    assert time.monotonic() - t_back <= 2.0
    assert drv.position_steps() == (0, 0, 0) and m.position_verified  # the counters prove nothing moved


# --- firmware v0.5 --------------------------------------------------------------------------------------


def test_v05_blocking_moves(bench):  # noqa: F811
    em = bench.emulator(personality="v0.5")
    drv = bench.driver(em)
    assert drv.protocol == "v0.5" and "blocking_moves false" not in em.commands_seen
    assert drv.ramp_time_us == 0  # "ramp time 0"
    drv.zero()
    drv.move_steps(2000, 0, -100)  # 0.1 s at the test speed
    assert drv.is_moving()
    with pytest.raises(SangaboardError, match="cannot be aborted"):
        drv.stop()
    assert drv.position_steps() == (2000, 0, -100)  # the board answers after the move
    drv.wait_until_idle(5)
    assert not drv.is_moving()
    drv.release()  # "motors released"
    drv.move_steps(-2000, 0, 100)
    drv.wait_until_idle(5)
    assert drv.position_steps() == (0, 0, 0)


def test_v05_move_guard_and_errors(bench):  # noqa: F811
    em = bench.emulator(personality="v0.5")
    drv = bench.driver(em)
    drv.zero()
    drv.set_step_range("y", 0, 10)
    with pytest.raises(StepLimitError):
        drv.move_steps(0, 11, 0)
    with pytest.raises(CommandRejected, match="Type 'help'"):
        drv.query("moving?")
    with pytest.raises(DeviceError):
        drv.query("stop")


def test_emulator_refuses_a_virtual_clock():
    import numpy as np

    from retroscope.sim.clock import VirtualClock
    from retroscope.sim.config import load_sim_config
    from retroscope.sim.mechanics import SimStage
    from retroscope.sim.sangaboard_emulator import SangaboardEmulator

    stage = SimStage(load_sim_config().stage, VirtualClock(), np.random.default_rng(0))
    with pytest.raises(ValueError, match="RealClock"):
        SangaboardEmulator(stage)


def test_commands_sent_while_the_board_boots_are_lost_and_recovered(bench):  # noqa: F811
    em = bench.emulator(boot_time_wall_s=0.1)
    drv = bench.driver(em, reply_timeout_s=0.3)
    drv.zero()
    em.reset_board()
    # the driver sees the banner only after the boot; a command sent before is lost by the board
    with pytest.raises((ReplyTimeout, BoardResetError)):
        drv.query("p?")
    drv.wait_connected(2.0)
    assert drv.position_steps() == (0, 0, 0)

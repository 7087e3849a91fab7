"""Conformance checks every device implementation must pass (python-microscope's test-mixin style).

A test module subclasses a mixin and provides a `device` fixture that yields a fresh device; pytest then
runs every check against it. The virtual microscope runs them now; each real driver runs them too.
"""

from __future__ import annotations

import numpy as np
import pytest

from retroscope.devices.protocols import (
    AXES, Camera, CameraHealth, CameraLockedError, Endstop, Frame, Stage, StageTimeout, StepLimitError,
)


class StageConformance:
    """`device` fixture: a Stage at rest whose counters may be zeroed; moves of a few hundred steps are safe."""

    long_move_steps = 5000  # long enough to still be moving right after it starts

    def test_is_a_stage(self, device):
        assert isinstance(device, Stage)

    def test_position_is_three_ints(self, device):
        pos = device.position_steps()
        assert len(pos) == 3 and all(isinstance(p, int) for p in pos)

    def test_relative_move_changes_counters_exactly(self, device):
        device.zero()
        device.move_steps(120, -80, 30)
        device.wait_until_idle(timeout_s=30)
        assert device.position_steps() == (120, -80, 30)
        device.move_steps(-120, 80, -30)
        device.wait_until_idle(timeout_s=30)
        assert device.position_steps() == (0, 0, 0)

    def test_single_axis_moves(self, device):
        device.zero()
        for i, axis in enumerate(AXES):
            d = [0, 0, 0]
            d[i] = 50
            device.move_steps(*d)
            device.wait_until_idle(timeout_s=30)
            assert device.position_steps()[i] == 50, axis

    def test_moving_then_idle(self, device):
        device.move_steps(self.long_move_steps, 0, 0)
        assert device.is_moving()
        device.stop()
        assert not device.is_moving()

    def test_wait_times_out_on_a_long_move(self, device):
        device.zero()
        device.move_steps(self.long_move_steps, 0, 0)
        with pytest.raises(StageTimeout):
            device.wait_until_idle(timeout_s=0.05)
        device.stop()
        assert not device.is_moving()

    def test_stop_halts_short_of_target(self, device):
        device.zero()
        device.move_steps(self.long_move_steps, 0, 0)
        device.stop()
        x = device.position_steps()[0]
        assert 0 <= x < self.long_move_steps
        assert device.position_steps()[0] == x  # it stays stopped

    def test_zero(self, device):
        device.move_steps(10, 10, 10)
        device.wait_until_idle(timeout_s=30)
        device.zero()
        assert device.position_steps() == (0, 0, 0)

    def test_step_range_refuses_before_moving(self, device):
        device.zero()
        device.set_step_range("x", -100, 100)
        with pytest.raises(StepLimitError, match="x"):
            device.move_steps(150, 0, 0)
        assert device.position_steps() == (0, 0, 0)
        assert not device.is_moving()
        device.move_steps(100, 0, 0)  # the bound itself is allowed
        device.wait_until_idle(timeout_s=30)
        assert device.position_steps()[0] == 100
        device.set_step_range("x", None, None)

    def test_release_keeps_counters(self, device):
        device.zero()
        device.move_steps(25, 0, 0)
        device.wait_until_idle(timeout_s=30)
        device.release()
        assert device.position_steps() == (25, 0, 0)
        device.move_steps(-25, 0, 0)  # moving again re-energises
        device.wait_until_idle(timeout_s=30)
        assert device.position_steps() == (0, 0, 0)


class CameraConformance:
    """`device` fixture: a Camera streaming frames."""

    def test_is_a_camera(self, device):
        assert isinstance(device, Camera)

    def test_frame_shape_and_type(self, device):
        frame = device.snap()
        assert isinstance(frame, Frame)
        w, h = device.resolution
        assert frame.image.shape == (h, w, 3)
        assert frame.image.dtype == np.uint8

    def test_snap_is_fresh(self, device):
        a = device.snap()
        b = device.snap()
        assert b.index > a.index
        assert b.timestamp_s > a.timestamp_s

    def test_latest_never_goes_back(self, device):
        a = device.snap()
        b = device.latest_frame()
        assert b.index >= a.index and b.timestamp_s >= a.timestamp_s

    def test_current_mode_is_listed(self, device):
        assert device.mode in device.modes
        assert (device.mode.width, device.mode.height) == device.resolution

    def test_settings_round_trip(self, device):
        device.set_settings(exposure_ms=5.0, gain=2.0)
        assert device.settings.exposure_ms == pytest.approx(5.0)
        assert device.settings.gain == pytest.approx(2.0)

    def test_bad_settings_name_the_field(self, device):
        with pytest.raises(ValueError, match="exposure_ms"):
            device.set_settings(exposure_ms=-1.0)
        with pytest.raises(ValueError, match="gain"):
            device.set_settings(gain=0.0)

    def test_lock_freezes_settings(self, device):
        device.lock("job-1")
        assert device.locked_by == "job-1"
        with pytest.raises(CameraLockedError):
            device.set_settings(exposure_ms=3.0)
        device.unlock("job-1")
        assert device.locked_by is None
        device.set_settings(exposure_ms=3.0)

    def test_health_says_frames_are_coming(self, device):
        device.snap()
        h = device.health
        assert isinstance(h, CameraHealth)
        assert h.state == "ok"
        assert isinstance(h.message, str)


class EndstopConformance:
    """`device` fixture: an Endstop with at least one switch."""

    def test_is_an_endstop(self, device):
        assert isinstance(device, Endstop)
        assert len(device.axes) >= 1

    def test_reads_are_bools(self, device):
        for axis in device.axes:
            assert isinstance(device.triggered(axis), bool)

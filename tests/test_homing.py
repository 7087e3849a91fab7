"""Homing through the Endstop protocol, on the emulator over a real pty (and in-process on the SimStage)."""

from __future__ import annotations

import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from conformance import EndstopConformance
from retroscope.devices.protocols import StepLimitError
from retroscope.devices.homing import HomingCancelled, HomingError, HomingParams, home, home_axis
from retroscope.devices.sangaboard import SangaboardEndstops
from retroscope.sim.clock import RealClock
from retroscope.sim.config import load_sim_config
from retroscope.sim.mechanics import SimEndstop, SimStage
from sangaboard_fixtures import bench  # noqa: F401

UM_Z = 0.0245  # reference z µm/step
SWITCH_UM = -950.0  # the reference virtual microscope's z switch


def test_home_z_external_switch_over_serial(bench):  # noqa: F811
    em = bench.emulator(speed=50)
    drv = bench.driver(em)
    em.stage.move_by_hand(dz_um=-900.0)  # 50 µm above the switch; the counters know nothing of it
    switch = SimEndstop(em.stage)
    res = home_axis(drv, switch, "z", HomingParams())
    assert drv.position_steps() == (0, 0, 0)
    z_true = em.stage.true_position_um()[2]
    # zero sits where the slow re-approach closes the switch: within a slow increment (+ jitter) of it
    assert SWITCH_UM - 8 * UM_Z <= z_true <= SWITCH_UM + 1e-9
    assert res.first_hit_steps is not None and res.first_hit_steps < 0
    assert res.backoff_steps >= 600
    assert res.final_hit_steps is not None


def test_homing_repeats_from_either_side(bench):  # noqa: F811
    em = bench.emulator(speed=50)
    drv = bench.driver(em)
    switch = SimEndstop(em.stage)
    zs = []
    for start_um in (-920.0, -870.0):
        em.stage.move_by_hand(dz_um=start_um - em.stage.true_position_um()[2])
        home_axis(drv, switch, "z")
        zs.append(em.stage.true_position_um()[2])
    assert abs(zs[0] - zs[1]) <= 8 * UM_Z  # repeatable to the slow increment


def test_homing_starting_on_the_switch_backs_off_first(bench):  # noqa: F811
    em = bench.emulator(speed=50)
    drv = bench.driver(em)
    switch = SimEndstop(em.stage)
    em.stage.move_by_hand(dz_um=-960.0)
    assert switch.triggered("z")
    res = home_axis(drv, switch, "z")
    assert res.first_hit_steps is None and res.backoff_steps >= 600
    assert drv.position_steps() == (0, 0, 0)


def test_homing_lifts_and_restores_the_guard(bench):  # noqa: F811
    em = bench.emulator(speed=50)
    drv = bench.driver(em)
    drv.set_step_range("z", -100, 100)
    with pytest.raises(StepLimitError):
        drv.move_steps(0, 0, -101)
    em.stage.move_by_hand(dz_um=-930.0)
    home_axis(drv, SimEndstop(em.stage), "z")
    assert drv.step_range("z") == (-100, 100)
    drv.move_steps(0, 0, 50)  # the guard applies in the homed frame
    drv.wait_until_idle(5)
    assert drv.position_steps()[2] == 50


def test_homing_reports_other_axes_before_zero(bench):  # noqa: F811
    em = bench.emulator(speed=50)
    drv = bench.driver(em)
    drv.zero()
    drv.move_steps(30, -20, 0)
    drv.wait_until_idle(5)
    em.stage.move_by_hand(dz_um=-940.0)
    res = home_axis(drv, SimEndstop(em.stage), "z")
    assert res.other_axes_before_zero == {"x": 30, "y": -20}


def test_no_switch_within_travel_is_an_error_and_stops():
    cfg = load_sim_config(None, {"stage": {"z": {"endstop_um": -999.0}}})
    stage = SimStage(cfg.stage, RealClock(200), np.random.default_rng(1))
    switch = SimEndstop(stage)
    with pytest.raises(HomingError, match="no switch within 2000 steps"):
        home_axis(stage, switch, "z", HomingParams(max_travel_steps=2000, poll_s=0.0001))
    assert not stage.is_moving()


def test_axis_without_switch_is_refused():
    cfg = load_sim_config()
    stage = SimStage(cfg.stage, RealClock(200), np.random.default_rng(1))
    with pytest.raises(HomingError, match="no switch on x"):
        home_axis(stage, SimEndstop(stage), "x")


def test_stuck_switch_is_an_error():
    cfg = load_sim_config()
    stage = SimStage(cfg.stage, RealClock(200), np.random.default_rng(1))

    class Stuck:
        axes = ("z",)

        def triggered(self, axis):
            return True

    with pytest.raises(HomingError, match="still pressed"):
        home_axis(stage, Stuck(), "z", HomingParams(max_backoff_steps=1000))
    assert not stage.is_moving()


def test_cancel_stops_the_stage(bench):  # noqa: F811
    em = bench.emulator(speed=5)
    drv = bench.driver(em)
    cancel = threading.Event()
    threading.Timer(0.1, cancel.set).start()
    with pytest.raises(HomingCancelled):
        home_axis(drv, SimEndstop(em.stage), "z", cancel=cancel)
    assert not drv.is_moving() and not em.board_moving()


def test_board_endstops_home_min(bench):  # noqa: F811
    em = bench.emulator(speed=50, endstops=True)
    drv = bench.driver(em)
    assert drv.has_board_endstops
    em.stage.move_by_hand(dz_um=-930.0)
    res = home(drv, ("z",))
    assert res[0].method == "board"
    # the firmware zeroes at the switch, then retreats `home_retreat_steps`
    assert drv.position_steps()[2] == em.config.home_retreat_steps
    z_true = em.stage.true_position_um()[2]
    assert z_true > SWITCH_UM
    assert any(e.kind == "endstop_hit" for e in drv.events)


def test_no_endstops_at_all_is_an_error(bench):  # noqa: F811
    em = bench.emulator()
    drv = bench.driver(em)
    with pytest.raises(HomingError, match="no endstops"):
        home(drv, ("z",))


class TestBoardEndstopsConformance(EndstopConformance):
    @pytest.fixture
    def device(self, bench):  # noqa: F811
        em = bench.emulator(endstops=True)
        yield SangaboardEndstops(bench.driver(em))


# --- homing on a loaded machine (issue 16) --------------------------------------------------------------------


class LatePolls:
    """The switch as a loaded Pi polls it: every read comes `late_s` after it was asked for."""

    def __init__(self, switch: SimEndstop, late_s: float) -> None:
        self._switch, self._late_s = switch, late_s
        self.axes = switch.axes

    def triggered(self, axis) -> bool:
        time.sleep(self._late_s)
        return self._switch.triggered(axis)


def test_homing_frame_does_not_depend_on_cpu_load(bench):  # noqa: F811
    """Issue 16: homing z lost ~117 µm of its frame on a busy machine. The fast approach ran past the switch by
    speed × poll latency into the hard stop (50 µm below the switch), where the motor slips: the counters then
    counted steps the stage never made. Beside a CPU hog, with switch reads 80 ms late, the travel counted from
    the start to the switch must still match the true travel."""
    hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(2)]
    try:
        em = bench.emulator(speed=50)  # 50 000 steps/s: 80 ms is 4000 steps (98 µm) at full speed
        drv = bench.driver(em)
        em.stage.move_by_hand(dz_um=-700.0)  # 250 µm above the switch
        start_true = em.stage.true_position_um()[2]
        start_counter = drv.position_steps()[2]
        res = home_axis(drv, LatePolls(SimEndstop(em.stage), 0.08), "z", HomingParams())
        counted_um = (res.final_hit_steps - start_counter) * UM_Z
        true_um = em.stage.true_position_um()[2] - start_true
        assert counted_um == pytest.approx(true_um, abs=3.0), (counted_um, true_um)
        assert SWITCH_UM - 8 * UM_Z - 1.0 <= em.stage.true_position_um()[2] <= SWITCH_UM + 1e-9
    finally:
        for h in hogs:
            h.kill()
            h.wait()

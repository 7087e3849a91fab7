"""The composition root: the virtual microscope in-process, and through the emulator and the real driver."""

from __future__ import annotations

import time

import numpy as np
import pytest

from retroscope.devices.sangaboard import SangaboardStage
from retroscope.instrument import build_sim_instrument
from retroscope.sim.clock import RealClock, VirtualClock
from sangaboard_fixtures import bench  # noqa: F401


def test_in_process_instrument_uses_the_virtual_stage():
    inst = build_sim_instrument(None, clock=VirtualClock())
    assert inst.stage is inst.sim.stage
    inst.close()


def test_serial_instrument_drives_the_virtual_stage_through_a_real_pty(tmp_path):
    inst = build_sim_instrument(None, clock=RealClock(speed=20), serial=True,
                                link_path=tmp_path / "ttySANGA", state_path=tmp_path / "state.json")
    try:
        assert isinstance(inst.stage, SangaboardStage)
        inst.camera.set_mode("half")
        inst.stage.zero()
        x0 = inst.sim.truth_stage_um()[0]
        before = inst.camera.snap().image
        inst.stage.move_steps(300, 0, 0)
        inst.stage.wait_until_idle(timeout_s=10)
        assert inst.stage.position_steps() == (300, 0, 0)
        assert inst.sim.stage.position_steps()[0] == 300
        moved = inst.sim.truth_stage_um()[0] - x0
        assert moved > 0  # some of it went into the backlash, the rest moved the stage
        after = inst.camera.snap().image
        assert not np.array_equal(before, after)
    finally:
        inst.close()
    assert not (tmp_path / "ttySANGA").exists()  # the emulator took its port away


def test_serial_instrument_refuses_a_virtual_clock(tmp_path):
    with pytest.raises(ValueError, match="RealClock"):
        build_sim_instrument(None, clock=VirtualClock(), serial=True, link_path=tmp_path / "p")


def test_a_hardware_session_persists_the_position_and_checks_it_at_the_next_start(bench, tmp_path):  # noqa: F811
    """Motion owns the position: on real hardware (the board's counters outlive the run) the session keeps it in
    the config dir, and the next session trusts it only where the board's counters agree."""
    from retroscope.instrument import Instrument, Nosepiece, open_session
    from retroscope.motion import StageProfile

    em = bench.emulator()

    def session():
        drv = bench.driver(em)
        inst = Instrument(mode="hardware", stage=drv, camera=None, nosepiece=Nosepiece(["4x"], "4x"))
        return drv, open_session(inst, config_dir=tmp_path / "cfg", stage_profile=StageProfile())

    drv, s = session()
    assert not s.motion.position_verified and "no persisted position" in s.motion.unverified_reason  # a first start
    s.motion.confirm_position()
    s.motion.move_by_um(100.0, -50.0, 0.0, mode="raw")
    where = s.motion.position_um()
    drv.close()
    drv, s = session()  # the board kept its counters: the position is the one left
    assert s.motion.position_verified and s.motion.position_um() == pytest.approx(where)
    drv.close()
    em.reset_board()  # power lost while the software was away: the counters are zero again
    time.sleep(0.3)
    drv, s = session()
    assert not s.motion.position_verified and "[0, 0, 0]" in s.motion.unverified_reason

"""Stored positions live in the stage's one frame: a new µm/step, zeroing or homing re-expresses the captures'
positions (a scan overview's map to the stage with them); a position kept after a hand move flags them."""

from __future__ import annotations

import sqlite3

import numpy as np
import pytest

from retroscope.storage import CaptureLibrary, Catalog
from retroscope.storage.catalog import SCHEMA_VERSION
from retroscope.storage.metadata import StagePosition

IMG = np.full((48, 64, 3), 128, np.uint8)


def _save(lib: CaptureLibrary, x: float, y: float, z: float | None = 5.0, **kw):
    return lib.save_snapshot(IMG, um_per_px=2.0, position=StagePosition(x_um=x, y_um=y, z_um=z), **kw)


def test_the_catalog_re_expresses_and_flags_positions(tmp_path):
    lib = CaptureLibrary(tmp_path / "lib")
    a = _save(lib, 1000.0, -400.0)
    m = [[-2.0, 0.1, 500.0], [0.1, 2.0, -300.0]]
    ov = _save(lib, 10.0, 20.0, params={"px_to_stage_um": m})
    none = lib.save_snapshot(IMG, um_per_px=2.0)  # no position: stays without one
    cat = lib.catalog
    assert cat.reexpress_positions({"x": 1.1}, {"y": 100.0, "z": 5.0}) == 2
    got = cat.get(a.id)
    assert (got.x_um, got.y_um, got.z_um) == pytest.approx((1100.0, -500.0, 0.0)) and got.frame_note == ""
    assert cat.get(none.id).x_um is None
    # the overview's map follows: the stage point it gives is re-expressed the same way
    m2 = cat.get(ov.id).params["params"]["px_to_stage_um"]
    for u, v in ((0.0, 0.0), (300.0, 120.0)):
        old = np.array(m) @ [u, v, 1.0]
        assert np.array(m2) @ [u, v, 1.0] == pytest.approx([old[0] * 1.1, old[1] - 100.0])
    assert cat.flag_positions("kept the position after: moved by hand") == 2  # the ones with a position
    assert cat.get(a.id).frame_note == "kept the position after: moved by hand"
    assert cat.reexpress_positions({"x": 2.0}, {}) == 0  # a flagged position is not re-expressed again
    assert cat.get(a.id).x_um == pytest.approx(1100.0)
    with pytest.raises(ValueError, match="note"):
        cat.flag_positions(" ")
    lib.close()


def test_a_version_3_catalog_gains_the_frame_note(tmp_path):
    path = tmp_path / "c.sqlite"
    Catalog(path).close()
    db = sqlite3.connect(path)
    db.execute("ALTER TABLE captures DROP COLUMN frame_note")
    db.execute("PRAGMA user_version=3")
    db.commit()
    db.close()
    cat = Catalog(path)
    assert cat.fetch("PRAGMA user_version")[0][0] == SCHEMA_VERSION == 4
    assert "frame_note" in {r[1] for r in cat.fetch("PRAGMA table_info(captures)")}
    cat.close()


@pytest.fixture()
def session(tmp_path):
    from retroscope.instrument import open_sim_session
    from retroscope.sim.clock import VirtualClock
    from retroscope.sim.config import load_sim_config

    ses = open_sim_session(load_sim_config(None), clock=VirtualClock(), serial=False, run_dir=tmp_path / "run",
                           config_dir=tmp_path / "cfg", library_root=tmp_path / "lib")
    try:
        yield ses
    finally:
        ses.instrument.close()


def _steps(ses) -> np.ndarray:
    """Where the instrument has the stage, in motor steps: what a stored position must bring it back to (the
    open-loop stage itself repeats a move only to ~±30 µm before calibration, so the truth cannot tell)."""
    st = ses.motion.state()["position_steps"]
    return np.array([st["x"], st["y"]])


def _go_to(ses, cap) -> None:
    ses.motion.move_to_um(x_um=cap.x_um, y_um=cap.y_um)


def test_go_to_position_lands_where_the_capture_was_taken_after_the_frame_changes(session):
    motion, lib = session.motion, session.library
    ups = {a: motion.profile.axis(a).um_per_step for a in "xy"}
    motion.move_to_um(x_um=600.0, y_um=-350.0)
    cap = _save(lib, *motion.position_um())
    x0, y0 = cap.x_um, cap.y_um
    taken_at = _steps(session)
    motion.move_to_um(x_um=-200.0, y_um=150.0)
    # a calibration writes a new µm/step (the nominal one was 4 % off): the instrument's µm change, and so do
    # the stored captures' (the steps to get there are the same); going there lands where it was taken
    prof = motion.profile.model_copy(deep=True)
    prof.x.um_per_step, prof.y.um_per_step = ups["x"] * 1.04, ups["y"] * 0.97
    motion.adopt_profile(prof)
    cap = lib.catalog.get(cap.id)
    assert (cap.x_um, cap.y_um) == pytest.approx((x0 * 1.04, y0 * 0.97), rel=1e-6)
    _go_to(session, cap)
    assert np.abs(_steps(session) - taken_at).max() <= 0.5, (_steps(session), taken_at)
    # zeroed somewhere else: the captures' positions shift with the origin
    motion.move_to_um(x_um=300.0, y_um=300.0)
    origin = motion.position_um()
    motion.zero()
    cap = lib.catalog.get(cap.id)
    assert (cap.x_um, cap.y_um) == pytest.approx((x0 * 1.04 - origin[0], y0 * 0.97 - origin[1]), abs=1e-6)
    zeroed_at = taken_at - np.array([origin[0] / (ups["x"] * 1.04), origin[1] / (ups["y"] * 0.97)])
    _go_to(session, cap)
    assert np.abs(_steps(session) - zeroed_at).max() <= 0.5, (_steps(session), zeroed_at)
    assert cap.frame_note == ""
    # a hand move, then the operator keeps the position as it stands: the frame is off by the hand move, so what
    # was stored before is flagged (and says why); a position confirmed with nothing doubted flags nothing
    motion.keep_position()
    assert lib.catalog.get(cap.id).frame_note == ""
    motion.manual_motion("the stage was moved by hand (test)")
    motion.keep_position()
    note = lib.catalog.get(cap.id).frame_note
    assert "moved by hand" in note and motion.position_verified
    new = _save(lib, *motion.position_um())
    assert lib.catalog.get(new.id).frame_note == ""  # taken in the frame as it is now


def test_the_overview_map_follows_a_new_um_per_step(session, tmp_path):
    """A scan overview's drawn area still lands on its content after the stage scale is calibrated."""
    from retroscope.acquisition.scan import FocusPlan, ScanParams, ScanPlan, overview, run_scan

    motion, lib = session.motion, session.library
    cam = session.instrument.camera
    a = motion.matrix()
    out = tmp_path / "scan"
    run_scan(motion, cam, ScanParams(plan=ScanPlan(rows=1, cols=2, center_um=(0.0, 0.0), overlap_pct=20),
                                     out=out, matrix=a.tolist(), focus=FocusPlan(mode="none")),
             clock=session.instrument.clock)
    ov = overview(out, a)
    cap = _save(lib, *ov.centre_um, params={"px_to_stage_um": ov.px_to_stage_um})
    u, v = ov.image.shape[1] * 0.4, ov.image.shape[0] * 0.5
    motion.move_to_um(*(np.array(ov.px_to_stage_um) @ [u, v, 1.0]))
    there = _steps(session)
    motion.move_to_um(x_um=0.0, y_um=0.0)
    prof = motion.profile.model_copy(deep=True)
    prof.x.um_per_step *= 1.05
    motion.adopt_profile(prof)
    m = lib.catalog.get(cap.id).params["params"]["px_to_stage_um"]
    motion.move_to_um(*(np.array(m) @ [u, v, 1.0]))
    assert np.abs(_steps(session) - there).max() <= 0.5, (_steps(session), there)

"""Calibration health check on the virtual microscope: a healthy stage passes, injected drift is flagged."""

import pytest

import retroscope.calibration  # noqa: F401  (registers the jobs)
from retroscope.acquisition import JobRunner, JobState
from retroscope.instrument import build_sim_instrument
from retroscope.motion import ProfileStore, StageProfile, default_objective
from retroscope.sim.clock import VirtualClock
from retroscope.sim.config import load_sim_config

REF = load_sim_config(None).stage


def _rig(tmp_path, overrides=None):
    """The profiles say the reference mechanics; the simulator runs `overrides` of them."""
    inst = build_sim_instrument(load_sim_config(None, overrides or {}), clock=VirtualClock(), objective="4x")
    inst.camera.set_mode("half")
    vm = inst.sim
    vm.stage.place_um(-2600.0, 700.0, vm.truth_focus_z_um(-2600.0, 700.0))
    store = ProfileStore(tmp_path)
    o = default_objective("4x")
    o.matrix["half"] = vm.truth_matrix("4x", "half").tolist()
    store.save_objective(o)
    p = StageProfile()
    for a in "xyz":
        p.axis(a).um_per_step = getattr(REF, a).um_per_step
        p.axis(a).backlash_steps = getattr(REF, a).backlash_steps
    store.save_stage(p)
    return inst, store


def _check(tmp_path, overrides=None):
    inst, store = _rig(tmp_path, overrides)
    before = store.stage_path.read_text()
    t0 = inst.clock.now()
    with JobRunner(inst) as r:
        info = r.wait(r.submit("calibrate.check", {"config_dir": str(tmp_path)}))
    assert info.state == JobState.completed, info.error
    assert store.stage_path.read_text() == before  # a check never writes the profiles
    return info.result, inst.clock.now() - t0


def test_a_healthy_stage_passes_in_well_under_a_minute(tmp_path):
    res, sim_s = _check(tmp_path)
    assert res["ok"] and res["recalibrate"] == [], res["message"]
    assert abs(res["axes"]["x"]["scale_drift_pct"]) < 1.0 and abs(res["axes"]["y"]["backlash_drift_steps"]) < 10
    assert sim_s < 40, sim_s


def test_a_two_percent_scale_change_is_flagged(tmp_path):
    res, _ = _check(tmp_path, {"stage": {"x": {"um_per_step": REF.x.um_per_step * 1.02}}})
    assert not res["ok"] and res["recalibrate"] == ["calibrate.stage_scale"], res["message"]
    assert not res["axes"]["x"]["scale_ok"] and res["axes"]["y"]["scale_ok"]
    assert res["axes"]["x"]["scale_drift_pct"] == pytest.approx(2.0, abs=0.8)


def test_a_backlash_change_of_twenty_steps_is_flagged(tmp_path):
    res, _ = _check(tmp_path, {"stage": {"y": {"backlash_steps": REF.y.backlash_steps + 20}}})
    assert not res["ok"] and "calibrate.backlash" in res["recalibrate"], res["message"]
    assert not res["axes"]["y"]["backlash_ok"] and res["axes"]["x"]["backlash_ok"]
    assert res["axes"]["y"]["backlash_drift_steps"] == pytest.approx(20, abs=7)


def test_a_scan_with_the_health_check_stops_before_its_tiles_when_the_stage_drifted(tmp_path):
    import retroscope.acquisition.scan  # noqa: F401  (registers "scan")

    inst, store = _rig(tmp_path, {"stage": {"x": {"um_per_step": REF.x.um_per_step * 1.03}}})
    out = tmp_path / "scan"
    with JobRunner(inst) as r:
        info = r.wait(r.submit("scan", {"plan": {"rows": 2, "cols": 2}, "out": str(out), "objective": "4x",
                                        "config_dir": str(tmp_path), "health_check": True,
                                        "focus": {"mode": "none"}}))
    assert info.state == JobState.failed and "health check" in info.error and "calibrate.stage_scale" in info.error
    assert not list(out.glob("tiles/*.tif"))

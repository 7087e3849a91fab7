"""Calibration jobs against the simulator's truth, on the reference and on other mechanics and optics."""

import json
import math

import numpy as np
import pytest

import retroscope.calibration  # noqa: F401
from retroscope.acquisition import JobRunner, JobState
from retroscope.calibration.backlash import branch_model, fit_branch
from retroscope.calibration.camera_stage import decompose
from retroscope.calibration.common import CalibrationError
from retroscope.calibration.pixel_scale import ruler_periods
from retroscope.instrument import build_sim_instrument
from retroscope.motion import ProfileStore, default_objective
from retroscope.sim.clock import VirtualClock
from retroscope.sim.config import load_sim_config


def _inst(overrides=None, objective="4x", mode="half", at=(0.0, 0.0)):
    inst = build_sim_instrument(load_sim_config(None, overrides or {}), clock=VirtualClock(), objective=objective)
    inst.camera.set_mode(mode)
    vm = inst.sim
    vm.stage.place_um(at[0], at[1], vm.truth_focus_z_um(*at))
    return inst


def _run(inst, kind, params):
    with JobRunner(inst) as r:
        return r.wait(r.submit(kind, params))


def _seed_profiles(store, inst, mode="half", objective="4x"):
    """Matrix from truth, for jobs that test something downstream of it."""
    o = default_objective(objective)
    o.matrix[mode] = inst.sim.truth_matrix(objective, mode).tolist()
    o.um_per_px[mode] = inst.sim.cfg.optics.objectives[objective].um_per_px * (2 if mode == "half" else 1)
    store.save_objective(o)


@pytest.mark.parametrize("rot,objective,mode", [(0.7, "4x", "full"), (-12.0, "10x", "half")])
def test_pixel_scale_from_micrometer_within_0p2_percent(rot, objective, mode):
    inst = _inst({"specimen": {"kind": "micrometer"}, "optics": {"camera_rotation_deg": rot}}, objective, mode)
    r = ruler_periods(inst.camera.snap().image)
    truth = inst.sim.cfg.optics.objectives[objective].um_per_px * (1 if mode == "full" else 2)
    assert r["um_per_px"] == pytest.approx(truth, rel=0.002)


def test_pixel_scale_job_writes_profile_and_report(tmp_path):
    inst = _inst({"specimen": {"kind": "micrometer"}})
    info = _run(inst, "calibrate.pixel_scale", {"config_dir": str(tmp_path)})
    assert info.state == JobState.completed, info.error
    prof = ProfileStore(tmp_path).load_objective("4x")
    assert prof.um_per_px["half"] == pytest.approx(4.0, rel=0.002)
    rep = json.loads(open(info.result["report"]).read())
    assert rep["kind"] == "pixel_scale" and "image.png" in rep["plots"]


def test_pixel_scale_blank_field_fails_and_leaves_profile(tmp_path):
    store = ProfileStore(tmp_path)
    o = default_objective("4x")
    o.um_per_px["half"] = 3.9
    store.save_objective(o)
    before = store.objective_path("4x").read_text()
    inst = _inst({"specimen": {"kind": "micrometer"}}, at=(9000.0, 7000.0))  # glass, far from the rulers
    info = _run(inst, "calibrate.pixel_scale", {"config_dir": str(tmp_path)})
    assert info.state == JobState.failed and "CalibrationError" in info.error
    assert store.objective_path("4x").read_text() == before


def test_manual_two_point_fallback(tmp_path):
    inst = _inst()
    info = _run(inst, "calibrate.pixel_scale", {"config_dir": str(tmp_path), "points_px": [[10, 10], [310, 410]],
                                                "distance_um": 2000.0})
    assert info.state == JobState.completed
    assert info.result["um_per_px"] == pytest.approx(4.0)


@pytest.mark.parametrize("rot,flip_x,flip_y", [(-35.0, True, False), (120.0, False, True), (10.0, True, True)])
def test_camera_stage_rotation_and_flips(tmp_path, rot, flip_x, flip_y):
    inst = _inst({"optics": {"camera_rotation_deg": rot, "flip_x": flip_x, "flip_y": flip_y}})
    _seed_profiles(ProfileStore(tmp_path), inst)
    start = inst.sim.stage.true_position_um()
    info = _run(inst, "calibrate.camera_stage", {"config_dir": str(tmp_path), "moves": 3})
    assert info.state == JobState.completed, info.error
    # it ends where it started, the spot the user centred, but for the moves' ~1% length error and the slack
    # unknown at the start (without the way back: 930 µm away, a third of the field)
    end = inst.sim.stage.true_position_um()
    assert math.hypot(end[0] - start[0], end[1] - start[1]) < 150.0, (start, end)
    A = np.array(ProfileStore(tmp_path).load_objective("4x").matrix["half"])
    truth = inst.sim.truth_matrix("4x", "half")
    assert np.allclose(A, truth, atol=0.005 * np.abs(truth).max())
    dec_t = decompose(truth)
    r = info.result
    assert abs(r["rotation_deg"] - dec_t["rotation_deg"]) <= 0.2
    assert (r["flip_x"], r["flip_y"]) == (dec_t["flip_x"], dec_t["flip_y"])


def test_decompose_reports_both_flips_as_a_half_turn():
    A = -np.eye(2)
    d = decompose(A)
    assert not d["flip_x"] and not d["flip_y"] and abs(abs(d["rotation_deg"]) - 180) < 1e-9


def test_camera_stage_without_pixel_scale_says_what_to_do(tmp_path):
    info = _run(_inst(), "calibrate.camera_stage", {"config_dir": str(tmp_path)})
    assert info.state == JobState.failed and "pixel-scale" in info.error


@pytest.mark.parametrize("ups_x,ups_y,y_mech", [
    (1.5, 4.0, {}),
    # a drawn stand (bench generalize, seed 0): y backlash 249 steps with a 31-step compliance, far above the
    # stated default of 100: a take-up of 200 steps left the first move after each reversal 35% short (y −5.4%)
    (3.75, 2.66, {"backlash_steps": 249.4, "compliance_steps": 30.8, "backlash_jitter_steps": 7.4}),
])
def test_stage_scale_on_other_mechanics(tmp_path, ups_x, ups_y, y_mech):
    inst = _inst({"stage": {"x": {"um_per_step": ups_x}, "y": {"um_per_step": ups_y, **y_mech}}})
    _seed_profiles(ProfileStore(tmp_path), inst)
    start = np.array(inst.sim.truth_stage_um()[:2])
    info = _run(inst, "calibrate.stage_scale", {"config_dir": str(tmp_path), "n": 10, "steps": 120})
    assert info.state == JobState.completed, info.error
    # back at the spot the user centred (an odd number of blocks had left it a block of moves away, 1.7 mm on
    # the reference): within the moves' 2% scale noise, a small part of the field
    end = np.array(inst.sim.truth_stage_um()[:2])
    assert np.abs(end - start).max() < 150.0, (start, end)
    prof = ProfileStore(tmp_path).load_stage()
    # each move's length varies by 2% (the reference's scale noise): the job goes on past n = 10 until the
    # mean's standard error is within 0.3%, so the scale lands within the chain's 1% target
    assert prof.x.um_per_step == pytest.approx(ups_x, rel=0.01)
    assert prof.y.um_per_step == pytest.approx(ups_y, rel=0.01)
    for a in (prof.x, prof.y):
        n = a.calibration["stage_scale"].detail["n"]
        assert a.um_per_step_sd > 0 and 10 <= n <= 60
        assert n == 60 or a.um_per_step_sd / n ** 0.5 <= 0.003 * a.um_per_step


def test_branch_fit_recovers_width_and_compliance():
    u = np.arange(0, 260, 4.0)
    d = branch_model(u, 70.0, 20.0, 1.0) + np.random.default_rng(0).normal(0, 0.3, u.size)
    f = fit_branch(u, d)
    assert f["b_steps"] == pytest.approx(90.0, abs=2.0) and f["compliance_steps"] == pytest.approx(20.0, abs=5)


@pytest.mark.parametrize("bx,by,cx", [(40, 200, 30)])
def test_backlash_xy_on_other_mechanics(tmp_path, bx, by, cx):
    inst = _inst({"stage": {"x": {"backlash_steps": bx, "compliance_steps": cx}, "y": {"backlash_steps": by}}})
    _seed_profiles(ProfileStore(tmp_path), inst)
    start = inst.sim.truth_stage_um()
    info = _run(inst, "calibrate.backlash", {"config_dir": str(tmp_path), "axes": ["x", "y"], "reversals": 2})
    assert info.state == JobState.completed, info.error
    prof = ProfileStore(tmp_path).load_stage()
    assert prof.x.backlash_steps == pytest.approx(bx, rel=0.12)
    assert prof.y.backlash_steps == pytest.approx(by, rel=0.12)
    # back at the spot the user centred (the sweeps had left it 1.1 mm away in x, a field's height): the next
    # step of the chain, the objectives' offsets, needs it
    end = inst.sim.truth_stage_um()
    assert abs(end[0] - start[0]) <= 3 * 2.223 and abs(end[1] - start[1]) <= 3 * 3.136, (start, end)
    rep = json.loads(open(info.result["report"]).read())
    assert set(rep["plots"]) == {"hysteresis.png", "fits.png", "residuals.png"}


def test_backlash_sweeps_cross_the_known_dead_band_in_one_command(tmp_path):
    """From the third reversal on, a sweep crosses the dead band up to 3 SD short of the earliest knee in one
    command (imaging every 4 steps of a 200-step band was ~50 frames and registrations a reversal) and still
    measures the width: the knee and the take-up are sampled every increment."""
    inst = _inst({"stage": {"y": {"backlash_steps": 200}}})
    _seed_profiles(ProfileStore(tmp_path), inst)
    info = _run(inst, "calibrate.backlash", {"config_dir": str(tmp_path), "axes": ["y"], "reversals": 4})
    assert info.state == JobState.completed, info.error
    assert ProfileStore(tmp_path).load_stage().y.backlash_steps == pytest.approx(200, rel=0.1)
    rep = json.loads(open(info.result["report"]).read())
    first = [s["u"][1] for s in rep["samples"]["y"]]
    assert first[0] == first[1] == 4 and min(first[2:]) >= 100, first


def test_backlash_z_on_the_focus_flank(tmp_path):
    inst = _inst()
    _seed_profiles(ProfileStore(tmp_path), inst)
    info = _run(inst, "calibrate.backlash", {"config_dir": str(tmp_path), "axes": ["z"], "reversals": 2})
    assert info.state == JobState.completed, info.error
    assert ProfileStore(tmp_path).load_stage().z.backlash_steps == pytest.approx(40, rel=0.2)
    assert inst.nosepiece.active == "4x"  # put back


def test_backlash_stage_not_moving_fails_and_keeps_profile(tmp_path):
    inst = _inst({"stage": {"x": {"um_per_step": 0.0001}}})  # a slipping coupling: the motor turns, nothing moves
    store = ProfileStore(tmp_path)
    _seed_profiles(store, inst)
    store.save_stage(store.load_stage())
    before = store.stage_path.read_text()
    info = _run(inst, "calibrate.backlash", {"config_dir": str(tmp_path), "axes": ["x"], "reversals": 1,
                                             "max_sweep_steps": 200})
    assert info.state == JobState.failed and "did not move" in info.error
    assert store.stage_path.read_text() == before


def test_corrupt_profile_fails_the_job_and_is_kept(tmp_path):
    store = ProfileStore(tmp_path)
    store.root.mkdir(parents=True, exist_ok=True)
    store.stage_path.write_text("[x\nbroken")
    info = _run(_inst(), "calibrate.stage_scale", {"config_dir": str(tmp_path)})
    assert info.state == JobState.failed and "corrupt" in info.error
    assert store.stage_path.read_text() == "[x\nbroken"


def test_offsets_10x(tmp_path):
    inst = _inst(at=(200.0, 100.0))
    _seed_profiles(ProfileStore(tmp_path), inst)
    info = _run(inst, "calibrate.offsets", {"config_dir": str(tmp_path), "objective": "10x", "reference": "4x"})
    assert info.state == JobState.completed, info.error
    p = ProfileStore(tmp_path).load_objective("10x")
    assert np.allclose(p.parcentric_um, (12.0, -8.0), atol=2.0)
    assert abs(p.parfocal_um - 6.0) < 4.4  # half a 10x DOF (the moves between the two focus sweeps err by ~1%)
    assert p.derived_from == "4x" and info.result["derived"]


def test_offsets_10x_at_full_resolution_beside_glass(tmp_path):
    # a field that is half glass: the 4x view resampled to 10x pixels holds none of the 10x's fine detail, so
    # the phase-correlation peak is weak (0.017) though the views match (template NCC 0.99, agreeing to 0.2 px)
    at = (6615.29, 2657.30)
    inst = _inst(mode="full", at=at)
    _seed_profiles(ProfileStore(tmp_path), inst, mode="full")
    info = _run(inst, "calibrate.offsets", {"config_dir": str(tmp_path), "objective": "10x", "reference": "4x"})
    assert info.state == JobState.completed, info.error
    p = ProfileStore(tmp_path).load_objective("10x")
    assert np.allclose(p.parcentric_um, (12.0, -8.0), atol=1.0)
    assert abs(p.parfocal_um - 6.0) < 4.4


def test_offsets_on_a_rotated_stand_derive_the_matrix_from_the_reference(tmp_path):
    # after the chain's pixel scale the 10x has its µm/px measured but only the nominal matrix (no rotation, no
    # flips); the offsets took that matrix as the 10x's own and resampled the 4x view through it: on a stand
    # rotated by tens of degrees the two views did not match
    from retroscope.motion.profiles import Calibrated

    inst = _inst({"optics": {"camera_rotation_deg": -35.0, "flip_y": True}}, at=(200.0, 100.0))
    store = ProfileStore(tmp_path)
    _seed_profiles(store, inst)
    store.save_objective(store.load_objective("4x").model_copy(update={"calibration": {
        "camera_stage.half": Calibrated(value_kind="camera_stage", when="2026-12-21T00:00:00Z", confidence=1.0),
        "pixel_scale.half": Calibrated(value_kind="pixel_scale", when="2026-12-21T00:00:00Z", confidence=1.0)}}))
    upp = inst.sim.cfg.optics.objectives["10x"].um_per_px * 2
    nominal = default_objective("10x")
    nominal.um_per_px["half"] = upp
    nominal.matrix["half"] = [[1 / upp, 0.0], [0.0, 1 / upp]]
    nominal.calibration["pixel_scale.half"] = Calibrated(value_kind="pixel_scale", when="2026-12-21T00:00:00Z",
                                                         confidence=1.0)
    store.save_objective(nominal)
    info = _run(inst, "calibrate.offsets", {"config_dir": str(tmp_path), "objective": "10x", "reference": "4x"})
    assert info.state == JobState.completed, info.error
    p = store.load_objective("10x")
    assert np.allclose(p.parcentric_um, (12.0, -8.0), atol=2.0), p.parcentric_um
    assert np.allclose(p.matrix["half"], inst.sim.truth_matrix("10x", "half"), rtol=0.01, atol=0.002), p.matrix
    assert p.derived_from == "4x" and info.result["derived"]
    assert p.um_per_px["half"] == upp  # the measured pixel scale is kept


def test_a_failed_calibration_puts_the_nosepiece_back_and_says_so(tmp_path):
    # a calibration on the 10x that cannot run there (no matrix): it had left the nosepiece on the 10x silently,
    # and the next wizard failed on it
    inst = _inst()
    _seed_profiles(ProfileStore(tmp_path), inst)
    info = _run(inst, "calibrate.stage_scale", {"config_dir": str(tmp_path), "objective": "10x"})
    assert info.state == JobState.failed
    assert inst.nosepiece.active == "4x" and "Put back: the 4x objective" in info.error, info.error


def test_a_cancelled_calibration_puts_the_stage_and_the_camera_mode_back(tmp_path):
    import time

    inst = _inst()
    store = ProfileStore(tmp_path)
    _seed_profiles(store, inst)
    _seed_profiles(store, inst, mode="full")
    from retroscope.instrument import open_session

    motion = open_session(inst, config_dir=tmp_path).motion
    start = motion.position_um()
    with JobRunner(inst) as r:
        job = r.submit("calibrate.stage_scale", {"config_dir": str(tmp_path), "camera_mode": "full", "n": 4,
                                                 "max_n": 4})
        t_end = time.monotonic() + 120
        while r.info(job).progress < 0.3 and not r.info(job).state.finished and time.monotonic() < t_end:
            time.sleep(0.01)
        assert inst.camera.mode.name == "full"  # the job's own mode while it runs
        info = r.wait(r.cancel(job).id, timeout_s=120)
    assert info.state == JobState.cancelled
    assert inst.camera.mode.name == "half", info.message
    assert "Put back:" in info.message and "camera mode half" in info.message, info.message
    end = motion.position_um()
    assert max(abs(a - b) for a, b in zip(end, start)) <= 0.6 * max(motion.profile.axis(a).um_per_step for a in "xy"), \
        (start, end, info.message)


def test_bad_params_are_refused_with_the_field_named():
    from retroscope.acquisition import JobParamsError
    with JobRunner(_inst()) as r:
        with pytest.raises(JobParamsError, match="distance_um"):
            r.submit("calibrate.pixel_scale", {"points_px": [[0, 0], [1, 1]]})
        with pytest.raises(JobParamsError, match="n"):
            r.submit("calibrate.stage_scale", {"n": 1})


# --- drawn stands: the ruler analysis at any rotation and flip, and a refusal on tissue ------------------------

@pytest.mark.parametrize("at,mode", [((0.0, 0.0), "full"), ((300.0, -200.0), "full"), ((300.0, -200.0), "half")])
def test_pixel_scale_on_tissue_refuses_with_advice(at, mode):
    # was accepted at 0.13-0.19 µm/px against a true 2.0 (2 of 3 fields of the reference)
    inst = _inst(mode=mode, at=at)
    with pytest.raises(CalibrationError, match="no ruler found.*stage micrometer"):
        ruler_periods(inst.camera.snap().image)


def test_pixel_scale_job_on_tissue_fails_and_leaves_the_profile(tmp_path):
    store = ProfileStore(tmp_path)
    store.save_objective(default_objective("4x"))
    before = store.objective_path("4x").read_text()
    info = _run(_inst(mode="full", at=(300.0, -200.0)), "calibrate.pixel_scale", {"config_dir": str(tmp_path)})
    assert info.state == JobState.failed and "no ruler found" in info.error
    assert store.objective_path("4x").read_text() == before


@pytest.mark.parametrize("rot,flip_x,flip_y,objective,mode,scale,at", [
    (-1.2, False, False, "4x", "full", 1.0, (300.0, -200.0)),  # the issue's: "rulers disagree by ~155%"
    (-170.0, False, True, "10x", "half", 0.93, (-40.0, 60.0)),
    # 40x at 44.5°: 25 divisions per ruler, the field's edge cutting the ticks at a slant: −0.28% (half) and
    # −0.21% (full) while each division's tick phase was taken over the whole tick (the xfail this case carried)
    (44.5, True, False, "40x", "half", 1.01, (-3.0, -35.0)),
    (44.5, True, False, "40x", "full", 1.01, (-3.0, -35.0)),
    (-135.0, False, True, "40x", "half", 0.85, (20.0, 15.0)),
])
def test_pixel_scale_on_drawn_stands_within_0p2_percent(rot, flip_x, flip_y, objective, mode, scale, at):
    upp = {"4x": 2.0, "10x": 0.8, "40x": 0.2}[objective] * scale
    inst = _inst({"specimen": {"kind": "micrometer"},
                  "optics": {"camera_rotation_deg": rot, "flip_x": flip_x, "flip_y": flip_y,
                             "objectives": {objective: {"um_per_px": upp}}}}, objective, mode, at)
    r = ruler_periods(inst.camera.snap().image)
    assert r["um_per_px"] == pytest.approx(upp * (2 if mode == "half" else 1), rel=0.002)


@pytest.mark.parametrize("parfocal_20x_um", [20.0, -32.0])
def test_backlash_z_when_the_z_objective_is_far_from_parfocal(tmp_path, parfocal_20x_um):
    # a 20x focusing 20 µm from the 4x (±25 µm on drawn stands): a ±4 DOF (±14 µm) search found "no focus
    # peak"; the search spans z_search_um around where the stage was left focused. In the chain that is the
    # 10x of the z scale: a drawn stand (bench generalize, seed 1) had the 20x 32 µm from it (−17.6 / +14.4
    # µm parfocal), past a ±30 µm search
    inst = _inst({"optics": {"objectives": {"20x": {"parfocal_um": parfocal_20x_um}}},
                  "stage": {"z": {"backlash_steps": 60}}})
    _seed_profiles(ProfileStore(tmp_path), inst)
    info = _run(inst, "calibrate.backlash", {"config_dir": str(tmp_path), "axes": ["z"], "reversals": 2})
    assert info.state == JobState.completed, info.error
    assert ProfileStore(tmp_path).load_stage().z.backlash_steps == pytest.approx(60, rel=0.2)


def test_pixel_scale_focuses_an_objective_switched_to_out_of_focus(tmp_path):
    """The chain measures every objective's pixel scale on the micrometer the user focused at 4x: the reference
    40x is then out by its parfocal offset, the rulers blur and none was found (the 40x was skipped, and the
    stack bench had no µm/px for it). The job focuses within ±30 µm and looks again."""
    inst = _inst({"specimen": {"kind": "micrometer"}}, "40x", "full")
    vm = inst.sim
    vm.stage.place_um(0.0, 0.0, vm.truth_focus_z_um(0.0, 0.0, "4x"))
    assert abs(vm.truth_focus_z_um(0.0, 0.0, "40x") - vm.truth_focus_z_um(0.0, 0.0, "4x")) > 3 * 0.55 / 0.65 ** 2
    with pytest.raises(CalibrationError, match="no ruler found"):
        ruler_periods(inst.camera.snap().image)
    no_focus = _run(inst, "calibrate.pixel_scale", {"config_dir": str(tmp_path), "focus_search_um": 0})
    assert no_focus.state == JobState.failed and "no ruler found" in no_focus.error
    info = _run(inst, "calibrate.pixel_scale", {"config_dir": str(tmp_path)})
    assert info.state == JobState.completed, info.error
    assert info.result["um_per_px"] == pytest.approx(vm.cfg.optics.objectives["40x"].um_per_px, rel=0.002)


def test_backlash_sweeps_swing_about_the_users_spot(tmp_path):
    """A 211-step band at 2 µm/step (bench generalize seed 1, microscope 4): after the take-up the sweeps stayed
    600 µm to one side of the spot (x −583 to +16 µm), off the tissue found on a sparse section. After the first
    reversal the stage goes on until the sweeps swing about the spot, and ends back on it."""
    inst = _inst({"stage": {"x": {"um_per_step": 2.0, "backlash_steps": 211.0}}})
    _seed_profiles(ProfileStore(tmp_path), inst)
    info = _run(inst, "calibrate.backlash", {"config_dir": str(tmp_path), "axes": ["x"], "reversals": 4})
    assert info.state == JobState.completed, info.error
    assert ProfileStore(tmp_path).load_stage().x.backlash_steps == pytest.approx(211, rel=0.05)
    xs = np.array([f[1] for f in inst.sim.frames_truth])
    assert xs.max() > 200 and xs.min() < -200, (xs.min(), xs.max())
    assert abs(inst.sim.truth_stage_um()[0]) < 5


def test_backlash_of_a_compliant_stage_takes_each_band_up_fully(tmp_path):
    """A compliance nearly as long as the band (bench generalize seed 0, microscope 6: y 48.6 steps of backlash,
    44.4 of compliance): each sweep ended before the exponential take-up did, so the next reversal started from
    a band not fully taken up and came out short (43.8 steps, branches 32-59, with the jitter at 1 step)."""
    inst = _inst({"stage": {"y": {"um_per_step": 2.058, "backlash_steps": 48.6, "compliance_steps": 44.4,
                                  "backlash_jitter_steps": 1.0}}})
    _seed_profiles(ProfileStore(tmp_path), inst)
    info = _run(inst, "calibrate.backlash", {"config_dir": str(tmp_path), "axes": ["y"], "reversals": 4})
    assert info.state == JobState.completed, info.error
    assert ProfileStore(tmp_path).load_stage().y.backlash_steps == pytest.approx(48.6, rel=0.05)
    widths = [b["b_steps"] for b in info.result["axes"][0]["branches"]]
    assert max(widths) - min(widths) < 12, widths  # one band, seen alike at every reversal

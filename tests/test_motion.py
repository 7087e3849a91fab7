"""Motion: compensation modes, closed loop, soft limits, pixel moves, persistence, jog — against the sim's truth."""

import numpy as np
import pytest

from retroscope.instrument import build_sim_instrument
from retroscope.motion import (Motion, ProfileError, ProfileStore, SoftLimitError, StageProfile,
                               default_objective)
from retroscope.motion.jog import Jogger
from retroscope.sim.clock import VirtualClock
from retroscope.sim.config import load_sim_config

TRUE_UPS = {"x": 2.223, "y": 3.136, "z": 0.0245}


def _rig(overrides=None, mode="half", seed=None):
    cfg = load_sim_config(None, overrides or {})
    inst = build_sim_instrument(cfg, clock=VirtualClock(), objective="4x")
    inst.camera.set_mode(mode)
    vm = inst.sim
    prof = StageProfile()
    for a in "xyz":
        ac = getattr(cfg.stage, a)
        ax = prof.axis(a)
        ax.um_per_step, ax.backlash_steps = ac.um_per_step, ac.backlash_steps
        ax.backlash_sd_steps, ax.um_per_step_sd = 5.0, 0.02 * ac.um_per_step
    obj = default_objective("4x")
    obj.matrix[mode] = vm.truth_matrix("4x", mode).tolist()
    vm.stage.place_um(0, 0, vm.truth_focus_z_um(0, 0))
    return inst, vm, prof, obj


def _trial(m, vm, axis, d, **kw):
    b = int(m.profile.axis(axis).backlash_steps)
    m.move_raw_steps(**{"d" + axis: -2 * b})
    p0 = np.array(vm.truth_stage_um())
    r = m.move_by_steps(**{"d" + axis: d}, **kw)
    p1 = np.array(vm.truth_stage_um())
    m.move_by_steps(**{"d" + axis: -d}, **kw)
    p2 = np.array(vm.truth_stage_um())
    i = "xyz".index(axis)
    return p1[i] - p0[i] - d * TRUE_UPS[axis], float(np.hypot(*(p2 - p0)[:2])), r


def test_raw_200_step_move_after_reversal_falls_short_like_the_paper():
    inst, vm, prof, obj = _rig()
    m = Motion(inst.stage, prof)
    errs = [_trial(m, vm, "x", 200, mode="raw")[0] for _ in range(6)]
    assert -204.3 * 1.25 < np.mean(errs) < -204.3 * 0.75


def test_slack_state_follows_the_papers_rule():
    inst, vm, prof, obj = _rig()
    m = Motion(inst.stage, prof)
    m.move_raw_steps(dx=-300)
    assert m.slack_steps()["x"] == -46.0
    before = inst.stage.position_steps()[0]
    m.move_by_steps(dx=10, mode="slack_state")
    assert inst.stage.position_steps()[0] - before == 10 + 92  # m = d + p, p = b/2 − s
    assert m.slack_steps()["x"] == 46.0
    m.move_by_steps(dx=10, mode="slack_state")
    assert inst.stage.position_steps()[0] - before == 10 + 92 + 10  # no take-up in the same direction


def test_sign_and_overshoot_commands():
    inst, vm, prof, obj = _rig()
    m = Motion(inst.stage, prof)
    m.move_raw_steps(dx=-300)
    r = m.move_by_steps(dx=50, mode="sign")
    assert r.commands == [(50 + 92, 0, 0)]
    r = m.move_by_steps(dx=-50, mode="overshoot")
    assert len(r.commands) == 2 and r.commands[1][0] > 92 and sum(c[0] for c in r.commands) == -50  # s was +b/2
    r = m.move_by_steps(dx=30, mode="overshoot")  # approached from + already: one plain command
    assert r.commands == [(30, 0, 0)]


@pytest.mark.parametrize("mode", ["slack_state", "overshoot"])
def test_compensated_modes_beat_raw_on_truth(mode):
    inst, vm, prof, obj = _rig()
    m = Motion(inst.stage, prof)
    errs = [_trial(m, vm, "x", 200, mode=mode)[0] for _ in range(6)]
    assert abs(np.mean(errs)) < 20


@pytest.mark.parametrize("axis,d", [("x", 100), ("y", 200)])
def test_closed_loop_reaches_half_a_step_on_truth(axis, d):
    inst, vm, prof, obj = _rig()
    m = Motion(inst.stage, prof, camera=inst.camera, objective=obj)
    out = [_trial(m, vm, axis, d, mode="slack_state", closed_loop=True) for _ in range(4)]
    errs = np.array([o[0] for o in out])
    rev = np.array([o[1] for o in out])
    assert np.all(np.abs(errs) < 0.5 * TRUE_UPS[axis] + 1.0)
    assert np.all(rev < 2.5)
    assert np.median([o[2].iterations for o in out]) <= 3
    assert all(o[2].converged for o in out)


def test_closed_loop_on_other_mechanics_and_a_rotated_flipped_camera():
    inst, vm, prof, obj = _rig({"stage": {"x": {"backlash_steps": 180, "um_per_step": 1.5}},
                                "optics": {"camera_rotation_deg": -20.0, "flip_x": True}})
    m = Motion(inst.stage, prof, camera=inst.camera, objective=obj)
    for _ in range(3):
        b = 180
        m.move_raw_steps(dx=-2 * b)
        p0 = np.array(vm.truth_stage_um())
        r = m.move_by_um(150.0, 0.0, mode="slack_state", closed_loop=True)
        p1 = np.array(vm.truth_stage_um())
        assert abs(p1[0] - p0[0] - 150.0) < 0.75 + 1.0 and abs(p1[1] - p0[1]) < 1.0, r


def test_closed_loop_on_coarse_steps_aims_at_the_requested_um_not_the_rounded_steps():
    """At 4.8 µm/step a request 0.45 step past a whole step was corrected to the request rounded to steps: 2.2 µm
    short on average before the half-step quantisation (±2.4 µm) added its own, 3-5 µm in all (`bench generalize`'s
    closed_loop_2.5um on drawn stands of 3.5-5 µm/step)."""
    ups = 4.8
    inst, vm, prof, obj = _rig({"stage": {"x": {"um_per_step": ups, "backlash_steps": 120},
                                          "y": {"um_per_step": ups, "backlash_steps": 120}}})
    vm.stage.place_um(300, -200, vm.truth_focus_z_um(300, -200))
    m = Motion(inst.stage, prof, camera=inst.camera, objective=obj)
    m.move_raw_steps(dx=-300, dy=-300)  # the slack known
    errs = []
    for k in (60, -90, 45, -70, 80):
        d = (k + 0.45 * np.sign(k)) * ups
        p0 = np.array(vm.truth_stage_um())
        r = m.move_by_um(d, 0.0, mode="slack_state", closed_loop=True)
        p1 = np.array(vm.truth_stage_um())
        errs.append(p1[0] - p0[0] - d)
        assert r.converged and abs(p1[1] - p0[1]) <= ups / 2 + 1.0, (d, p1 - p0, r)
    errs = np.array(errs)
    assert np.all(np.abs(errs) <= ups / 2 + 1.0), errs  # half a step, and the registration's error
    assert abs(errs.mean()) < 1.2, errs


def test_closed_loop_leaves_the_estimate_where_the_camera_measured_the_stage():
    """The closed loop corrects the move to the requested displacement; the position estimate must follow it, not
    the step accounting: it moved by 195.6 µm for a true 301.1 (the slack unknown at the start), −4.7 for 120.3."""
    inst, vm, prof, obj = _rig()
    m = Motion(inst.stage, prof, camera=inst.camera, objective=obj)
    for d in [(300.0, 0.0), (-250.0, 120.0), (80.0, -300.0)]:
        e0, t0 = np.array(m.position_um()[:2]), np.array(vm.truth_stage_um()[:2])
        r = m.move_by_um(*d, mode="slack_state", closed_loop=True)
        e1, t1 = np.array(m.position_um()[:2]), np.array(vm.truth_stage_um()[:2])
        assert r.converged and np.hypot(*(t1 - t0 - d)) < 3.0, (d, t1 - t0)
        assert np.hypot(*((e1 - e0) - (t1 - t0))) < 2.0, (d, e1 - e0, t1 - t0)


def test_closed_loop_long_move_in_hops():
    inst, vm, prof, obj = _rig()
    m = Motion(inst.stage, prof, camera=inst.camera, objective=obj)
    p0 = np.array(vm.truth_stage_um())
    r = m.move_by_um(2500.0, -1500.0, closed_loop=True)
    p1 = np.array(vm.truth_stage_um())
    assert r.registrations >= 4 and r.converged
    want = np.array([round(2500.0 / 2.223) * 2.223, round(-1500.0 / 3.136) * 3.136])
    # half mode: 4 µm/px; hop registration errors add up over the hops
    assert np.hypot(*(p1[:2] - p0[:2] - want)) < 4.0


def test_soft_limits_refuse_before_moving_and_set_the_step_guard():
    inst, vm, prof, obj = _rig()
    prof.limits.x_um = (-1000.0, 1000.0)
    m = Motion(inst.stage, prof)
    before = inst.stage.position_steps()
    with pytest.raises(SoftLimitError, match=r"x_um = \[-1000, 1000\]"):
        m.move_by_um(1500.0)
    assert inst.stage.position_steps() == before
    with pytest.raises(SoftLimitError, match="z_min_um"):
        m.move_to_um(z_um=-2000.0)
    # overshoot detours are checked too
    m.move_to_um(x_um=-950.0, mode="slack_state")
    with pytest.raises(SoftLimitError):
        m.move_by_um(-30.0, mode="overshoot")
    # the driver's guard: a raw driver move far outside is refused by the stage itself
    from retroscope.devices.protocols import StepLimitError
    with pytest.raises(StepLimitError):
        inst.stage.move_steps(5000, 0, 0)


def test_tap_to_move_brings_the_pixel_to_the_centre():
    inst, vm, prof, obj = _rig({"optics": {"camera_rotation_deg": 30.0}})
    m = Motion(inst.stage, prof, camera=inst.camera, objective=obj)
    w, h = inst.camera.resolution
    A = np.array(obj.matrix["half"])
    p0 = np.array(vm.truth_stage_um()[:2])
    m.tap_to_move(100.0, 50.0, closed_loop=True)
    moved_px = A @ (np.array(vm.truth_stage_um()[:2]) - p0)
    assert np.allclose(moved_px, [(w - 1) / 2 - 100, (h - 1) / 2 - 50], atol=1.0)
    with pytest.raises(ValueError, match="outside"):
        m.tap_to_move(w + 5, 0)


def test_closed_loop_without_matrix_or_texture_says_why():
    inst, vm, prof, obj = _rig({"specimen": {"extent_mm": [5.0, 5.0]}})
    m = Motion(inst.stage, prof, camera=inst.camera, objective=default_objective("4x"))
    from retroscope.motion import ClosedLoopError
    with pytest.raises(ClosedLoopError, match="calibrate camera-stage"):
        m.move_by_um(100.0, closed_loop=True)
    m.objective = obj
    vm.stage.place_um(11500.0, 8500.0, 0.0)  # empty glass beyond the specimen
    with pytest.raises(ClosedLoopError, match="texture"):
        m.move_by_um(100.0, closed_loop=True)


def test_state_persists_and_resets(tmp_path):
    inst, vm, prof, obj = _rig()
    store = ProfileStore(tmp_path)
    m = Motion(inst.stage, prof, store=store)
    m.move_raw_steps(dx=-300, dy=200)
    m2 = Motion(inst.stage, prof, store=store)  # same counters: restored
    assert m2.slack_steps() == m.slack_steps() and m2.position_um() == pytest.approx(m.position_um())
    inst.stage.zero()  # a board reset: counters differ, state not trusted
    m3 = Motion(inst.stage, prof, store=store)
    assert m3.slack_steps()["x"] == 0.0 and not m3.slack_known["x"]
    # released motors keep position and slack (the gearbox holds the shaft); a hand move forgets them
    m3.move_raw_steps(dx=-300)
    before = (m3.position_um(), m3.slack_steps())
    m3.release()
    assert (m3.position_um(), m3.slack_steps()) == before and m3.slack_known["x"]
    m3.manual_motion()
    assert not m3.slack_known["x"] and m3.slack_steps()["x"] == 0.0 and not m3.position_verified
    m4 = Motion(inst.stage, prof, store=store)  # unverified survives a restart
    assert not m4.position_verified and "by hand" in m4.unverified_reason


def test_profiles_corrupt_or_newer_are_reported_and_kept(tmp_path):
    store = ProfileStore(tmp_path)
    p = StageProfile()
    p.x.backlash_steps = 77
    store.save_stage(p)
    assert store.load_stage().x.backlash_steps == 77
    o = default_objective("10x")
    o.um_per_px["full"] = 0.8
    store.save_objective(o)
    assert store.load_objective("10x").um_per_px == {"full": 0.8}
    store.stage_path.write_text("this is = = not toml")
    with pytest.raises(ProfileError, match="corrupt"):
        store.load_stage()
    with pytest.raises(ProfileError, match="corrupt"):
        store.save_stage(StageProfile())
    assert store.stage_path.read_text() == "this is = = not toml"
    store.objective_path("10x").write_text("format_version = 99\nname = '10x'\n")
    with pytest.raises(ProfileError, match="newer"):
        store.save_objective(o)
    assert "99" in store.objective_path("10x").read_text()


def test_config_dir_is_overridable(tmp_path, monkeypatch):
    monkeypatch.setenv("RETROSCOPE_CONFIG_DIR", str(tmp_path / "cfg"))
    assert ProfileStore().root == tmp_path / "cfg"


def test_jog_coalesces_and_stops_within_a_chunk():
    inst, vm, prof, obj = _rig()
    m = Motion(inst.stage, prof)
    jog = Jogger(m, chunk_s=0.1)
    clock = vm.clock
    jog.set_velocity(200.0, 0.0)  # µm/s
    x0 = vm.truth_stage_um()[0]
    sent = 0
    for _ in range(50):  # a UI loop ticking every 20 ms: only one chunk in flight at a time
        sent += jog.tick()
        clock.sleep(0.02)
    assert 0 < sent < 50
    jog.set_velocity(0.0)
    inst.stage.wait_until_idle(5)
    assert not jog.tick()
    x1 = vm.truth_stage_um()[0]
    assert x1 > x0
    jog.set_velocity(-200.0)
    jog.tick()
    jog.stop()
    assert not inst.stage.is_moving()


def test_unverified_position_refuses_absolute_moves_until_set_again():
    from retroscope.motion.controller import PositionUnverifiedError

    inst, vm, prof, obj = _rig()
    m = Motion(inst.stage, prof)
    m.move_by_um(200.0, 0.0, mode="slack_state")
    m.manual_motion("the view moved by 340 px with the motors idle")
    steps = inst.stage.position_steps()
    with pytest.raises(PositionUnverifiedError, match="340 px"):
        m.move_to_um(x_um=0.0)
    assert inst.stage.position_steps() == steps  # nothing moved
    m.move_by_um(-50.0, 0.0)  # relative moves need no absolute position
    m.set_position_um(x_um=1234.5, y_um=-20.0)
    assert m.position_verified and m.position_um()[:2] == pytest.approx((1234.5, -20.0), abs=0.5)
    assert not m.slack_known["x"] and not m.slack_known["y"]
    m.move_to_um(x_um=1200.0)
    assert m.position_um()[0] == pytest.approx(1200.0, abs=2 * prof.x.um_per_step)


def test_the_same_target_asked_again_does_not_reverse_the_axis():
    """A scan's row: x moves on, y stays at one target. With a calibrated backlash that is no whole number of
    steps, the reversal's take-up lands a fraction of a step off the other direction's grid: the same y asked
    again reversed again, at every tile (the rough stand's scan: y toggled 86 steps per tile, each reversal
    with ±75 µm of lost-motion jitter)."""
    toggled = 0
    for backlash, ups in ((84.7, 3.1), (84.7, 3.2), (84.7, 3.05), (83.5, 3.05)):
        inst, vm, prof, obj = _rig()
        prof.y.backlash_steps, prof.y.um_per_step = backlash, ups
        m = Motion(inst.stage, prof)
        for target in np.linspace(-500, -490, 7):
            m.move_to_um(x_um=0.0, y_um=float(target) - 300.0)  # the take-up from below, as a scan starts
            ys = []
            for k in range(6):
                m.move_to_um(x_um=200.0 * k, y_um=float(target))
                ys.append(inst.stage.position_steps()[1])
            toggled += len(set(ys[1:])) > 1
            assert abs(m.position_um()[1] - target) <= ups  # still within a step of the target
    assert toggled == 0

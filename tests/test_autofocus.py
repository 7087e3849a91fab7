"""Autofocus and focus stacking as jobs on the virtual microscope, judged by its true focus."""

from __future__ import annotations

import numpy as np
import pytest

import retroscope.acquisition.relocalize  # noqa: F401  (registers "relocalize")
from retroscope.acquisition import JobRunner, JobState
from retroscope.acquisition.autofocus import AutofocusParams
from retroscope.bench.autofocus import start_at
from retroscope.instrument import build_sim_instrument
from retroscope.sim.clock import VirtualClock
from retroscope.sim.config import load_sim_config


def instrument(objective: str, overrides: dict | None = None):
    cfg = load_sim_config(None, overrides or {})
    inst = build_sim_instrument(cfg, clock=VirtualClock(), objective=objective)
    inst.camera.set_mode("half")
    return cfg, inst


def run(inst, kind: str, params: dict):
    with JobRunner(inst, clock=inst.clock) as runner:
        return runner.wait(runner.submit(kind, params))


TISSUE = (300.0, -200.0)  # a field the truth shows covered by tissue


@pytest.mark.parametrize("objective, mode, offset_dof", [("10x", "stepped", 1.7), ("40x", "stepped", -1.8),
                                                         ("10x", "sweep", -1.5), ("40x", "sweep", 1.9)])
def test_autofocus_lands_within_a_quarter_dof_of_true_focus(objective, mode, offset_dof):
    cfg, inst = instrument(objective)
    dof = cfg.dof_um(objective)
    x, y = TISSUE
    start_at(inst, cfg, x, y, inst.sim.truth_focus_z_um(x, y) + offset_dof * dof)
    info = run(inst, "autofocus", {"mode": mode})
    assert info.state == JobState.completed, info.error
    tx, ty, tz = inst.sim.truth_stage_um()
    assert abs(tz - inst.sim.truth_focus_z_um(tx, ty)) <= dof / 4
    assert info.result["frames"] <= 25
    assert info.result["confidence"] > 0.3


def test_a_blank_field_is_refused_and_the_stage_goes_back():
    cfg, inst = instrument("10x")
    pc = cfg.optics.objectives["10x"].parcentric_um
    ox, oy = np.meshgrid(np.linspace(-300, 300, 13), np.linspace(-180, 180, 9))
    blank = next((x, y) for x in np.arange(-11000, 11000, 400.0) for y in np.arange(-8000, 8000, 400.0)
                 if not inst.sim.specimen.tissue_points(pc[0] - x + ox, pc[1] - y + oy).any())
    start_at(inst, cfg, *blank, 0.0)  # empty glass inside the soft limits
    z0 = inst.sim.truth_stage_um()[2]
    info = run(inst, "autofocus", {"mode": "stepped"})
    assert info.state == JobState.failed
    assert "flat" in info.error and "returned" in info.error
    # back to the start, as well as open-loop z can return after ~90 µm of search (1% move-length noise)
    assert inst.sim.truth_stage_um()[2] == pytest.approx(z0, abs=2.0)


def test_autofocus_can_be_cancelled_and_leaves_the_stage_stopped():
    cfg, inst = instrument("4x")
    x, y = TISSUE
    start_at(inst, cfg, x, y, inst.sim.truth_focus_z_um(x, y) + 60.0)
    with JobRunner(inst, clock=inst.clock) as runner:
        seen = []

        def on_event(ev):
            if ev.event == "progress":
                seen.append(ev.progress)
                if len(seen) == 3:
                    runner.cancel(ev.job_id)

        runner.subscribe(on_event)
        info = runner.wait(runner.submit("autofocus", {"mode": "stepped"}))
    assert info.state == JobState.cancelled
    assert not inst.stage.is_moving()
    assert seen == sorted(seen)


@pytest.mark.parametrize("params, field", [({"range_dof": -1}, "range_dof"), ({"mode": "blind"}, "mode"),
                                           ({"fine_step_dof": 3, "coarse_step_dof": 1}, "fine_step_dof"),
                                           ({"bogus": 1}, "bogus")])
def test_bad_autofocus_parameters_name_the_field(params, field):
    from retroscope.acquisition import JobParamsError

    _, inst = instrument("10x")
    with JobRunner(inst, clock=inst.clock) as runner:
        with pytest.raises(JobParamsError, match=field):
            runner.submit("autofocus", params)


def test_autofocus_without_a_motion_layer_says_so():
    _, inst = instrument("10x")
    info = run(inst, "autofocus", {})
    assert info.state == JobState.failed and "motion layer" in info.error


def test_stack_stores_fused_and_planes_with_their_z(tmp_path):
    from retroscope.storage import CaptureLibrary

    cfg, inst = instrument("40x", {"specimen": {"layers_um": [-1.5, 1.5]}})
    x, y = TISSUE
    z_focus = inst.sim.truth_focus_z_um(x, y)
    start_at(inst, cfg, x, y, z_focus)
    z_est = inst.motion.position_um()[2]
    info = run(inst, "stack", {"planes": 6, "store": {"library": str(tmp_path / "lib"), "um_per_px": 0.4}})
    assert info.state == JobState.completed, info.error
    res = info.result
    dof = cfg.dof_um("40x")
    assert res["step_um"] == pytest.approx(dof / 2)
    assert np.allclose(np.diff(res["z_um"]), dof / 2) and np.mean(res["z_um"]) == pytest.approx(z_est)
    assert inst.sim.truth_stage_um()[2] == pytest.approx(z_focus, abs=0.15)  # back where it started
    lib = CaptureLibrary(tmp_path / "lib", reconcile=False)
    try:
        rec = lib.get(res["capture_id"])
        assert rec.type == "stack" and rec.planes == 1
        planes = lib.read(res["capture_id"], "planes")
        assert planes.shape == (6, 360, 640, 3)
        assert lib.read(res["capture_id"], "main").shape[-3:] == (360, 640, 3)
    finally:
        lib.close()


@pytest.mark.parametrize("params, field", [({"planes": 0}, "planes"), ({"planes": 10 ** 9}, "planes"),
                                           ({"step_um": -0.5}, "step_um")])
def test_bad_stack_parameters_are_refused_before_anything_moves(params, field):
    from retroscope.acquisition import JobParamsError

    _, inst = instrument("40x")
    with JobRunner(inst, clock=inst.clock) as runner:
        with pytest.raises(JobParamsError, match=field):
            runner.submit("stack", params)


def test_stack_step_beyond_the_dof_or_the_z_limit_is_refused_without_moving():
    cfg, inst = instrument("40x")
    x, y = TISSUE
    start_at(inst, cfg, x, y, inst.sim.truth_focus_z_um(x, y))
    before = inst.stage.position_steps()
    info = run(inst, "stack", {"step_um": 5.0})
    assert info.state == JobState.failed and "depth of field" in info.error
    start_at(inst, cfg, x, y, -895.0)  # near the z soft limit (collision side)
    before = inst.stage.position_steps()
    info = run(inst, "stack", {"planes": 40})
    assert info.state == JobState.failed and "z_min_um" in info.error
    assert inst.stage.position_steps() == before


@pytest.mark.parametrize("kind, params", [("autofocus", {}), ("stack", {}), ("home", {}),
                                           ("relocalize", {"overview": "/nonexistent"})])
def test_jobs_that_move_by_um_fail_at_once_without_a_motion_layer(kind, params):
    _, inst = instrument("10x")
    inst.motion = None  # no stage profile configured
    before = inst.stage.position_steps()
    info = run(inst, kind, params)
    assert info.state == JobState.failed, info
    assert info.error == f"MissingMotionLayer: {kind} needs the motion layer (a stage profile); none is configured"
    assert inst.stage.position_steps() == before


def test_autofocus_defaults_follow_the_dof_rule():
    p = AutofocusParams()
    assert p.range_dof == 10 and p.coarse_step_dof == 1 and p.fine_step_dof == pytest.approx(1 / 3)


def _cli(*args: str, tmp_path) -> dict:
    import json
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-m", "retroscope.cli", *args, "--json", "--config-dir", str(tmp_path / "cfg")],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout.strip().splitlines()[-1])


def test_cli_autofocus_and_stack(tmp_path):
    af = _cli("autofocus", "--objective", "20x", "--mode", "sweep", "--defocus-dof", "-1.5", tmp_path=tmp_path)
    assert abs(af["truth_error_um"]) <= af["dof_um"] / 4
    st = _cli("stack", "--objective", "20x", "--planes", "4", "--data-dir", str(tmp_path / "data"), tmp_path=tmp_path)
    assert st["planes"] == 4 and st["capture_id"]
    assert (tmp_path / "data" / "library").is_dir()


def test_sweep_ends_when_its_last_chunk_rounds_to_no_step():
    # z moves in whole motor steps: a window that ends 0.2 step past a chunk boundary left a last chunk that
    # rounded to no move, and "until the stage is at the end" never ended (the job held the stage)
    from retroscope.acquisition.autofocus import run_autofocus

    step = 0.0245
    dof = 54.04 * step  # chunks of 9.007 steps: after 30 of them the window's end is 0.2 step away

    class SteppedZ:  # the FocusAxis protocol over a stage that moves whole steps
        def __init__(self):
            self.steps, self.moves = 0, 0

        def z_um(self):
            return self.steps * step

        def move_z_to(self, z_um):
            self.step_raw(z_um - self.z_um())

        def take_up(self, direction):
            pass

        def step_raw(self, dz_um):
            self.moves += 1
            assert self.moves < 1000, "the sweep does not end"
            self.steps += int(round(dz_um / step))

        def stop(self):
            pass

        def z_limits_um(self):
            return None, None

    axis, t, n = SteppedZ(), [0.0], [0]

    class Frame:
        def __init__(self):
            n[0] += 1
            t[0] += 0.05
            self.index, self.timestamp_s, self.image = n[0], t[0], axis.z_um()

    focus = 30 * dof  # far above the window: the score rises all the way, so the sweep reaches the edge
    out = run_autofocus(axis, Frame, dof, AutofocusParams(mode="sweep", max_widen=0, min_confidence=0.0),
                        latest=Frame, now=lambda: t[0], exposure_s=0.0,
                        score=lambda z: float(np.exp(-((z - focus) / (10 * dof)) ** 2)))
    assert axis.moves < 100 and out.frames <= 40


@pytest.mark.parametrize("offset_dof", [-7.0, 6.5])
def test_sweep_from_far_at_40x_widens_and_lands_on_a_drawn_stand(offset_dof):
    # focus beyond the first window: the sweep carries on by a window (was: stopped at the edge, 1.1-1.5 DOF
    # out); z µm/step 7% off the nominal profile's, whose slack is unknown, as a user starts (the backlash is
    # the nominal one: the last approach meets it, and an uncalibrated width would be this test's error)
    from retroscope.motion import Motion
    from retroscope.motion.profiles import StageProfile

    cfg, inst = instrument("40x", {"stage": {"z": {"um_per_step": 0.0262}}})
    dof = cfg.dof_um("40x")
    x, y = TISSUE
    inst.sim.stage.place_um(x, y, inst.sim.truth_focus_z_um(x, y) + offset_dof * dof)
    inst.motion = Motion(inst.stage, StageProfile(), camera=inst.camera)
    info = run(inst, "autofocus", {"mode": "sweep"})
    assert info.state == JobState.completed, info.error
    tx, ty, tz = inst.sim.truth_stage_um()
    assert abs(tz - inst.sim.truth_focus_z_um(tx, ty)) <= dof / 4
    assert info.result["widened"] >= 1

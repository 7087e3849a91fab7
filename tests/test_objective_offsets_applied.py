"""Calibrated parfocal and parcentric offsets are applied when the objective changes (issue 15), on a drawn
stand whose offsets are far from the reference's, from profiles a user could write (engraved magnification,
nominal µm/px, no rotation): the offsets come from the offsets calibration, never from the simulator."""

from __future__ import annotations

import numpy as np

import retroscope.calibration  # noqa: F401  (registers the calibration jobs)
from retroscope.acquisition import JobRunner, JobState
from retroscope.instrument import build_sim_instrument
from retroscope.motion import Motion, ProfileStore, default_objective
from retroscope.motion.controller import objective_offset_change
from retroscope.motion.profiles import StageProfile
from retroscope.sim.clock import VirtualClock
from retroscope.sim.config import load_sim_config

# backlash as the nominal stage profile's (the chain calibrates it before the offsets; a wrong width would be
# this test's error: the parcentric move is a few steps)
DRAWN = {"stage": {"x": {"backlash_steps": 100}, "y": {"backlash_steps": 130}, "z": {"um_per_step": 0.026}},
         "optics": {"camera_rotation_deg": -1.5,
                    "objectives": {"20x": {"parfocal_um": 18.0, "parcentric_um": [-30.0, 25.0]}}}}
AT = (200.0, 100.0)  # tissue


def _nominal(store: ProfileStore, name: str, mode: str = "half") -> None:
    o = default_objective(name)
    upp = 2 * 2.0 * 4.0 / o.magnification  # a 2 µm/px-at-4x camera, binned 2×2
    o.um_per_px[mode] = upp
    o.matrix[mode] = (np.eye(2) / upp).tolist()
    store.save_objective(o)


def test_offsets_only_between_objectives_that_share_a_reference():
    a, b, c = default_objective("4x"), default_objective("20x"), default_objective("40x")
    b.parfocal_um, b.parcentric_um, b.offsets_reference = 18.0, (-30.0, 25.0), "4x"
    c.parfocal_um, c.parcentric_um, c.offsets_reference = 9.0, (20.0, 14.0), "4x"
    assert objective_offset_change(a, b) == (-30.0, 25.0, 18.0)
    assert objective_offset_change(b, a) == (30.0, -25.0, -18.0)
    assert objective_offset_change(b, c) == (50.0, -11.0, -9.0)
    c.offsets_reference = "10x"
    assert objective_offset_change(b, c) is None  # no common reference: nothing is guessed


def test_switching_objective_keeps_the_spot_centred_and_in_focus(tmp_path):
    cfg = load_sim_config(None, DRAWN)
    inst = build_sim_instrument(cfg, clock=VirtualClock(), objective="4x")
    inst.camera.set_mode("half")
    vm = inst.sim
    vm.stage.place_um(AT[0], AT[1], vm.truth_focus_z_um(*AT))  # the user has focused a textured spot at 4x
    store = ProfileStore(tmp_path)
    for name in ("4x", "20x"):
        _nominal(store, name)
    inst.motion = Motion(inst.stage, StageProfile(), camera=inst.camera)
    with JobRunner(inst) as r:
        info = r.wait(r.submit("calibrate.offsets", {"config_dir": str(tmp_path), "objective": "20x",
                                                     "reference": "4x"}))
    assert info.state == JobState.completed, info.error
    p4, p20 = store.load_objective("4x"), store.load_objective("20x")
    # the user, back at 4x, focuses a spot; the motion layer has moved since start-up (its slack is known)
    inst.nosepiece.set_active("4x")
    vm.stage.place_um(AT[0] - 300, AT[1] + 300, vm.truth_focus_z_um(*AT) - 2.0)
    motion = Motion(inst.stage, StageProfile(), camera=inst.camera, objective=p4)
    motion.move_raw_steps(dx=200, dy=-200, dz=120)
    # its last moves in the parcentric move's directions here (a short move that reverses meets the backlash
    # jitter and compliance: 13 µm in x, ~35 µm in y open loop, the stage's error, not the offsets')
    motion.move_by_um(-150.0, 150.0, -1.0)

    def view():  # the specimen point at the field centre and the defocus (truth: scoring only)
        x, y, z = vm.truth_stage_um()
        return vm.optics.centre_specimen_um((x, y), vm.objective), z - vm.truth_focus_z_um(x, y, vm.objective)

    spot4, _ = view()
    z4 = vm.truth_stage_um()[2] - vm.truth_focus_z_um(*vm.truth_stage_um()[:2], "4x")
    inst.nosepiece.set_active("20x")
    assert motion.change_objective(p20) is not None
    spot20, defocus20 = view()
    # without the offsets: 18 µm (5 DOF) out of focus and 39 µm off centre
    assert abs(defocus20 - z4) <= cfg.dof_um("20x") / 2, (defocus20, z4)
    assert np.hypot(*(spot20 - spot4)) < 6.0, (spot4, spot20)

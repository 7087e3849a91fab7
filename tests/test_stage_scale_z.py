"""z µm/step by defocus: the blur σ between three views D apart, through the engraved NA and the calibrated
µm/px (calibration.stage_scale)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

import retroscope.calibration  # noqa: F401  (registers the jobs)
from retroscope.acquisition import JobRunner, JobState
from retroscope.calibration.stage_scale import relative_blur_px
from retroscope.instrument import build_sim_instrument
from retroscope.motion.profiles import ProfileStore, default_objective
from retroscope.sim.clock import VirtualClock
from retroscope.sim.config import load_sim_config


def test_relative_blur_finds_the_gaussian_between_two_views():
    rng = np.random.default_rng(3)
    sharp = cv2.GaussianBlur(rng.uniform(0, 255, (360, 640)).astype(np.float32), (0, 0), 1.0)
    for sigma in (1.5, 3.0, 6.0):
        blurred = cv2.GaussianBlur(sharp, (0, 0), sigma)
        assert relative_blur_px(sharp, blurred) == pytest.approx(sigma, rel=0.03)


@pytest.mark.parametrize("parfocal_um, off_um", [
    (None, 4.0),  # the reference, near focus, as a user leaves it
    # a drawn stand (bench generalize, seed 1): focused at 4x, the 10x is out by its parfocal 23 µm; a
    # ±3 DOF (±26 µm) search found "no focus peak"
    (23.2, None),
])
def test_z_stage_scale_by_defocus_at_10x(tmp_path, parfocal_um, off_um):
    cfg = load_sim_config(None, {} if parfocal_um is None else
                          {"optics": {"objectives": {"10x": {"parfocal_um": parfocal_um}}}})
    inst = build_sim_instrument(cfg, clock=VirtualClock(), objective="10x")
    vm = inst.sim
    x, y = 300.0, -200.0
    vm.stage.place_um(x, y, vm.truth_focus_z_um(x, y, "10x") + off_um if off_um is not None
                      else vm.truth_focus_z_um(x, y, "4x"))
    store = ProfileStore(tmp_path)
    o = default_objective("10x")
    o.um_per_px["full"] = 0.8  # what the pixel-scale calibration measures (within 0.2%)
    store.save_objective(o)
    nominal = store.load_stage().z.um_per_step
    with JobRunner(inst) as runner:
        info = runner.wait(runner.submit("calibrate.stage_scale", {"config_dir": str(tmp_path), "objective": "10x",
                                                                   "axes": ["z"], "z_n": 3}))
    assert info.state is JobState.completed, info.error
    z = info.result["axes"][0]
    truth = cfg.stage.z.um_per_step
    assert z["mean_um_per_step"] == pytest.approx(truth, rel=0.03)
    assert abs(nominal / truth - 1) > 0.003  # the nominal value was not already the answer ...
    assert store.load_stage().z.um_per_step == pytest.approx(z["mean_um_per_step"])  # ... and it is stored


def test_z_stage_scale_needs_a_pixel_scale(tmp_path):
    inst = build_sim_instrument(None, clock=VirtualClock(), objective="10x")
    with JobRunner(inst) as runner:
        info = runner.wait(runner.submit("calibrate.stage_scale", {"config_dir": str(tmp_path), "objective": "10x",
                                                                   "axes": ["z"]}))
    assert info.state is JobState.failed
    assert "has no pixel scale" in info.error and "calibrate pixel-scale" in info.error

"""Focus measure: peaks at the true focus, ignores blank areas, does not care about exposure, is fast."""

import time

import cv2
import numpy as np
import pytest

from retroscope.imaging.focus import centre_region, focus_measure, focus_score
from retroscope.instrument import build_sim_instrument
from retroscope.sim.clock import VirtualClock


@pytest.fixture(scope="module")
def scope20():
    inst = build_sim_instrument(None, clock=VirtualClock(), objective="20x")
    inst.camera.set_mode("half")
    return inst


def _texture(seed=0, shape=(360, 640)):
    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur(rng.uniform(0, 255, shape).astype(np.float32), (0, 0), 1.5)
    img = (img - img.mean()) * 4 + 128
    return np.clip(img, 0, 255).astype(np.uint8)


def test_peak_at_true_focus_and_monotone_flanks(scope20):
    vm = scope20.sim
    z0 = vm.truth_focus_z_um(0, 0)
    dof = vm.cfg.dof_um("20x")
    ks = np.linspace(-3, 3, 13)
    scores = []
    for k in ks:
        vm.stage.place_um(0, 0, z0 + k * dof)
        scores.append(focus_score(scope20.camera.snap().image))
    scores = np.array(scores)
    assert ks[int(np.argmax(scores))] == 0
    assert np.all(np.diff(scores[:7]) > 0) and np.all(np.diff(scores[6:]) < 0)
    assert scores[6] > 3 * scores[0]


def test_exposure_does_not_change_the_score(scope20):
    vm = scope20.sim
    vm.stage.place_um(0, 0, vm.truth_focus_z_um(0, 0))
    cam = scope20.camera
    out = []
    for e in (4.0, 7.0, 10.0):
        cam.set_settings(exposure_ms=e)
        out.append(focus_score(cam.snap().image))
    cam.set_settings(exposure_ms=10.0)
    assert max(out) / min(out) < 1.1, out


def test_gain_scaling_of_a_synthetic_image():
    img = _texture()
    dim = (img.astype(np.float32) * 0.5).astype(np.uint8)
    assert focus_score(dim, None) == pytest.approx(focus_score(img, None), rel=0.05)


def test_blank_field_scores_zero_and_blank_tiles_do_not_dilute():
    blank = np.full((360, 640, 3), 200, np.uint8)
    fm = focus_measure(blank)
    assert fm.score == 0.0 and fm.tiles_used == 0
    tex = _texture()
    half = tex.copy()
    half[:, 320:] = 128  # half of the region blank
    full_score = focus_score(tex, None)
    half_score = focus_score(half, None)
    assert half_score > 0.7 * full_score  # pooled over the strongest tiles, not averaged with glass


def test_sharper_scores_higher():
    tex = _texture(1)
    s = [focus_score(cv2.GaussianBlur(tex, (0, 0), sig) if sig else tex, None) for sig in (0, 1, 2, 4)]
    assert s == sorted(s, reverse=True)


def test_bad_region_is_refused_with_a_clear_message():
    img = _texture()
    with pytest.raises(ValueError, match="region"):
        focus_score(img, (600, 0, 100, 100))
    with pytest.raises(ValueError, match="region"):
        focus_score(img, "middle")
    with pytest.raises(ValueError, match="image must be"):
        focus_score(np.zeros((4, 4, 4, 4)))


def test_centre_region():
    assert centre_region(1280, 720) == (320, 180, 640, 360)


def test_default_region_of_a_1280x720_frame_within_3_ms():
    img = cv2.cvtColor(_texture(2, (720, 1280)), cv2.COLOR_GRAY2RGB)
    for _ in range(20):
        focus_score(img)
    times = []
    for _ in range(100):
        t0 = time.perf_counter()
        focus_score(img)
        times.append(time.perf_counter() - t0)
    assert np.median(times) * 1000 <= 3.0

"""Registration: how content moved from A to B, checked against the simulator's truth and synthetic shifts."""

import cv2
import numpy as np
import pytest

from retroscope.imaging.registration import RegistrationError, phase_correlation, register, template_match
from retroscope.instrument import build_sim_instrument
from retroscope.sim.clock import VirtualClock


def _shifted_pair(dx, dy, shape=(360, 640), seed=0, noise=2.0):
    """B is A with its content moved by (dx, dy) px (subpixel, by Fourier shift), both with sensor noise."""
    rng = np.random.default_rng(seed)
    h, w = shape[0] + 200, shape[1] + 200
    base = cv2.GaussianBlur(rng.uniform(0, 255, (h, w)).astype(np.float32), (0, 0), 2.0)
    base = (base - base.mean()) * 5 + 128
    fy, fx = np.fft.fftfreq(h)[:, None], np.fft.fftfreq(w)[None, :]
    moved = np.fft.ifft2(np.fft.fft2(base) * np.exp(-2j * np.pi * (fx * dx + fy * dy))).real
    crop = (slice(100, 100 + shape[0]), slice(100, 100 + shape[1]))
    a = base[crop] + rng.normal(0, noise, shape)
    b = moved[crop] + rng.normal(0, noise, shape)
    return np.clip(a, 0, 255).astype(np.uint8), np.clip(b, 0, 255).astype(np.uint8)


@pytest.mark.parametrize("dx,dy", [(0.0, 0.0), (3.3, -1.7), (-57.25, 20.6), (140.4, -95.8)])
def test_synthetic_shifts_subpixel(dx, dy):
    a, b = _shifted_pair(dx, dy)
    r = register(a, b)
    assert r.agree
    assert r.dx_px == pytest.approx(dx, abs=0.1) and r.dy_px == pytest.approx(dy, abs=0.1)
    assert r.check.dx_px == pytest.approx(dx, abs=0.15) and r.check.dy_px == pytest.approx(dy, abs=0.15)
    assert r.quality > 0.1


def test_sign_convention_content_moves_right_and_down():
    a, _ = _shifted_pair(0, 0)
    b = np.zeros_like(a)
    b[10:, 20:] = a[:-10, :-20]  # feature at (x, y) in A is at (x + 20, y + 10) in B
    s = phase_correlation(a, b)
    assert (round(s.dx_px), round(s.dy_px)) == (20, 10)


def test_sim_frames_against_truth_matrix():
    inst = build_sim_instrument(None, clock=VirtualClock(), objective="4x")
    inst.camera.set_mode("half")
    vm = inst.sim
    A = vm.truth_matrix("4x", "half")
    rng = np.random.default_rng(3)
    x0, y0 = 300.0, -200.0
    z = vm.truth_focus_z_um(x0, y0)
    errs = []
    for _ in range(6):
        vm.stage.place_um(x0, y0, z)
        a = inst.camera.snap().image
        d = rng.uniform(-500, 500, 2)
        vm.stage.place_um(x0 + d[0], y0 + d[1], z)
        b = inst.camera.snap().image
        r = register(a, b)
        assert r.ok()
        errs.append(np.hypot(*(r.vector - A @ d)))
    assert max(errs) < 0.15  # px (0.6 µm at 4x half)


def test_prior_resolves_shifts_beyond_half_the_frame():
    a, b = _shifted_pair(260.0, 0.0, shape=(256, 480), seed=5)
    r = register(a, b, prior=(250.0, 5.0))
    assert r.dx_px == pytest.approx(260.0, abs=0.1)


def test_unrelated_images_do_not_agree_or_have_low_quality():
    a, _ = _shifted_pair(0, 0, seed=1)
    b, _ = _shifted_pair(0, 0, seed=2)
    r = register(a, b)
    assert not r.ok()


def test_blank_images_are_not_ok():
    a = np.full((360, 640), 128, np.uint8)
    rng = np.random.default_rng(0)
    a = (a + rng.normal(0, 2, a.shape)).astype(np.uint8)
    b = (np.full((360, 640), 128, np.uint8) + rng.normal(0, 2, a.shape)).astype(np.uint8)
    assert not register(a, b).ok()


def test_bad_input():
    with pytest.raises(RegistrationError, match="differ in size"):
        register(np.zeros((200, 300)), np.zeros((200, 301)))
    with pytest.raises(RegistrationError, match="too small"):
        register(np.zeros((20, 20)), np.zeros((20, 20)))


def test_template_match_alone():
    a, b = _shifted_pair(-12.4, 7.8)
    s = template_match(a, b)
    assert s.dx_px == pytest.approx(-12.4, abs=0.15) and s.dy_px == pytest.approx(7.8, abs=0.15)

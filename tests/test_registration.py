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


def _sparse_field_pair(dx, dy, shape=(720, 1280), seed=4):
    """A sparse section's field: tissue on the left quarter only, the rest glass, both under the optics'
    shading (fixed in the frame, not moving with the content); B has the content moved by (dx, dy) px."""
    h, w = shape
    rng = np.random.default_rng(seed)
    H, W = h + 2 * 400, w + 2 * 400
    texture = cv2.GaussianBlur(rng.uniform(0, 255, (H, W)).astype(np.float32), (0, 0), 2.0)
    texture = (texture - texture.mean()) * 6
    yy, xx = np.mgrid[0:H, 0:W]
    tissue = ((xx - 400) < 0.27 * w).astype(np.float32)  # a section's edge, running down the field
    tissue = cv2.GaussianBlur(tissue, (0, 0), 8.0)
    scene = 200.0 - tissue * (70.0 - texture)  # stained tissue darker than the glass
    vy, vx = np.mgrid[0:h, 0:w]
    shading = 1.0 - 0.25 * (((vx - w / 2) / w) ** 2 + ((vy - h / 2) / h) ** 2)

    def frame(ox, oy):  # the content at scene (X, Y) is at (X − 400 + ox, Y − 400 + oy)
        m = np.float32([[1, 0, 400 - ox], [0, 1, 400 - oy]])
        view = cv2.warpAffine(scene, m, (w, h), flags=cv2.INTER_CUBIC | cv2.WARP_INVERSE_MAP)
        return np.clip(view * shading + rng.normal(0, 1.0, (h, w)), 0, 255).astype(np.uint8)

    return frame(0.0, 0.0), frame(dx, dy)


def test_a_sparse_field_is_registered_where_its_tissue_is():
    """The camera↔stage and backlash moves on a sparse section (bench generalize seed 1, microscope 9, seed 0,
    microscope 19: "only 1 of 4 moves could be measured"): the field's centre is glass, and the template
    placed there matched the shading, fixed in the frame, instead of the tissue. The second opinion is taken
    where the field has detail."""
    dx, dy = -64.3, 240.2
    a, b = _sparse_field_pair(dx, dy)
    central = template_match(a, b, prior=(dx, dy))
    assert np.hypot(central.dx_px - dx, central.dy_px - dy) > 50  # (what the centre said: the shading)
    r = register(a, b, prior=(dx, dy))
    assert r.ok() and r.disagreement_px < 0.2
    assert r.dx_px == pytest.approx(dx, abs=0.1) and r.dy_px == pytest.approx(dy, abs=0.1)
    r = register(a, b)  # without the commanded move as a prior too
    assert r.ok() and np.hypot(r.dx_px - dx, r.dy_px - dy) < 0.1

"""The virtual camera's live stream (`SimCamera.live_frame`): frames rendered smaller for the live view, with
their own noise, while stills and scan tiles stay full size and unchanged."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from retroscope.sim.clock import VirtualClock
from retroscope.sim.config import load_sim_config
from retroscope.sim.microscope import VirtualMicroscope


def vm_with(overrides: dict | None = None) -> VirtualMicroscope:
    return VirtualMicroscope(load_sim_config(None, overrides or {}), clock=VirtualClock())


def glass(vm: VirtualMicroscope) -> None:
    """Stage where the field is clear glass (beyond the section's extent), in focus."""
    x = -(vm.cfg.specimen.extent_mm[0] * 500.0 + 2000.0)
    vm.stage.place_um(x, 0.0, vm.truth_focus_z_um(x, 0.0))


def tissue(vm: VirtualMicroscope) -> None:
    vm.stage.place_um(300.0, -200.0, vm.truth_focus_z_um(300.0, -200.0))


def test_live_frame_is_the_same_exposure_at_a_quarter_of_the_pixels():
    vm = vm_with()
    cam = vm.camera
    assert cam.resolution == (1280, 720)
    vm.clock.sleep(1.0)
    full, live = cam.latest_frame(), cam.live_frame(640)
    assert full.image.shape == (720, 1280, 3) and live.image.shape == (360, 640, 3)
    assert (live.index, live.timestamp_s) == (full.index, full.timestamp_s)
    assert cam.live_frame(500).image.shape == (240, 426, 3)  # the smallest whole reduction that fits: 1/3
    assert cam.live_frame(4000).image.shape == (720, 1280, 3)  # never larger than the frame itself
    cam.set_mode("half")
    vm.clock.sleep(0.1)
    assert cam.live_frame(640).image.shape == (360, 640, 3)  # already small enough: the frame itself
    assert cam.live_frame(640) is cam.latest_frame()


def test_stills_stay_full_size_and_bit_identical_when_the_live_view_runs():
    a, b = vm_with(), vm_with()
    tissue(a)
    tissue(b)
    for k in range(3):
        a.clock.sleep(0.05)
        b.clock.sleep(0.05)
        b.camera.live_frame(640)  # only b serves a live view meanwhile
        fa, fb = a.camera.snap(), b.camera.snap()
        assert fb.image.shape == (720, 1280, 3) and fa.index == fb.index
        assert np.array_equal(fa.image, fb.image)  # same frame, same noise: the live view changed nothing
    still = b.camera.latest_frame()
    b.camera.live_frame(640)
    assert b.camera.latest_frame() is still  # the still's cache is its own


def test_live_frame_shows_the_field_of_the_frame():
    vm = vm_with({"camera": {"noise": False}})
    tissue(vm)
    vm.clock.sleep(0.1)
    full = vm.camera.latest_frame().image.astype(np.float32)
    live = vm.camera.live_frame(640).image.astype(np.float32)
    small = cv2.resize(full, (640, 360), interpolation=cv2.INTER_AREA)
    g = [cv2.cvtColor(im, cv2.COLOR_RGB2GRAY) for im in (small, live)]
    assert np.corrcoef(g[0].ravel(), g[1].ravel())[0, 1] > 0.95  # same place, same orientation and scale
    assert np.abs(small - live).mean() < 6.0  # and the same brightness and colour


def test_live_noise_has_the_sensor_variance_at_its_own_size_and_is_fresh_every_frame():
    vm = vm_with({"optics": {"vignetting_corner": 0.0}})
    clean = vm_with({"optics": {"vignetting_corner": 0.0}, "camera": {"noise": False}})
    glass(vm)
    glass(clean)
    ref = clean.camera.live_frame(640).image.astype(np.float64)
    noises = []
    for _ in range(3):
        vm.clock.sleep(1 / 30)
        noises.append(vm.camera.live_frame(640).image.astype(np.float64) - ref)
    patch = (slice(100, 260), slice(150, 490), 1)
    k = 255.0 / vm.cfg.camera.full_well_e  # DN per electron at gain 1
    expected_sd = np.sqrt(k * ref[patch].mean() + (k * vm.cfg.camera.read_noise_e) ** 2)
    for n in noises:  # the same SD per pixel as a full frame's: the live view is no gentler
        assert n[patch].std() == pytest.approx(expected_sd, rel=0.1)
    flat = [n.reshape(n.shape[0], -1) for n in noises]
    flat = [(n - n.mean()) / n.std() for n in flat]
    for a, b in ((flat[0], flat[1]), (flat[1], flat[2])):  # no noise shared between frames at any shift
        xc = np.fft.irfft2(np.fft.rfft2(a) * np.conj(np.fft.rfft2(b)), s=a.shape) / a.size
        assert np.abs(xc).max() < 0.03


def test_live_noise_is_not_the_frames_own_noise():
    """Seeded apart from the still of the same index (the same seed would repeat its first rows' noise)."""
    vm = vm_with({"optics": {"vignetting_corner": 0.0}})
    clean = vm_with({"optics": {"vignetting_corner": 0.0}, "camera": {"noise": False}})
    glass(vm)
    glass(clean)
    vm.clock.sleep(0.2)
    full = vm.camera.latest_frame().image.astype(np.float64) - clean.camera.latest_frame().image
    live = vm.camera.live_frame(640).image.astype(np.float64) - clean.camera.live_frame(640).image
    head = full.reshape(-1)[:live.size]  # the samples the still drew first, as many as the live frame has
    assert abs(np.corrcoef(head, live.reshape(-1))[0, 1]) < 0.03

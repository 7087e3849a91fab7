"""Focus-stack alignment and fusion on virtual-microscope stacks, judged against the all-in-focus truth."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from skimage.metrics import structural_similarity as ssim

from retroscope.imaging.fusion import align_planes, fuse_stack
from retroscope.sim.clock import VirtualClock
from retroscope.sim.config import load_sim_config
from retroscope.sim.microscope import VirtualMicroscope


def luma(img):
    return cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)


@pytest.fixture(scope="module")
def two_layer_stack():
    """Half-resolution 40x stack through a two-layer section, noise off, flat lamp, no vignetting."""
    cfg = load_sim_config(None, {"specimen": {"layers_um": [-1.5, 1.5]},
                                 "camera": {"noise": False},
                                 "optics": {"vignetting_corner": 0.0, "lamp_rgb": [1.0, 1.0, 1.0]}})
    vm = VirtualMicroscope(cfg, clock=VirtualClock(), objective="40x")
    vm.camera.set_mode("half")
    x, y = 300.0, -200.0
    z0 = vm.truth_focus_z_um(x, y)
    planes = []
    for dz in np.arange(-3.0, 3.01, 0.65):
        vm.stage.place_um(x, y, z0 + dz)
        planes.append(vm.camera.snap().image)
    truth = (vm.truth_render(x, y, mode="half").astype(np.float32) * 0.85).astype(np.uint8)
    return planes, truth


def test_fused_stack_is_sharper_than_any_plane(two_layer_stack):
    planes, truth = two_layer_stack
    best = max(ssim(luma(p), luma(truth), data_range=255) for p in planes)
    fused = fuse_stack(planes)
    score = ssim(luma(fused.image), luma(truth), data_range=255)
    assert score > best + 0.03, (score, best)
    assert score > 0.93
    assert fused.choice.shape == truth.shape[:2]
    assert set(np.unique(fused.choice)) > {0} or len(np.unique(fused.choice)) > 1  # both layers contribute


def test_alignment_recovers_a_known_drift(two_layer_stack):
    planes, _ = two_layer_stack
    h, w = planes[0].shape[:2]
    drift = np.array([0.6, -0.4])  # px per plane, as a parasitic xy drift would do
    moved = []
    for i, p in enumerate(planes):
        d = drift * (i - len(planes) // 2)
        moved.append(cv2.warpAffine(p, np.float64([[1, 0, d[0]], [0, 1, d[1]]]), (w, h),
                                    flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT))
    al = align_planes(moved)
    for i, (dx, dy) in enumerate(al.shifts_px):
        if i in al.unregistered:
            continue
        expect = -drift * (i - len(planes) // 2)
        assert np.hypot(dx - expect[0], dy - expect[1]) < 0.25, (i, (dx, dy), expect)
    assert len(al.unregistered) <= len(planes) // 3


def test_one_plane_is_returned_unchanged(two_layer_stack):
    p = two_layer_stack[0][3]
    assert np.array_equal(fuse_stack([p]).image, p)


def test_bad_stacks_are_refused_with_the_reason():
    a = np.zeros((64, 64, 3), np.uint8)
    with pytest.raises(ValueError, match="at least one plane"):
        fuse_stack([])
    with pytest.raises(ValueError, match=r"planes\[1\]"):
        fuse_stack([a, np.zeros((64, 32, 3), np.uint8)])
    with pytest.raises(ValueError, match="RGB uint8"):
        fuse_stack([np.zeros((64, 64), np.float32)])
    with pytest.raises(ValueError, match="reference"):
        align_planes([a, a], reference=5)

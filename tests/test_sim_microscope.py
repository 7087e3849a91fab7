"""The virtual microscope measured against its own ground truth: optics, sensor, mechanics, determinism."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from skimage.registration import phase_cross_correlation

from conformance import CameraConformance, EndstopConformance, StageConformance
from retroscope.devices.protocols import CameraLockedError
from retroscope.sim.clock import VirtualClock
from retroscope.sim.config import load_sim_config
from retroscope.sim.microscope import VirtualMicroscope

# An ideal instrument for geometry: no lost motion, no move noise, no sensor noise, no vignetting.
IDEAL = {
    "stage": {"parasitic_z_um_per_mm": 0.0,
              **{a: {"backlash_steps": 0, "backlash_jitter_steps": 0, "compliance_steps": 0,
                     "scale_noise_frac": 0.0, "missed_step_prob": 0.0} for a in "xyz"}},
    "camera": {"noise": False},
    "optics": {"vignetting_corner": 0.0},
}


def vm_with(overrides: dict | None = None, objective: str = "4x") -> VirtualMicroscope:
    cfg = load_sim_config(None, overrides or {})
    return VirtualMicroscope(cfg, clock=VirtualClock(), objective=objective)


def luma(img: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(img, cv2.COLOR_RGB2GRAY).astype(np.float64)


def sharpness(img: np.ndarray) -> float:
    """Laplacian variance of the central quarter, lightly smoothed so 8-bit quantisation sets no floor."""
    g = cv2.GaussianBlur(luma(img), (0, 0), 1.0)
    h, w = g.shape
    c = g[h // 4:3 * h // 4, w // 4:3 * w // 4]
    return float(cv2.Laplacian(c, cv2.CV_64F).var())


def tissue_spot(vm: VirtualMicroscope, near=(0.0, 0.0)) -> tuple[float, float]:
    """A stage position whose field is mostly tissue (the specimen point at the centre is −stage)."""
    sp = vm.specimen
    for r in np.arange(0, 5000, 250.0):
        for ang in np.linspace(0, 2 * np.pi, 12, endpoint=False):
            x, y = near[0] + r * np.cos(ang), near[1] + r * np.sin(ang)
            ox, oy = np.meshgrid(np.linspace(-250, 250, 7), np.linspace(-150, 150, 5))
            if sp.tissue_points(-x + ox, -y + oy).mean() > 0.95:
                return float(x), float(y)
    raise AssertionError("no tissue found")


def place_in_focus(vm, x, y, dz=0.0):
    vm.stage.place_um(x, y, vm.truth_focus_z_um(x, y) + dz)


# --- conformance ------------------------------------------------------------------------------------
class TestSimStageConformance(StageConformance):
    @pytest.fixture
    def device(self):
        return vm_with().stage


class TestSimCameraConformance(CameraConformance):
    @pytest.fixture
    def device(self):
        vm = vm_with()
        vm.camera.set_mode("half")
        return vm.camera


class TestSimEndstopConformance(EndstopConformance):
    @pytest.fixture
    def device(self):
        return vm_with().endstop


def test_endstop_triggers_at_its_position():
    vm = vm_with(IDEAL)
    vm.stage.place_um(0, 0, -900.0)
    assert not vm.endstop.triggered("z")
    steps = int(-100.0 / vm.cfg.stage.z.um_per_step)
    vm.stage.move_steps(dz=steps)
    vm.stage.wait_until_idle(60)
    assert vm.endstop.triggered("z")
    with pytest.raises(Exception, match="no endstop on x"):
        vm.endstop.triggered("x")


# --- optics -----------------------------------------------------------------------------------------
@pytest.mark.parametrize("objective, shift_steps", [("4x", (37, 0)), ("4x", (-21, 30)), ("10x", (0, -19)),
                                                     ("40x", (6, -4))])
def test_image_shift_matches_the_matrix(objective, shift_steps):
    """A commanded move of known µm moves the image by A · d (within 0.1 px)."""
    vm = vm_with(IDEAL, objective)
    x, y = tissue_spot(vm)
    place_in_focus(vm, x, y)
    before = vm.camera.snap().image
    dx, dy = shift_steps
    vm.stage.move_steps(dx, dy, 0)
    vm.stage.wait_until_idle(30)
    after = vm.camera.snap().image
    d_um = np.array([dx * vm.cfg.stage.x.um_per_step, dy * vm.cfg.stage.y.um_per_step])
    assert np.allclose(np.array(vm.truth_stage_um()[:2]) - (x, y), d_um, atol=1e-9)
    expected_px = vm.truth_matrix() @ d_um
    shift_rc, _, _ = phase_cross_correlation(luma(after), luma(before), upsample_factor=100,
                                             normalization=None)
    measured_px = shift_rc[::-1]  # (row, col) shift that registers `before` onto `after`, as (dx, dy)
    assert np.linalg.norm(measured_px - expected_px) < 0.1, (measured_px, expected_px)


def test_rotation_and_flips_live_in_the_matrix():
    vm = vm_with({**IDEAL, "optics": {**IDEAL["optics"], "camera_rotation_deg": 30.0, "flip_x": True}})
    a = vm.truth_matrix()
    th = np.radians(30.0)
    expected = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]]) @ np.diag([-1, 1]) / 2.0
    assert np.allclose(a, expected)
    x, y = tissue_spot(vm)
    place_in_focus(vm, x, y)
    before = vm.camera.snap().image
    vm.stage.move_steps(25, 0, 0)
    vm.stage.wait_until_idle(30)
    after = vm.camera.snap().image
    shift_rc, _, _ = phase_cross_correlation(luma(after), luma(before), upsample_factor=100, normalization=None)
    expected_px = a @ np.array([25 * vm.cfg.stage.x.um_per_step, 0.0])
    assert np.linalg.norm(shift_rc[::-1] - expected_px) < 0.1


def test_half_mode_has_twice_the_pixel_size():
    vm = vm_with(IDEAL)
    assert np.allclose(vm.truth_matrix(mode="half"), vm.truth_matrix(mode="full") / 2)
    vm.camera.set_mode("half")
    assert vm.camera.snap().image.shape == (360, 640, 3)


@pytest.mark.parametrize("objective", ["4x", "20x", "40x"])
def test_defocus_blur_grows_monotonically_with_distance_from_focus(objective):
    vm = vm_with(IDEAL, objective)
    x, y = tissue_spot(vm)
    dof = vm.cfg.dof_um(objective)
    z0 = vm.truth_focus_z_um(x, y)
    scores = {}
    for k in range(-6, 7):
        vm.stage.place_um(x, y, z0 + k * dof / 4)
        scores[k] = sharpness(vm.camera.snap().image)
    assert max(scores, key=scores.get) == 0
    for k in range(0, 6):
        assert scores[k + 1] < scores[k], (k, scores)
        assert scores[-k - 1] < scores[-k], (-k, scores)
    assert scores[6] < 0.5 * scores[0] and scores[-6] < 0.5 * scores[0]  # 1.5 DOF off is clearly blurred


def test_focus_follows_tilt_parfocal_and_curvature():
    vm = vm_with(IDEAL)
    fs = vm.cfg.focus_surface
    assert vm.truth_focus_z_um(0, 0, "4x") == pytest.approx(fs.z0_um)
    assert vm.truth_focus_z_um(1000, 0, "4x") == pytest.approx(fs.z0_um + fs.tilt_um_per_mm[0]
                                                              + fs.curvature_um_per_mm2)
    assert vm.truth_focus_z_um(0, 2000, "4x") == pytest.approx(fs.z0_um + 2 * fs.tilt_um_per_mm[1]
                                                              + 4 * fs.curvature_um_per_mm2)
    obj = vm.cfg.optics.objectives["10x"]
    pc = obj.parcentric_um
    assert vm.truth_focus_z_um(pc[0], pc[1], "10x") == pytest.approx(fs.z0_um + obj.parfocal_um)
    # Away from the origin, the rendered image is sharpest at the predicted z (within DOF/8).
    vm.set_objective("20x")
    x, y = tissue_spot(vm, near=(6000.0, -4000.0))
    dof = vm.cfg.dof_um("20x")
    z0 = vm.truth_focus_z_um(x, y)
    ks = np.arange(-4, 5)
    scores = []
    for k in ks:
        vm.stage.place_um(x, y, z0 + k * dof / 8)
        scores.append(sharpness(vm.camera.snap().image))
    assert ks[int(np.argmax(scores))] == 0, scores


def test_tilted_field_is_sharp_where_it_is_in_focus():
    """At 40x the reference tilt moves focus across the field: focusing on the left edge blurs the right."""
    vm = vm_with({**IDEAL, "focus_surface": {"tilt_um_per_mm": [12.0, 0.0], "curvature_um_per_mm2": 0.0}}, "40x")
    x, y = tissue_spot(vm)
    z0 = vm.truth_focus_z_um(x, y)
    upp = vm.cfg.optics.objectives["40x"].um_per_px
    half_width_um = 640 * upp
    # Specimen to the image's right is at slide coordinate u = x - offset: its focus is lower by tilt·offset.
    edge_z = z0 - 12.0 * half_width_um / 1000 * 0.8
    vm.stage.place_um(x, y, edge_z)
    img = luma(vm.camera.snap().image)

    def lap(a):
        return float(cv2.Laplacian(a, cv2.CV_64F).var())

    left, right = img[:, :256], img[:, -256:]
    vm.stage.place_um(x, y, 2 * z0 - edge_z)
    img2 = luma(vm.camera.snap().image)
    assert (lap(right) > lap(left)) != (lap(img2[:, -256:]) > lap(img2[:, :256]))


def test_all_in_focus_truth_matches_the_camera_in_focus():
    vm = vm_with({**IDEAL, "optics": {**IDEAL["optics"], "lamp_rgb": [1.0, 1.0, 1.0]}}, "10x")
    x, y = tissue_spot(vm)
    place_in_focus(vm, x, y)
    frame = vm.camera.snap().image.astype(np.float64)
    truth = vm.truth_render(x, y).astype(np.float64)
    # the camera sees truth · 0.85 (glass fills 85% of the well at the reference exposure); tilt across
    # the field blurs the frame slightly where truth is all in focus, so compare the field centre
    c = (slice(300, 420), slice(560, 720))
    assert np.abs(frame[c] - 0.85 * truth[c]).mean() < 3.0


def test_no_frame_is_rendered_from_more_than_twice_its_pixels():
    vm = vm_with()
    seen = []
    real_region = vm.tiles.region

    def spy(upp, layer, col0, row0, cols, rows, out=None):
        seen.append(cols * rows)
        return real_region(upp, layer, col0, row0, cols, rows, out=out)

    vm.tiles.region = spy
    for mode in ("full", "half"):
        vm.camera.set_mode(mode)
        w, h = vm.camera.resolution
        for obj in vm.cfg.optics.objectives:
            vm.set_objective(obj)
            for dz_dof in (0.0, 3.0, 20.0):
                seen.clear()
                dz = min(dz_dof * vm.cfg.dof_um(obj), 900.0)
                vm.stage.place_um(500, -300, vm.truth_focus_z_um(500, -300) + dz)
                vm.camera.snap()
                assert 0 < max(seen) <= 2 * w * h, (mode, obj, dz_dof, max(seen))


# --- sensor and camera ------------------------------------------------------------------------------
def glass_spot(vm) -> tuple[float, float]:
    """Outside the section (beyond the extent) there is only glass and the odd speck of dust."""
    hx = vm.cfg.specimen.extent_mm[0] * 500.0
    return -(hx + 2000.0), 0.0  # specimen point +hx + 2 mm: glass


def test_exposure_gain_and_white_balance_scale_the_signal():
    vm = vm_with({"camera": {"noise": False}})
    x, y = glass_spot(vm)
    place_in_focus(vm, x, y)
    cam = vm.camera
    cam.set_mode("half")

    def centre_mean():
        img = cam.snap().image.astype(np.float64)
        return img[150:210, 290:350].mean(axis=(0, 1))

    base = centre_mean()
    assert 190 < base[0] < 235  # clear glass near 217 DN in red at the reference settings
    cam.set_settings(exposure_ms=5.0)
    assert centre_mean() == pytest.approx(base / 2, rel=0.02)
    cam.set_settings(exposure_ms=10.0, gain=0.5)
    assert centre_mean() == pytest.approx(base / 2, rel=0.02)
    cam.set_settings(gain=1.0, white_balance=(1.0, 1.0, 0.5))
    got = centre_mean()
    assert got[0] == pytest.approx(base[0], rel=0.01) and got[2] == pytest.approx(base[2] / 2, rel=0.02)
    vm.illumination.set_level(0.25)
    assert centre_mean()[0] == pytest.approx(base[0] / 4, rel=0.03)
    with pytest.raises(ValueError, match="illumination"):
        vm.illumination.set_level(1.5)


def test_vignetting_darkens_the_corners_by_the_configured_share():
    vm = vm_with({"camera": {"noise": False}})
    x, y = glass_spot(vm)
    place_in_focus(vm, x, y)
    img = vm.camera.snap().image.astype(np.float64)[..., 1]
    centre = img[340:380, 620:660].mean()
    corner = img[:6, :6].mean()
    assert corner / centre == pytest.approx(1 - vm.cfg.optics.vignetting_corner, abs=0.02)


def test_noise_has_the_shot_and_read_variance_and_changes_every_frame():
    vm = vm_with({"optics": {"vignetting_corner": 0.0}})
    x, y = glass_spot(vm)
    place_in_focus(vm, x, y)
    a = vm.camera.snap().image.astype(np.float64)
    b = vm.camera.snap().image.astype(np.float64)
    patch = (slice(200, 500), slice(300, 900))
    diff = (a - b)[patch][..., 1]
    mean_dn = (a + b)[patch][..., 1].mean() / 2
    k = 255.0 / vm.cfg.camera.full_well_e  # DN per electron at gain 1
    expected_sd = np.sqrt(k * mean_dn + (k * vm.cfg.camera.read_noise_e) ** 2)
    assert diff.std() / np.sqrt(2) == pytest.approx(expected_sd, rel=0.1)
    c = vm.camera.snap().image.astype(np.float64)
    # consecutive noise patterns are independent
    assert abs(np.corrcoef((a - b)[patch].ravel(), (b - c)[patch].ravel())[0, 1]) < 0.55


def test_noise_of_two_frames_is_uncorrelated_at_every_shift():
    """Each frame's noise is fresh: the cross-correlation of two frames' noise is ≈ 0 at every lag (a shifted
    window of one bank would correlate fully at the lag between the windows)."""
    vm = vm_with({"optics": {"vignetting_corner": 0.0}})
    clean = vm_with({"optics": {"vignetting_corner": 0.0}, "camera": {"noise": False}})
    x, y = glass_spot(vm)
    place_in_focus(vm, x, y)
    place_in_focus(clean, x, y)
    ref = clean.camera.snap().image.astype(np.float64)
    noises = []
    for _ in range(3):
        n = vm.camera.snap().image.astype(np.float64) - ref
        n = n.reshape(n.shape[0], -1)  # rows of interleaved RGB: every lag between channels is a lag here
        n -= n.mean()
        noises.append(n / n.std())
    assert all(0.5 < np.abs(n).mean() < 1.0 for n in noises)  # there is noise to correlate
    for a, b in ((noises[0], noises[1]), (noises[1], noises[2])):
        # circular cross-correlation over every (row, column) lag at once
        xc = np.fft.irfft2(np.fft.rfft2(a) * np.conj(np.fft.rfft2(b)), s=a.shape) / a.size
        assert np.abs(xc).max() < 0.03
    auto = np.fft.irfft2(np.abs(np.fft.rfft2(noises[0])) ** 2, s=noises[0].shape) / noises[0].size
    assert auto[0, 0] == pytest.approx(1.0)  # the same computation does find a perfect match


def test_frames_follow_the_clock():
    vm = vm_with()
    cam = vm.camera
    cam.set_mode("half")
    f1 = cam.snap()
    f2 = cam.snap()
    assert f2.index == f1.index + 1
    assert f2.timestamp_s - f1.timestamp_s == pytest.approx(1 / 30)
    assert cam.latest_frame().index == f2.index  # no time has passed: the same frame
    vm.clock.sleep(0.5)
    f3 = cam.latest_frame()
    assert f3.index == f2.index + 15
    cam.set_settings(exposure_ms=100.0)  # a long exposure slows the stream down
    f4, f5 = cam.snap(), cam.snap()
    assert f5.timestamp_s - f4.timestamp_s == pytest.approx(0.1)
    assert f5.timestamp_s - 0.1 >= f4.timestamp_s  # the exposure of a snap starts after the call


def test_settings_ranges_and_lock():
    cam = vm_with().camera
    with pytest.raises(ValueError, match="white_balance"):
        cam.set_settings(white_balance=(1.0, 0.0, 1.0))
    with pytest.raises(ValueError, match="mode"):
        cam.set_mode("quarter")
    cam.lock("scan-7")
    with pytest.raises(CameraLockedError, match="scan-7"):
        cam.lock("other")
    cam.unlock("other")  # not the owner: no effect
    assert cam.locked_by == "scan-7"
    cam.unlock("scan-7")


def test_motion_blur_while_the_stage_moves():
    vm = vm_with({**IDEAL, "camera": {"noise": False, "motion_blur": True}})
    x, y = tissue_spot(vm)
    place_in_focus(vm, x, y)
    static = vm.camera.snap().image
    vm.stage.move_steps(2000, 0, 0)  # 2 s at 1000 steps/s: 22 µm = 11 px per 10 ms exposure
    moving = vm.camera.snap().image
    assert vm.stage.is_moving()

    def anisotropy(im):  # mean |d/dx| over mean |d/dy|
        g = luma(im)
        return float(np.abs(np.diff(g, axis=1)).mean() / np.abs(np.diff(g, axis=0)).mean())

    assert anisotropy(moving) < 0.6 * anisotropy(static)  # smeared along x, the direction of motion
    vm.stage.stop()


def test_jpeg_round_trip_is_applied_when_asked():
    vm = vm_with({"camera": {"noise": False, "jpeg_quality": 60}})
    x, y = tissue_spot(vm)
    place_in_focus(vm, x, y)
    vm.camera.set_mode("half")
    jpeg = vm.camera.snap().image
    vm.camera.jpeg_quality = 0
    raw = vm.camera.snap().image
    err = np.abs(jpeg.astype(int) - raw.astype(int))
    assert 0.3 < err.mean() < 6.0


# --- determinism ------------------------------------------------------------------------------------
def _session(seed: int) -> list[np.ndarray]:
    vm = vm_with({"seed": seed})
    vm.camera.set_mode("half")
    out = [vm.camera.snap().image]
    vm.stage.move_steps(150, -60, 400)
    vm.stage.wait_until_idle(30)
    out.append(vm.camera.snap().image)
    out.append(np.array(vm.truth_stage_um()))
    return out


def test_same_seed_same_instrument():
    a, b = _session(3), _session(3)
    for u, v in zip(a, b):
        assert np.array_equal(u, v)
    c = _session(4)
    assert not np.array_equal(a[0], c[0])
    assert not np.array_equal(a[2], c[2])


# --- mechanics --------------------------------------------------------------------------------------
NO_MOVE_NOISE = {"stage": {a: {"scale_noise_frac": 0.0, "missed_step_prob": 0.0} for a in "xyz"}}


def _move(vm, **steps):
    vm.stage.move_steps(**steps)
    vm.stage.wait_until_idle(60)


def test_reversal_loses_the_backlash_and_slack_stays_in_band():
    vm = vm_with(NO_MOVE_NOISE)
    cfg = vm.cfg.stage.x
    b, upp = cfg.backlash_steps, cfg.um_per_step
    _move(vm, dx=400)
    assert vm.truth_slack_steps()[0] == pytest.approx(b / 2, abs=0.5)  # fully taken up after a long + move
    lost = []
    for _ in range(12):
        x0 = vm.truth_stage_um()[0]
        _move(vm, dx=-300)
        x1 = vm.truth_stage_um()[0]
        # taken up the other way, within the band of this reversal (width b ± jitter)
        assert vm.truth_slack_steps()[0] == pytest.approx(-b / 2, abs=3 * cfg.backlash_jitter_steps / 2 + 0.5)
        lost.append(300 - (x0 - x1) / upp)
        _move(vm, dx=300)
        lost.append(300 - (vm.truth_stage_um()[0] - x1) / upp)
        assert -b / 2 <= vm.truth_slack_steps()[0] <= b / 2
    lost = np.array(lost)
    # mean lost motion is the band width
    assert lost.mean() == pytest.approx(b, abs=3 * cfg.backlash_jitter_steps / np.sqrt(len(lost)) + 1.5)


@pytest.mark.parametrize("axis", ["x", "y"])
def test_lost_motion_per_reversal_has_the_configured_sd_and_is_independent(axis):
    """Over 2,000 reversals the lost motion's SD is the configured jitter (±15%), not jitter/√2, and one
    reversal's lost motion says nothing about the next one's."""
    vm = vm_with(NO_MOVE_NOISE)
    cfg = getattr(vm.cfg.stage, axis)
    i, d = "xyz".index(axis), 300
    _move(vm, **{"d" + axis: d})
    lost = []
    for k in range(2000):
        sign = -1 if k % 2 == 0 else 1
        p0 = vm.truth_stage_um()[i]
        _move(vm, **{"d" + axis: sign * d})
        lost.append(d - abs(vm.truth_stage_um()[i] - p0) / cfg.um_per_step)
    lost = np.array(lost)
    assert lost.mean() == pytest.approx(cfg.backlash_steps, abs=1.0)
    assert lost.std(ddof=1) == pytest.approx(cfg.backlash_jitter_steps, rel=0.15)
    assert abs(np.corrcoef(lost[:-1], lost[1:])[0, 1]) < 0.1


def test_paper_raw_200_step_forward_error():
    """Paper, Table 2: a raw 200-step X move after a reversal falls short by about 204 µm."""
    errors = []
    for seed in range(8):
        vm = vm_with({"seed": seed})
        _move(vm, dx=-400)
        x0 = vm.truth_stage_um()[0]
        _move(vm, dx=200)
        errors.append(vm.truth_stage_um()[0] - x0 - 200 * vm.cfg.stage.x.um_per_step)
    assert np.median(errors) == pytest.approx(-204.3, abs=25)


def test_compliance_takes_up_the_slack_smoothly():
    vm = vm_with(NO_MOVE_NOISE)
    _move(vm, dy=-300)
    y0 = vm.truth_stage_um()[1]
    positions = []
    for _ in range(20):  # walk through the band in 5-step moves
        _move(vm, dy=5)
        positions.append((vm.truth_stage_um()[1] - y0) / vm.cfg.stage.y.um_per_step)
    gains = np.diff([0.0] + positions)
    # starts flat (inside the band), then creeps up before moving 1:1 - never a jump
    assert gains[0] < 0.5 and gains.max() <= 5.0 + 1e-9
    assert np.all(np.diff(gains) > -1e-9)  # each 5-step move moves at least as much as the one before


def test_missed_steps_and_scale_noise_show_up_over_many_moves():
    vm = vm_with({"stage": {"x": {"missed_step_prob": 0.5, "backlash_steps": 0, "backlash_jitter_steps": 0,
                                  "compliance_steps": 0}}})
    moved = []
    for _ in range(40):
        x0 = vm.truth_stage_um()[0]
        _move(vm, dx=100)
        moved.append((vm.truth_stage_um()[0] - x0) / vm.cfg.stage.x.um_per_step)
    moved = np.array(moved)
    assert vm.stage.position_steps()[0] == 4000  # the counters never know
    assert moved.std() == pytest.approx(2.0, rel=0.5)  # 2% of 100 steps
    assert moved.mean() < 100.0


def test_travel_limit_stops_the_stage_and_the_motor_slips():
    vm = vm_with(NO_MOVE_NOISE)
    vm.stage.place_um(14_000.0, 0, 0)
    _move(vm, dx=2000)  # 4.4 mm more than the 15 mm travel allows
    assert vm.truth_stage_um()[0] == pytest.approx(15_000.0)
    assert vm.stage.position_steps()[0] == int(round(14_000.0 / vm.cfg.stage.x.um_per_step)) + 2000


def test_xy_moves_drift_z_and_hand_moves_are_invisible_to_the_counters():
    vm = vm_with(NO_MOVE_NOISE)
    z0 = vm.truth_stage_um()[2]
    _move(vm, dx=4000)  # 8.9 mm of x travel
    assert abs(vm.truth_stage_um()[2] - z0) == pytest.approx(0.3 * 8.9, rel=0.05)
    counters = vm.stage.position_steps()
    x0 = vm.truth_stage_um()[0]
    vm.stage.move_by_hand(dx_um=-500.0)
    assert vm.stage.position_steps() == counters
    assert vm.truth_stage_um()[0] == pytest.approx(x0 - 500.0)


def test_latest_frame_after_a_hand_move_shows_the_new_view():
    """A hand move between two `latest_frame()` calls in the same frame period: the second shows the new field."""
    vm = vm_with({"camera": {"noise": False}})
    x, y = 300.0, -200.0
    place_in_focus(vm, x, y)
    cam = vm.camera
    before = cam.latest_frame()
    vm.stage.move_by_hand(dx_um=60.0)  # 30 px at 4x, no clock time passes
    after = cam.latest_frame()
    assert after.index == before.index  # the same frame period ...
    assert after.image is not before.image
    shift, _, _ = phase_cross_correlation(luma(before.image), luma(after.image), upsample_factor=4)
    expected = vm.truth_matrix("4x") @ np.array([60.0, 0.0])  # content moves with the stage through A
    assert np.hypot(*(-shift[::-1] - expected)) < 1.0  # ... the view after the move


def test_move_speed_comes_from_the_step_delay():
    vm = vm_with()
    t0 = vm.clock.now()
    _move(vm, dx=1500, dy=300)
    assert vm.clock.now() - t0 == pytest.approx(1500 * 1e-3, rel=0.01)


def test_frames_show_the_stage_where_it_was_when_they_were_exposed():
    """A frame asked for after the move ended still shows the stage at its exposure time."""
    vm = vm_with(IDEAL)
    x, y = tissue_spot(vm)
    place_in_focus(vm, x, y)
    vm.camera.set_mode("half")
    t0 = vm.clock.now()
    vm.stage.move_steps(600, 0, 0)  # 0.6 s
    vm.clock.sleep(0.2)
    mid_true = vm.stage.true_position_um(vm.clock.now())
    vm.stage.wait_until_idle(10)
    assert vm.stage.true_position_um(t0 + 0.2) == pytest.approx(mid_true)
    assert vm.stage.true_position_um(t0 - 1.0)[0] == pytest.approx(x)
    assert vm.stage.true_position_um()[0] == pytest.approx(x + 600 * vm.cfg.stage.x.um_per_step)

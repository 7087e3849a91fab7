"""Position integrity: the live-frame shift, the view-on-overview search, the watcher and re-localization."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from retroscope.imaging.localize import frame_shift, locate, prepare_watch_frame


def _texture(h: int, w: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    base = cv2.GaussianBlur(rng.random((h, w)).astype(np.float32), (0, 0), 2.0)
    coarse = cv2.resize(rng.random((h // 32 + 1, w // 32 + 1)).astype(np.float32), (w, h),
                        interpolation=cv2.INTER_CUBIC)
    g = 120 + 900 * (base - base.mean()) + 60 * (coarse - coarse.mean())
    return np.clip(g, 0, 255).astype(np.float32)


def _rgb(g: np.ndarray) -> np.ndarray:
    u = np.clip(g, 0, 255).astype(np.uint8)
    return np.dstack([u, u, u])


def _view(big: np.ndarray, centre: tuple[float, float], m_view_to_big: np.ndarray, size=(640, 360)) -> np.ndarray:
    """What a camera sees: view px → big px through `m`, the view's centre at `centre` (big px)."""
    w, h = size
    c_in = np.array([(w - 1) / 2, (h - 1) / 2])
    aff = np.hstack([m_view_to_big, (np.array(centre) - m_view_to_big @ c_in)[:, None]]).astype(np.float32)
    return cv2.warpAffine(big, aff, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                          borderMode=cv2.BORDER_REFLECT)


def test_frame_shift_measures_motion_and_ignores_the_lamp():
    big = _texture(500, 800, 1)
    a = _view(big, (400.0, 250.0), np.eye(2))
    b = _view(big, (400.0 - 7.3, 250.0 + 4.1), np.eye(2))  # the stage moved: content moves by (+7.3, −4.1)
    sh = frame_shift(prepare_watch_frame(_rgb(a)), prepare_watch_frame(_rgb(b)))
    assert (sh.dx_px, sh.dy_px) == pytest.approx((7.3, -4.1), abs=1.0) and sh.similarity > 0.8
    dim = frame_shift(prepare_watch_frame(_rgb(a)), prepare_watch_frame(_rgb(0.8 * a + 10)))
    assert dim.magnitude_px < 0.5 and dim.similarity > 0.9
    other = frame_shift(prepare_watch_frame(_rgb(a)), prepare_watch_frame(_rgb(_view(_texture(500, 800, 9),
                                                                                         (400.0, 250.0), np.eye(2)))))
    assert other.similarity < 0.25


@pytest.mark.parametrize("scale,rot_deg", [(1.0, 0.0), (0.4, 0.8)])
def test_locate_finds_the_view_to_subpixel(scale, rot_deg):
    ov = _texture(1500, 2400, 2)
    r = math.radians(rot_deg)
    m = scale * np.array([[math.cos(r), -math.sin(r)], [math.sin(r), math.cos(r)]])  # view px → overview px
    centre = (1333.37, 702.61)
    view = _rgb(_view(ov, centre, m))
    k = 4
    coarse = cv2.resize(ov, (ov.shape[1] // k, ov.shape[0] // k), interpolation=cv2.INTER_AREA)

    def window(x0, y0, w, h):
        out = np.full((h, w), 128.0, np.float32)
        xs, ys = max(0, x0), max(0, y0)
        xe, ye = min(ov.shape[1], x0 + w), min(ov.shape[0], y0 + h)
        out[ys - y0:ye - y0, xs - x0:xe - x0] = ov[ys:ye, xs:xe]
        return out

    loc = locate(view, m, coarse, k, window)
    assert loc.found, loc.reason
    assert math.hypot(loc.x_px - centre[0], loc.y_px - centre[1]) < 0.3, (loc.x_px, loc.y_px)
    # a view of somewhere else, and blank glass: not found, with the best score
    lost = locate(_rgb(_view(_texture(1500, 2400, 7), centre, m)), m, coarse, k, window)
    assert not lost.found and lost.score < 0.5 and lost.reason
    blank = locate(np.full((360, 640, 3), 230, np.uint8), m, coarse, k, window)
    assert not blank.found and "nothing to match" in blank.reason


# --- on the virtual microscope ---------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    """4x, half mode, virtual clock; a 3×3 overview scan over tissue; profiles from the simulator's truth."""
    from retroscope.bench.relocalize import _profiles, overview_scan
    from retroscope.instrument import build_sim_instrument
    from retroscope.motion import Motion
    from retroscope.sim.clock import VirtualClock
    from retroscope.sim.config import load_sim_config

    cfg = load_sim_config(None)
    clock = VirtualClock()
    inst = build_sim_instrument(cfg, clock, "4x")
    inst.camera.set_mode("half")
    vm = inst.sim
    stage, objs = _profiles(cfg, vm)
    for o in objs.values():  # the profiles for the camera mode in use
        o.matrix = {"half": vm.truth_matrix(o.name, "half").tolist()}
        o.um_per_px = {"half": 2 * cfg.optics.objectives[o.name].um_per_px}
    centre = (-2600.0, 700.0)
    vm.stage.place_um(centre[0] - 3000, centre[1] - 2000, vm.truth_focus_z_um(*centre))
    motion = Motion(inst.stage, stage, camera=inst.camera, objective=objs["4x"])
    ov, offset = overview_scan(inst, motion, objs, tmp_path_factory.mktemp("ov"), 3, 3, centre, mode="half")
    return inst, motion, objs, ov, offset, centre


def test_watcher_flags_a_hand_move_and_not_the_stages_own(rig):
    from retroscope.acquisition.watch import MotionWatcher

    inst, motion, objs, ov, offset, centre = rig
    vm, clock = inst.sim, inst.clock
    events = []
    w = MotionWatcher(inst.camera, inst.stage, clock, events.append,
                      context=lambda: (vm.objective, inst.camera.mode.name, inst.camera.settings.exposure_ms))

    def watch(seconds):
        for _ in range(int(seconds / 0.25)):
            clock.sleep(0.25)
            w.step()

    motion.move_to_um(x_um=centre[0], y_um=centre[1])
    watch(2.0)
    assert w.state == "watching"
    motion.move_by_um(150.0, -80.0)  # its own moves, focus too: no alarm
    watch(1.0)
    motion.move_by_um(dz_um=20.0)
    watch(1.0)
    inst.camera.set_settings(exposure_ms=inst.camera.settings.exposure_ms * 1.3)
    watch(1.0)
    vm.illumination.set_level(0.85)
    watch(1.0)
    vm.illumination.set_level(1.0)
    assert events == [] and w.state == "watching"
    vm.stage.move_by_hand(40.0, 0.0)  # 10 px at 4x half: above the 4 px threshold
    watch(1.0)
    assert len(events) == 1 and "moved by" in events[0].reason and w.state == "alarm"


def _relocalize_after_hand_move(rig, tmp_path, start_from_centre, hand_um):
    """From centre + start, a hand move, then the relocalize job on the rig's overview; returns its info."""
    from retroscope.acquisition import JobRunner
    import retroscope.acquisition.relocalize  # noqa: F401  (registers "relocalize")
    from retroscope.motion import ProfileStore

    inst, motion, objs, ov, offset, centre = rig
    store = ProfileStore(tmp_path)
    for o in objs.values():
        store.save_objective(o)
    inst.motion = motion
    if not motion.position_verified:  # left so by a test before
        motion.confirm_position()
    motion.move_to_um(x_um=centre[0] + start_from_centre[0], y_um=centre[1] + start_from_centre[1])
    inst.sim.stage.move_by_hand(*hand_um)
    motion.manual_motion("test")
    with JobRunner(inst) as r:
        return r.wait(r.submit("relocalize", {"overview": str(ov.folder), "config_dir": str(tmp_path)}))


def test_relocalize_job_recovers_a_hand_move_and_refuses_nowhere(rig, tmp_path):
    from retroscope.acquisition import JobRunner, JobState

    inst, motion, objs, ov, offset, centre = rig
    vm = inst.sim
    info = _relocalize_after_hand_move(rig, tmp_path, (300.0, -200.0), (-700.0, 450.0))
    assert info.state == JobState.completed, info.error
    tx, ty, _ = vm.stage.true_position_um()
    got = motion.position_um()
    assert motion.position_verified
    assert math.hypot(got[0] - (tx - offset[0]), got[1] - (ty - offset[1])) < 2.0
    assert info.result["found"] and info.result["score"] > 0.5
    # off the overview: not found, the position left unverified
    vm.stage.move_by_hand(6000.0, 0.0)
    motion.manual_motion("test")
    with JobRunner(inst) as r:
        info = r.wait(r.submit("relocalize", {"overview": str(ov.folder), "config_dir": str(tmp_path)}))
    assert info.state == JobState.failed and "not found" in info.error and "NCC" in info.error
    assert not motion.position_verified
    vm.stage.move_by_hand(-6000.0, 0.0)  # back over the overview for the tests after (the rig is shared)


@pytest.mark.parametrize("hand_um", [(-700.0, 450.0), (520.0, -380.0)])
def test_the_first_move_after_a_relocalize_lands(rig, tmp_path, hand_um):
    # a hand move leaves the slack anywhere in its band: a move planned on a forgotten slack missed by
    # 82-181 µm (half the backlash on each axis). Relocalize takes the slack up before it looks and hands the
    # motion layer the position and the slack it took up: both are checked against the simulator's truth, then
    # a short move against the last direction on both axes (a reversal: the move the fault missed) must land
    # within the stage's own reversal jitter (SD 11 µm in x, 19 µm in y on the reference). The forgotten slack
    # misses this move by 115-142 µm. (A 1 mm move, as this test made before, adds the stage's 2 % length noise,
    # SD ~25 µm per axis: 21.8 / 38.2 / 52.1 µm measured were that noise, not the hand-off.)
    from retroscope.acquisition import JobState

    inst, motion, objs, ov, offset, centre = rig
    vm = inst.sim
    info = _relocalize_after_hand_move(rig, tmp_path, (-200.0, 150.0), hand_um)
    assert info.state == JobState.completed, info.error
    assert motion.slack_known["x"] and motion.slack_known["y"]
    here = motion.position_um()
    tx, ty, _ = vm.stage.true_position_um()
    assert math.hypot(tx - offset[0] - here[0], ty - offset[1] - here[1]) < 2.0  # the position handed over
    true_slack = vm.truth_slack_steps()
    for i, a in enumerate("xy"):  # the slack handed over: where the take-up left it, within the reversal jitter
        jitter = getattr(vm.cfg.stage, a).backlash_jitter_steps
        assert abs(motion.slack_steps()[a] - true_slack[i]) <= 3 * jitter, (a, motion.slack_steps(), true_slack)
    target = (here[0] + 120.0, here[1] + 90.0)  # against the return move's direction on both axes
    motion.move_to_um(x_um=target[0], y_um=target[1], mode="slack_state")
    tx, ty, _ = vm.stage.true_position_um()
    miss = math.hypot(tx - offset[0] - target[0], ty - offset[1] - target[1])
    print(f"first move after relocalize misses by {miss:.1f} µm")
    assert miss < 50.0, miss


def test_watcher_sees_a_move_from_glass_onto_tissue(rig):
    from retroscope.acquisition.watch import MotionWatcher

    inst, motion, objs, ov, offset, centre = rig
    vm, clock = inst.sim, inst.clock
    events = []
    w = MotionWatcher(inst.camera, inst.stage, clock, events.append)
    vm.stage.place_um(11500.0, 8500.0, vm.truth_focus_z_um(11500.0, 8500.0))  # empty glass beyond the specimen
    for _ in range(8):
        clock.sleep(0.25)
        w.step()
    assert events == []  # glass (a little dust to see)
    vm.stage.move_by_hand(centre[0] - 11500.0, centre[1] - 8500.0)
    for _ in range(4):
        clock.sleep(0.25)
        w.step()
    assert len(events) == 1

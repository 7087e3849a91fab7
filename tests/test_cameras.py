"""Camera backends: OpenCV with a video file as its source (the code path of /dev/videoN), picamera2 and
gphoto2 behind fakes of the calls they rely on. Each passes the shared Camera conformance."""

from __future__ import annotations

import sys
import time
import types

import cv2
import numpy as np
import pytest

from conformance import CameraConformance
from retroscope.devices.cameras.dslr import DslrCamera, nearest_choice, shutter_ms
from retroscope.devices.cameras.opencv import OpenCVCamera
from retroscope.devices.cameras.pi_camera import PiCamera
from retroscope.devices.protocols import CameraMode, DeviceError
from video_source import FPS, H, W, write_video



@pytest.fixture(scope="module")
def video(tmp_path_factory):
    path = tmp_path_factory.mktemp("video") / "source.avi"
    write_video(path, 90)
    return path


def opencv_camera(source, **kw) -> OpenCVCamera:
    kw.setdefault("reconnect_min_s", 0.05)
    kw.setdefault("reconnect_max_s", 0.2)
    return OpenCVCamera(source, [CameraMode("full", W, H, FPS)], **kw).start()


class TestOpenCVConformance(CameraConformance):
    @pytest.fixture
    def device(self, video):
        cam = opencv_camera(str(video))
        cam.wait_first_frame(5.0)
        yield cam
        cam.close()


def test_opencv_frames_are_rgb_paced_and_counted(video):
    cam = opencv_camera(str(video))
    try:
        cam.wait_first_frame(5.0)
        a = cam.snap()
        # the red square (BGR in the file) is red in RGB: channel 0 high, channel 2 low
        square = a.image[12:18][a.image[12:18, :, 0] > 150]
        assert len(square) > 0 and square[:, 2].max() < 80
        t0 = time.monotonic()
        frames = [cam.snap() for _ in range(6)]
        dt = time.monotonic() - t0
        assert [f.index for f in frames] == sorted({f.index for f in frames})
        assert dt > 5 / FPS * 0.8  # a file is read at the mode's fps, not as fast as it decodes
        assert cam.health.state == "ok" and cam.health.frames >= 7
        assert cam.controls == {"white_balance": False, "exposure_ms": False, "gain": False}
        cam.set_settings(exposure_ms=10.0)
        cam.snap()
        assert cam.controls["exposure_ms"] is False  # a file has no exposure control: kept, reported not applied
    finally:
        cam.close()
    assert cam.health.state == "closed"


def test_opencv_white_balance_multiplies_channels(video):
    cam = opencv_camera(str(video))
    try:
        g0 = cam.snap().image[60:, 100:, 1].mean()
        cam.set_settings(white_balance=(1.0, 0.5, 1.0))
        g1 = cam.snap().image[60:, 100:, 1].mean()
        assert g1 == pytest.approx(g0 * 0.5, rel=0.05)
    finally:
        cam.close()


def test_opencv_lost_and_back(tmp_path):
    """The source ends (a capture device unplugged): lost, reported, reconnected with backoff, back."""
    src = tmp_path / "short.avi"
    write_video(src, 8)
    events = []
    cam = opencv_camera(str(src))
    try:
        cam.wait_first_frame(5.0)
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline and len(events) < 4:
            st = cam.health.state
            if not events or events[-1] != st:
                events.append(st)
            time.sleep(0.005)
        assert events[:3] == ["ok", "lost", "ok"], events
        assert cam.health.reconnects >= 1
        last = cam.latest_frame()
        assert cam.snap().index > last.index  # frames flow again after the reconnect
    finally:
        cam.close()


def test_opencv_missing_device_names_it(tmp_path, caplog):
    cam = opencv_camera(str(tmp_path / "video7"))
    try:
        with pytest.raises(DeviceError, match="video7: not found"):
            cam.wait_first_frame(0.5)
        assert cam.health.state == "lost"
        assert "video7: not found" in cam.health.message
        with pytest.raises(DeviceError, match="no fresh frame"):
            cam.snap_timeout_s = 0.3
            cam.snap()
        # the file appears (the camera is plugged in): the reconnect picks it up
        write_video(tmp_path / "tmp.avi", 30)
        (tmp_path / "tmp.avi").rename(tmp_path / "video7")
        cam.wait_first_frame(5.0)
        assert cam.health.state == "ok"
    finally:
        cam.close()


def test_opencv_wrong_size_is_reported(video):
    cam = OpenCVCamera(str(video), [CameraMode("full", 320, 240, FPS)], reconnect_min_s=0.05,
                       reconnect_max_s=0.1).start()
    try:
        with pytest.raises(DeviceError, match=r"160×120 frames but mode 'full' is 320×240"):
            cam.wait_first_frame(0.5)
    finally:
        cam.close()


def test_opencv_mode_switch(tmp_path):
    big = tmp_path / "big.avi"
    write_video(big, 60, w=W, h=H)
    cam = OpenCVCamera(str(big), [CameraMode("full", W, H, FPS), CameraMode("other", W, H, 15.0)],
                       reconnect_min_s=0.05).start()
    try:
        cam.wait_first_frame(5.0)
        cam.set_mode("other")
        assert cam.mode.name == "other"
        assert cam.snap().meta["mode"] == "other"
        with pytest.raises(ValueError, match="not one of"):
            cam.set_mode("nope")
    finally:
        cam.close()


# --- picamera2 ----------------------------------------------------------------------------------------------

class FakeRequest:
    def __init__(self, cam, bgr, meta):
        self.cam, self.bgr, self.meta, self.released = cam, bgr, meta, False

    def make_array(self, name):
        assert name == "main" and not self.released
        return self.bgr

    def get_metadata(self):
        return dict(self.meta)

    def release(self):
        assert not self.released
        self.released = True
        self.cam.outstanding -= 1


class FakePicamera2:
    """libcamera's RGB888 is B, G, R in memory; frames at the configured FrameRate; at most buffer_count
    requests held at once (the real one stalls when they are not released)."""

    cameras = [{"Model": "imx477", "Num": 0, "Location": 2}]
    instances: list = []
    fail_after: int | None = None

    @classmethod
    def global_camera_info(cls):
        return list(cls.cameras)

    def __init__(self, camera_num=0):
        assert camera_num < len(self.cameras)
        self.config = None
        self.controls: dict = {"AeEnable": True}
        self.started = self.closed = False
        self.outstanding = 0
        self.frames = 0
        self.t_next = None
        FakePicamera2.instances.append(self)

    def create_video_configuration(self, main=None, controls=None, buffer_count=6):
        return {"main": dict(main), "controls": dict(controls or {}), "buffer_count": buffer_count}

    def configure(self, config):
        assert not self.started
        assert config["main"]["format"] == "RGB888"
        self.config = config

    def start(self):
        assert self.config is not None
        self.started = True
        self.t_next = time.monotonic()

    def set_controls(self, controls):
        assert set(controls) <= {"AeEnable", "ExposureTime", "AnalogueGain", "ColourGains", "AwbEnable"}
        self.controls.update(controls)

    def capture_request(self, wait=None):
        assert self.started and wait is False
        return ("job", self.frames)

    def wait(self, job, timeout=None):
        if self.fail_after is not None and self.frames >= self.fail_after:
            time.sleep(timeout)
            raise TimeoutError("no frame")
        assert self.outstanding < self.config["buffer_count"]
        period = 1.0 / self.config["controls"]["FrameRate"]
        delay = self.t_next - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        self.t_next = max(self.t_next + period, time.monotonic())
        w, h = self.config["main"]["size"]
        bgr = np.zeros((h, w, 3), np.uint8)
        bgr[:, :, 0] = 200  # blue in memory
        bgr[:, :, 2] = 10 + self.frames % 100
        self.frames += 1
        self.outstanding += 1
        exp = self.controls.get("ExposureTime", 10000)
        return FakeRequest(self, bgr, {"SensorTimestamp": time.monotonic_ns(), "ExposureTime": exp,
                                       "AnalogueGain": self.controls.get("AnalogueGain", 1.0)})

    def stop(self):
        self.started = False

    def close(self):
        self.closed = True


@pytest.fixture
def fake_picamera2(monkeypatch):
    mod = types.ModuleType("picamera2")
    mod.Picamera2 = FakePicamera2
    FakePicamera2.instances = []
    FakePicamera2.fail_after = None
    monkeypatch.setitem(sys.modules, "picamera2", mod)
    return FakePicamera2


def pi_camera(**kw):
    return PiCamera(0, [CameraMode("full", 64, 48, 60.0)], reconnect_min_s=0.05, reconnect_max_s=0.1,
                    lost_after_s=0.2, **kw).start()


class TestPiCameraConformance(CameraConformance):
    @pytest.fixture
    def device(self, fake_picamera2):
        cam = pi_camera()
        cam.wait_first_frame(5.0)
        yield cam
        cam.close()


def test_picamera_bgr_becomes_rgb_and_controls_apply(fake_picamera2):
    cam = pi_camera()
    try:
        f = cam.snap()
        assert f.image[0, 0, 2] == 200 and f.image[0, 0, 0] < 120  # blue stays blue
        fake = fake_picamera2.instances[-1]
        assert fake.controls == {"AeEnable": True}  # automatic until an exposure is asked for
        cam.set_settings(exposure_ms=12.5, gain=4.0)
        cam.snap()
        assert fake.controls["AeEnable"] is False
        assert fake.controls["ExposureTime"] == 12500 and fake.controls["AnalogueGain"] == 4.0
        assert cam.last_metadata["ExposureTime"] == 12500
        assert fake.outstanding == 0  # every request went back to libcamera
    finally:
        cam.close()
    assert fake_picamera2.instances[-1].closed


def test_picamera_lost_and_back(fake_picamera2):
    fake_picamera2.fail_after = 5
    cam = pi_camera()
    try:
        cam.wait_first_frame(5.0)
        deadline = time.monotonic() + 3
        while cam.health.state != "lost" and time.monotonic() < deadline:
            time.sleep(0.01)
        assert cam.health.state == "lost" and "no frame" in cam.health.message
        fake_picamera2.fail_after = None  # frames again (the reopened camera)
        deadline = time.monotonic() + 3
        while cam.health.state != "ok" and time.monotonic() < deadline:
            time.sleep(0.01)
        assert cam.health.state == "ok" and cam.health.reconnects == 1
        assert len(fake_picamera2.instances) >= 2  # closed and opened again
    finally:
        cam.close()


def test_picamera_missing_camera(fake_picamera2, monkeypatch):
    monkeypatch.setattr(FakePicamera2, "cameras", [])
    cam = pi_camera()
    try:
        with pytest.raises(DeviceError, match="no Pi camera 0"):
            cam.wait_first_frame(0.3)
    finally:
        cam.close()


def test_picamera_not_installed(monkeypatch):
    monkeypatch.setitem(sys.modules, "picamera2", None)
    cam = pi_camera()
    try:
        with pytest.raises(DeviceError, match="python3-picamera2"):
            cam.wait_first_frame(0.3)
    finally:
        cam.close()


# --- gphoto2 ------------------------------------------------------------------------------------------------

class GPhoto2Error(Exception):
    def __init__(self, code):
        super().__init__(f"[{code}] {'Unknown model' if code == -105 else 'I/O problem'}")
        self.code = code


class Widget:
    def __init__(self, name, value=None, choices=()):
        self.name, self.value, self.choices, self.children = name, value, list(choices), {}

    def get_child_by_name(self, name):
        if name not in self.children:
            raise GPhoto2Error(-2)
        return self.children[name]

    def get_choices(self):
        yield from self.choices

    def set_value(self, v):
        if self.choices and v not in self.choices:
            raise GPhoto2Error(-2)
        self.value = v


class FakeGphotoCamera:
    """A DSLR: a card with files, shutter and ISO settings, a JPEG per capture whose brightness follows them."""

    connected = True
    size = (120, 80)
    taken: list = []

    @staticmethod
    def autodetect():
        return [("Canon EOS 600D", "usb:001,004")] if FakeGphotoCamera.connected else []

    def __init__(self):
        self.inited = False
        self.card: dict[tuple[str, str], bytes] = {}
        self.settings = {"shutterspeed": "1/60", "iso": "100"}
        self.n = 0

    def _check(self):
        if not self.inited:
            raise GPhoto2Error(-1)
        if not FakeGphotoCamera.connected:
            raise GPhoto2Error(-7)

    def init(self):
        if not FakeGphotoCamera.connected:
            raise GPhoto2Error(-105)
        self.inited = True

    def exit(self):
        self.inited = False

    def get_config(self):
        self._check()
        root = Widget("main")
        root.children["shutterspeed"] = Widget("shutterspeed", self.settings["shutterspeed"],
                                               ["30", "2", "1", "0.5", "1/4", "1/15", "1/60", "1/125", "1/250",
                                                "1/1000", "bulb"])
        root.children["iso"] = Widget("iso", self.settings["iso"], ["Auto", "100", "200", "400", "800", "1600"])
        return root

    def set_config(self, config):
        self._check()
        for k in self.settings:
            self.settings[k] = config.children[k].value

    def capture(self, kind):
        self._check()
        assert kind == 0
        self.n += 1
        exposure = float(__import__("fractions").Fraction(self.settings["shutterspeed"]))
        level = min(255, int(4000 * exposure * int(self.settings["iso"]) / 100))
        img = np.full((self.size[1], self.size[0], 3), (0, 0, level), np.uint8)  # BGR: red
        ok, buf = cv2.imencode(".jpg", img)
        name = f"IMG_{self.n:04d}.JPG"
        self.card[("/store_00010001/DCIM/100CANON", name)] = buf.tobytes()
        FakeGphotoCamera.taken.append(dict(self.settings))
        return types.SimpleNamespace(folder="/store_00010001/DCIM/100CANON", name=name)

    def file_get(self, folder, name, kind):
        self._check()
        data = self.card[(folder, name)]
        return types.SimpleNamespace(get_data_and_size=lambda: memoryview(data))

    def file_delete(self, folder, name):
        self._check()
        del self.card[(folder, name)]


@pytest.fixture
def fake_gphoto2(monkeypatch):
    mod = types.ModuleType("gphoto2")
    mod.Camera = FakeGphotoCamera
    mod.GPhoto2Error = GPhoto2Error
    mod.GP_CAPTURE_IMAGE = 0
    mod.GP_FILE_TYPE_NORMAL = 1
    mod.GP_ERROR_MODEL_NOT_FOUND = -105
    FakeGphotoCamera.connected = True
    FakeGphotoCamera.taken = []
    monkeypatch.setitem(sys.modules, "gphoto2", mod)
    return mod


class TestDslrConformance(CameraConformance):
    @pytest.fixture
    def device(self, fake_gphoto2):
        cam = DslrCamera(CameraMode("still", 120, 80, 0.5)).open()
        yield cam
        cam.close()


def test_dslr_settings_pick_the_nearest_choices(fake_gphoto2):
    cam = DslrCamera(CameraMode("still", 120, 80, 0.5)).open()
    cam.set_settings(exposure_ms=7.0, gain=4.0)  # 1/125 s is 8 ms, ISO 400
    f = cam.snap()
    assert FakeGphotoCamera.taken[-1] == {"shutterspeed": "1/125", "iso": "400"}
    assert f.meta["shutterspeed"] == "1/125" and f.image[0, 0, 0] > 100  # red (BGR JPEG → RGB)
    cam.set_settings(exposure_ms=2100.0, gain=1.0)
    cam.snap()
    assert FakeGphotoCamera.taken[-1] == {"shutterspeed": "2", "iso": "100"}
    assert cam._cam.card == {}  # downloaded stills are deleted from the card by default
    cam.close()


def test_dslr_unplugged_then_back(fake_gphoto2):
    cam = DslrCamera(CameraMode("still", 120, 80, 0.5)).open()
    cam.snap()
    FakeGphotoCamera.connected = False
    with pytest.raises(DeviceError, match="DSLR"):
        cam.snap()
    assert cam.health.state == "lost"
    FakeGphotoCamera.connected = True
    f = cam.snap()
    assert cam.health.state == "ok" and cam.health.reconnects == 1 and f.index == 2


def test_dslr_missing_and_wrong_size(fake_gphoto2):
    FakeGphotoCamera.connected = False
    with pytest.raises(DeviceError, match="no camera found by gphoto2"):
        DslrCamera(CameraMode("still", 120, 80, 0.5)).open()
    FakeGphotoCamera.connected = True
    cam = DslrCamera(CameraMode("still", 6000, 4000, 0.5)).open()
    with pytest.raises(DeviceError, match=r"120×80 but \[stills\] says 6000×4000"):
        cam.snap()


def test_shutter_parsing():
    assert shutter_ms("1/125") == pytest.approx(8.0)
    assert shutter_ms("30") == 30000 and shutter_ms("0.5") == 500 and shutter_ms("2s") == 2000
    assert shutter_ms("bulb") is None
    assert nearest_choice(["1/60", "1/125", "bulb"], 9.0, shutter_ms) == "1/125"


def test_snapshot_job_takes_a_dslr_still_beside_the_live_view(fake_gphoto2, tmp_path):
    """`snapshot` with camera "stills": the DSLR's full-resolution frame is stored with the stills mode's
    µm/px, while the live camera keeps streaming."""
    from retroscope.acquisition import JobRunner
    from retroscope.instrument import build_sim_instrument
    from retroscope.sim.clock import VirtualClock
    from retroscope.storage.ometiff import read_ome_tiff

    inst = build_sim_instrument(clock=VirtualClock())
    try:
        with JobRunner(inst, clock=inst.clock) as runner:
            info = runner.wait(runner.submit("snapshot", {"camera": "stills", "out": str(tmp_path / "a.png")}),
                               timeout_s=30)
            assert info.state.value == "failed" and "no stills camera is configured" in info.message
            inst.stills = DslrCamera(CameraMode("still", 120, 80, 0.5)).open()
            info = runner.wait(runner.submit("snapshot", {"camera": "stills", "store": {
                "library": str(tmp_path / "lib"), "um_per_px": 0.37}}), timeout_s=30)
            assert info.state.value == "completed", info.message
            assert (info.result["width"], info.result["height"]) == (120, 80)
            assert inst.stills.locked_by is None  # the job's lock was released
            img, meta = read_ome_tiff(info.result["ome_path"])
            assert img.shape == (1, 80, 120, 3)
            assert meta.ome.images[0].pixels.physical_size_x == pytest.approx(0.37)
            live = runner.wait(runner.submit("snapshot", {"out": str(tmp_path / "live.png")}), timeout_s=30)
            assert live.result["width"] == inst.camera.resolution[0]
    finally:
        if inst.stills is not None:
            inst.stills.close()
        inst.close()

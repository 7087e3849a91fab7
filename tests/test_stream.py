"""The live view's producer (`server/stream.FrameBroadcaster`): the camera's live stream, taken only when a
client waits, sent at the size it was taken with the camera mode's full frame size beside it; the focus meter
from that live frame; `snapshot.jpg` a full-resolution still."""

from __future__ import annotations

import os
import sys
import threading
import time

import cv2
import numpy as np
import pytest
from fastapi.testclient import TestClient

from retroscope.devices.protocols import CameraMode, CameraSettings, Frame
from retroscope.server import build_runtime, create_app
from retroscope.server.stream import LIVE_VIEW_WIDTH_PX, FrameBroadcaster
from retroscope.sim.clock import RealClock
from retroscope.sim.config import load_sim_config
from retroscope.sim.microscope import VirtualMicroscope


def decode(jpeg: bytes) -> np.ndarray:
    img = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
    assert img is not None
    return img


def detail(img: np.ndarray) -> float:
    """Laplacian variance of the grey image: fine structure (and noise) per pixel."""
    return float(cv2.Laplacian(cv2.cvtColor(img, cv2.COLOR_BGR2GRAY).astype(np.float64), cv2.CV_64F).var())


class SpyCamera:
    """The virtual camera, counting what the live view asks of it."""

    def __init__(self, cam) -> None:
        self.cam = cam
        self.live_widths: list[int] = []
        self.live_shapes: list[tuple] = []

    def live_frame(self, max_width: int) -> Frame:
        f = self.cam.live_frame(max_width)
        self.live_widths.append(max_width)
        self.live_shapes.append(f.image.shape)
        return f

    def __getattr__(self, name):
        return getattr(self.cam, name)


@pytest.fixture
def vm():
    vm = VirtualMicroscope(load_sim_config(None), clock=RealClock())
    vm.stage.place_um(300.0, -200.0, vm.truth_focus_z_um(300.0, -200.0))
    return vm


def test_live_view_is_taken_small_and_sent_small_with_the_full_frame_size(vm):
    cam = SpyCamera(vm.camera)
    fb = FrameBroadcaster(cam, vm.clock)
    try:
        f = fb.latest(timeout_s=60)
        g = fb.latest(f.index, timeout_s=60)
    finally:
        fb.close()
    assert cam.live_widths and set(cam.live_widths) == {LIVE_VIEW_WIDTH_PX}
    assert set(cam.live_shapes) == {(360, 640, 3)}  # 1280×720 taken at a quarter of the pixels
    for jf in (f, g):
        assert (jf.width, jf.height) == (640, 360) and decode(jf.jpeg).shape == (360, 640, 3)  # never scaled up
        assert (jf.full_width, jf.full_height) == (1280, 720)  # what the UI maps taps and µm/px through
    assert g.index > f.index


def test_snapshot_is_a_full_resolution_still(vm):
    fb = FrameBroadcaster(vm.camera, vm.clock)
    try:
        live = fb.latest(timeout_s=60)
        still = fb.snapshot()
    finally:
        fb.close()
    a, b = decode(live.jpeg), decode(still.jpeg)
    assert a.shape == (360, 640, 3) and b.shape == (720, 1280, 3)
    assert (still.width, still.height) == (still.full_width, still.full_height) == (1280, 720)
    up = cv2.resize(a, (1280, 720), interpolation=cv2.INTER_LINEAR)
    assert detail(b) > 2 * detail(up)  # rendered at full resolution, not scaled up from the live view's


def test_no_frame_is_taken_while_no_client_waits(vm):
    cam = SpyCamera(vm.camera)
    fb = FrameBroadcaster(cam, vm.clock)
    assert cam.live_widths == [LIVE_VIEW_WIDTH_PX]  # warmed at start-up: the first viewer's frame comes at once
    cam.live_widths.clear()
    try:
        fb.add_viewer()  # connected, but (say) busy sending: it asks for nothing
        time.sleep(0.6)
        assert cam.live_widths == [] and fb.frames_encoded == 0
        fb.latest(timeout_s=60)
        assert fb.frames_encoded >= 1 and len(cam.live_widths) >= 1
        fb.remove_viewer()
    finally:
        fb.close()


class NiceSpyCamera(SpyCamera):
    """Notes the nice value of the thread that takes each live frame."""

    def __init__(self, cam) -> None:
        super().__init__(cam)
        self.nices: list[int] = []

    def live_frame(self, max_width: int) -> Frame:
        self.nices.append(os.getpriority(os.PRIO_PROCESS, threading.get_native_id()))
        return super().live_frame(max_width)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="per-thread nice values are Linux's")
def test_the_producer_is_not_niced_below_the_server(vm):
    # a niced producer holding the GIL on a busy machine stalls every thread of the server (retroscope.priority)
    cam = NiceSpyCamera(vm.camera)
    fb = FrameBroadcaster(cam, vm.clock)
    try:
        fb.latest(timeout_s=60)
    finally:
        fb.close()
    assert len(cam.nices) >= 2  # warmed here, then taken on the producer thread
    assert set(cam.nices) == {os.getpriority(os.PRIO_PROCESS, threading.get_native_id())}


class PlainCamera:
    """A camera without a live stream of its own: 320×240 frames, a new one on every ask."""

    def __init__(self) -> None:
        self.mode = CameraMode("only", 320, 240, 30.0)
        self.resolution = (320, 240)
        self.settings = CameraSettings(exposure_ms=10.0, gain=1.0)
        self.n = 0

    def latest_frame(self) -> Frame:
        self.n += 1
        img = np.random.default_rng(self.n).integers(0, 255, (240, 320, 3), dtype=np.uint8)
        return Frame(img, time.monotonic(), self.n)


def test_a_camera_without_a_live_stream_streams_its_frames():
    fb = FrameBroadcaster(PlainCamera())
    try:
        f = fb.latest(timeout_s=30)
    finally:
        fb.close()
    assert (f.width, f.height) == (320, 240) and decode(f.jpeg).shape == (240, 320, 3)


def test_snapshot_route_serves_the_full_resolution_still(tmp_path):
    rt = build_runtime(sim=True, sim_speed=50, config_dir=tmp_path / "cfg", data_dir=tmp_path / "data")
    try:
        with TestClient(create_app(rt), headers={"X-Client-Id": "tester"}) as c:
            r = c.get("/api/v1/camera/snapshot.jpg")
            assert r.status_code == 200, r.text
            assert decode(r.content).shape == (720, 1280, 3)
            assert int(r.headers["x-frame-index"]) >= 0
        assert rt.stream.frames_encoded == 0  # a still wakes no live view
    finally:
        rt.close()


def test_focus_meter_scores_the_live_frame_not_a_full_one(vm):
    """The focus meter's score is the live view's frame (already rendered while someone watches), never a full
    frame per poll; in focus scores higher than out of focus at that size."""
    cam = SpyCamera(vm.camera)
    fb = FrameBroadcaster(cam, vm.clock)
    try:
        fb.latest(timeout_s=60)
        calls = {"n": 0}
        full = vm.camera.latest_frame

        def counting_latest_frame():
            calls["n"] += 1
            return full()
        cam.latest_frame = counting_latest_frame  # the spy's own attribute: a full frame asked is counted
        inf = fb.focus()
        x, y, z = vm.truth_stage_um()
        vm.stage.place_um(x, y, z + 60.0)
        time.sleep(0.1)  # a newer frame (the state changed: the live stream renders it afresh)
        off = fb.focus()
    finally:
        fb.close()
    assert calls["n"] == 0  # no full frame rendered for the meter
    assert inf["width"] == off["width"] == 640
    assert inf["score"] > 1.5 * off["score"], (inf, off)


def test_the_next_frame_is_taken_ahead_once_and_only_once(vm):
    """Once a client took the newest frame the producer takes the next one when it is due, before that client
    asks (on a loaded machine the hand-over costs a scheduler wait); a frame nobody took is never followed."""
    cam = SpyCamera(vm.camera)
    fb = FrameBroadcaster(cam, vm.clock)
    try:
        fb.add_viewer()
        first = fb.latest(timeout_s=60)
        t_end = time.monotonic() + 30
        while fb.frames_encoded < 2 and time.monotonic() < t_end:
            time.sleep(0.02)
        assert fb.frames_encoded == 2  # the next one, unasked
        time.sleep(0.5)  # 15 camera periods: nobody took the second, so no third
        assert fb.frames_encoded == 2
        second = fb.latest(first.index, timeout_s=60)
        assert second.index > first.index
        fb.remove_viewer()
    finally:
        fb.close()

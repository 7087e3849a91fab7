"""The instrument server's API on the virtual microscope behind the Sangaboard emulator and the real serial driver.

One runtime (RealClock speed 50) for the module; each test leaves the stage idle and no job running.
"""

from __future__ import annotations

import json
import math
import threading
import time

import httpx
import pytest
from serve_process import free_port
from fastapi.testclient import TestClient

from retroscope.server import build_runtime, create_app

STATUS_KEYS = {"mode", "stage", "objective", "job", "lease", "camera"}  # camera: its health (issue 8)
STAGE_KEYS = {"x_um", "y_um", "z_um", "x_steps", "y_steps", "z_steps", "moving", "position_verified"}
STAGE_ADDED = {"unverified_reason", "motors_released", "watch", "link", "estop"}  # fields added to the contract's (link, estop: issue 16)


@pytest.fixture(scope="module")
def rt(tmp_path_factory):
    d = tmp_path_factory.mktemp("server")
    runtime = build_runtime(sim=True, sim_speed=50, config_dir=d / "cfg", data_dir=d / "data", stream_fps=10)
    yield runtime
    runtime.close()


@pytest.fixture(scope="module")
def client(rt):
    with TestClient(create_app(rt), headers={"X-Client-Id": "tester"}) as c:
        yield c


@pytest.fixture(autouse=True)
def _idle(rt):
    yield
    rt.control.emergency_stop()
    if rt.leases.lease is not None:
        rt.leases.release(rt.leases.lease["client"])
    rt.inst.stage.wait_until_idle(5)


def wait_job(client, job_id, timeout_s=60):
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        j = client.get(f"/api/v1/jobs/{job_id}").json()
        if j["state"] in ("completed", "failed", "cancelled"):
            return j
        time.sleep(0.05)
    raise AssertionError(f"job {job_id} still {j['state']} after {timeout_s} s")


def wait_idle(client, timeout_s=10):
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        st = client.get("/api/v1/status").json()["stage"]
        if not st["moving"]:
            return st
        time.sleep(0.05)
    raise AssertionError("stage still moving")


def test_status_has_exactly_the_contract_shape(client):
    st = client.get("/api/v1/status").json()
    assert set(st) == STATUS_KEYS
    assert set(st["stage"]) == STAGE_KEYS | STAGE_ADDED
    assert st["mode"] == "sim" and st["objective"] == "4x" and st["job"] is None and st["lease"] is None
    assert st["stage"]["position_verified"] is True
    assert st["camera"]["state"] == "ok" and st["camera"]["frames"] >= 0
    assert client.get("/openapi.json").status_code == 200


def test_relative_and_absolute_moves_reach_the_stage(client):
    t0 = client.get("/api/v1/sim/truth").json()["stage_um"]
    r = client.post("/api/v1/stage/move", json={"x_um": 300, "y_um": -200, "relative": True})
    assert r.status_code == 200, r.text
    st = wait_idle(client)
    t1 = client.get("/api/v1/sim/truth").json()["stage_um"]
    assert st["x_steps"] > 0 and st["y_steps"] < 0
    assert t1["x"] - t0["x"] > 150 and t1["y"] - t0["y"] < -100  # the stage really moved (backlash aside)
    r = client.post("/api/v1/stage/move", json={"x_um": 0, "y_um": 0, "relative": False})
    assert r.status_code == 200, r.text
    st = wait_idle(client)
    assert abs(st["x_um"]) < 3 and abs(st["y_um"]) < 4


def test_sim_frames_say_where_each_frame_truly_was(client):
    """/sim/frames (scoring only): each frame's true stage position, by the frame's timestamp."""
    r = client.post("/api/v1/stage/move", json={"x_um": 150, "y_um": 90, "relative": True})
    assert r.status_code == 200, r.text
    wait_idle(client)
    t = client.get("/api/v1/sim/truth").json()["stage_um"]
    deadline = time.monotonic() + 20
    while True:
        frames = client.get("/api/v1/sim/frames").json()["frames"]
        last = frames[-1]["stage_um"] if frames else None
        if last is not None and abs(last["x"] - t["x"]) < 1e-6 and abs(last["y"] - t["y"]) < 1e-6:
            break
        assert time.monotonic() < deadline, (last, t)
        time.sleep(0.1)
    stamps = [f["timestamp_s"] for f in frames]
    assert stamps == sorted(stamps)
    later = client.get("/api/v1/sim/frames", params={"since_s": stamps[-1]}).json()["frames"]
    assert later and all(f["timestamp_s"] >= stamps[-1] for f in later)


@pytest.mark.parametrize("body,field", [
    ({"x_um": "far"}, "x_um"),
    ({"x_um": 1e9}, "x_um"),
    ({"x_um": 10, "speed": 3}, "speed"),
    ({"x_um": 10, "compensation": "magic"}, "compensation"),
    ({}, "x_um"),
])
def test_bad_moves_are_4xx_naming_the_field(client, body, field):
    r = client.post("/api/v1/stage/move", json=body)
    assert r.status_code == 422, r.text
    assert field in r.json()["detail"] and r.json()["field"] == field


def test_malformed_json_and_unknown_kind_are_4xx(client):
    r = client.post("/api/v1/stage/move", content=b"{nope", headers={"Content-Type": "application/json"})
    assert r.status_code == 422 and "detail" in r.json()
    r = client.post("/api/v1/jobs", json={"kind": "teleport", "params": {}})
    assert r.status_code == 422 and r.json()["field"] == "kind" and "snapshot" in r.json()["detail"]
    r = client.post("/api/v1/jobs", json={"kind": "stack", "params": {"planes": 1}})
    assert r.status_code == 422 and "planes" in r.json()["detail"]
    assert client.get("/api/v1/jobs/doesnotexist").status_code == 404


def test_soft_limit_move_is_refused_not_clamped(client):
    r = client.post("/api/v1/stage/move", json={"x_um": 50000, "relative": False})
    assert r.status_code == 422 and "soft limit" in r.json()["detail"]


def test_jog_dead_man_expires_without_renewal(client, rt):
    r = client.post("/api/v1/stage/jog", json={"vx_um_s": 800, "vy_um_s": 0, "vz_um_s": 0})
    assert r.status_code == 200
    x0 = client.get("/api/v1/status").json()["stage"]["x_steps"]
    time.sleep(1.2)  # never renewed: expires 0.5 s after, the chunk in flight ends it
    assert rt.control.jogger.velocity_um_s == (0.0, 0.0, 0.0)
    st = wait_idle(client)
    x1 = st["x_steps"]
    time.sleep(0.4)
    assert client.get("/api/v1/status").json()["stage"]["x_steps"] == x1  # stopped for good
    assert x1 > x0 or x0 > 0


def test_renewed_jog_keeps_moving(client):
    x0 = client.get("/api/v1/status").json()["stage"]["x_steps"]
    for _ in range(8):
        client.post("/api/v1/stage/jog", json={"vx_um_s": 1000})
        time.sleep(0.15)
    x_mid = client.get("/api/v1/status").json()["stage"]["x_steps"]
    client.post("/api/v1/stage/jog", json={"vx_um_s": 0})
    assert x_mid - x0 > 100  # ≈ 1.2 s × 1000 µm/s ÷ 2.2 µm/step, backlash and chunking aside


def test_snapshot_job_over_events_and_in_the_gallery(client):
    with client.websocket_connect("/api/v1/events?client=tester") as ws:
        assert json.loads(ws.receive_text())["type"] == "hello"
        r = client.post("/api/v1/jobs", json={"kind": "snapshot", "params": {}})
        assert r.status_code == 201 and set(r.json()) >= {"id", "state"}
        job_id = r.json()["id"]
        seen, added = [], None
        t_end = time.monotonic() + 30
        while time.monotonic() < t_end and added is None:
            ev = json.loads(ws.receive_text())
            if ev["type"] == "job" and ev["id"] == job_id:
                seen.append((ev["event"], ev["state"], ev["progress"]))
            if ev["type"] == "capture_added":
                added = ev["id"]
    assert ("state", "running", 0.0) in seen and any(s == "completed" for _, s, _ in seen)
    j = client.get(f"/api/v1/jobs/{job_id}").json()
    assert {"id", "kind", "state", "progress", "message", "result", "error"} <= set(j)
    assert j["state"] == "completed" and j["result"]["capture_ids"] == [added]
    caps = client.get("/api/v1/captures").json()
    assert caps["total"] >= 1 and any(c["id"] == added and c["type"] == "snapshot" for c in caps["items"])
    prev = client.get(f"/api/v1/captures/{added}/preview.jpg")
    assert prev.status_code == 200 and prev.content[:2] == b"\xff\xd8"
    assert client.get(f"/api/v1/captures/{added}/file").status_code == 200
    assert client.get("/api/v1/captures/nope").status_code == 404


def test_jog_over_the_socket_stops_when_the_socket_closes(client, rt):
    with client.websocket_connect("/api/v1/events?client=wsjogger") as ws:
        ws.receive_text()
        ws.send_text(json.dumps({"type": "jog", "vx_um_s": -600}))
        time.sleep(0.15)
        assert rt.control.jogger.velocity_um_s[0] == -600
    t_end = time.monotonic() + 2
    while rt.control.jogger.velocity_um_s != (0.0, 0.0, 0.0) and time.monotonic() < t_end:
        time.sleep(0.02)
    assert rt.control.jogger.velocity_um_s == (0.0, 0.0, 0.0)


def test_manual_moves_409_while_a_job_runs_and_estop_cancels_all(client, rt):
    a = client.post("/api/v1/jobs", json={"kind": "stack", "params": {"planes": 30}}).json()["id"]
    b = client.post("/api/v1/jobs", json={"kind": "snapshot", "params": {}}).json()["id"]
    t_end = time.monotonic() + 20
    while client.get(f"/api/v1/jobs/{a}").json()["state"] == "pending" and time.monotonic() < t_end:
        time.sleep(0.02)
    r = client.post("/api/v1/stage/move", json={"x_um": 10})
    assert r.status_code == 409 and a in r.json()["detail"]
    assert client.get("/api/v1/status").json()["job"]["id"] == a
    r = client.post("/api/v1/stage/stop")
    assert r.status_code == 200 and set(r.json()["cancelled"]) == {a, b}
    assert wait_job(client, a)["state"] == "cancelled"
    assert wait_job(client, b)["state"] == "cancelled"
    assert not rt.inst.stage.is_moving()
    assert client.post("/api/v1/stage/move", json={"x_um": 10}).status_code == 200


def test_lease_holder_only_moves(client):
    r = client.post("/api/v1/lease", json={"name": "bench pi"})
    assert r.status_code == 200 and r.json()["lease"]["client"] == r.json()["client"]  # its public id
    other = TestClient(client.app, headers={"X-Client-Id": "intruder"})  # another client: no secret of the holder's
    r = other.post("/api/v1/stage/move", json={"x_um": 5})
    assert r.status_code == 409 and "bench pi" in r.json()["detail"]
    assert other.post("/api/v1/lease", json={}).status_code == 409
    r = other.post("/api/v1/lease", json={"take_over": True})
    assert r.status_code == 200 and r.json()["lease"]["name"] == "intruder"
    assert client.post("/api/v1/stage/move", json={"x_um": 5}).status_code == 409
    assert client.get("/api/v1/status").json()["lease"]["client"] == r.json()["client"]


def test_objectives_and_camera_settings(client):
    obj = client.get("/api/v1/objectives").json()
    assert obj["active"] == "4x" and {"4x", "40x"} <= {o["name"] for o in obj["items"]}
    assert math.isclose(next(o for o in obj["items"] if o["name"] == "4x")["dof_um"], 55.0, rel_tol=1e-6)
    assert client.post("/api/v1/objectives/active", json={"name": "10x"}).status_code == 200
    assert client.get("/api/v1/status").json()["objective"] == "10x"
    r = client.post("/api/v1/objectives/active", json={"name": "1000x"})
    assert r.status_code == 404 and "1000x" in r.json()["detail"]
    r = client.put("/api/v1/objectives/10x", json={"na": 7})
    assert r.status_code == 422 and r.json()["field"] == "na"
    r = client.put("/api/v1/objectives/10x", json={"parfocal_um": 3.5})
    assert r.status_code == 200
    assert next(o for o in r.json()["items"] if o["name"] == "10x")["parfocal_um"] == 3.5
    client.post("/api/v1/objectives/active", json={"name": "4x"})
    cam = client.get("/api/v1/camera/settings").json()
    assert cam["width"] == 1280 and cam["um_per_px"] > 0
    r = client.put("/api/v1/camera/settings", json={"exposure_ms": -5})
    assert r.status_code == 422 and "exposure_ms" in r.json()["detail"]
    r = client.put("/api/v1/camera/settings", json={"gain": 2.0})
    assert r.status_code == 200 and r.json()["gain"] == 2.0


def test_sim_truth_shape(client):
    t = client.get("/api/v1/sim/truth").json()
    assert set(t) == {"stage_um", "slack_steps", "focus_z_um", "config"}
    assert set(t["stage_um"]) == set(t["slack_steps"]) == {"x", "y", "z"}


def test_mjpeg_stream_over_real_uvicorn_carries_timestamps(rt):
    import uvicorn

    port = free_port()
    server = uvicorn.Server(uvicorn.Config(create_app(rt), host="127.0.0.1", port=port, log_level="warning",
                                           timeout_graceful_shutdown=1))
    th = threading.Thread(target=server.run, daemon=True)
    th.start()
    try:
        t_end = time.monotonic() + 20
        while not server.started and time.monotonic() < t_end:
            time.sleep(0.05)
        base = f"http://127.0.0.1:{port}"
        assert httpx.get(base + "/api/v1/status", timeout=10).status_code == 200
        parts, buf = [], b""
        with httpx.stream("GET", base + "/api/v1/camera/stream.mjpg", timeout=20) as r:
            assert r.headers["content-type"].startswith("multipart/x-mixed-replace")
            for chunk in r.iter_bytes():
                buf += chunk
                while True:
                    i = buf.find(b"\r\n\r\n")
                    if i < 0:
                        break
                    head = dict(line.split(": ", 1) for line in buf[:i].decode().split("\r\n")[1:])
                    n = int(head["Content-Length"])
                    if len(buf) < i + 4 + n + 2:
                        break
                    assert buf[i + 4:i + 6] == b"\xff\xd8"
                    parts.append((float(head["X-Timestamp"]), int(head["X-Frame-Index"]), time.time()))
                    buf = buf[i + 4 + n + 2:]
                if len(parts) >= 4:
                    break
        idx = [p[1] for p in parts]
        assert idx == sorted(idx) and len(set(idx)) == len(idx)
        for ts, _, got in parts:
            assert 0 <= got - ts < 5.0  # capture timestamps are on the wall clock, and recent
        snap = httpx.get(base + "/api/v1/camera/snapshot.jpg", timeout=20)
        assert snap.status_code == 200 and snap.content[:2] == b"\xff\xd8" and "x-timestamp" in snap.headers
    finally:
        server.should_exit = True
        th.join(10)


def test_record_job_stores_an_h264_video_while_the_stage_stays_free(client, rt, tmp_path):
    from retroscope.storage.video import probe_mp4

    r = client.post("/api/v1/jobs", json={"kind": "record", "params": {"duration_s": 1.5, "fps": 10,
                                                                        "max_width": 640}})
    assert r.status_code == 201, r.text
    jid = r.json()["id"]
    t_end = time.monotonic() + 10
    while client.get(f"/api/v1/jobs/{jid}").json()["progress"] <= 0 and time.monotonic() < t_end:
        time.sleep(0.05)
    # recording only reads the camera: a manual move goes through meanwhile
    mv = client.post("/api/v1/stage/move", json={"x_um": 50, "relative": True})
    assert mv.status_code == 200, mv.text
    j = wait_job(client, jid, 30)
    assert j["state"] == "completed", j
    res = j["result"]
    # every slot of 1/10 s is a frame or, where the recorder fell behind (a loaded machine), left empty
    assert res["frames"] + res["dropped"] == 15 and res["duration_s"] == pytest.approx(1.5)
    assert res["frames"] >= 5 and res["capture_ids"] == [res["capture_id"]]
    cap = client.get(f"/api/v1/captures/{res['capture_id']}").json()
    assert cap["type"] == "video" and cap["params"]["frames"] == res["frames"]
    assert cap["params"]["duration_s"] == pytest.approx(1.5)
    body = client.get(f"/api/v1/captures/{res['capture_id']}/file")
    assert body.status_code == 200 and body.headers["content-type"] == "video/mp4"
    f = tmp_path / "v.mp4"
    f.write_bytes(body.content)
    info = probe_mp4(f)
    w, h = rt.inst.camera.resolution
    assert info["codec"] == "h264" and info["frames"] == res["frames"] and info["fps"] == 10
    assert info["duration_s"] == pytest.approx(1.5, abs=0.01)  # plays as long as it was recorded
    assert (info["width"], info["height"]) == (640, round(h * 640 / w) // 2 * 2)
    prev = client.get(f"/api/v1/captures/{res['capture_id']}/preview.jpg?size=160")
    assert prev.status_code == 200 and prev.headers["content-type"] == "image/jpeg"


def test_cancelled_recording_keeps_nothing(client, rt):
    before = client.get("/api/v1/captures?type=video").json()["total"]
    jid = client.post("/api/v1/jobs", json={"kind": "record", "params": {"duration_s": 30}}).json()["id"]
    t_end = time.monotonic() + 10
    while client.get(f"/api/v1/jobs/{jid}").json()["progress"] <= 0 and time.monotonic() < t_end:
        time.sleep(0.05)
    client.delete(f"/api/v1/jobs/{jid}")
    assert wait_job(client, jid, 10)["state"] == "cancelled"
    assert client.get("/api/v1/captures?type=video").json()["total"] == before
    assert not list((rt.library_root / "captures").glob(".recording*"))


@pytest.mark.parametrize("params,field", [({"duration_s": 0}, "params.duration_s"),
                                          ({"duration_s": 5000}, "params.duration_s"),
                                          ({"fps": 100}, "params.fps")])
def test_bad_record_params_name_the_field(client, params, field):
    r = client.post("/api/v1/jobs", json={"kind": "record", "params": params})
    assert r.status_code == 422 and r.json()["field"] == field, r.text


def _decode_jpeg(content: bytes):
    import cv2
    import numpy as np

    return cv2.cvtColor(cv2.imdecode(np.frombuffer(content, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)


@pytest.mark.parametrize("pyramid", [True, False])
def test_tiles_of_a_capture_come_from_its_levels(client, rt, pyramid):
    import numpy as np

    yy, xx = np.mgrid[0:1500, 0:2100]
    img = np.stack([(xx // 7) % 256, (yy // 5) % 256, ((xx + yy) // 11) % 256], axis=-1).astype(np.uint8)
    rec = rt.library.save_snapshot(img, um_per_px=1.5, capture_type="scan", pyramid=pyramid)
    info = client.get(f"/api/v1/captures/{rec.id}/tiles").json()
    t = info["tile_size"]
    assert t == (512 if pyramid else 256) and info["um_per_px"] == 1.5
    lv = info["levels"]
    assert (lv[0]["width"], lv[0]["height"]) == (2100, 1500) and lv[1]["width"] == 1050
    assert max(lv[-1]["width"], lv[-1]["height"]) <= t
    # a full-resolution tile equals the image there (JPEG: within its loss); the edge tile is cropped
    r = client.get(f"/api/v1/captures/{rec.id}/tiles/0/1_2.jpg")
    assert r.status_code == 200 and r.headers["content-type"] == "image/jpeg"
    tile = _decode_jpeg(r.content)
    want = img[2 * t:3 * t, t:2 * t]
    assert tile.shape == want.shape
    assert np.abs(tile.astype(int) - want).mean() < 6
    last = lv[0]["cols"] - 1, lv[0]["rows"] - 1
    edge = _decode_jpeg(client.get(f"/api/v1/captures/{rec.id}/tiles/0/{last[0]}_{last[1]}.jpg").content)
    assert edge.shape[:2] == (1500 - last[1] * t, 2100 - last[0] * t)
    # level 1 is the image halved
    half = _decode_jpeg(client.get(f"/api/v1/captures/{rec.id}/tiles/1/0_0.jpg").content)
    assert half.shape[:2] == (min(t, 750), min(t, 1050))
    for bad in (f"{len(lv)}/0_0", f"0/{lv[0]['cols']}_0", f"0/0_{lv[0]['rows']}"):
        r = client.get(f"/api/v1/captures/{rec.id}/tiles/{bad}.jpg")
        assert r.status_code == 404 and r.json()["field"] in ("level", "col_row"), (bad, r.text)
    assert client.get(f"/api/v1/captures/{rec.id}/tiles/0/a_b.jpg").status_code == 422
    assert client.get("/api/v1/captures/nope/tiles/0/0_0.jpg").status_code == 404


def test_patch_slide_metadata_and_tags_then_filter_by_them(client, rt):
    import numpy as np

    a = rt.library.save_snapshot(np.zeros((32, 48, 3), np.uint8), um_per_px=1.0)
    b = rt.library.save_snapshot(np.zeros((32, 48, 3), np.uint8), um_per_px=1.0)
    r = client.patch(f"/api/v1/captures/{a.id}", json={
        "tags": ["teaching", "liver"], "slide": {"slide_id": "PATH-2024-17 A1", "specimen": "liver",
                                                  "stain": "H&E", "notes": "portal triad, centre"}})
    assert r.status_code == 200, r.text
    c = r.json()
    assert c["tags"] == ["teaching", "liver"]
    assert c["slide"] == {"slide_id": "PATH-2024-17 A1", "specimen": "liver", "stain": "H&E", "operator": None,
                          "notes": "portal triad, centre"}
    # only the slide fields given change; "" clears one
    c = client.patch(f"/api/v1/captures/{a.id}", json={"slide": {"stain": "PAS", "notes": ""}}).json()
    assert c["slide"]["stain"] == "PAS" and c["slide"]["notes"] is None and c["slide"]["specimen"] == "liver"
    assert c["tags"] == ["teaching", "liver"]
    client.patch(f"/api/v1/captures/{b.id}", json={"slide": {"specimen": "kidney", "stain": "PAS"}, "name": "glom"})
    ids = lambda q: {i["id"] for i in client.get("/api/v1/captures?page_size=500&" + q).json()["items"]}  # noqa
    assert ids("specimen=liver") == {a.id} and ids("stain=PAS") >= {a.id, b.id}
    assert ids("tag=teaching&tag=liver") == {a.id} and ids("text=2024-17") == {a.id} and ids("text=kidney") == {b.id}
    assert client.get(f"/api/v1/captures/{b.id}").json()["name"] == "glom"
    for body, field in [({"slide": {"stain": "x" * 201}}, "slide.stain"), ({"slide": {"colour": "red"}}, "slide.colour"),
                        ({"tags": [""]}, "tags"), ({}, "tags"), ({"name": ""}, "name")]:
        r = client.patch(f"/api/v1/captures/{a.id}", json=body)
        assert r.status_code == 422 and r.json()["field"] == field, (body, r.text)
    assert client.patch("/api/v1/captures/nope", json={"tags": []}).status_code == 404


def test_motion_settings_change_the_stage_profile(client, rt):
    st = client.get("/api/v1/motion/settings").json()
    assert st["compensation"] == "slack_state" and st["step_delay_settable"] is True
    assert st["axes"]["x"]["um_per_step"] > 0 and st["limits"]["z_min_um"] is not None
    old_limits = st["limits"]
    try:
        r = client.put("/api/v1/motion/settings", json={"compensation": "sign", "limits": {"x_um": [-500, 500]},
                                                        "step_delay_us": 1500})
        assert r.status_code == 200, r.text
        got = r.json()
        assert got["compensation"] == "sign" and got["limits"]["x_um"] == [-500, 500]
        assert got["limits"]["y_um"] == old_limits["y_um"]  # untouched
        assert got["step_delay_us"] == 1500  # as the board (emulator) reports it back
        assert rt.store.load_stage().motion.compensation == "sign"  # saved in the profile
        # the new soft limit is in force at once, refused not clamped
        r = client.post("/api/v1/stage/move", json={"x_um": 800, "relative": False})
        assert r.status_code == 422 and "soft limit" in r.json()["detail"]
        for body, field in [({"limits": {"x_um": [5, -5]}}, "limits.x_um"), ({"compensation": "magic"}, "compensation"),
                            ({"step_delay_us": 10}, "step_delay_us"), ({"tolerance_um": -1}, "tolerance_um"),
                            ({"speed": 3}, "speed"), ({}, "body")]:
            r = client.put("/api/v1/motion/settings", json=body)
            assert r.status_code == 422 and r.json()["field"] == field, (body, r.text)
    finally:
        client.put("/api/v1/motion/settings", json={"compensation": "slack_state", "step_delay_us": 1000,
                                                    "limits": {"x_um": old_limits["x_um"]}})


def test_storage_and_server_info(client, rt):
    s = client.get("/api/v1/storage").json()
    assert s["data_dir"] == str(rt.data_dir) and 0 < s["free_bytes"] <= s["total_bytes"]
    info = client.get("/api/v1/server").json()
    assert info["token_required"] is False and info["token"] is None


def _to_tissue_in_focus(client, rt, near=(3000.0, 1800.0)):
    """Relative moves (allowed also while the position is unverified) to a field that is all tissue (found from
    the simulator's specimen), then to its true focus: earlier tests may leave the stage on glass or far out of
    focus (an emergency stop in the middle of a stack or an autofocus)."""
    from retroscope.bench.relocalize import _tissue_centre

    cx, cy = _tissue_centre(rt.inst.sim, near)
    wait_idle(client)
    t = client.get("/api/v1/sim/truth").json()["stage_um"]
    r = client.post("/api/v1/stage/move", json={"x_um": cx - t["x"], "y_um": cy - t["y"], "relative": True})
    assert r.status_code == 200, r.text
    _wait_true_stage(client, lambda t: math.hypot(t["stage_um"]["x"] - cx, t["stage_um"]["y"] - cy) < 400,
                     f"the stage did not reach the tissue at ({cx}, {cy})")
    # z in steps of the server's µm/step, which is nominal until calibrated (off by several %): a long way to
    # focus lands short or long of it, and a second move (shorter, so its error is smaller) brings it within 5 µm
    for _ in range(4):
        t = client.get("/api/v1/sim/truth").json()
        z = t["focus_z_um"]
        if abs(t["stage_um"]["z"] - z) < 5:
            break
        r = client.post("/api/v1/stage/move", json={"z_um": z - t["stage_um"]["z"], "relative": True})
        assert r.status_code == 200, r.text
        _wait_true_stage(client, lambda t: True, "the z move did not end")
    t = client.get("/api/v1/sim/truth").json()
    assert abs(t["stage_um"]["z"] - t["focus_z_um"]) < 5, f"the stage did not reach focus z: {t}"


def _wait_true_stage(client, arrived, what, timeout_s=30.0):
    # a move is answered before the stage starts: wait until the simulator's truth says it got there and stopped
    t_end = time.monotonic() + timeout_s
    while True:
        t = client.get("/api/v1/sim/truth").json()
        if arrived(t) and not client.get("/api/v1/status").json()["stage"]["moving"]:
            return
        assert time.monotonic() < t_end, f"{what}: {t['stage_um']}"
        time.sleep(0.05)


def test_calibration_job_result_numbers_and_report_plots(client, rt):
    # stage scale measures with the camera↔stage matrix: store the one the server uses (the sim's nominal)
    rt.store.save_objective(rt.objective_profile("4x"))
    try:
        _stage_scale_report(client, rt)
    finally:
        rt.store.objective_path("4x").unlink()


def _stage_scale_report(client, rt):
    _to_tissue_in_focus(client, rt, near=(6000.0, 4000.0))
    r = client.post("/api/v1/jobs", json={"kind": "calibrate.stage_scale",
                                          "params": {"n": 3, "max_n": 3, "steps": 120, "write_profile": False}})
    assert r.status_code == 201, r.text
    j = wait_job(client, r.json()["id"], 120)
    assert j["state"] == "completed", j["error"]
    res = j["result"]
    assert set(res["x"]) == {"um_per_step", "sd", "n"} and 2 <= res["x"]["n"] <= 3 and res["y"]["um_per_step"] > 0
    name = res["report_name"]
    listed = client.get("/api/v1/calibration/reports?kind=stage_scale").json()["items"]
    assert name in [i["name"] for i in listed]
    rep = client.get(f"/api/v1/calibration/reports/{name}").json()
    assert rep["kind"] == "stage_scale" and rep["plots"]
    png = client.get(f"/api/v1/calibration/reports/{name}/{rep['plots'][0].removesuffix('.png')}.png")
    assert png.status_code == 200 and png.content[:8] == b"\x89PNG\r\n\x1a\n"
    assert client.get(f"/api/v1/calibration/reports/{name}/nope.png").json()["field"] == "plot"
    assert client.get("/api/v1/calibration/reports/..%2Fcfg").status_code == 404
    assert client.get("/api/v1/calibration/reports/nothere").status_code == 404


def test_a_recording_stopped_early_is_kept(client):

    jid = client.post("/api/v1/jobs", json={"kind": "record", "params": {"duration_s": 60, "fps": 10,
                                                                          "max_width": 320}}).json()["id"]
    t_end = time.monotonic() + 10
    while client.get(f"/api/v1/jobs/{jid}").json()["progress"] < 1 / 60 and time.monotonic() < t_end:
        time.sleep(0.05)
    time.sleep(1.0)
    r = client.post(f"/api/v1/jobs/{jid}/finish")
    assert r.status_code == 200, r.text
    j = wait_job(client, jid, 20)
    assert j["state"] == "completed", j
    # ≥ 1 s recorded before the stop: 10 slots of 0.1 s, each a frame or (a loaded machine) left empty
    res = j["result"]
    assert 1.0 <= res["duration_s"] < 6.0 and res["frames"] >= 2, res
    assert res["frames"] + res["dropped"] == round(res["duration_s"] * 10), res
    cap = client.get(f"/api/v1/captures/{j['result']['capture_id']}").json()
    assert cap["params"]["frames"] == j["result"]["frames"]
    # a job that cannot finish early says so
    sid = client.post("/api/v1/jobs", json={"kind": "stack", "params": {"planes": 30}}).json()["id"]
    r = client.post(f"/api/v1/jobs/{sid}/finish")
    assert r.status_code == 409 and "cancel" in r.json()["detail"]
    client.delete(f"/api/v1/jobs/{sid}")


def test_live_focus_score_is_higher_in_focus(client, rt):
    _to_tissue_in_focus(client, rt)
    time.sleep(0.2)
    inf = client.get("/api/v1/camera/focus").json()["score"]
    client.post("/api/v1/stage/move", json={"z_um": 150, "relative": True})
    wait_idle(client)
    time.sleep(0.2)
    off = client.get("/api/v1/camera/focus").json()["score"]
    client.post("/api/v1/stage/move", json={"z_um": -150, "relative": True})
    wait_idle(client)
    assert inf > 1.5 * off, (inf, off)


def test_stitch_job_catalogs_a_zoomable_mosaic_of_a_scan(client, rt):
    r = client.post("/api/v1/jobs", json={"kind": "scan", "params": {
        "plan": {"kind": "grid", "rows": 2, "cols": 2, "overlap_pct": 20}, "focus": {"mode": "none"}}})
    assert r.status_code == 201, r.text
    scan = wait_job(client, r.json()["id"], 120)
    assert scan["state"] == "completed", scan
    overview = scan["result"]["capture_id"]
    r = client.post("/api/v1/jobs", json={"kind": "stitch", "params": {"capture_id": overview}})
    assert r.status_code == 201, r.text
    j = wait_job(client, r.json()["id"], 120)
    assert j["state"] == "completed", j["error"]
    res = j["result"]
    cap = client.get(f"/api/v1/captures/{res['capture_id']}").json()
    assert cap["type"] == "scan" and cap["parent_id"] == overview and (cap["width"], cap["height"]) == (
        res["width"], res["height"])
    assert cap["um_per_px"] == pytest.approx(client.get(f"/api/v1/captures/{overview}").json()["um_per_px"]
                                             / client.get(f"/api/v1/captures/{overview}").json()["params"]["params"]
                                             ["downsample"], rel=1e-6)
    tiles = client.get(f"/api/v1/captures/{res['capture_id']}/tiles").json()
    assert tiles["width"] == res["width"] and len(tiles["levels"]) >= 2 and tiles["tile_size"] == 512
    assert client.get(f"/api/v1/captures/{res['capture_id']}/tiles/0/0_0.jpg").status_code == 200
    for params, field in [({"capture_id": "nope"}, "params.capture_id"), ({}, "params.folder"),
                          ({"capture_id": 3}, "params.capture_id")]:
        r = client.post("/api/v1/jobs", json={"kind": "stitch", "params": params})
        assert r.status_code == 422 and r.json()["field"] == field, (params, r.text)


def test_hand_move_makes_the_position_unverified_and_relocalize_recovers_it(client, rt):
    centre = wait_idle(client)
    j = client.post("/api/v1/jobs", json={"kind": "scan", "params": {"plan": {"rows": 3, "cols": 3}}})
    assert j.status_code == 201, j.text
    assert wait_job(client, j.json()["id"], 180)["state"] == "completed"  # the overview, around here
    r = client.post("/api/v1/stage/move", json={"x_um": centre["x_um"], "y_um": centre["y_um"], "relative": False})
    assert r.status_code == 200, r.text
    wait_idle(client)
    t_end = time.monotonic() + 10
    while client.get("/api/v1/status").json()["stage"]["watch"] != "watching":
        assert time.monotonic() < t_end, "the watcher never took its reference"
        time.sleep(0.05)
    # located on the overview once here (the uncalibrated sim profile's estimate is off by its backlash error)
    j = client.post("/api/v1/jobs", json={"kind": "relocalize", "params": {}})
    assert wait_job(client, j.json()["id"], 60)["state"] == "completed"
    t_end = time.monotonic() + 10
    while client.get("/api/v1/status").json()["stage"]["watch"] != "watching":
        assert time.monotonic() < t_end, "the watcher never took its reference again"
        time.sleep(0.05)
    before = client.get("/api/v1/status").json()["stage"]
    truth_before = rt.inst.sim.truth_stage_um()
    rt.inst.sim.stage.move_by_hand(400.0, -300.0)  # someone turns the knobs
    t_end = time.monotonic() + 10
    while (st := client.get("/api/v1/status").json()["stage"])["position_verified"]:
        assert time.monotonic() < t_end, "the hand move was not noticed"
        time.sleep(0.05)
    assert "by hand" in st["unverified_reason"] or "idle" in st["unverified_reason"]
    r = client.post("/api/v1/stage/move", json={"x_um": 0, "y_um": 0, "relative": False})
    assert r.status_code == 409 and "unverified" in r.json()["detail"]
    # focusing does not need the x/y position: a stack (and its way back to the start z) still works
    j = client.post("/api/v1/jobs", json={"kind": "stack", "params": {"planes": 3}})
    assert j.status_code == 201, j.text
    done = wait_job(client, j.json()["id"], 60)
    assert done["state"] == "completed", done["error"]
    j = client.post("/api/v1/jobs", json={"kind": "relocalize", "params": {}})
    assert j.status_code == 201, j.text
    done = wait_job(client, j.json()["id"], 60)
    assert done["state"] == "completed", done["error"]
    st = client.get("/api/v1/status").json()["stage"]
    assert st["position_verified"] and st["unverified_reason"] == ""
    # the hand move and the slack relocalize took up on its way (unknown before; truth scores it), as the
    # instrument sees it: the view found on the overview, through its (here nominal, uncalibrated)
    # camera↔stage matrix — a few % and a rotation away from the true displacement
    import numpy as np

    from retroscope.motion.controller import matrix_for_mode

    truth_after = rt.inst.sim.truth_stage_um()
    moved = np.array([truth_after[0] - truth_before[0], truth_after[1] - truth_before[1]])
    assert math.hypot(moved[0] - 400.0, moved[1] + 300.0) < 400.0
    mode = rt.inst.camera.mode.name
    a_prof = matrix_for_mode(rt.objective_profile(rt.inst.nosepiece.active), mode,
                             {m.name: (m.width, m.height) for m in rt.inst.camera.modes})
    seen = np.linalg.inv(a_prof) @ rt.inst.sim.truth_matrix(None, mode) @ moved
    assert st["x_um"] - before["x_um"] == pytest.approx(seen[0], abs=2.0)
    assert st["y_um"] - before["y_um"] == pytest.approx(seen[1], abs=2.0)
    r = client.post("/api/v1/stage/move", json={"x_um": st["x_um"], "y_um": st["y_um"], "relative": False})
    assert r.status_code == 200, r.text


def test_idle_motors_are_released_keeping_the_position(client):
    wait_idle(client)
    r = client.put("/api/v1/motion/settings", json={"release_after_s": 1})
    assert r.status_code == 200, r.text
    try:
        before = client.get("/api/v1/status").json()["stage"]
        t_end = time.monotonic() + 10
        while not (st := client.get("/api/v1/status").json()["stage"])["motors_released"]:
            assert time.monotonic() < t_end, "the motors were never released"
            time.sleep(0.1)
        assert (st["x_um"], st["y_um"], st["position_verified"]) == (before["x_um"], before["y_um"], True)
        assert client.post("/api/v1/stage/move", json={"x_um": 50, "relative": True}).status_code == 200
        t_end = time.monotonic() + 10
        while client.get("/api/v1/status").json()["stage"]["motors_released"]:
            assert time.monotonic() < t_end, "a move did not re-engage the motors"
            time.sleep(0.05)
    finally:
        assert client.put("/api/v1/motion/settings", json={"release_after_s": 120}).status_code == 200
    assert client.put("/api/v1/motion/settings", json={"release_after_s": -1}).status_code == 422


def test_confirm_position_after_a_hand_move_allows_absolute_moves_again(client, rt):
    wait_idle(client)
    # the watcher has not looked since the last test's move yet: a hand move before it does coincides with that
    # move's counters change, and is taken as part of it (its "watching" is still the state from before)
    time.sleep(1.0)
    t_end = time.monotonic() + 10
    while client.get("/api/v1/status").json()["stage"]["watch"] != "watching":
        assert time.monotonic() < t_end, "the watcher never took its reference"
        time.sleep(0.05)
    rt.inst.sim.stage.move_by_hand(-200.0, 0.0)
    t_end = time.monotonic() + 30  # the watcher's checks are niced: seconds apart on a loaded machine
    while client.get("/api/v1/status").json()["stage"]["position_verified"]:
        assert time.monotonic() < t_end, "the hand move was not noticed"
        time.sleep(0.05)
    r = client.post("/api/v1/stage/confirm_position")
    assert r.status_code == 200 and r.json()["position_verified"], r.text
    st = client.get("/api/v1/status").json()["stage"]
    assert client.post("/api/v1/stage/move", json={"x_um": st["x_um"] + 10, "relative": False}).status_code == 200


def test_emergency_stop_keeps_the_recording_and_cancels_the_rest(client):
    rec = client.post("/api/v1/jobs", json={"kind": "record", "params": {"duration_s": 60, "max_width": 320}}).json()["id"]
    t_end = time.monotonic() + 10
    while client.get(f"/api/v1/jobs/{rec}").json()["progress"] <= 0 and time.monotonic() < t_end:
        time.sleep(0.05)
    stack = client.post("/api/v1/jobs", json={"kind": "stack", "params": {"planes": 40}}).json()["id"]
    t_end = time.monotonic() + 10
    while (js := client.get(f"/api/v1/jobs/{stack}").json())["state"] == "pending" and time.monotonic() < t_end:
        time.sleep(0.02)
    assert js["state"] == "running", js
    r = client.post("/api/v1/stage/stop").json()
    assert r["finished"] == [rec] and stack in r["cancelled"], (r, client.get(f"/api/v1/jobs/{stack}").json())
    assert wait_job(client, stack, 10)["state"] == "cancelled"
    j = wait_job(client, rec, 10)
    assert j["state"] == "completed" and j["result"]["frames"] > 0, j
    assert not client.get("/api/v1/status").json()["stage"]["moving"]


def test_the_virtual_slide_is_swapped_like_a_real_one(client, rt):
    """Tissue ↔ stage micrometer from the API (the UI's Calibrate tab): the next frames are of the new slide, the
    stage and its counters stay, and the swap is no hand move; a slide that does not exist is refused by name."""
    import numpy as np

    steps = client.get("/api/v1/status").json()["stage"]
    before = rt.inst.camera.latest_frame().image.astype(float)
    r = client.post("/api/v1/sim/slide", json={"kind": "micrometer"})
    assert r.status_code == 200, r.text
    try:
        time.sleep(0.5)
        after = rt.inst.camera.latest_frame().image.astype(float)
        assert np.abs(after - before).mean() > 10  # another picture
        st = client.get("/api/v1/status").json()["stage"]
        assert [st[f"{a}_steps"] for a in "xyz"] == [steps[f"{a}_steps"] for a in "xyz"]
        bad = client.post("/api/v1/sim/slide", json={"kind": "blood smear"})
        assert bad.status_code == 422 and "tissue" in bad.text and "micrometer" in bad.text
        time.sleep(1.5)  # a few watcher checks
        st = client.get("/api/v1/status").json()["stage"]
        assert st["position_verified"], (st["unverified_reason"], st["watch"], st)
    finally:
        assert client.post("/api/v1/sim/slide", json={"kind": "tissue"}).status_code == 200

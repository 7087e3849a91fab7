"""Telepathology over the instrument server's API, with a real Orthanc: settings, publish, state per capture,
the PACS's slides in the gallery (QIDO list, tiles from WADO frames, Deep Zoom), and a lab of instruments."""

from __future__ import annotations

import time

import cv2
import numpy as np
import pytest
from fastapi.testclient import TestClient

from orthanc_server import PASSWORD, USER, OrthancServer
from retroscope.server import build_runtime, create_app
from slide_fixtures import make_slide
from test_server_api import wait_job

JOB_TIMEOUT_S = 180  # a busy machine


@pytest.fixture(scope="module")
def orthanc(tmp_path_factory):
    with OrthancServer(tmp_path_factory.mktemp("orthanc")) as server:
        yield server


def _instrument(folder, orthanc, name):
    rt = build_runtime(sim=True, sim_speed=50, config_dir=folder / "cfg", data_dir=folder / "data", stream_fps=5)
    client = TestClient(create_app(rt), headers={"X-Client-Id": name})
    client.__enter__()
    r = client.put("/api/v1/pacs", json={"url": orthanc.dicomweb, "username": USER, "password": PASSWORD,
                                         "station_name": name,
                                         "viewer_url": orthanc.url + "/wsi/app/viewer.html?series={orthanc_series}"})
    assert r.status_code == 200, r.text
    return rt, client


@pytest.fixture(scope="module")
def instrument(tmp_path_factory, orthanc):
    rt, client = _instrument(tmp_path_factory.mktemp("bench1"), orthanc, "bench 1")
    yield rt, client
    client.__exit__(None, None, None)
    rt.close()


def test_settings_never_show_the_password_and_refuse_bad_urls(instrument):
    rt, client = instrument
    s = client.get("/api/v1/pacs").json()
    assert s["configured"] and s["password_set"] and "password" not in s and s["station_name"] == "bench 1"
    assert (rt.config_dir / "pacs.toml").stat().st_mode & 0o777 == 0o600
    r = client.put("/api/v1/pacs", json={"url": "http://lab:pw@pacs:8042/dicom-web"})
    assert r.status_code == 422 and "credentials" in r.json()["detail"] and r.json()["field"] == "url"
    assert client.get("/api/v1/pacs").json()["url"] != "http://lab:pw@pacs:8042/dicom-web"


def test_publish_a_slide_then_list_and_view_it_from_the_pacs(instrument, orthanc):
    rt, client = instrument
    rec, img = make_slide(rt.library, width=1500, height=1100, slide_id="API-1")
    r = client.post(f"/api/v1/captures/{rec.id}/publish")
    assert r.status_code == 202, r.text
    assert r.json()["publication"]["state"] == "queued"
    job = wait_job(client, r.json()["job_id"], timeout_s=JOB_TIMEOUT_S)
    assert job["state"] == "completed", job
    assert job["result"]["state"] == "sent" and job["result"]["duplicates"] == 0
    pub = client.get(f"/api/v1/captures/{rec.id}/publication").json()
    assert pub["state"] == "sent" and pub["instances_sent"] == 3
    orthanc_series = pub["viewer_url"].rsplit("=", 1)[1]
    assert orthanc.rest(f"/series/{orthanc_series}")["MainDicomTags"]["SeriesInstanceUID"] == pub["series_uid"]
    assert rec.id in client.get(f"/api/v1/publications?ids={rec.id}").json()["items"]
    again = client.post(f"/api/v1/captures/{rec.id}/publish").json()  # sent already: nothing to do
    assert again["job_id"] is None and again["publication"]["state"] == "sent"
    # the gallery's PACS list and viewer
    slides = client.get("/api/v1/pacs/slides?slide_id=API-1").json()["items"]
    assert [s["series_uid"] for s in slides] == [pub["series_uid"]]
    assert slides[0]["slide_id"] == "API-1" and slides[0]["station"] == "bench 1"
    base = f"/api/v1/pacs/slides/{pub['study_uid']}/{pub['series_uid']}"
    info = client.get(base + "/tiles").json()
    assert "width" in info, info
    assert (info["width"], info["height"], info["tile_size"]) == (1500, 1100, 512)
    assert [lv["downsample"] for lv in info["levels"]] == [1, 2, 4]
    assert info["um_per_px"] == pytest.approx(0.55)
    edge = client.get(base + "/tiles/0/2_2.jpg")  # the bottom-right tile, cropped to the image
    tile = cv2.cvtColor(cv2.imdecode(np.frombuffer(edge.content, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    assert tile.shape == (1100 - 1024, 1500 - 1024, 3)
    assert np.abs(tile.astype(int) - img[1024:, 1024:].astype(int)).mean() < 5
    assert client.get(base + "/tiles/0/3_0.jpg").status_code == 404
    dzi = client.get(base + "/slide.dzi").text
    assert 'TileSize="512"' in dzi and 'Width="1500"' in dzi and 'Height="1100"' in dzi
    top = 11  # ceil(log2(1500))
    full = client.get(base + f"/slide_files/{top}/1_0.jpeg")
    assert full.status_code == 200 and full.content[:2] == b"\xff\xd8"
    thumb = cv2.imdecode(np.frombuffer(client.get(base + "/slide_files/7/0_0.jpeg").content, np.uint8), 1)
    assert thumb.shape[:2] == (69, 94)  # 1100/16, 1500/16 rounded up: below the PACS's coarsest level


def test_a_capture_that_is_not_a_slide_is_422(instrument):
    rt, client = instrument
    snap = rt.library.save_snapshot(np.full((64, 64, 3), 200, np.uint8), um_per_px=1.0)
    r = client.post(f"/api/v1/captures/{snap.id}/publish")
    assert r.status_code == 422 and "is a snapshot" in r.json()["detail"] and r.json()["field"] == "capture_id"
    assert client.post("/api/v1/captures/nope/publish").status_code == 404


def test_wrong_credentials_fail_the_job_naming_the_pacs_answer(instrument, orthanc):
    rt, client = instrument
    rec, _ = make_slide(rt.library, width=600, height=600, slide_id="API-2")
    good = client.get("/api/v1/pacs").json()
    client.put("/api/v1/pacs", json={"url": good["url"], "username": USER, "password": "wrong",
                                     "station_name": "bench 1"})
    try:
        job = wait_job(client, client.post(f"/api/v1/captures/{rec.id}/publish").json()["job_id"],
                       timeout_s=JOB_TIMEOUT_S)
        assert job["state"] == "failed" and "401 Unauthorized" in job["error"] and "wrong" not in job["error"]
        pub = client.get(f"/api/v1/captures/{rec.id}/publication").json()
        assert pub["state"] == "failed" and "401" in pub["last_error"]
    finally:
        client.put("/api/v1/pacs", json={"url": good["url"], "username": USER, "password": PASSWORD,
                                         "station_name": "bench 1"})


def test_auto_publish_sends_each_finished_stitch(instrument, orthanc):
    from retroscope.acquisition import JobEvent, JobState

    rt, client = instrument
    s = client.get("/api/v1/pacs").json()
    client.put("/api/v1/pacs", json={"url": s["url"], "username": USER, "station_name": "bench 1",
                                     "auto_publish": True})
    try:
        rec, _ = make_slide(rt.library, width=600, height=600, slide_id="API-3")
        # the event the runner sends when a stitch job completes (a real stitch takes a scan first)
        rt.pacs._on_job_event(JobEvent(job_id="j", kind="stitch", event="state", state=JobState.completed,
                                       progress=1.0, data={"capture_id": rec.id}, time_s=time.time()))
        t_end = time.monotonic() + 120
        while client.get(f"/api/v1/captures/{rec.id}/publication").json()["state"] != "sent":
            assert time.monotonic() < t_end, client.get(f"/api/v1/captures/{rec.id}/publication").json()
            time.sleep(0.2)
    finally:
        client.put("/api/v1/pacs", json={"url": s["url"], "username": USER, "station_name": "bench 1"})


def test_a_lab_of_instruments_publishes_to_one_pacs_one_study_per_slide(instrument, orthanc, tmp_path):
    rt1, c1 = instrument
    rt2, c2 = _instrument(tmp_path / "bench2", orthanc, "bench 2")
    try:
        a, _ = make_slide(rt1.library, width=600, height=600, slide_id="LAB-7", seed=5)
        b, _ = make_slide(rt2.library, width=600, height=600, slide_id="LAB-7", seed=6)  # a rescan elsewhere
        jobs = [(c1, c1.post(f"/api/v1/captures/{a.id}/publish").json()["job_id"]),
                (c2, c2.post(f"/api/v1/captures/{b.id}/publish").json()["job_id"])]
        assert all(wait_job(c, j, timeout_s=JOB_TIMEOUT_S)["state"] == "completed" for c, j in jobs)
        pa = c1.get(f"/api/v1/captures/{a.id}/publication").json()
        pb = c2.get(f"/api/v1/captures/{b.id}/publication").json()
        assert pa["study_uid"] == pb["study_uid"] and pa["series_uid"] != pb["series_uid"]
        # the teacher's page on either instrument lists both students' scans of the slide
        listed = c1.get("/api/v1/pacs/slides?slide_id=LAB-7").json()["items"]
        assert {s["series_uid"] for s in listed} == {pa["series_uid"], pb["series_uid"]}
        assert {s["station"] for s in listed} == {"bench 1", "bench 2"}
    finally:
        c2.__exit__(None, None, None)
        rt2.close()

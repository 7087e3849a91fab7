"""The time-lapse job through the server (virtual microscope, speed 50): points at the interval, the hardware
free between points (manual moves go through, and the series returns to its position), resumable from its folder."""

from __future__ import annotations

import json
import re
import time

import pytest
from fastapi.testclient import TestClient

from retroscope.server import build_runtime, create_app


@pytest.fixture(scope="module")
def rt(tmp_path_factory):
    d = tmp_path_factory.mktemp("timelapse")
    runtime = build_runtime(sim=True, sim_speed=50, config_dir=d / "cfg", data_dir=d / "data", stream_fps=5)
    yield runtime
    runtime.close()


@pytest.fixture(scope="module")
def client(rt):
    with TestClient(create_app(rt), headers={"X-Client-Id": "tl"}) as c:
        yield c


def _wait(client, job_id, pred, timeout_s=60):
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        j = client.get(f"/api/v1/jobs/{job_id}").json()
        if pred(j):
            return j
        time.sleep(0.05)
    raise AssertionError(f"job {job_id}: condition not met in {timeout_s} s; last {j}")


def test_timelapse_frees_the_hardware_between_points_and_returns(client, rt, tmp_path):
    out = rt.data_dir / "tl"  # job params' paths lie in the data dir (issue 16)
    r = client.post("/api/v1/jobs", json={"kind": "timelapse", "params": {
        "action": "snapshot", "interval_s": 2.0, "duration_s": 4.0, "out": str(out)}})
    assert r.status_code == 201, r.text
    jid = r.json()["id"]
    start = client.get("/api/v1/sim/truth").json()["stage_um"]
    # between point 1 and 2 the stage is ours: a manual move goes through (no 409) ...
    _wait(client, jid, lambda j: j["state"] == "running" and re.fullmatch(r"t2/3 in \d+ s", j["message"]))
    mv = client.post("/api/v1/stage/move", json={"x_um": 400, "relative": True})
    assert mv.status_code == 200, mv.text
    j = _wait(client, jid, lambda j: j["state"] in ("completed", "failed", "cancelled"), 90)
    assert j["state"] == "completed", j
    res = j["result"]
    assert res["points"] == 3 and [p["index"] for p in res["done"]] == [0, 1, 2] and res["missed"] == []
    assert len(res["capture_ids"]) == 3 and j["result"]["capture_ids"] == res["capture_ids"]
    gaps = [b["started_s"] - a["started_s"] for a, b in zip(res["done"], res["done"][1:])]
    assert all(1.5 < g < 3.5 for g in gaps), gaps
    # ... and the series went back to where it started (open-loop: within the backlash)
    end = client.get("/api/v1/sim/truth").json()["stage_um"]
    assert abs(end["x"] - start["x"]) < 250, (start, end)
    state = json.loads((out / "timelapse.json").read_text())
    assert len(state["done"]) == 3


def test_timelapse_resumes_without_repeating_points(client, rt, tmp_path):
    out = rt.data_dir / "tl2"
    body = {"kind": "timelapse", "params": {"action": "snapshot", "interval_s": 1.5, "duration_s": 4.5,
                                            "out": str(out)}}
    jid = client.post("/api/v1/jobs", json=body).json()["id"]
    _wait(client, jid, lambda j: re.fullmatch(r"t2/4 in \d+ s", j["message"]))  # point 1 done, waiting for point 2
    client.delete(f"/api/v1/jobs/{jid}")
    _wait(client, jid, lambda j: j["state"] == "cancelled")
    time.sleep(2.5)  # point 2 passes while nothing runs
    jid2 = client.post("/api/v1/jobs", json=body).json()["id"]
    j = _wait(client, jid2, lambda j: j["state"] in ("completed", "failed", "cancelled"), 90)
    assert j["state"] == "completed", j
    res = j["result"]
    assert res["resumed_from"] == 1
    assert 1 in res["missed"] and 0 in [p["index"] for p in res["done"]]
    assert sorted([p["index"] for p in res["done"]] + res["missed"]) == [0, 1, 2, 3]


@pytest.mark.parametrize("params,field", [
    ({"interval_s": 0, "duration_s": 5}, "params.interval_s"),
    ({"interval_s": 1, "duration_s": 5, "action": "autofocus"}, "params.action"),
    ({"interval_s": 1, "duration_s": 5, "params": {"planes": 1}, "action": "stack"}, "params"),
])
def test_bad_timelapse_params_are_422_naming_the_field(client, params, field):
    r = client.post("/api/v1/jobs", json={"kind": "timelapse", "params": params})
    assert r.status_code == 422, r.text
    assert r.json()["field"].startswith(field), r.json()


def test_other_jobs_run_between_time_points_and_the_series_resumes(client, rt, tmp_path):
    out = rt.data_dir / "tl3"
    jid = client.post("/api/v1/jobs", json={"kind": "timelapse", "params": {
        "action": "snapshot", "interval_s": 3.0, "duration_s": 3.0, "out": str(out)}}).json()["id"]
    j = _wait(client, jid, lambda j: re.fullmatch(r"t2/2 in \d+ s", j["message"]))
    assert j["holding"] is False and client.get("/api/v1/status").json()["job"]["id"] == jid
    # a snapshot job submitted between the points runs now, not after the series
    sid = client.post("/api/v1/jobs", json={"kind": "snapshot", "params": {}}).json()["id"]
    s = _wait(client, sid, lambda j: j["state"] in ("completed", "failed", "cancelled"), 30)
    assert s["state"] == "completed", s
    assert client.get(f"/api/v1/jobs/{jid}").json()["state"] == "running"  # still waiting for point 2
    assert s["finished_s"] < client.get(f"/api/v1/jobs/{jid}").json()["created_s"] + 3.0
    j = _wait(client, jid, lambda j: j["state"] in ("completed", "failed", "cancelled"), 60)
    assert j["state"] == "completed" and [p["index"] for p in j["result"]["done"]] == [0, 1], j
    assert j["result"]["done"][1]["started_s"] > s["finished_s"]

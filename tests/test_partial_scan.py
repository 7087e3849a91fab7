"""A scan cut short shows in the gallery as partial (its tiles kept), to resume into the same folder or delete
with its tiles; the resumed scan's complete overview replaces the partial one. Through the API, on the virtual
microscope behind the Sangaboard emulator."""

from __future__ import annotations

import time
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from retroscope.server import build_runtime, create_app
from test_server_api import wait_job


@pytest.fixture(scope="module")
def client(tmp_path_factory):
    d = tmp_path_factory.mktemp("partial")
    rt = build_runtime(sim=True, sim_speed=50, config_dir=d / "cfg", data_dir=d / "data", stream_fps=5)
    try:
        with TestClient(create_app(rt), headers={"X-Client-Id": "tester"}) as c:
            yield c
    finally:
        rt.close()


def _cancelled_scan(client) -> tuple[str, Path]:
    """A 5×5 scan cancelled once it has two tiles on disk: (its job id, its folder)."""
    r = client.post("/api/v1/jobs/scan", json={"plan": {"rows": 5, "cols": 5}, "focus": {"mode": "none"}})
    assert r.status_code == 201, r.text
    job = client.get(f"/api/v1/jobs/{r.json()['id']}").json()
    folder = Path(job["params"]["out"])
    t_end = time.monotonic() + 120
    while len(list((folder / "tiles").glob("tile_*.tif"))) < 2 and time.monotonic() < t_end:
        time.sleep(0.05)
    client.delete(f"/api/v1/jobs/{job['id']}")
    assert wait_job(client, job["id"], 120)["state"] == "cancelled"
    return job["id"], folder


def _scan_captures(client) -> list[dict]:
    return client.get("/api/v1/captures?type=scan&page_size=100").json()["items"]


def test_a_cancelled_scan_is_partial_in_the_gallery_and_resumes_into_its_folder(client):
    job_id, folder = _cancelled_scan(client)
    partial = [c for c in _scan_captures(client) if c["job_id"] == job_id]
    assert len(partial) == 1, partial
    info = partial[0]["params"]["params"]
    assert info["folder"] == str(folder) and info["partial"]["tiles"] == 25
    taken = info["partial"]["acquired"]
    assert 2 <= taken < 25 and f"partial {taken}/25" in partial[0]["name"]

    # resume: the folder says its plan; nothing taken twice; the complete overview replaces the partial one
    r = client.post("/api/v1/jobs/scan", json={"out": str(folder)})
    assert r.status_code == 201, r.text
    done = wait_job(client, r.json()["id"], 300)
    assert done["state"] == "completed", done
    assert done["result"]["resumed_from"] == taken and done["result"]["acquired"] == 25 - taken
    assert client.get(f"/api/v1/captures/{partial[0]['id']}").status_code == 404
    complete = [c for c in _scan_captures(client) if c["params"]["params"].get("folder") == str(folder)]
    assert len(complete) == 1 and "partial" not in complete[0]["params"]["params"], complete
    assert not (folder / ".partial-capture").exists() and len(list((folder / "tiles").glob("tile_*.tif"))) == 25


def test_deleting_a_partial_scan_removes_its_tiles_and_nothing_else(client):
    job_id, folder = _cancelled_scan(client)
    cap = next(c for c in _scan_captures(client) if c["job_id"] == job_id)
    others = [Path(c["params"]["params"]["folder"]) for c in _scan_captures(client) if c["id"] != cap["id"]]
    assert client.delete(f"/api/v1/captures/{cap['id']}").status_code in (200, 204)
    assert not folder.exists()
    assert all(f.exists() for f in others)  # a complete scan's folder stays when its overview is deleted too

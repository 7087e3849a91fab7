"""`retroscope.client.Microscope` against a real uvicorn server on a free port (virtual microscope, speed 50).

The runtime is built as if bound beyond loopback, so a token is required: the client sends it as a bearer
header, and a client without it is refused with 401.
"""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from serve_process import free_port

from retroscope.client import JobFailed, Microscope, MicroscopeError
from retroscope.server import build_runtime, create_app


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    import uvicorn

    d = tmp_path_factory.mktemp("client")
    rt = build_runtime(sim=True, sim_speed=50, config_dir=d / "cfg", data_dir=d / "data", stream_fps=10,
                       host="0.0.0.0")
    port = free_port()
    srv = uvicorn.Server(uvicorn.Config(create_app(rt), host="127.0.0.1", port=port, log_level="warning",
                                        timeout_graceful_shutdown=1))
    th = threading.Thread(target=srv.run, daemon=True)
    th.start()
    try:
        t_end = time.monotonic() + 30
        while not srv.started:
            assert time.monotonic() < t_end, "uvicorn did not start"
            time.sleep(0.05)
        yield f"http://127.0.0.1:{port}", rt
    finally:
        srv.should_exit = True
        th.join(15)
        rt.close()


@pytest.fixture()
def scope(server):
    url, rt = server
    with Microscope(url, rt.token, client_id="client-test") as m:
        yield m
        m.stop()
        m.wait_idle(30)


def test_token_is_required_and_accepted(server):
    url, rt = server
    assert rt.token
    with Microscope(url) as anon:
        assert anon.status()["mode"] == "sim"  # /status is public
        with pytest.raises(MicroscopeError) as e:
            anon.camera_settings()
        assert e.value.status == 401


def test_move_and_position(scope, server):
    _, rt = server
    p0, t0 = scope.position(), rt.sim.truth()["stage_um"]
    p1 = scope.move(x_um=200, y_um=-100)
    assert not p1["moving"]
    assert p1["x_um"] - p0["x_um"] == pytest.approx(200, abs=5)
    assert p1["y_um"] - p0["y_um"] == pytest.approx(-100, abs=5)
    t1 = rt.sim.truth()["stage_um"]  # open loop on the reference mechanics (backlash): the direction, not µm
    assert t1["x"] > t0["x"] and t1["y"] < t0["y"]
    with pytest.raises(MicroscopeError) as e:
        scope.move(x_um=float("1e9"))
    assert e.value.status == 422 and e.value.field == "x_um"


def test_snapshot_is_numpy_rgb(scope):
    img = scope.snapshot()
    assert isinstance(img, np.ndarray) and img.dtype == np.uint8
    cam = scope.camera_settings()
    assert img.shape == (cam["height"], cam["width"], 3)
    assert img.std() > 1  # a specimen, not a blank


def test_run_job_with_progress_then_list_and_download(scope, tmp_path):
    seen = []
    res = scope.run("snapshot", progress=lambda f, msg: seen.append(f), timeout_s=120)
    assert res["capture_ids"], res
    assert seen and seen[-1] == pytest.approx(1.0)
    cid = res["capture_ids"][0]
    page = scope.captures(type="snapshot")
    assert page["total"] >= 1 and cid in [c["id"] for c in page["items"]]
    assert scope.capture(cid)["id"] == cid
    path = scope.download(cid, tmp_path)
    assert path.parent == tmp_path and path.stat().st_size > 1000
    with pytest.raises(MicroscopeError) as e:
        scope.download("no-such-capture", tmp_path)
    assert e.value.status == 404


def test_bad_job_and_cancelled_job(scope):
    with pytest.raises(MicroscopeError) as e:
        scope.start_job("no.such.kind")
    assert e.value.status == 422 and e.value.field == "kind"
    job_id = scope.start_job("scan", {"plan": {"kind": "grid", "rows": 3, "cols": 3}, "focus": {"mode": "none"}})
    scope.cancel(job_id)
    with pytest.raises(JobFailed) as e:
        scope.wait_job(job_id, timeout_s=60)
    assert e.value.job["state"] == "cancelled"


def test_example_remote_scan(server, tmp_path, capsys):
    import importlib.util
    from pathlib import Path

    url, rt = server
    spec = importlib.util.spec_from_file_location("remote_scan", Path(__file__).parents[1] / "examples" /
                                                  "remote_scan.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    out = tmp_path / "centre.jpg"
    rc = mod.main(["--url", url, f"--token={rt.token}", "--rows", "2", "--cols", "2", "--center-um", "300", "200",
                   "--out", str(out)])
    text = capsys.readouterr().out
    assert rc == 0, text
    assert "4 tiles" in text and "focus at z" in text
    assert out.stat().st_size > 1000
    assert rt.leases.lease is None  # released


def test_server_info_shows_the_token_only_to_local_clients(server):
    import httpx
    from fastapi.testclient import TestClient

    url, rt = server
    auth = {"Authorization": f"Bearer {rt.token}"}
    local = httpx.get(url + "/api/v1/server", headers=auth, timeout=10).json()  # 127.0.0.1: the touchscreen
    assert local["token_required"] is True and local["client_is_local"] is True and local["token"] == rt.token
    with TestClient(create_app(rt)) as remote:  # its client address is not loopback
        info = remote.get("/api/v1/server", headers=auth).json()
        assert info["token_required"] is True and info["client_is_local"] is False and info["token"] is None
        assert rt.token not in remote.get("/api/v1/server", headers=auth).text
    assert httpx.get(url + "/api/v1/server", timeout=10).status_code == 401
    # the page's cookie is accepted like the bearer header
    assert httpx.get(url + "/api/v1/storage", cookies={"retroscope_token": rt.token}, timeout=10).status_code == 200


def test_update_capture_slide_metadata(scope):
    cid = scope.run("snapshot", {})["capture_id"]
    c = scope.update_capture(cid, tags=["teaching"], slide_id="S-7", specimen="lung", stain="H&E")
    assert c["tags"] == ["teaching"] and c["slide"]["specimen"] == "lung" and c["slide"]["stain"] == "H&E"
    c = scope.update_capture(cid, notes="alveoli")
    assert c["slide"]["notes"] == "alveoli" and c["slide"]["slide_id"] == "S-7" and c["tags"] == ["teaching"]
    with pytest.raises(MicroscopeError) as e:
        scope.update_capture(cid, colour="red")
    assert e.value.status == 422 and e.value.field == "slide.colour"

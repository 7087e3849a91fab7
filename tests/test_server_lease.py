"""Issue 16: the control lease belongs to the client holding its secret, never to whoever names its public id.

Before the fix the public id shown in `/status` and in 409 messages was the credential: a second client sending
it as `X-Client-Id`, cookie or `client` query moved the stage and cancelled the holder's job."""

from __future__ import annotations

import logging
import time

import pytest
from fastapi.testclient import TestClient

from retroscope.client import Microscope
from retroscope.server import build_runtime, create_app
from retroscope.server.clients import SECRET_COOKIE

from safety_support import server_fixtures, wait_job

server, rt, client = server_fixtures("lease", sim_speed=50)


@pytest.fixture(autouse=True)
def _free(server):
    rt, _ = server
    yield
    rt.control.emergency_stop()
    if rt.leases.lease is not None:
        rt.leases.release(rt.leases.lease["client"])
    rt.inst.stage.wait_until_idle(5)


def _impostors(app, public_id: str):
    """A second client naming the holder's public id every way a request can carry an id."""
    yield "header", TestClient(app, headers={"X-Client-Id": public_id})
    yield "cookie", TestClient(app, cookies={"retroscope_client": public_id, SECRET_COOKIE: public_id})
    yield "query", TestClient(app), {"client": public_id}


def test_the_public_id_moves_nothing_and_ends_no_job(server):
    rt, holder = server
    r = holder.post("/api/v1/lease", json={"name": "bench pi"})
    assert r.status_code == 200, r.text
    secret, public_id = r.json()["secret"], r.json()["client"]
    assert r.json()["lease"]["client"] == public_id and public_id.startswith("c-") and secret not in public_id
    assert rt.clients.public_id(secret) == public_id
    status = holder.get("/api/v1/status").json()
    assert status["lease"]["client"] == public_id and secret not in str(status)
    job = holder.post("/api/v1/jobs", json={"kind": "record", "params": {"duration_s": 30}})
    assert job.status_code == 201, job.text
    jid = job.json()["id"]
    app = holder.app
    for way, *rest in _impostors(app, public_id):
        other = rest[0]
        q = rest[1] if len(rest) > 1 else None
        for method, path, body in (("POST", "/api/v1/stage/move", {"x_um": 5}),
                                   ("POST", "/api/v1/stage/jog", {"vx_um_s": 100}),
                                   ("POST", f"/api/v1/jobs/{jid}/finish", None),
                                   ("DELETE", f"/api/v1/jobs/{jid}", None),
                                   ("POST", "/api/v1/jobs", {"kind": "snapshot", "params": {}}),
                                   ("DELETE", "/api/v1/lease", None)):
            r = other.request(method, path, json=body, params=q)
            assert r.status_code == 409, f"{way}: {method} {path} -> {r.status_code} {r.text}"
            assert "lease is held by 'bench pi'" in r.json()["detail"], r.text
        assert rt.runner.info(jid).state.value == "running", way
    # the public id sent as the secret itself: refused as no secret this server issued
    r = TestClient(app, headers={"X-Client-Secret": public_id}).post("/api/v1/stage/move", json={"x_um": 5})
    assert r.status_code == 403 and "X-Client-Secret" in r.json()["detail"]
    assert rt.leases.lease["client"] == public_id
    # the holder (its cookie in the test client's jar; or the header, as an API client sends it) still may
    assert holder.post("/api/v1/stage/move", json={"x_um": 5}).status_code == 200
    rt.inst.stage.wait_until_idle(10)
    api_client = TestClient(app, headers={"X-Client-Secret": secret})
    assert api_client.post(f"/api/v1/jobs/{jid}/finish").status_code == 200
    assert wait_job(holder, jid)["state"] == "completed"
    assert api_client.delete("/api/v1/lease").json()["lease"] is None


def test_take_over_is_explicit_and_the_stop_always_allowed(server, caplog):
    rt, holder = server
    holder_id = holder.post("/api/v1/lease", json={"name": "holder"}).json()["client"]
    other = TestClient(holder.app, headers={"X-Client-Id": "laptop"})
    r = other.post("/api/v1/lease", json={})
    assert r.status_code == 409 and holder_id in r.json()["detail"]
    with caplog.at_level(logging.WARNING, logger="retroscope"):
        r = other.post("/api/v1/stage/stop")  # safety: any client, logged with who
    assert r.status_code == 200 and r.json()["by"].startswith("anon:") and "'laptop'" in r.json()["by"]
    assert any("emergency stop by anon:" in m for m in caplog.messages)
    r = other.post("/api/v1/lease", json={"take_over": True})
    assert r.status_code == 200 and r.json()["lease"]["name"] == "laptop" and r.json()["client"] != holder_id
    assert holder.post("/api/v1/stage/move", json={"x_um": 5}).status_code == 409
    assert other.post("/api/v1/stage/move", json={"x_um": 5}).status_code == 200


def test_handshake_issues_a_secret_once_and_the_page_gets_it_as_httponly_cookie(server):
    rt, holder = server
    fresh = TestClient(holder.app)
    page = fresh.get("/")
    cookie = page.headers["set-cookie"]
    assert SECRET_COOKIE in cookie and "HttpOnly" in cookie and "SameSite=strict" in cookie
    r = fresh.post("/api/v1/client").json()  # the cookie the page set: known, nothing new issued
    assert r["issued"] is False and r["secret"] is None and r["client"].startswith("c-")
    api = TestClient(holder.app)
    api.cookies.clear()
    first = api.post("/api/v1/client").json()
    assert first["issued"] is True and rt.clients.public_id(first["secret"]) == first["client"]


def test_a_socket_naming_the_holder_jogs_nothing(server):
    import json

    rt, holder = server
    public_id = holder.post("/api/v1/lease", json={"name": "bench pi"}).json()["client"]
    impostor = TestClient(holder.app, headers={"X-Client-Id": public_id},
                          cookies={"retroscope_client": public_id})
    with impostor.websocket_connect(f"/api/v1/events?client={public_id}") as ws:
        assert json.loads(ws.receive_text())["type"] == "hello"
        ws.send_text(json.dumps({"type": "jog", "vx_um_s": 500}))
        while (ev := json.loads(ws.receive_text()))["type"] != "error":
            pass
    assert ev["status"] == 409 and "bench pi" in ev["detail"]
    assert rt.control.jogger.velocity_um_s == (0.0, 0.0, 0.0)
    with holder.websocket_connect("/api/v1/events") as ws:  # the holder's socket carries its secret cookie
        assert json.loads(ws.receive_text())["type"] == "hello"
        ws.send_text(json.dumps({"type": "jog", "vx_um_s": 500}))
        t_end = time.monotonic() + 30
        while rt.control.jogger.velocity_um_s == (0.0, 0.0, 0.0):
            assert time.monotonic() < t_end, "the holder's jog over its socket never started"
            time.sleep(0.02)
        ws.send_text(json.dumps({"type": "jog"}))


def test_a_restart_keeps_the_lease_with_its_holder(tmp_path):
    def runtime():
        return build_runtime(sim=True, sim_speed=50, config_dir=tmp_path / "cfg", data_dir=tmp_path / "data",
                             stream_fps=5)

    rt = runtime()
    try:
        with TestClient(create_app(rt)) as c:
            r = c.post("/api/v1/lease", json={"name": "morning session"}).json()
            secret, public_id = r["secret"], r["client"]
    finally:
        rt.close()
    assert secret not in (tmp_path / "cfg" / "lease.json").read_text()  # public ids only on disk
    rt = runtime()
    try:
        app = create_app(rt)
        with TestClient(app, headers={"X-Client-Id": public_id}) as impostor:
            assert impostor.get("/api/v1/status").json()["lease"]["client"] == public_id
            r = impostor.post("/api/v1/stage/move", json={"x_um": 5})
            assert r.status_code == 409 and "morning session" in r.json()["detail"]
            assert impostor.post("/api/v1/lease", json={}).status_code == 409
        holder = TestClient(app, headers={"X-Client-Secret": secret})
        assert holder.post("/api/v1/stage/move", json={"x_um": 5}).status_code == 200
    finally:
        rt.close()


def test_the_python_client_holds_its_secret(server):
    rt, holder = server
    import threading

    import uvicorn

    config = uvicorn.Config(holder.app, host="127.0.0.1", port=0, log_level="warning", lifespan="off")
    srv = uvicorn.Server(config)
    th = threading.Thread(target=srv.run, daemon=True)
    th.start()
    try:
        while not srv.started:
            th.join(0.05)
        port = srv.servers[0].sockets[0].getsockname()[1]
        url = f"http://127.0.0.1:{port}"
        with Microscope(url, client_id="script") as scope:
            lease = scope.take_lease("my script")
            assert lease["client"] == scope.client_id and lease["name"] == "my script"
            with Microscope(url, client_id=scope.client_id) as impostor:
                with pytest.raises(Exception) as e:
                    impostor.move(x_um=5)
                assert getattr(e.value, "status", None) == 409
            scope.move(x_um=5, timeout_s=30)
            scope.release_lease()
        assert rt.leases.lease is None
    finally:
        srv.should_exit = True
        th.join(10)

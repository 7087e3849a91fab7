"""Issue 16, no request can wedge the server, and who may do what: body limits, Host and Origin checks, loopback
trust by the resolved address, non-ASCII tokens, tag filters, bounded scan plans, `/status` and `GET /jobs` whose
cost does not grow with what the jobs hold, paths in job params, objective validation, sim run folders.

Against the real server on the virtual microscope (in-process test client; a real uvicorn for the streamed body
and the WebSocket)."""

from __future__ import annotations

import json
import os
import socket
import tempfile
import time
from pathlib import Path

import pytest
from starlette.websockets import WebSocketDisconnect

from retroscope.server import build_runtime
from retroscope.server.guard import HostPolicy, is_loopback_bind
from safety_support import server_fixtures, wait_job


server, rt, client = server_fixtures("guard", sim_speed=20)


# --- bodies -----------------------------------------------------------------------------------------------

def test_a_body_beyond_1_mb_is_413_at_once(client):
    body = b'{"kind": "scan", "params": {"plan": {"kind": "points", "points_um": [' + b"[1, 2], " * 200_000 + b"[0, 0]]}}}"
    assert len(body) > 1_000_000
    r = client.post("/api/v1/jobs", content=body, headers={"Content-Type": "application/json"})
    assert r.status_code == 413 and "limit" in r.json()["detail"]


def test_a_chunked_body_beyond_the_limit_is_413(client):
    def chunks():
        for _ in range(30):
            yield b"x" * 100_000
    r = client.post("/api/v1/jobs", content=chunks(), headers={"Content-Type": "application/json"})
    assert r.status_code == 413


# --- Host and Origin --------------------------------------------------------------------------------------

def test_foreign_host_is_refused_on_state_changing_routes(client):
    r = client.post("/api/v1/stage/move", json={"x_um": 5}, headers={"Host": "attacker.example"})
    assert r.status_code == 403 and "attacker.example" in r.json()["detail"]
    assert client.get("/api/v1/status", headers={"Host": "attacker.example"}).status_code == 200  # reads: fine
    assert client.post("/api/v1/stage/move", json={"x_um": 5, "relative": True},
                       headers={"Host": "127.0.0.1:8000"}).status_code == 200


def test_foreign_origin_is_refused_but_the_estop_always_works(client):
    r = client.post("/api/v1/stage/move", json={"x_um": 5}, headers={"Origin": "http://attacker.example"})
    assert r.status_code == 403 and "Origin" in r.json()["detail"]
    r = client.post("/api/v1/stage/move", json={"x_um": 5}, headers={"Origin": "null"})
    assert r.status_code == 403
    assert client.post("/api/v1/stage/stop", headers={"Origin": "http://attacker.example"}).status_code == 200
    r = client.post("/api/v1/stage/move", json={"x_um": 5, "relative": True},
                    headers={"Origin": "http://localhost:8000"})
    assert r.status_code == 200, r.text


def test_websocket_from_a_foreign_origin_cannot_jog(client, rt):
    with pytest.raises(WebSocketDisconnect) as e:
        with client.websocket_connect("/api/v1/events", headers={"Origin": "http://attacker.example"}) as ws:
            ws.send_text(json.dumps({"type": "jog", "vx_um_s": 500}))
            ws.receive_text()
    assert e.value.code == 4403
    assert rt.control.jogger.velocity_um_s == (0.0, 0.0, 0.0)
    with client.websocket_connect("/api/v1/events", headers={"Origin": "http://127.0.0.1:8000"}) as ws:
        assert json.loads(ws.receive_text())["type"] == "hello"


def test_configured_names_are_allowed(monkeypatch):
    monkeypatch.setenv("RETROSCOPE_ALLOWED_HOSTS", "scope.lab.example, other")
    p = HostPolicy("0.0.0.0")
    assert p.host_allowed("scope.lab.example") and p.host_allowed("other") and p.host_allowed("192.168.4.7")
    assert not p.host_allowed("attacker.example")
    assert p.origin_allowed("http://scope.lab.example:8000") and not p.origin_allowed("http://attacker.example")
    assert not p.origin_allowed("http://192.0.2.99")  # another machine's page


# --- loopback trust ---------------------------------------------------------------------------------------

def test_loopback_trust_follows_the_resolved_address(monkeypatch):
    assert is_loopback_bind("127.0.0.1") and is_loopback_bind("localhost") and is_loopback_bind("::1")
    assert not is_loopback_bind("0.0.0.0") and not is_loopback_bind("") and not is_loopback_bind("no.such.host.invalid")
    real = socket.getaddrinfo

    def fake(host, *a, **kw):  # the case: a name that looks loopback and resolves to a LAN address
        if host == "127.lab.example":
            return [(socket.AF_INET, socket.SOCK_STREAM, 6, "", ("192.168.1.20", 0))]
        return real(host, *a, **kw)
    monkeypatch.setattr(socket, "getaddrinfo", fake)
    assert not is_loopback_bind("127.lab.example")
    from retroscope.server.runtime import is_loopback

    assert not is_loopback("127.lab.example")


# --- tokens and queries -----------------------------------------------------------------------------------

@pytest.mark.parametrize("where", ["header", "query", "cookie"])
def test_a_non_ascii_token_is_a_4xx(client, where):
    tok = "tøken-é"
    if where == "header":
        r = client.get("/api/v1/jobs", headers={"Authorization": ("Bearer " + tok).encode()})
    elif where == "query":
        r = client.get("/api/v1/jobs", params={"token": tok})
    else:
        client.cookies.set("retroscope_token", "t%C3%B8ken")
        try:
            r = client.get("/api/v1/jobs")
        finally:
            client.cookies.clear()
    assert 400 <= r.status_code < 500, r.text


def test_many_tag_filters_are_a_422(client):
    r = client.get("/api/v1/captures", params=[("tag", f"t{i}") for i in range(999)])
    assert r.status_code == 422 and r.json()["field"] == "tag"


# --- scan plans -------------------------------------------------------------------------------------------

def test_scan_plans_are_bounded(client):
    r = client.post("/api/v1/jobs", json={"kind": "scan", "params": {"plan": {
        "kind": "polygon", "polygon_um": [[-1e300, -1e300], [1e300, -1e300], [0, 1e300]]}}})
    assert r.status_code == 422 and "within" in r.text
    r = client.post("/api/v1/jobs", json={"kind": "scan", "params": {"plan": {"kind": "grid", "rows": 500,
                                                                               "cols": 500}}})
    assert r.status_code == 422 and "maximum" in r.text
    # coordinates allowed, but the area holds too many tiles at 40x: the job fails at once, naming the count
    r = client.post("/api/v1/jobs", json={"kind": "scan", "params": {"objective": "4x", "plan": {
        "kind": "polygon", "polygon_um": [[-90000, -90000], [90000, -90000], [0, 90000]]}}})
    assert r.status_code == 201, r.text
    j = wait_job(client, r.json()["id"], timeout_s=30)
    assert j["state"] == "failed" and "more than the maximum" in j["error"], j


def test_status_and_job_list_cost_does_not_grow_with_job_params(client, rt):
    def p95_ms(path, n=15):
        ts = []
        for _ in range(n):
            t = time.perf_counter()
            assert client.get(path).status_code == 200
            ts.append((time.perf_counter() - t) * 1000)
        return sorted(ts)[int(0.95 * (n - 1))]
    points = [[float(i % 100), float(i // 100)] for i in range(10_000)]  # the most a plan may hold
    for _ in range(5):
        r = client.post("/api/v1/jobs", json={"kind": "scan", "params": {"objective": "4x", "plan": {
            "kind": "points", "points_um": points}}})
        assert r.status_code == 201
        client.delete(f"/api/v1/jobs/{r.json()['id']}")
    items = client.get("/api/v1/jobs").json()["items"]
    big = [i for i in items if i["kind"] == "scan" and "omitted_bytes" in i["params"]]
    assert len(big) >= 5  # the list leaves out params beyond 16 kB ...
    assert client.get(f"/api/v1/jobs/{big[0]['id']}").json()["params"]["plan"]["points_um"][:1] == [[0.0, 0.0]]
    # ... so a list and a status poll stay small (bytes, not time: the machine may be busy)
    assert len(client.get("/api/v1/jobs").content) < 100_000
    assert len(client.get("/api/v1/status").content) < 10_000


# --- paths in job params ----------------------------------------------------------------------------------

@pytest.mark.parametrize("kind,params,field", [
    ("snapshot", {"out": "/tmp/anywhere.png"}, "params.out"),
    ("snapshot", {"store": {"library": "/tmp/elsewhere-lib", "um_per_px": 2}}, "params.store.library"),
    ("stitch", {"folder": "/etc"}, "params.folder"),
    ("relocalize", {"overview": "/"}, "params.overview"),
    ("snapshot", {"out": "../../escape.png"}, "params.out"),
    ("calibrate.backlash", {"config_dir": "/tmp/other-profiles"}, "params.config_dir"),
])
def test_paths_in_params_outside_the_data_dir_are_422(client, kind, params, field):
    r = client.post("/api/v1/jobs", json={"kind": kind, "params": params})
    assert r.status_code == 422 and r.json()["field"] == field, r.text
    assert not Path("/tmp/anywhere.png").exists() and not Path("/tmp/elsewhere-lib").exists()


def test_a_relative_path_lands_in_the_data_dir(client, rt):
    r = client.post("/api/v1/jobs", json={"kind": "snapshot", "params": {"out": "one.png"}})
    assert r.status_code == 201, r.text
    j = wait_job(client, r.json()["id"])
    assert j["state"] == "completed", j
    assert (rt.data_dir / "one.png").exists()


# --- objectives -------------------------------------------------------------------------------------------

@pytest.mark.parametrize("body,field", [
    ({"magnification": 1e30}, "magnification"),
    ({"um_per_px": {"nosuchmode": 1.0}}, "um_per_px"),
    ({"um_per_px": {"full": 1e9}}, "um_per_px"),
    ({"parcentric_um": [1e300, 0]}, "parcentric_um"),
    ({"parfocal_um": 1e12}, "parfocal_um"),
    ({"matrix": {}}, "matrix"),
    ({"matrix": {"full": [[1, 2], [2, 4]]}}, "matrix"),
    ({"matrix": {"full": []}}, "matrix"),
])
def test_objective_put_is_validated(client, body, field):
    before = client.get("/api/v1/objectives").json()
    r = client.put("/api/v1/objectives/4x", json=body)
    assert r.status_code == 422 and field in (r.json().get("field") or "") + r.json()["detail"], r.text
    assert client.get("/api/v1/objectives").json() == before
    assert client.put("/api/v1/objectives/4x", json={"parfocal_um": 1.5}).status_code == 200


# --- sim run folders --------------------------------------------------------------------------------------

def test_sim_run_folders_are_cleaned_and_the_position_lives_in_the_config_dir(tmp_path):
    stale = Path(tempfile.gettempdir()) / "retroscope-serve-999999-stale"
    stale.mkdir(exist_ok=True)
    rt = build_runtime(sim=True, sim_speed=20, config_dir=tmp_path / "cfg", data_dir=tmp_path / "data")
    run_dir = Path(rt.inst.stage.port).parent
    try:
        assert not stale.exists()
        assert run_dir.name.startswith(f"retroscope-serve-{os.getpid()}-")
        rt.motion.move_by_um(dx_um=10.0)  # Motion (the position's one owner) writes it with the profiles
        assert (tmp_path / "cfg" / "stage-state.toml").exists()
        assert not list(run_dir.glob("*.json")) and not list(run_dir.glob("*.toml"))
    finally:
        rt.close()
    assert not run_dir.exists()

"""Manual control's threads wait for events instead of polling the controller (issue 14, "a thin server").

The idle release looked at the controller's counters twice a second for as long as the server ran (two serial
round trips per look, on the link the jobs share); the jog thread woke every 20 ms while nobody jogged."""

from __future__ import annotations

import time

import pytest

from retroscope.server.control import WATCH_PERIOD_S

from safety_support import emulator_of, server_fixtures

server, rt, client = server_fixtures("control", sim_speed=50)


def _wait(pred, timeout_s=30.0):
    t_end = time.monotonic() + timeout_s
    while not pred():
        assert time.monotonic() < t_end, "timed out"
        time.sleep(0.05)


def test_idle_release_asks_the_controller_nothing_until_the_time_is_up(rt, client):
    em = emulator_of(rt)
    watcher = rt.control.watcher
    assert client.put("/api/v1/motion/settings", json={"release_after_s": 4}).status_code == 200
    try:
        assert client.post("/api/v1/stage/move", json={"x_um": 20}).status_code == 200
        rt.inst.stage.wait_until_idle(30)
        watcher.stop()  # the camera watcher asks the stage too: out of the way while we count
        time.sleep(0.3)  # a look in flight ends
        n0 = len(em.commands_seen)
        time.sleep(1.5)
        asked = em.commands_seen[n0:]
        assert asked == [], f"the controller was asked {asked} while nothing moved"
        _wait(lambda: rt.control.motors_released)
        assert client.post("/api/v1/stage/move", json={"x_um": -20}).status_code == 200
        _wait(lambda: not rt.control.motors_released, 5)  # a move re-engages them at once
    finally:
        assert client.put("/api/v1/motion/settings", json={"release_after_s": 120}).status_code == 200
        watcher.start(WATCH_PERIOD_S)


def test_a_job_keeps_the_motors_engaged_and_its_end_restarts_the_idle_time(rt, client):
    assert client.put("/api/v1/motion/settings", json={"release_after_s": 5}).status_code == 200
    try:
        _wait(lambda: rt.control.motors_released)
        r = client.post("/api/v1/jobs", json={"kind": "snapshot", "params": {}})
        assert r.status_code == 201, r.text
        _wait(lambda: rt.runner.info(r.json()["id"]).state.value == "completed", 60)
        assert not rt.control.motors_released  # the job's events are activity
        _wait(lambda: rt.control.motors_released)  # and idle again 5 s after its end
    finally:
        assert client.put("/api/v1/motion/settings", json={"release_after_s": 120}).status_code == 200


def test_the_jog_thread_sleeps_while_nobody_jogs(rt, client):
    jogger = rt.control.jogger
    assert jogger.velocity_um_s == (0.0, 0.0, 0.0)
    assert not rt.control._jog_wake.is_set()  # noqa: SLF001  (it waits on this event, not on a 20 ms tick)
    chunks = jogger.chunks
    assert client.post("/api/v1/stage/jog", json={"vx_um_s": 300}).status_code == 200
    _wait(lambda: jogger.chunks > chunks, 10)  # woken by the jog
    _wait(lambda: jogger.velocity_um_s == (0.0, 0.0, 0.0), 10)  # the dead-man ends it
    rt.inst.stage.wait_until_idle(30)


def test_status_never_fails_whatever_the_driver_raises(rt, client, monkeypatch):
    """A bench run once got a non-JSON /status (an unhandled error) right after the cable was pulled: whatever a
    driver raises mid-drop, /status answers with the last known position and names the error."""
    rt.inst.stage.wait_until_idle(30)
    before = client.get("/api/v1/status").json()["stage"]

    def torn(*_a, **_k):
        raise TypeError("a reply cut in half")

    monkeypatch.setattr(rt.inst.stage, "position_steps", torn)
    r = client.get("/api/v1/status")
    assert r.status_code == 200, r.text
    st = r.json()["stage"]
    assert "TypeError: a reply cut in half" in st["link"]["error"] and st["position_verified"] is False
    assert (st["x_um"], st["y_um"]) == pytest.approx((before["x_um"], before["y_um"]), abs=0.01)

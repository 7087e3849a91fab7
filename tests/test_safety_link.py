"""Issue 16, the serial link: the driver reconnects for as long as the server runs, `/status` never answers 500
(it names the link's state and gives the last known position), a move while the link is down gets 503 naming the
state, and the link comes back on its own within 2 s of the port's return, at any drop length.

The cable is pulled with the emulator's `drop_connection` (its pty vanishes: the driver's reads fail as on a
USB unplug) and put back with `restore_connection`. The 2-minute drop is marked `slow` (out of the default run);
`retroscope bench faults` runs it too.
"""

from __future__ import annotations

import time

import pytest
from safety_support import emulator_of, server_fixtures


server, rt, client = server_fixtures("link", sim_speed=4)


def _drop_and_return(client, rt, down_s: float) -> None:
    em = emulator_of(rt)
    rt.inst.stage.wait_until_idle(30)  # the last test's move ends first
    assert client.post("/api/v1/stage/move", json={"x_um": 20, "relative": True}).status_code == 200
    rt.inst.stage.wait_until_idle(30)
    before = client.get("/api/v1/status").json()["stage"]
    assert before["link"]["state"] == "connected" and before["position_verified"]
    em.drop_connection()
    t_end = time.monotonic() + down_s
    states, codes = set(), []
    moved = False
    while time.monotonic() < t_end:
        r = client.get("/api/v1/status")
        codes.append(r.status_code)
        if r.status_code == 200:
            st = r.json()["stage"]
            states.add(st["link"]["state"])
            if st["link"]["state"] != "connected":
                assert (st["x_steps"], st["y_steps"], st["z_steps"]) == \
                    (before["x_steps"], before["y_steps"], before["z_steps"])  # the last known position
                if not moved:
                    m = client.post("/api/v1/stage/move", json={"x_um": 10, "relative": True})
                    assert m.status_code == 503 and st["link"]["state"] in m.json()["detail"], m.text
                    j = client.post("/api/v1/jobs", json={"kind": "snapshot", "params": {}})
                    assert j.status_code == 503, j.text
                    moved = True
        time.sleep(0.2)
    assert set(codes) == {200}, f"/status answered {sorted(set(codes))} while the link was down"
    assert moved and states & {"reconnecting", "lost"}
    em.restore_connection()
    t_back = time.monotonic()
    while client.get("/api/v1/status").json()["stage"]["link"]["state"] != "connected":
        assert time.monotonic() - t_back < 10, "the link did not come back"
        time.sleep(0.05)
    recover_s = time.monotonic() - t_back
    assert recover_s <= 5.0  # the bench holds it to 2 s; a busy CI machine gets slack
    st = client.get("/api/v1/status").json()["stage"]
    assert st["position_verified"], st  # the board's counters prove nothing moved
    assert client.post("/api/v1/stage/move", json={"x_um": -20, "relative": True}).status_code == 200


def test_a_2_s_drop_recovers_on_its_own(client, rt):
    _drop_and_return(client, rt, 2.0)


def test_a_40_s_drop_recovers_on_its_own(client, rt):
    """The driver used to give up after 30 s: /status then answered 500 until a restart."""
    _drop_and_return(client, rt, 40.0)
    assert rt.inst.stage.link_state == "connected"


@pytest.mark.slow
def test_a_2_min_drop_recovers_on_its_own(client, rt):
    _drop_and_return(client, rt, 120.0)


def test_a_relative_move_costs_one_mr(client, rt):
    """Issue 14/16: a relative move paid ≥ 3 serial round trips before `mr` (`moving?`, `p?`, `moving?`/`p?`);
    after a move seen to end the counters are known and the move is its `mr` alone
    (tests/test_sangaboard_motion.py counts the other cases)."""
    em = emulator_of(rt)
    rt.inst.stage.wait_until_idle(30)
    assert client.post("/api/v1/stage/move", json={"x_um": 10, "relative": True}).status_code == 200
    rt.inst.stage.wait_until_idle(30)
    client.get("/api/v1/status")  # the last move's end is seen (its deadline cleared)
    with rt.control.lock:  # (no status poll or watcher query in between)
        n = len(em.commands_seen)
        rt.motion.move_by_um(-10, 0, 0, mode="raw", closed_loop=False, wait=False)
        seen = em.commands_seen[n:]
    assert [c.split(" ", 1)[0] for c in seen] == ["mr"], seen

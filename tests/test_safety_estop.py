"""Issue 16, emergency stop: after an e-stop no job sends a single motor command (a cancel may return to the start,
an e-stop never), and a stop never reports a success it did not get.

The virtual microscope behind the Sangaboard emulator and the real serial driver; the emulator's own command log
is the witness: after the stop's `Move aborted`, the motor commands it receives are counted.
"""

from __future__ import annotations

import time

import pytest
from safety_support import emulator_of, server_fixtures, wait_job
from retroscope.sim.sangaboard_emulator import SangaboardEmulator

MOTOR_VERBS = ("mr", "move_rel", "home_min", "home_max")


def motor_commands(em: SangaboardEmulator, since: int) -> list[str]:
    return [c for c in em.commands_seen[since:] if c.split(" ", 1)[0] in MOTOR_VERBS]


def _nominal_objectives_saved(runtime) -> None:
    for name in ("4x", "10x"):  # the calibration jobs measure with the camera↔stage matrix: the sim's nominal
        runtime.store.save_objective(runtime.objective_profile(name))


server, rt, client = server_fixtures("estop", sim_speed=4, setup=_nominal_objectives_saved)


# job kinds that drive the stage, with parameters that keep them moving for a while
MOVING_JOBS = {
    "autofocus": {"range_dof": 20},
    "stack": {"planes": 40},
    "scan": {"plan": {"rows": 4, "cols": 4}, "objective": "4x", "focus": {"mode": "none"}},
    "home": {"axes": ["z"]},
    "calibrate.backlash": {"write_profile": False, "axes": ["x"]},
    "calibrate.stage_scale": {"write_profile": False, "n": 10},
    "calibrate.camera_stage": {"write_profile": False},
    "calibrate.check": {"write_profile": False, "axes": ["x"]},
    "calibrate.offsets": {"write_profile": False, "reference": "4x", "objective": "10x"},
    "timelapse": {"action": "stack", "params": {"planes": 40}, "interval_s": 1, "duration_s": 3},
}


@pytest.mark.parametrize("kind", sorted(MOVING_JOBS))
def test_no_motor_command_after_an_estop(client, rt, kind):
    em = emulator_of(rt)
    client.post("/api/v1/stage/move", json={"x_um": 1, "relative": True})  # clears an earlier stop; idle after
    rt.inst.stage.wait_until_idle(30)
    n0 = len(em.commands_seen)
    r = client.post("/api/v1/jobs", json={"kind": kind, "params": MOVING_JOBS[kind]})
    assert r.status_code == 201, r.text
    jid = r.json()["id"]
    t_end = time.monotonic() + 60
    while not motor_commands(em, n0):  # mid-run: the job has started moving the stage
        j = client.get(f"/api/v1/jobs/{jid}").json()
        assert j["state"] in ("pending", "running"), f"{kind} ended before it moved: {j}"
        assert time.monotonic() < t_end, f"{kind} never moved the stage"
        time.sleep(0.01)
    time.sleep(0.3)
    r = client.post("/api/v1/stage/stop")
    n_stop = len(em.commands_seen)
    pass  # PRE
    pass  # PRE2
    j = wait_job(client, jid)
    assert j["state"] in ("cancelled", "failed"), j
    time.sleep(1.5)  # a cancel handler that drives back does so within this (2-3 s of sim time at speed 4)
    after = motor_commands(em, n_stop)
    assert after == [], f"{kind}: motor commands after the e-stop: {after}"
    assert not em.board_moving()


def test_cancel_may_return_but_estop_latch_refuses_until_a_person_acts(client, rt):
    em = emulator_of(rt)
    client.post("/api/v1/stage/stop")
    assert rt.motion.stop_latch.latched
    with pytest.raises(Exception, match="emergency stop"):
        rt.motion.move_by_um(0, 0, 5)
    n = len(em.commands_seen)
    r = client.post("/api/v1/stage/move", json={"z_um": 5, "relative": True})  # a person's action clears it
    assert r.status_code == 200, r.text
    assert motor_commands(em, n) and not rt.motion.stop_latch.latched


def test_stop_with_the_link_down_says_so_and_is_sent_when_the_link_returns(client, rt):
    em = emulator_of(rt)
    drv = rt.inst.stage
    client.post("/api/v1/stage/move", json={"x_um": 1, "relative": True})
    drv.wait_until_idle(30)
    drv.move_steps(3000, 0, 0)  # a long move in flight
    em.drop_connection()
    t_end = time.monotonic() + 10
    while drv.link_state == "connected" and time.monotonic() < t_end:
        time.sleep(0.01)
    r = client.post("/api/v1/stage/stop")
    assert r.status_code == 503, r.text
    body = r.json()
    assert body["stopped"] is False and body["acknowledged"] is False
    assert "link down: the stage may still be moving" in body["detail"]
    n = len(em.commands_seen)
    em.restore_connection()
    drv.wait_connected(30)
    seen = em.commands_seen[n:]
    assert "stop" in seen and seen.index("stop") <= 1, seen  # after `version`, before anything else
    assert not em.board_moving()

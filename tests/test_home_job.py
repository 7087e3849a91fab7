"""The home job on the virtual microscope: its SimEndstop on z, the Sangaboard emulator on a pty behind the real
serial driver (RealClock speed 50); through the job runner, the server's job route and the CLI."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time

import pytest
from fastapi.testclient import TestClient

from retroscope.acquisition import JobParamsError, JobRunner, JobState
from retroscope.instrument import Instrument, build_sim_instrument
from retroscope.motion.controller import Motion
from retroscope.motion.profiles import StageProfile
from retroscope.server import build_runtime, create_app
from retroscope.sim.clock import RealClock
from retroscope.sim.config import load_sim_config
from sangaboard_fixtures import bench  # noqa: F401

SWITCH_UM = -950.0  # the reference virtual microscope's z switch (true µm; the slide's focus is at 0)
UM_Z = 0.0245
SLOW = 4  # the homing's slow increment (steps): where the switch closes is known to within it (+ jitter)


def move_tol_um(d_um: float) -> float:
    """How far a z move of `d_um` may land off in the reference simulator: 3 SD of its 1 % scale noise, and the
    backlash jitter and compliance (a wrong frame is off by the 950 µm between the focus and the switch)."""
    return 0.03 * abs(d_um) + 0.4


@pytest.fixture
def sim(tmp_path):
    cfg = load_sim_config()
    inst = build_sim_instrument(cfg, clock=RealClock(50), serial=True, link_path=tmp_path / "sangaboard",
                                state_path=tmp_path / "sangaboard.json")
    vm = inst.sim
    vm.stage.place_um(0.0, 0.0, vm.truth_focus_z_um(0.0, 0.0))
    inst.stage.zero()
    base = StageProfile()
    profile = base.model_copy(update={a: base.axis(a).model_copy(
        update={"um_per_step": getattr(cfg.stage, a).um_per_step}) for a in "xyz"})
    inst.motion = Motion(inst.stage, profile, camera=inst.camera)
    inst.motion.move_by_um(500.0, -300.0, 0.0)  # x/y counters away from 0: the board's re-zero must not move them
    yield inst
    inst.close()


def run_job(inst, params, *, on_event=None, timeout_s=60):
    with JobRunner(inst, clock=inst.clock) as runner:
        events = []
        runner.subscribe(events.append)
        if on_event is not None:
            runner.subscribe(lambda ev: on_event(runner, ev))
        job = runner.submit("home", params)
        info = runner.wait(job, timeout_s)
    return info, events


def test_home_z_puts_z_at_the_switch_and_keeps_xy(sim):
    m, vm = sim.motion, sim.sim
    x0, y0, _ = m.position_um()
    tx0, ty0, _ = vm.truth_stage_um()
    info, events = run_job(sim, {})
    assert info.state is JobState.completed, info.error
    phases = [e.data["phase"] for e in events if e.event == "progress" and e.data]
    assert phases == ["approach", "back off", "re-approach"]
    fractions = [e.progress for e in events if e.event == "progress"]
    assert fractions == sorted(fractions) and fractions[-1] == 1.0
    assert sim.stage.position_steps() == (0, 0, 0)  # the board zeroed all three counters
    x, y, z = m.position_um()
    assert z == 0.0 and info.result["position_um"][2] == 0.0
    assert abs(x - x0) <= m.profile.x.um_per_step and abs(y - y0) <= m.profile.y.um_per_step
    tx, ty, tz = vm.truth_stage_um()
    assert (tx, ty) == pytest.approx((tx0, ty0), abs=1e-9)  # x/y did not move
    assert SWITCH_UM - (SLOW + 3) * UM_Z <= tz <= SWITCH_UM + 1e-9  # zero where the slow re-approach met it
    assert info.result["homed"][0]["switch_before_um"] == pytest.approx(SWITCH_UM, abs=5.0)
    assert any("z_min_um" in w for w in info.result["warnings"])  # the default limit (-900) is below the switch
    # the new frame drives the stage: z 100 µm above the switch, and an absolute x move goes where it should
    m.move_to_um(z_um=100.0)
    assert vm.truth_stage_um()[2] == pytest.approx(SWITCH_UM + 100.0, abs=move_tol_um(100.0))
    m.move_to_um(x_um=x0 + 100.0)
    assert vm.truth_stage_um()[0] - tx0 == pytest.approx(100.0, abs=30.0)  # backlash-compensation error at most
    assert m.position_verified


def test_final_backoff_leaves_the_switch_and_the_estimate_follows(sim):
    info, _ = run_job(sim, {"final_backoff_um": 50.0})
    assert info.state is JobState.completed, info.error
    z = sim.motion.position_um()[2]
    assert 45.0 < z < 50.0  # 50 µm of counter, less the z backlash taken up on the way back
    assert sim.sim.truth_stage_um()[2] == pytest.approx(SWITCH_UM + z, abs=move_tol_um(50.0))
    assert not sim.sim.endstop.triggered("z")


def test_return_to_start_brings_z_back_near_its_focus_counted_from_the_switch(sim):
    z0_true = sim.sim.truth_stage_um()[2]
    info, events = run_job(sim, {"return_to_start": True})
    assert info.state is JobState.completed, info.error
    assert any(e.message == "back to where it started" for e in events if e.event == "progress")
    d = z0_true - SWITCH_UM  # the way down to the switch and back up
    assert sim.sim.truth_stage_um()[2] == pytest.approx(z0_true, abs=move_tol_um(d))
    assert sim.motion.position_um()[2] == pytest.approx(d, abs=move_tol_um(d))  # now from the switch
    assert not sim.sim.endstop.triggered("z")


def test_cancel_during_the_approach_stops_the_stage_and_keeps_the_frame(sim):
    m, vm = sim.motion, sim.sim
    x0, y0, z0 = m.position_um()
    counters0 = sim.stage.position_steps()
    guard0 = sim.stage.step_range("z")
    approaching = threading.Event()

    def on_event(runner, ev):
        if ev.event == "progress" and (ev.data or {}).get("phase") == "approach":
            approaching.set()
            threading.Timer(0.2, runner.cancel, args=(ev.job_id,)).start()

    info, _ = run_job(sim, {}, on_event=on_event)
    assert approaching.is_set()
    assert info.state is JobState.cancelled
    assert not sim.stage.is_moving() and not vm.stage.is_moving()
    counters = sim.stage.position_steps()
    assert counters[:2] == counters0[:2] and counters[2] < counters0[2]  # not zeroed; z went down some way
    assert vm.truth_stage_um()[2] > SWITCH_UM + 1.0  # stopped before the switch
    x, y, z = m.position_um()
    assert (x, y) == (x0, y0)
    # the same frame: the z estimate follows the counter (the approach counted as a raw move)
    assert z == pytest.approx(z0 + (counters[2] - counters0[2]) * UM_Z, abs=m.profile.z.backlash_steps * UM_Z)
    assert sim.stage.step_range("z") == guard0


def test_switch_not_found_fails_with_the_stage_stopped_and_the_frame_unchanged(sim):
    m = sim.motion
    x0, y0, z0 = m.position_um()
    counters0 = sim.stage.position_steps()
    info, _ = run_job(sim, {"max_travel_um": 100.0})
    assert info.state is JobState.failed
    assert "HomingError" in info.error and "no switch within 4082 steps" in info.error
    assert not sim.stage.is_moving()
    counters = sim.stage.position_steps()
    assert counters[:2] == counters0[:2] and counters[2] == counters0[2] - 4082
    x, y, z = m.position_um()
    assert (x, y) == (x0, y0) and z == pytest.approx(z0 - 100.0, abs=1.5)


def test_no_endstop_fails_at_once_naming_what_is_missing(sim):
    sim.endstop = None  # what the composition root gives a Pi without an [endstop] section
    counters0 = sim.stage.position_steps()
    tz0 = sim.sim.truth_stage_um()[2]
    info, _ = run_job(sim, {})
    assert info.state is JobState.failed
    assert "no endstop" in info.error and "[endstop] z_pin" in info.error and "endstops module" in info.error
    assert sim.stage.position_steps() == counters0 and sim.sim.truth_stage_um()[2] == tz0


def test_an_axis_without_a_switch_is_refused_before_anything_moves(sim):
    counters0 = sim.stage.position_steps()
    info, _ = run_job(sim, {"axes": ["z", "x"]})
    assert info.state is JobState.failed
    assert "no switch on x" in info.error and "it has z" in info.error
    assert sim.stage.position_steps() == counters0  # z was not homed first


@pytest.mark.parametrize("params, field", [({"axes": ["w"]}, "axes.0"), ({"axes": ["z", "z"]}, "axes"),
                                           ({"axes": []}, "axes"), ({"backoff_um": -1}, "backoff_um"),
                                           ({"final_backoff_um": float("nan")}, "final_backoff_um"),
                                           ({"final_backoff_um": 5, "return_to_start": True}, "params"),
                                           ({"speed": 3}, "speed")])
def test_bad_parameters_are_refused_naming_the_field(sim, params, field):
    with JobRunner(sim) as runner, pytest.raises(JobParamsError) as exc:
        runner.submit("home", params)
    assert exc.value.errors[0]["field"] == field


def test_a_step_smaller_than_the_motor_step_is_refused(sim):
    info, _ = run_job(sim, {"slow_step_um": 0.01})
    assert info.state is JobState.failed
    assert "slow_step_um: 0.01 µm is less than one z step (0.0245 µm/step)" in info.error


def test_the_boards_own_endstops_home_z_when_no_external_switch_is_configured(bench):  # noqa: F811
    em = bench.emulator(speed=50, endstops=True)
    drv = bench.driver(em)
    drv.zero()
    inst = Instrument(mode="sim", stage=drv, camera=None, nosepiece=None, endstop=None)
    inst.motion = Motion(drv, StageProfile())
    inst.motion.move_by_um(300.0, 0.0, 0.0)
    x0 = inst.motion.position_um()[0]
    em.stage.move_by_hand(dz_um=-900.0)  # the counters know nothing of it
    info, events = run_job(inst, {})
    assert info.state is JobState.completed, info.error
    assert info.result["homed"][0]["method"] == "board"
    assert [e.data["phase"] for e in events if e.event == "progress" and e.data] == ["board"]
    assert drv.position_steps()[2] == em.config.home_retreat_steps  # the firmware retreats after its zero
    z = inst.motion.position_um()[2]
    assert em.stage.true_position_um()[2] == pytest.approx(SWITCH_UM + z, abs=move_tol_um(z) + 0.3)
    assert inst.motion.position_um()[0] == x0
    # approach parameters are the firmware's own there: giving them is an error, not ignored
    info, _ = run_job(inst, {"backoff_um": 20.0})
    assert info.state is JobState.failed and "backoff_um: the board's own endstops" in info.error


# --- the server ---------------------------------------------------------------------------------------------

def test_server_runs_the_home_job_and_its_motion_takes_the_new_frame(tmp_path):
    rt = build_runtime(sim=True, sim_speed=50, config_dir=tmp_path / "cfg", data_dir=tmp_path / "data",
                       stream_fps=10)
    try:
        with TestClient(create_app(rt), headers={"X-Client-Id": "tester"}) as client:
            r = client.post("/api/v1/stage/move", json={"x_um": 400.0, "y_um": -250.0, "relative": True})
            assert r.status_code == 200, r.text
            rt.inst.stage.wait_until_idle(10)
            before = client.get("/api/v1/status").json()["stage"]
            bad = client.post("/api/v1/jobs", json={"kind": "home", "params": {"axes": ["q"]}})
            assert bad.status_code == 422 and bad.json()["field"] == "params.axes.0"
            r = client.post("/api/v1/jobs", json={"kind": "home", "params": {"axes": ["z"]}})
            assert r.status_code == 201, r.text
            assert r.json()["kind"] == "home"
            t_end = time.monotonic() + 60
            while (j := client.get(f"/api/v1/jobs/{r.json()['id']}").json())["state"] not in \
                    ("completed", "failed", "cancelled"):
                assert time.monotonic() < t_end, j
                time.sleep(0.05)
            assert j["state"] == "completed", j
            st = client.get("/api/v1/status").json()["stage"]
            assert st["z_um"] == 0.0 and st["z_steps"] == 0
            assert st["x_um"] == pytest.approx(before["x_um"], abs=2.3)
            assert st["y_um"] == pytest.approx(before["y_um"], abs=3.2)
            truth = client.get("/api/v1/sim/truth").json()["stage_um"]
            assert SWITCH_UM - (SLOW + 3) * UM_Z <= truth["z"] <= SWITCH_UM + 1e-9
            # the server's own motion layer moves in the new frame
            r = client.post("/api/v1/stage/move", json={"z_um": 100.0, "relative": False})
            assert r.status_code == 200, r.text
            rt.inst.stage.wait_until_idle(10)
            truth = client.get("/api/v1/sim/truth").json()["stage_um"]
            assert truth["z"] == pytest.approx(SWITCH_UM + 100.0, abs=move_tol_um(100.0))
    finally:
        rt.close()


# --- the CLI ------------------------------------------------------------------------------------------------

def _cli(*args: str, **kw):
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in sys.path if p)}
    return subprocess.Popen([sys.executable, "-m", "retroscope.cli", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env, **kw)


def test_cli_home_reaches_the_switch(tmp_path):
    p = _cli("home", "--sim-speed", "50", "--config-dir", str(tmp_path), "--json")
    out, err = p.communicate(timeout=120)
    assert p.returncode == 0, err
    res = json.loads(out)
    assert res["axes"] == ["z"] and res["position_um"][2] == 0.0
    assert SWITCH_UM - (SLOW + 3) * UM_Z <= res["truth_stage_um"][2] <= SWITCH_UM + 1e-9


def test_cli_home_help_and_ctrl_c_cancels(tmp_path):
    h = _cli("home", "--help")
    out, _ = h.communicate(timeout=60)
    assert h.returncode == 0 and "--axes" in out and "--final-backoff-um" in out
    import glob
    import os
    import tempfile

    t_start = time.time()
    p = _cli("home", "--sim-speed", "1", "--config-dir", str(tmp_path))  # 39 s to the switch at speed 1
    # the emulator's port appears (its run folder, `retroscope-home-*`) once the instrument is being built
    t_end = time.monotonic() + 60
    pattern = os.path.join(tempfile.gettempdir(), "retroscope-home-*", "sangaboard")
    while not any(os.path.getctime(os.path.dirname(f)) >= t_start - 1 for f in glob.glob(pattern)):
        assert time.monotonic() < t_end and p.poll() is None, "the instrument was never built"
        time.sleep(0.05)
    time.sleep(5.0)  # the driver connects and the job starts (a busy machine takes seconds); the approach takes 39 s
    p.send_signal(signal.SIGINT)
    out, err = p.communicate(timeout=30)
    assert p.returncode == 2, (out, err)
    assert "home cancelled; the stage is stopped" in err

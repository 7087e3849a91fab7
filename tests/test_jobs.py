"""The job runner: queueing, progress, cancellation, failure, validation; and the snapshot job.

The queueing and cancel tests use small jobs defined here (real jobs, run by the real runner) that drive the
real virtual stage (`SimStage`) on a fast real clock. Tests are sequenced with events, never with sleeps:
a job announces that it has started by setting an event, and a held job waits for the test to release it.
"""

from __future__ import annotations

import json
import threading
import time
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from pydantic import BaseModel, Field

from retroscope.acquisition import (
    Job,
    JobCancelled,
    JobContext,
    JobEvent,
    JobParams,
    JobParamsError,
    JobRunner,
    JobState,
    RunnerClosed,
    SnapshotParams,
    UnknownJobKind,
    register_job,
    write_png_atomic,
)
from retroscope import atomic as atomic_module
from retroscope.sim.clock import RealClock, VirtualClock
from retroscope.sim.config import load_sim_config
from retroscope.sim.mechanics import SimStage

T = 60.0  # s: upper bound for any wait in these tests; reached only when something is broken (the Pi is never quiet)
LONG_MOVE = 1_000_000  # steps: 1000 s of simulated travel, 20 s real at speed 50; always cancelled first


# --- a tiny instrument: the real virtual stage, plus what the test jobs need to report back --------------


class CountingStage(SimStage):
    """The virtual stage, counting stop() calls (so a test can see the runner stopped it)."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.stop_calls = 0

    def stop(self) -> None:
        self.stop_calls += 1
        super().stop()


@dataclass
class Rig:
    stage: CountingStage
    camera: Any = None
    log: list = field(default_factory=list)  # what the test jobs did, in order
    gates: defaultdict = field(default_factory=lambda: defaultdict(threading.Event))
    lock: threading.Lock = field(default_factory=threading.Lock)
    active: int = 0
    max_active: int = 0

    def gate(self, name: str) -> threading.Event:
        with self.lock:
            return self.gates[name]

    def note(self, *entry: Any) -> None:
        with self.lock:
            self.log.append(entry)


@pytest.fixture
def rig() -> Rig:
    clock = RealClock(speed=50)
    stage = CountingStage(load_sim_config(None).stage, clock, np.random.default_rng(0))
    return Rig(stage=stage)


@pytest.fixture
def runner(rig: Rig):
    r = JobRunner(rig, clock=rig.stage.clock)
    yield r
    assert r.shutdown(timeout_s=T), "a test job did not stop on shutdown"


class Recorder:
    """A subscriber that keeps every event and can wait for one."""

    def __init__(self) -> None:
        self.events: list[JobEvent] = []
        self._cond = threading.Condition()

    def __call__(self, event: JobEvent) -> None:
        with self._cond:
            self.events.append(event)
            self._cond.notify_all()

    def of(self, job_id: str) -> list[JobEvent]:
        with self._cond:
            return [e for e in self.events if e.job_id == job_id]

    def states(self, job_id: str) -> list[str]:
        return [e.state.value for e in self.of(job_id) if e.event == "state"]


# --- test jobs -----------------------------------------------------------------------------------------


class Done(BaseModel):
    name: str
    x_steps: int = 0


class RecordParams(JobParams):
    name: str
    steps: int = Field(20, ge=0, le=10_000)
    hold: bool = False  # wait for the test to set gate "release:<name>"


@register_job
class RecordJob(Job):
    """Notes its start and end, moves the stage a little; optionally waits to be released."""

    kind = "test.record"
    Params = RecordParams
    Result = Done

    def run(self, ctx: JobContext, params: RecordParams) -> Done:
        rig: Rig = ctx.instrument
        with rig.lock:
            rig.active += 1
            rig.max_active = max(rig.max_active, rig.active)
        try:
            rig.note("start", params.name)
            rig.gate(f"started:{params.name}").set()
            if params.hold:
                release = rig.gate(f"release:{params.name}")
                while not release.is_set():
                    ctx.sleep(0.25)  # 5 ms real: raises JobCancelled on cancel
            if params.steps:
                rig.stage.move_steps(dx=params.steps)  # refused if another job's move were still running
                ctx.wait_stage(timeout_s=60)
            rig.note("end", params.name)
            return Done(name=params.name, x_steps=rig.stage.position_steps()[0])
        finally:
            with rig.lock:
                rig.active -= 1


class ProgressParams(JobParams):
    steps: list[float] = [0.25, 0.5, 1.0]


@register_job
class ProgressJob(Job):
    """Reports the given fractions, with a message and data each."""

    kind = "test.progress"
    Params = ProgressParams
    Result = Done

    def run(self, ctx: JobContext, params: ProgressParams) -> Done:
        for i, f in enumerate(params.steps):
            ctx.progress(f, f"step {i}", {"i": i, "f": f})
        return Done(name="progress")


class NoParams(JobParams):
    pass


@register_job
class SleepJob(Job):
    """Sleeps an hour (on the runner's clock) unless cancelled."""

    kind = "test.sleep"
    Params = NoParams
    Result = Done

    def run(self, ctx: JobContext, params: NoParams) -> Done:
        rig: Rig = ctx.instrument
        rig.gate("started:sleep").set()
        try:
            ctx.sleep(3600)
        except JobCancelled:
            rig.note("raised", "sleep")
            raise
        rig.note("end", "sleep")
        return Done(name="sleep")


class MoveParams(JobParams):
    restart_after_cancel: bool = False  # misbehave: swallow the cancel, start another move and return


@register_job
class LongMoveJob(Job):
    """Starts a very long move and waits for it."""

    kind = "test.long-move"
    Params = MoveParams
    Result = Done

    def run(self, ctx: JobContext, params: MoveParams) -> Done:
        rig: Rig = ctx.instrument
        rig.stage.move_steps(dx=LONG_MOVE)
        rig.gate("started:move").set()
        try:
            ctx.wait_stage(timeout_s=1e5)
        except JobCancelled:
            rig.note("raised", "move")
            if not params.restart_after_cancel:
                raise
            rig.stage.move_steps(dx=LONG_MOVE)
            return Done(name="move")
        rig.note("end", "move")
        return Done(name="move")


class FailParams(JobParams):
    move_first: bool = False


@register_job
class FailJob(Job):
    """Raises RuntimeError('boom'), optionally in the middle of a long move."""

    kind = "test.fail"
    Params = FailParams
    Result = Done

    def run(self, ctx: JobContext, params: FailParams) -> Done:
        if params.move_first:
            ctx.instrument.stage.move_steps(dx=LONG_MOVE)
        raise RuntimeError("boom")


class YieldParams(JobParams):
    name: str = "yield"


@register_job
class YieldJob(Job):
    """Releases the hardware until gate "back:<name>" is set, takes it back, then moves 5 steps."""

    kind = "test.yield"
    Params = YieldParams
    Result = Done

    def run(self, ctx: JobContext, params: YieldParams) -> Done:
        rig: Rig = ctx.instrument
        ctx.release_hardware()
        rig.note("released", params.name)
        rig.gate(f"released:{params.name}").set()
        back = rig.gate(f"back:{params.name}")
        while not back.is_set():
            ctx.sleep(0.25)
        ctx.acquire_hardware()
        rig.note("holding", params.name)
        rig.stage.move_steps(dx=5)
        ctx.wait_stage(timeout_s=60)
        return Done(name=params.name, x_steps=rig.stage.position_steps()[0])


def wait_gate(rig: Rig, name: str) -> None:
    assert rig.gate(name).wait(T), f"gate {name!r} never set"


# --- queueing --------------------------------------------------------------------------------------------


def test_jobs_run_one_at_a_time_in_submission_order(rig: Rig, runner: JobRunner):
    first = runner.submit("test.record", {"name": "j0", "hold": True})
    wait_gate(rig, "started:j0")
    rest = [runner.submit("test.record", {"name": f"j{i}"}) for i in range(1, 6)]
    assert runner.info(first).state is JobState.running
    assert [runner.info(j).state for j in rest] == [JobState.pending] * 5  # queued behind the running one
    rig.gate("release:j0").set()
    infos = [runner.wait(j, timeout_s=T) for j in [first, *rest]]

    assert [i.state for i in infos] == [JobState.completed] * 6
    names = [f"j{i}" for i in range(6)]
    assert rig.log == [e for n in names for e in (("start", n), ("end", n))]  # FIFO, each done before the next
    assert rig.max_active == 1
    assert [i.result["x_steps"] for i in infos] == [20 * (k + 1) for k in range(6)]
    assert not rig.stage.is_moving()


def test_result_is_typed_and_listed(runner: JobRunner):
    job = runner.submit(RecordJob, RecordParams(name="typed", steps=5))
    info = runner.wait(job, timeout_s=T)
    assert info.state is JobState.completed and info.progress == 1.0 and info.error is None
    assert runner.result(job) == Done(name="typed", x_steps=5)
    assert info.result == {"name": "typed", "x_steps": 5}
    assert info.params == {"name": "typed", "steps": 5, "hold": False}
    assert [i.id for i in runner.list()] == [job]
    json.loads(info.model_dump_json())  # what the server will send


# --- progress ---------------------------------------------------------------------------------------------


def test_subscriber_gets_state_and_progress_events_in_order(runner: JobRunner):
    rec = Recorder()

    def broken(event: JobEvent) -> None:
        raise RuntimeError("subscriber bug")

    runner.subscribe(broken)  # first, so it is called before the good one every time
    runner.subscribe(rec)
    job = runner.submit("test.progress")
    info = runner.wait(job, timeout_s=T)

    assert info.state is JobState.completed
    events = rec.of(job)  # complete already: wait() returns only after the final event was delivered
    assert [(e.event, e.state.value) for e in events] == [
        ("state", "running"), ("progress", "running"), ("progress", "running"), ("progress", "running"),
        ("state", "completed")]
    progress = [e for e in events if e.event == "progress"]
    assert [e.progress for e in progress] == [0.25, 0.5, 1.0]
    assert [e.message for e in progress] == ["step 0", "step 1", "step 2"]
    assert [e.data for e in progress] == [{"i": 0, "f": 0.25}, {"i": 1, "f": 0.5}, {"i": 2, "f": 1.0}]
    assert events[-1].data == {"name": "progress", "x_steps": 0}  # the final event carries the result
    assert all(e.kind == "test.progress" for e in events)

    runner.unsubscribe(rec)
    runner.unsubscribe(broken)
    runner.wait(runner.submit("test.progress"), timeout_s=T)
    assert len(rec.events) == 5  # nothing more after unsubscribe


def test_equal_progress_is_allowed(runner: JobRunner):
    job = runner.submit("test.progress", {"steps": [0.0, 0.3, 0.3, 1.0]})
    assert runner.wait(job, timeout_s=T).state is JobState.completed


@pytest.mark.parametrize("steps, error", [
    ([0.2, 1.5], "ValueError: progress fraction must be in [0, 1] (got 1.5)"),
    ([-0.1], "ValueError: progress fraction must be in [0, 1] (got -0.1)"),
    ([float("nan")], "ValueError: progress fraction must be in [0, 1] (got nan)"),
    ([0.6, 0.4], "ValueError: progress fraction must not go back (got 0.4 after 0.6)"),
])
def test_bad_progress_fails_the_job_instead_of_clamping(runner: JobRunner, steps, error):
    job = runner.submit("test.progress", {"steps": steps})
    info = runner.wait(job, timeout_s=T)
    assert info.state is JobState.failed
    assert info.error == error
    assert info.progress <= 1.0


# --- cancellation -----------------------------------------------------------------------------------------


def test_cancel_pending_job_never_runs(rig: Rig, runner: JobRunner):
    rec = Recorder()
    runner.subscribe(rec)
    a = runner.submit("test.record", {"name": "a", "hold": True})
    wait_gate(rig, "started:a")
    b = runner.submit("test.record", {"name": "b"})
    c = runner.submit("test.record", {"name": "c"})

    info = runner.cancel(b)
    assert info.state is JobState.cancelled and info.started_s is None and info.cancel_requested
    assert runner.wait(b, timeout_s=T).state is JobState.cancelled  # settled at once, while a still runs
    assert runner.info(a).state is JobState.running

    rig.gate("release:a").set()
    assert runner.wait(a, timeout_s=T).state is JobState.completed
    assert runner.wait(c, timeout_s=T).state is JobState.completed
    assert rig.log == [("start", "a"), ("end", "a"), ("start", "c"), ("end", "c")]
    assert rec.states(b) == ["cancelled"]  # no running event: it never started
    assert runner.cancel(a).state is JobState.completed  # cancelling a finished job changes nothing


def test_cancel_running_job_in_sleep(rig: Rig, runner: JobRunner):
    rec = Recorder()
    runner.subscribe(rec)
    job = runner.submit("test.sleep")
    wait_gate(rig, "started:sleep")
    assert runner.cancel(job).cancel_requested
    info = runner.wait(job, timeout_s=T)
    assert info.state is JobState.cancelled
    assert info.result is None and info.error is None and runner.result(job) is None
    assert rig.log == [("raised", "sleep")]
    assert rec.states(job) == ["running", "cancelled"]
    assert rig.stage.stop_calls >= 1


def test_cancel_running_job_stops_the_stage(rig: Rig, runner: JobRunner):
    job = runner.submit("test.long-move")
    wait_gate(rig, "started:move")
    runner.cancel(job)
    assert runner.wait(job, timeout_s=T).state is JobState.cancelled
    assert rig.log == [("raised", "move")]  # ctx.wait_stage raised JobCancelled
    assert rig.stage.stop_calls >= 1
    assert not rig.stage.is_moving()
    x = rig.stage.position_steps()[0]
    assert 0 <= x < LONG_MOVE  # stopped part-way, and the counter says where
    assert rig.stage.position_steps()[0] == x  # and stays there

    after = runner.submit("test.record", {"name": "after", "steps": 7})  # the runner carries on
    info = runner.wait(after, timeout_s=T)
    assert info.state is JobState.completed and info.result["x_steps"] == x + 7


def test_job_that_ignores_cancel_still_ends_cancelled_with_stage_stopped(rig: Rig, runner: JobRunner):
    job = runner.submit("test.long-move", {"restart_after_cancel": True})
    wait_gate(rig, "started:move")
    runner.cancel(job)
    info = runner.wait(job, timeout_s=T)
    assert info.state is JobState.cancelled and info.result is None  # its late result is not trusted
    assert rig.log == [("raised", "move")]
    assert rig.stage.stop_calls >= 2  # once by cancel(), once more when the job ended
    assert not rig.stage.is_moving()


def test_cancel_all_cancels_running_and_queued(rig: Rig, runner: JobRunner):
    a = runner.submit("test.long-move")
    wait_gate(rig, "started:move")
    queued = [runner.submit("test.record", {"name": n}) for n in ("q1", "q2")]
    runner.cancel_all()
    assert [runner.wait(j, timeout_s=T).state for j in [a, *queued]] == [JobState.cancelled] * 3
    assert rig.log == [("raised", "move")]
    assert not rig.stage.is_moving()
    assert runner.wait(runner.submit("test.record", {"name": "next"}), timeout_s=T).state is JobState.completed


def test_shutdown_cancels_queue_and_refuses_new_jobs(rig: Rig):
    runner = JobRunner(rig, clock=rig.stage.clock)
    rec = Recorder()
    runner.subscribe(rec)
    a = runner.submit("test.record", {"name": "a", "hold": True})
    wait_gate(rig, "started:a")
    b = runner.submit("test.record", {"name": "b"})
    assert runner.shutdown(timeout_s=T)
    assert runner.info(a).state is JobState.cancelled
    assert runner.info(b).state is JobState.cancelled and runner.info(b).started_s is None
    assert rec.states(a) == ["running", "cancelled"] and rec.states(b) == ["cancelled"]
    assert rig.log == [("start", "a")]
    with pytest.raises(RunnerClosed):
        runner.submit("test.record", {"name": "c"})
    assert not runner._thread.is_alive()


# --- failure ----------------------------------------------------------------------------------------------


def test_failure_is_recorded_and_runner_keeps_working(rig: Rig, runner: JobRunner):
    rec = Recorder()
    runner.subscribe(rec)
    bad = runner.submit("test.fail", {"move_first": True})
    info = runner.wait(bad, timeout_s=T)
    assert info.state is JobState.failed
    assert info.error == "RuntimeError: boom" and info.message == "RuntimeError: boom"
    assert info.result is None
    assert rec.of(bad)[-1].message == "RuntimeError: boom"
    assert rig.stage.stop_calls >= 1 and not rig.stage.is_moving()  # a failed job's move is stopped
    assert rig.stage.position_steps()[0] < LONG_MOVE
    good = runner.submit("test.record", {"name": "good"})
    assert runner.wait(good, timeout_s=T).state is JobState.completed


def test_wait_from_a_subscriber_on_the_worker_thread_refuses_instead_of_deadlocking(rig: Rig, runner: JobRunner):
    seen: list[str] = []
    other = runner.submit("test.record", {"name": "blocker", "hold": True})
    wait_gate(rig, "started:blocker")
    probe = runner.submit("test.progress")

    def waits(event: JobEvent) -> None:
        if event.job_id == probe and event.event == "state" and event.state is JobState.running:
            try:
                runner.wait(runner.submit("test.progress"), timeout_s=T)
            except RuntimeError as e:
                seen.append(str(e))

    runner.subscribe(waits)
    rig.gate("release:blocker").set()
    assert runner.wait(other, timeout_s=T).state is JobState.completed
    assert runner.wait(probe, timeout_s=T).state is JobState.completed
    assert len(seen) == 1 and "would deadlock" in seen[0]


# --- validation -------------------------------------------------------------------------------------------


def test_bad_params_name_the_field(runner: JobRunner):
    with pytest.raises(JobParamsError) as e:
        runner.submit("test.record", {"name": "x", "steps": -3})
    assert e.value.errors[0]["field"] == "steps"
    assert "steps: Input should be greater than or equal to 0 (got -3)" in str(e.value)

    with pytest.raises(JobParamsError) as e:
        runner.submit("test.record", {"name": "x", "speed": 3})
    assert e.value.errors == [{"field": "speed", "message": "Extra inputs are not permitted (got 3)"}]

    with pytest.raises(JobParamsError, match="name: Field required"):
        runner.submit("test.record", {})

    with pytest.raises(JobParamsError, match="out: must be a path ending in .png"):
        runner.submit("snapshot", {"out": "/tmp/picture.jpg"})
    assert runner.list() == []  # nothing was queued


def test_unknown_kind_lists_the_known_ones(runner: JobRunner):
    with pytest.raises(UnknownJobKind) as e:
        runner.submit("autofocs")
    assert "autofocs" in str(e.value)
    assert "snapshot" in str(e.value) and "test.record" in str(e.value)
    assert "snapshot" in e.value.known


def test_wait_times_out_while_the_job_goes_on(rig: Rig, runner: JobRunner):
    job = runner.submit("test.record", {"name": "slow", "hold": True})
    wait_gate(rig, "started:slow")
    with pytest.raises(TimeoutError, match="still running after 0.05 s"):
        runner.wait(job, timeout_s=0.05)
    assert runner.info(job).state is JobState.running
    rig.gate("release:slow").set()
    assert runner.wait(job, timeout_s=T).state is JobState.completed


# --- the snapshot job -------------------------------------------------------------------------------------


def no_temp_files(folder: Path) -> bool:
    return not [p for p in folder.iterdir() if p.name.endswith(".tmp")]


def test_write_png_atomic_round_trips(tmp_path: Path):
    rgb = np.zeros((12, 20, 3), np.uint8)
    rgb[..., 0] = 200  # red: checks the RGB→BGR swap
    rgb[3, 5] = (1, 2, 3)
    out = tmp_path / "a.png"
    write_png_atomic(out, rgb)
    back = cv2.cvtColor(cv2.imread(str(out), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    assert np.array_equal(back, rgb)
    assert [p.name for p in tmp_path.iterdir()] == ["a.png"]
    assert out.stat().st_mode & 0o044  # readable by others as umask allows, not mkstemp's 0o600


def test_write_png_atomic_failure_leaves_old_file_and_no_temp(tmp_path: Path, monkeypatch):
    out = tmp_path / "a.png"
    out.write_bytes(b"old picture")

    def broken_replace(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(atomic_module.os, "replace", broken_replace)
    with pytest.raises(OSError, match="disk full"):
        write_png_atomic(out, np.zeros((4, 4, 3), np.uint8))
    assert out.read_bytes() == b"old picture"
    assert [p.name for p in tmp_path.iterdir()] == ["a.png"]


def test_write_png_atomic_missing_folder(tmp_path: Path):
    with pytest.raises(FileNotFoundError, match="out: folder .* does not exist"):
        write_png_atomic(tmp_path / "nope" / "a.png", np.zeros((4, 4, 3), np.uint8))
    assert list(tmp_path.iterdir()) == []


def test_snapshot_params_are_absolute(tmp_path: Path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert SnapshotParams(out="pic.PNG").out == tmp_path / "pic.PNG"
    assert SnapshotParams().out is None


@pytest.fixture(scope="module")
def sim_instrument():
    """One virtual microscope for the module: its first frame is costly (the specimen is rendered)."""
    pytest.importorskip("retroscope.sim.microscope",
                        reason="retroscope.sim.microscope (the virtual microscope's camera) is not written yet")
    from retroscope.instrument import build_sim_instrument

    clock = VirtualClock()
    instrument = build_sim_instrument(config=None, clock=clock)
    yield instrument, clock
    instrument.close()


@pytest.fixture
def sim_runner(sim_instrument):
    instrument, clock = sim_instrument
    runner = JobRunner(instrument, clock=clock)
    yield runner, instrument
    assert runner.shutdown(timeout_s=T)


def test_snapshot_writes_a_png(sim_runner, tmp_path: Path):
    runner, instrument = sim_runner
    rec = Recorder()
    runner.subscribe(rec)
    out = tmp_path / "snap.png"
    job = runner.submit("snapshot", {"out": str(out)})
    info = runner.wait(job, timeout_s=T)
    assert info.state is JobState.completed, info.error
    width, height = instrument.camera.resolution
    assert info.result["path"] == str(out)
    assert (info.result["width"], info.result["height"]) == (width, height)
    image = cv2.imread(str(out), cv2.IMREAD_COLOR)
    assert image.shape == (height, width, 3)
    assert [p.name for p in tmp_path.iterdir()] == ["snap.png"]
    progress = [e.progress for e in rec.of(job) if e.event == "progress"]
    assert progress == sorted(progress) and progress[-1] == 1.0


def test_snapshot_without_out_only_reports(sim_runner):
    runner, instrument = sim_runner
    first = runner.wait(runner.submit("snapshot"), timeout_s=T)
    second = runner.wait(runner.submit("snapshot"), timeout_s=T)
    assert first.state is second.state is JobState.completed
    assert first.result["path"] is None
    assert second.result["frame_index"] > first.result["frame_index"]  # a fresh frame each time


def test_snapshot_into_missing_folder_fails_clearly(sim_runner, tmp_path: Path):
    runner, _ = sim_runner
    job = runner.submit("snapshot", {"out": str(tmp_path / "missing" / "snap.png")})
    info = runner.wait(job, timeout_s=T)
    assert info.state is JobState.failed
    assert info.error == f"FileNotFoundError: out: folder {str(tmp_path / 'missing')!r} does not exist"
    assert list(tmp_path.iterdir()) == []
    assert runner.wait(runner.submit("snapshot"), timeout_s=T).state is JobState.completed


class LockParams(JobParams):
    pass


@register_job
class LockThenFailJob(Job):
    kind = "test.lock-then-fail"
    Params = LockParams
    Result = Done

    def run(self, ctx: JobContext, params: LockParams) -> Done:
        ctx.lock_camera()
        assert ctx.instrument.camera.locked_by == ctx.owner
        raise ValueError("after locking")


def test_camera_lock_released_when_a_job_fails(sim_runner):
    runner, instrument = sim_runner
    info = runner.wait(runner.submit("test.lock-then-fail"), timeout_s=T)
    assert info.state is JobState.failed and info.error == "ValueError: after locking"
    assert instrument.camera.locked_by is None


@register_job
class LeakyJob(Job):
    """Keeps its context after it ended (as a stray thread would)."""

    kind = "test.leaky"
    Params = NoParams
    Result = Done

    def run(self, ctx: JobContext, params: NoParams) -> Done:
        ctx.instrument.log.append(ctx)
        return Done(name="leaky")


def test_progress_after_the_job_ended_is_refused(rig: Rig, runner: JobRunner):
    rec = Recorder()
    runner.subscribe(rec)
    job = runner.submit("test.leaky")
    assert runner.wait(job, timeout_s=T).state is JobState.completed
    ctx = rig.log[0]
    with pytest.raises(RuntimeError, match="completed; it can no longer report progress"):
        ctx.progress(1.0, "late")
    assert rec.states(job) == ["running", "completed"] and len(rec.of(job)) == 2


# --- releasing the hardware ---------------------------------------------------------------------------------


def test_a_job_that_releases_the_hardware_lets_the_queue_run_and_takes_it_back(rig: Rig, runner: JobRunner):
    y = runner.submit("test.yield")
    wait_gate(rig, "released:yield")
    assert runner.info(y).state is JobState.running and runner.info(y).holding is False
    a = runner.submit("test.record", {"name": "a", "steps": 10})
    assert runner.wait(a, timeout_s=T).state is JobState.completed  # ran while the yielding job waited
    assert runner.info(y).state is JobState.running
    b = runner.submit("test.record", {"name": "b", "hold": True})
    wait_gate(rig, "started:b")
    assert runner.info(b).holding is True
    rig.gate("back:yield").set()
    time.sleep(0.1)
    assert runner.info(y).holding is False  # waits for b, the holder, to end
    c = runner.submit("test.record", {"name": "c", "steps": 1})
    rig.gate("release:b").set()
    info = runner.wait(y, timeout_s=T)
    assert info.state is JobState.completed and info.result["x_steps"] == 10 + 20 + 5
    assert runner.wait(c, timeout_s=T).state is JobState.completed
    # the job taking the hardware back goes before the queued c
    assert rig.log.index(("holding", "yield")) < rig.log.index(("start", "c"))
    assert rig.max_active == 1  # never two of the moving jobs at once


def test_cancelling_a_released_job_leaves_the_holders_move_alone(rig: Rig, runner: JobRunner):
    y = runner.submit("test.yield")
    wait_gate(rig, "released:yield")
    m = runner.submit("test.long-move")
    wait_gate(rig, "started:move")
    stops = rig.stage.stop_calls
    runner.cancel(y)
    assert runner.wait(y, timeout_s=T).state is JobState.cancelled
    assert rig.stage.stop_calls == stops and rig.stage.is_moving()  # the long move goes on
    assert runner.info(m).state is JobState.running
    runner.cancel_all()
    assert runner.wait(m, timeout_s=T).state is JobState.cancelled and not rig.stage.is_moving()


def test_a_job_error_says_what_to_do_and_what_was_put_right():
    from retroscope.devices.sangaboard_protocol import ReplyTimeout, WaitCancelled
    from retroscope.jobs.runner import describe_error

    e = ReplyTimeout("no reply from the Sangaboard on /dev/ttyACM0 to 'p?' within 2.0 s")
    e.add_note("Put back: the 4x objective.")
    text = describe_error(e)
    assert text.startswith("ReplyTimeout: no reply from the Sangaboard")  # the type stays first (clients match it)
    assert "check the Sangaboard's USB cable and power" in text and text.endswith("Put back: the 4x objective.")
    assert describe_error(WaitCancelled("cancelled")) == "WaitCancelled: cancelled"  # nothing to advise
    assert describe_error(ValueError()) == "ValueError"

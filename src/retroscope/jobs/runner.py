"""The job runner: every workflow is a job with typed parameters, progress events, cancellation and a typed result.

One job at a time holds the hardware (stage, camera settings); submitted jobs queue in order behind it (FIFO,
never two holding at a time). The CLI, the server and the UI all start jobs through a `JobRunner`; none of them
runs a workflow itself.

A job is a `Job` subclass with `kind`, `Params` and `Result` pydantic models and a `run(ctx, params)` that
returns a `Result` (or something `Result.model_validate` accepts). It reports through `ctx.progress(...)` and
must notice cancellation: `ctx.sleep`, `ctx.wait_stage` and `ctx.progress` raise `JobCancelled` once the job is
cancelled, and long loops call `ctx.check_cancelled()`.

Rules the runner enforces (and the tests check):

- States: `pending` → `running` → one of `completed`, `cancelled`, `failed`; or `pending` → `cancelled`.
  A job cancelled while pending never runs.
- `cancel()` of a running job sets its cancel flag and stops the stage at once (the emergency-stop path does
  not wait for the job to notice). A job seen `running` by `cancel()` always ends `cancelled`, even if its
  `run` was just returning: a cancel stopped the stage under it, so its result is not trusted. Whenever a job
  ends other than `completed` the stage is stopped again, in case the job started a move after the cancel.
- A job that raises ends `failed` with `error = "ExceptionType: message"`; the runner carries on with the
  next job. An exception raised after the job was cancelled (e.g. a device error caused by the stop) counts
  as the cancellation, not as a failure.
- Progress: `fraction` must be a finite number in [0, 1] and never smaller than the fraction reported before.
  Anything else is a bug in the job, so `ctx.progress` raises `ValueError` (the job then fails with that
  message) instead of clamping silently. A job with phases maps each phase onto its own sub-range.
- Hardware: a job starts holding the hardware. `ctx.release_hardware()` lets go of it while the job waits or
  only reads the camera (a time-lapse between points, a video recording): the next queued job then starts, and
  `JobInfo.holding` is False so the server lets manual moves through. `ctx.acquire_hardware()` takes it back,
  waiting until the job holding it ends or releases it (a job taking it back goes before the queued ones). Each
  job runs on its own thread; a cancel stops the stage only if the cancelled job holds the hardware (a
  released job's cancel must not stop another job's or the user's move; the emergency stop always stops it).
- Events: per job, subscribers see `running`, then the progress events in the order reported, then the final
  state event (carrying the result JSON in `data` when completed, the error in `message` when failed). A
  raising subscriber is logged and skipped; it never affects the job or the other subscribers. `wait()`
  returns only after the final event has been delivered to every subscriber.
"""

from __future__ import annotations

import contextlib
import json
import logging
import threading
import time
import uuid
from collections import OrderedDict, deque
from enum import Enum
from pathlib import Path
from typing import Any, Callable, ClassVar, Literal, Protocol

from pydantic import BaseModel, ConfigDict, ValidationError

from retroscope.devices.protocols import StageTimeout

log = logging.getLogger(__name__)

WAIT_SLICE_S = 0.1  # how often a blocking wait looks at the cancel flag


class JobState(str, Enum):
    pending = "pending"
    running = "running"
    completed = "completed"
    cancelled = "cancelled"
    failed = "failed"

    @property
    def finished(self) -> bool:
        return self in (JobState.completed, JobState.cancelled, JobState.failed)


class JobEvent(BaseModel):
    """A state change (`event="state"`) or a progress report (`event="progress"`) of one job.

    The final state event of a completed job carries the result in `data`; a failed one the error in `message`.
    """

    model_config = ConfigDict(frozen=True)

    job_id: str
    kind: str  # the job's kind, e.g. "snapshot"
    event: Literal["state", "progress"]
    state: JobState
    progress: float
    message: str = ""
    data: dict | None = None
    time_s: float  # wall clock (time.time())


class JobInfo(BaseModel):
    id: str
    kind: str
    state: JobState
    progress: float
    message: str
    result: dict | None  # the Result model as JSON
    error: str | None  # "ExceptionType: message" when failed
    params: dict  # the validated Params as JSON
    cancel_requested: bool = False  # cancel() was called; a running job may still be winding down
    holding: bool = False  # running and driving the hardware now (False while it released it, see the module doc)
    created_s: float
    started_s: float | None = None
    finished_s: float | None = None
    retries: int = 0  # lost serial replies the motion layer resolved and retried while this job drove the stage


class JobCancelled(Exception):
    """Raised inside a running job once it has been cancelled."""


class JobError(Exception):
    """Base of the runner's own errors."""


class MissingMotionLayer(JobError, ValueError):
    """The job moves by µm, and the instrument has no motion layer (no stage profile)."""


class UnknownJobKind(JobError, ValueError):
    def __init__(self, kind: str, known: list[str]) -> None:
        super().__init__(f"unknown job kind {kind!r}; known kinds: {', '.join(known) or '(none)'}")
        self.kind = kind
        self.known = list(known)


class JobNotFound(JobError, LookupError):
    def __init__(self, job_id: str) -> None:
        super().__init__(f"no job with id {job_id!r}")
        self.job_id = job_id


class RunnerClosed(JobError, RuntimeError):
    """`submit` after `shutdown`."""


class JobParamsError(JobError, ValueError):
    """Parameters refused at submit time. `errors` lists `{"field", "message"}` for each bad field."""

    def __init__(self, kind: str, err: ValidationError) -> None:
        self.kind = kind
        self.errors: list[dict[str, str]] = []
        parts = []
        for e in err.errors():
            field = ".".join(str(p) for p in e["loc"]) or "params"
            msg = e["msg"].removeprefix("Value error, ")
            if e["type"] != "missing":
                msg += f" (got {e['input']!r})"
            self.errors.append({"field": field, "message": msg})
            parts.append(f"{field}: {msg}")
        super().__init__(f"{kind} parameters: " + "; ".join(parts))


class JobParams(BaseModel):
    """Base for job parameters: unknown fields are refused rather than silently ignored."""

    model_config = ConfigDict(extra="forbid")


class Job:
    """Base class of all jobs. Subclasses set `kind`, `Params`, `Result` and implement `run`."""

    kind: ClassVar[str]
    Params: ClassVar[type[BaseModel]] = JobParams
    Result: ClassVar[type[BaseModel]]
    # True: the job honours `runner.finish(id)` (end early and keep what it has, e.g. a recording)
    finishable: ClassVar[bool] = False
    # fields a request may carry besides the Params, which `fill_defaults` turns into Params (name → description)
    request_fields: ClassVar[dict[str, str]] = {}

    def run(self, ctx: "JobContext", params: Any) -> BaseModel:
        raise NotImplementedError

    # -- what the job declares to the server (no branch on kind there) -------------------------------------------
    @classmethod
    def fill_defaults(cls, params: dict, env: "JobEnvironment") -> dict:
        """Fill, from the session, what a client need not know (folders, profiles, the position); never a
        workflow. Default: a `config_dir` the Params have is the session's; a `store` (a gallery entry) gets the
        session's catalog fields unless the client sent `store: null`."""
        fields = cls.Params.model_fields
        if "config_dir" in fields:
            params.setdefault("config_dir", str(env.config_dir))
        if "store" in fields:
            cls.fill_store(params, env)
        return params

    @classmethod
    def fill_store(cls, params: dict, env: "JobEnvironment") -> None:
        """The gallery entry (`store`): the session's catalog fields, unless the client sent `store: null`."""
        if params.get("store", {}) is not None:
            params["store"] = env.store_defaults(params.get("store"), stills=params.get("camera") == "stills")

    @classmethod
    def describe_result(cls, result: dict) -> dict:
        """The result as the server shows it: `capture_ids` always (one capture or several), and the
        `report_name` of a report (GET /calibration/reports/{name})."""
        if result.get("capture_id") and "capture_ids" not in result:
            result = {**result, "capture_ids": [result["capture_id"]]}
        if isinstance(result.get("report"), str):
            from pathlib import Path

            result = {**result, "report_name": Path(result["report"]).parent.name}
        return result

    @classmethod
    def on_completed(cls, result: dict, env: "JobEnvironment") -> None:
        """What the session does when the job has completed. Default: a job that may write the profiles
        (a `write_profile` parameter) has the motion layer take them up."""
        if "write_profile" in cls.Params.model_fields:
            env.reload_profiles()


class JobEnvironment(Protocol):
    """What a job's declarations get from the server's session (`retroscope.server.jobsetup.JobSetup`)."""

    config_dir: Path
    data_dir: Path
    library_root: Path

    @property
    def session(self) -> Any: ...  # retroscope.instrument.Session
    def store_defaults(self, store: dict | None, stills: bool = False) -> dict: ...
    def new_folder(self, what: str, prefix: str) -> Path: ...  # a fresh folder under the data dir, e.g. scans/
    def view_matrix(self, objective_profile: Any) -> Any: ...  # A for the camera mode in use, or None
    def capture(self, capture_id: str) -> Any: ...  # a catalog record; a 422 naming params.capture_id if none
    def fill_defaults(self, kind: str, params: dict) -> dict: ...  # another kind's (a time-lapse's action)
    def reload_profiles(self) -> None: ...
    def position_set(self) -> None: ...  # the position was set from outside the moves: watch again from here
    def publish(self, event: dict) -> None: ...


def describe_error(e: BaseException) -> str:
    """`"ExceptionType: message"` (just the type when the message is empty), then what to do where the error
    says (its `advice`) and what the job put right on its way out (its notes)."""
    text = str(e)
    out = f"{type(e).__name__}: {text}" if text else type(e).__name__
    advice = getattr(e, "advice", "")
    if advice:
        out += f" — {advice}"
    return " ".join([out, *getattr(e, "__notes__", ())])


from retroscope.jobs.registry import _check_job_class, job_class, job_kinds, register_job  # noqa: E402,F401

class JobContext:
    """What a running job gets: the instrument, progress reporting and cancellation."""

    def __init__(self, runner: "JobRunner", rec: "_Record", instrument: Any, clock: Any) -> None:
        self._runner = runner
        self._rec = rec
        self._cancel = rec.cancel_event
        self._clock = clock
        self.job_id = rec.id
        self.kind = rec.cls.kind
        self.instrument = instrument
        self.owner = f"job:{rec.id}"  # camera lock owner; the runner unlocks it when the job ends
        self._exits = contextlib.ExitStack()

    def progress(self, fraction: float, message: str = "", data: dict | BaseModel | None = None) -> None:
        """Report progress: `fraction` in [0, 1], not below the last one; `data` a JSON-able dict or a model.

        Raises `ValueError` for a bad fraction (see the module doc) and `JobCancelled` once cancelled.
        """
        if isinstance(fraction, bool):
            raise ValueError(f"progress fraction must be a number in [0, 1] (got {fraction!r})")
        try:
            f = float(fraction)
        except (TypeError, ValueError):
            raise ValueError(f"progress fraction must be a number in [0, 1] (got {fraction!r})") from None
        if not (0.0 <= f <= 1.0):  # also refuses NaN
            raise ValueError(f"progress fraction must be in [0, 1] (got {fraction!r})")
        if isinstance(data, BaseModel):
            data = data.model_dump(mode="json")
        elif data is not None and not isinstance(data, dict):
            raise TypeError(f"progress data must be a dict or a pydantic model (got {type(data).__name__})")
        self._runner._report(self._rec, f, str(message), data)

    @property
    def cancelled(self) -> bool:
        return self._cancel.is_set()

    def session(self, config_dir=None):
        """The instrument's one session (motion layer, profile store, library): the run's, or one opened on the
        stored profiles of `config_dir` for a bare instrument. Jobs never build their own Motion."""
        from retroscope.instrument import session_of

        return session_of(self.instrument, config_dir)

    def drive(self, session=None, *, timeout_s: float = 600.0, **profiles):
        """The session's motion layer, driven by this job (its stage wait and cancel check) until the job ends;
        `profiles` (`profile=`, `objective=`) replace the motion layer's until then."""
        motion = (session or self.session()).motion
        retries_before = motion.retries
        self._exits.callback(lambda: setattr(self._rec, "retries", self._rec.retries + motion.retries
                                             - retries_before))  # the job's share, however it ends
        return self._exits.enter_context(motion.driven_by(
            wait=lambda: self.wait_stage(timeout_s), check_cancelled=self.check_cancelled, **profiles))

    def require_motion(self):
        """The instrument's motion layer; `MissingMotionLayer` (the job fails at once) when it has none."""
        motion = getattr(self.instrument, "motion", None)
        if motion is None:
            raise MissingMotionLayer(f"{self.kind} needs the motion layer (a stage profile); none is configured")
        return motion

    @property
    def cancel_event(self) -> threading.Event:
        """Set when the job is cancelled: for lower layers that take a cancel event (homing), not to be set here."""
        return self._cancel

    def check_cancelled(self) -> None:
        if self._cancel.is_set():
            raise JobCancelled(f"job {self.job_id} cancelled")

    def sleep(self, dt_s: float) -> None:
        """Wait `dt_s` s (on the runner's clock, if it was given one); raises `JobCancelled` early on cancel."""
        self.check_cancelled()
        if self._clock is not None:
            self._clock.wait(self._cancel, dt_s)
        else:
            self._cancel.wait(max(dt_s, 0.0))
        self.check_cancelled()

    def wait_wall(self, dt_s: float) -> None:
        """Wait `dt_s` s of wall-clock time (what a viewer or a specimen lives by, whatever the simulator's
        speed); raises `JobCancelled` early on cancel."""
        self.check_cancelled()
        self._cancel.wait(max(dt_s, 0.0))
        self.check_cancelled()

    def wait_stage(self, timeout_s: float = 60.0) -> None:
        """Wait for the stage to stop, in slices so a cancel is noticed; `StageTimeout` after `timeout_s`.

        Raises `JobCancelled` if cancelled, also when the stage went idle because the cancel stopped it.
        The timeout is counted in the stage's own time (a virtual clock may compress it).
        """
        stage = self.instrument.stage
        waited = 0.0
        while True:
            self.check_cancelled()
            dt = min(WAIT_SLICE_S, timeout_s - waited)
            if dt <= 0:
                raise StageTimeout(f"stage still moving after {timeout_s} s")
            try:
                stage.wait_until_idle(dt)
                break
            except StageTimeout:
                waited += dt
        self.check_cancelled()

    def lock_camera(self) -> None:
        """Freeze camera settings for this job; released by the runner however the job ends."""
        self.instrument.camera.lock(self.owner)

    @property
    def holding(self) -> bool:
        return self._rec.holding

    @property
    def finish_requested(self) -> bool:
        """`runner.finish()` asked this job to end early and keep its result (only `finishable` jobs look)."""
        return self._rec.finish_event.is_set()

    def release_hardware(self) -> None:
        """Let go of the stage and the camera settings (this job's camera lock ends) until `acquire_hardware()`:
        queued jobs and manual moves may then run. The job keeps running (it may still read frames)."""
        self._runner._release_hardware(self._rec, self.owner)

    def acquire_hardware(self) -> None:
        """Take the hardware back: waits until the job holding it ends or releases it; `JobCancelled` on cancel."""
        self._runner._acquire_hardware(self._rec)


class _Record:
    def __init__(self, job_id: str, cls: type[Job], params: BaseModel) -> None:
        self.id = job_id
        self.cls = cls
        self.params = params
        self.params_json = params.model_dump(mode="json")  # once: infos cost the same whatever the params hold
        self.params_bytes = len(json.dumps(self.params_json, default=str))
        self.state = JobState.pending
        self.progress = 0.0
        self.message = ""
        self.result: BaseModel | None = None
        self.result_json: dict | None = None
        self.error: str | None = None
        self.created_s = time.time()
        self.started_s: float | None = None
        self.finished_s: float | None = None
        self.cancel_event = threading.Event()
        self.settled = False  # finished and its final event delivered: what wait() waits for
        self.holding = False  # drives the hardware now (the runner's one holder)
        self.finish_event = threading.Event()  # finish(): end early, keeping the result
        self.retries = 0  # see JobInfo.retries

    def info(self, max_params_bytes: int | None = None) -> JobInfo:
        """`max_params_bytes`: params larger than this are left out (`{"omitted_bytes": n}`): a list or a status
        poll then costs the same whatever a job holds (a 200 k point scan made every /status take 2 s)."""
        params = self.params_json if max_params_bytes is None or self.params_bytes <= max_params_bytes \
            else {"omitted_bytes": self.params_bytes}
        return JobInfo.model_construct(id=self.id, kind=self.cls.kind, state=self.state, progress=self.progress,
                                       message=self.message, result=self.result_json, error=self.error,
                                       params=params, cancel_requested=self.cancel_event.is_set(),
                                       holding=self.holding, created_s=self.created_s, started_s=self.started_s,
                                       finished_s=self.finished_s, retries=self.retries)

    def event(self, kind: Literal["state", "progress"], data: dict | None = None) -> JobEvent:
        return JobEvent(job_id=self.id, kind=self.cls.kind, event=kind, state=self.state,
                        progress=self.progress, message=self.message, data=data, time_s=time.time())


class JobRunner:
    """Runs jobs in submission order, one holding the hardware at a time; each job on its own thread.

    Subscriber callbacks are called synchronously from the job's thread (keep them quick: hand the event to
    a queue), except the `cancelled` event of a job cancelled while still pending, which comes from the
    thread that cancelled it; a subscriber may therefore be called from several threads at once. Callbacks may
    call the runner (submit, cancel, info); `wait()` from a callback on a job's thread for an unfinished
    job raises `RuntimeError` rather than deadlock. `clock` (optional, with `wait(event, dt_s)`) is what
    `ctx.sleep` waits on; without it, the wall clock.
    """

    def __init__(self, instrument: Any, *, clock: Any = None, max_history: int = 1000) -> None:
        self.instrument = instrument
        self._clock = clock
        self._max_history = max_history
        self._cond = threading.Condition()
        self._jobs: OrderedDict[str, _Record] = OrderedDict()
        self._queue: deque[str] = deque()
        self._running: dict[str, _Record] = {}  # started, not finished (at most one of them holding)
        self._holder: _Record | None = None  # the job that holds the hardware
        self._reacquiring: deque[_Record] = deque()  # released jobs waiting to take the hardware back
        self._job_threads: dict[int, threading.Thread] = {}  # ident → thread of each running job
        self._subscribers: list[Callable[[JobEvent], None]] = []
        self._closed = False
        self._thread = threading.Thread(target=self._dispatch, name="retroscope-jobs", daemon=True)
        self._thread.start()

    # -- public API ---------------------------------------------------------------------------------

    def submit(self, kind_or_cls: str | type[Job], params: dict | BaseModel | None = None) -> str:
        """Validate `params` and queue the job; returns its id.

        An unknown kind raises `UnknownJobKind`, bad params `JobParamsError`, a shut-down runner `RunnerClosed`.
        """
        if isinstance(kind_or_cls, str):
            cls = job_class(kind_or_cls)
        else:
            _check_job_class(kind_or_cls)
            cls = kind_or_cls
        if isinstance(params, BaseModel):
            params = params.model_dump()  # revalidated: a model may have been mutated, and the queue keeps a copy
        try:
            p = cls.Params.model_validate({} if params is None else params)
        except ValidationError as e:
            raise JobParamsError(cls.kind, e) from None
        rec = _Record(uuid.uuid4().hex[:12], cls, p)
        with self._cond:
            if self._closed:
                raise RunnerClosed("job runner is shut down")
            self._jobs[rec.id] = rec
            self._queue.append(rec.id)
            self._prune()
            self._cond.notify_all()
        return rec.id

    def info(self, job_id: str) -> JobInfo:
        with self._cond:
            return self._get(job_id).info()

    def result(self, job_id: str) -> BaseModel | None:
        """The typed Result of a completed job (None otherwise)."""
        with self._cond:
            return self._get(job_id).result

    def list(self, max_params_bytes: int | None = None) -> list[JobInfo]:
        with self._cond:
            return [r.info(max_params_bytes) for r in self._jobs.values()]

    def cancel(self, job_id: str) -> JobInfo:
        """Pending: cancelled at once, never runs. Running: flag set and the stage stopped now; the job ends
        `cancelled` once it notices. Finished: unchanged. Returns the job's info after the call."""
        with self._cond:
            rec = self._get(job_id)
            was = rec.state
            if was is JobState.pending:
                self._cancel_pending(rec)
            elif was is JobState.running:
                rec.cancel_event.set()
                if rec.holding:
                    self._stop_stage()  # under the lock, so the next job cannot have started yet
                self._cond.notify_all()  # a job waiting to take the hardware back notices
            info = rec.info()
        if was is JobState.pending:
            self._finish_event(rec, rec.event("state"))
        return info

    def finish(self, job_id: str) -> JobInfo:
        """Ask a running `finishable` job to end early and keep its result (a recording stopped by the user).
        `ValueError` if the job is not running or cannot finish early (cancel it instead)."""
        with self._cond:
            rec = self._get(job_id)
            if not rec.cls.finishable:
                raise ValueError(f"job {job_id} ({rec.cls.kind}) cannot finish early; cancel it instead")
            if rec.state is not JobState.running:
                raise ValueError(f"job {job_id} is {rec.state.value}, not running")
            rec.finish_event.set()
            self._cond.notify_all()
            return rec.info()

    def cancel_all(self, spare: set[str] | frozenset[str] = frozenset(), stop_stage: bool = True) -> None:
        """Cancel the running jobs (stopping the stage) and every queued one. For the emergency stop. `spare`:
        ids of running jobs that do not hold the hardware and are left to end by themselves (a recording that
        was asked to finish keeps its video); a job holding the hardware is never spared."""
        with self._cond:
            for running in self._running.values():
                if running.id in spare and not running.holding:
                    continue
                running.cancel_event.set()
            self._cond.notify_all()
            if stop_stage:  # the e-stop stops it itself (latched, acknowledged or not)
                self._stop_stage()  # always, and first: the stage may be moving without a job, too
            dropped = [self._jobs[i] for i in self._queue]
            for rec in dropped:
                self._cancel_pending(rec)
        for rec in dropped:
            self._finish_event(rec, rec.event("state"))

    def wait(self, job_id: str, timeout_s: float | None = None) -> JobInfo:
        """Block until the job has finished and its final event is delivered; `TimeoutError` after `timeout_s`
        (None: no limit). The job keeps going after a timeout."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        with self._cond:
            rec = self._get(job_id)
            if not rec.settled and threading.get_ident() in self._job_threads:
                if rec.state.finished:
                    return rec.info()  # called from a subscriber of this job's own final event
                raise RuntimeError(f"wait() for job {job_id} from the job runner's own thread would deadlock")
            while not rec.settled:
                left = None if deadline is None else deadline - time.monotonic()
                if left is not None and left <= 0:
                    raise TimeoutError(f"job {job_id} ({rec.cls.kind}) still {rec.state.value} after {timeout_s} s")
                self._cond.wait(left)
            return rec.info()

    def subscribe(self, callback: Callable[[JobEvent], None]) -> None:
        with self._cond:
            self._subscribers.append(callback)

    def unsubscribe(self, callback: Callable[[JobEvent], None]) -> None:
        with self._cond:
            if callback in self._subscribers:
                self._subscribers.remove(callback)

    @property
    def closed(self) -> bool:
        return self._closed

    def shutdown(self, timeout_s: float = 10.0) -> bool:
        """Refuse new jobs, cancel the queued ones and the running one, then stop the worker thread.

        Returns False if the running job did not end within `timeout_s` (it is then left to notice the cancel).
        """
        with self._cond:
            self._closed = True
        self.cancel_all()
        with self._cond:
            self._cond.notify_all()
        if threading.get_ident() in self._job_threads:
            return True  # called from a subscriber: the threads exit once this job's events are out
        deadline = time.monotonic() + timeout_s
        self._thread.join(timeout_s)
        with self._cond:
            threads = list(self._job_threads.values())
        for t in threads:
            t.join(max(0.0, deadline - time.monotonic()))
        if self._thread.is_alive() or any(t.is_alive() for t in threads):
            log.warning("job runner: the running job did not stop within %s s of shutdown", timeout_s)
            return False
        return True

    def __enter__(self) -> "JobRunner":
        return self

    def __exit__(self, *exc: object) -> None:
        self.shutdown()

    # -- internals ----------------------------------------------------------------------------------

    def _get(self, job_id: str) -> _Record:
        rec = self._jobs.get(job_id)
        if rec is None:
            raise JobNotFound(job_id)
        return rec

    def _cancel_pending(self, rec: _Record) -> None:  # caller holds the lock
        self._queue.remove(rec.id)
        rec.cancel_event.set()
        rec.state = JobState.cancelled
        rec.message = "cancelled before it started"
        rec.finished_s = time.time()

    def _finish_event(self, rec: _Record, event: JobEvent) -> None:
        try:
            self._emit(event)
        finally:
            with self._cond:
                rec.settled = True
                self._cond.notify_all()

    def _prune(self) -> None:  # caller holds the lock; forget the oldest finished jobs
        excess = len(self._jobs) - self._max_history
        if excess <= 0:
            return
        for job_id in [i for i, r in self._jobs.items() if r.state.finished][:excess]:
            del self._jobs[job_id]

    def _stop_stage(self) -> None:
        stage = getattr(self.instrument, "stage", None)
        if stage is None:
            return
        try:
            stage.stop()
        except Exception:
            log.exception("stage.stop() failed")

    def _emit(self, event: JobEvent) -> None:
        with self._cond:
            subscribers = list(self._subscribers)
        for cb in subscribers:
            try:
                cb(event)
            except Exception:  # a broken subscriber must not kill the runner or the job
                log.exception("job event subscriber %r failed", cb)

    def _report(self, rec: _Record, fraction: float, message: str, data: dict | None) -> None:
        with self._cond:
            if rec.cancel_event.is_set():
                raise JobCancelled(f"job {rec.id} cancelled")
            if rec.state is not JobState.running:
                raise RuntimeError(f"job {rec.id} is {rec.state.value}; it can no longer report progress")
            if fraction < rec.progress:
                raise ValueError(f"progress fraction must not go back (got {fraction!r} after {rec.progress!r})")
            rec.progress = fraction
            rec.message = message
            event = rec.event("progress", data)
        # delivered outside the lock (a subscriber may call the runner, or wait on a thread that does). The
        # order still holds: this job's final state event comes later from this same thread.
        self._emit(event)

    def _dispatch(self) -> None:
        """Start the next queued job whenever nobody holds the hardware (nor waits to take it back)."""
        while True:
            with self._cond:
                while not self._closed and not (self._queue and self._holder is None and not self._reacquiring):
                    self._cond.wait()
                if self._closed and not self._queue:
                    return  # closed and drained
                if not (self._queue and self._holder is None and not self._reacquiring):
                    self._cond.wait(WAIT_SLICE_S)
                    continue
                rec = self._jobs[self._queue.popleft()]
                rec.state = JobState.running
                rec.started_s = time.time()
                rec.holding = True
                self._holder = rec
                self._running[rec.id] = rec
                t = threading.Thread(target=self._job_thread, args=(rec,), name=f"retroscope-job-{rec.id}",
                                     daemon=True)
                t.start()
                self._job_threads[t.ident] = t
                self._cond.notify_all()

    def _job_thread(self, rec: _Record) -> None:
        try:
            with self._cond:
                event = rec.event("state")
            self._emit(event)
            self._run(rec)
        except BaseException:  # the runner's own bug: never leave a job running or a waiter hanging
            log.exception("job runner: internal error around job %s", rec.id)
            with self._cond:
                if not rec.state.finished:
                    rec.state = JobState.failed
                    rec.error = rec.message = "internal error in the job runner (see the log)"
                    rec.finished_s = time.time()
                self._let_go(rec)
                rec.settled = True
                self._cond.notify_all()
        finally:
            with self._cond:
                self._job_threads.pop(threading.get_ident(), None)
                self._cond.notify_all()

    def _let_go(self, rec: _Record) -> None:  # caller holds the lock; the job is over
        self._running.pop(rec.id, None)
        if self._holder is rec:
            self._holder = None
        rec.holding = False
        if rec in self._reacquiring:
            self._reacquiring.remove(rec)

    def _release_hardware(self, rec: _Record, owner: str) -> None:
        with self._cond:
            if self._holder is not rec:
                return
            self._release_camera(owner)  # the next job may need to lock the camera settings
            self._holder = None
            rec.holding = False
            self._cond.notify_all()

    def _acquire_hardware(self, rec: _Record) -> None:
        with self._cond:
            if self._holder is rec:
                return
            self._reacquiring.append(rec)
            try:
                while not (self._holder is None and self._reacquiring[0] is rec):
                    if rec.cancel_event.is_set():
                        raise JobCancelled(f"job {rec.id} cancelled")
                    self._cond.wait(WAIT_SLICE_S)
                if rec.cancel_event.is_set():
                    raise JobCancelled(f"job {rec.id} cancelled")
                self._holder = rec
                rec.holding = True
            finally:
                if rec in self._reacquiring:
                    self._reacquiring.remove(rec)
                self._cond.notify_all()

    def _run(self, rec: _Record) -> None:
        ctx = JobContext(self, rec, self.instrument, self._clock)
        result: BaseModel | None = None
        result_json: dict | None = None
        error: str | None = None
        failure: BaseException | None = None
        cancelled = False
        cancel_notes: list[str] = []  # what the job put right on its way out (e.g. a calibration's put-back)
        try:
            ctx.check_cancelled()
            with ctx._exits:  # noqa: SLF001  (what the job entered for its run, left however it ends)
                out = rec.cls().run(ctx, rec.params)
            result = out if isinstance(out, rec.cls.Result) else rec.cls.Result.model_validate(out)
            result_json = result.model_dump(mode="json")
        except JobCancelled as e:
            cancelled = True
            cancel_notes = list(getattr(e, "__notes__", ()))
        except BaseException as e:  # anything a job raises ends that job, never the runner
            failure = e
            error = describe_error(e)
        with self._cond:
            # decided under the lock: a cancel() that saw this job running wins over a late result
            if cancelled or rec.cancel_event.is_set():
                if failure is not None:
                    log.debug("job %s raised after its cancel: %s", rec.id, error)
                state, result, result_json, error = JobState.cancelled, None, None, None
            elif failure is not None:
                state = JobState.failed
            else:
                state = JobState.completed
            if state is not JobState.completed and rec.holding:
                self._stop_stage()  # again: the job may have started a move after a cancel
            self._release_camera(ctx.owner)
            rec.state = state
            rec.result = result
            rec.result_json = result_json
            rec.error = error
            rec.finished_s = time.time()
            if state is JobState.completed:
                rec.progress = 1.0
                rec.message = rec.message or "completed"
            elif state is JobState.cancelled:
                rec.message = " ".join(["cancelled.", *cancel_notes]) if cancel_notes else "cancelled"
            else:
                rec.message = error or ""
            self._let_go(rec)
            self._prune()
            self._cond.notify_all()
            event = rec.event("state", result_json)
        if state is JobState.failed:
            log.error("job %s (%s) failed: %s", rec.id, rec.cls.kind, error, exc_info=failure)
        self._finish_event(rec, event)

    def _release_camera(self, owner: str) -> None:
        camera = getattr(self.instrument, "camera", None)
        try:
            if camera is not None and camera.locked_by == owner:
                camera.unlock(owner)
        except Exception:
            log.exception("camera unlock failed")

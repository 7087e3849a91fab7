"""Jobs on the server: submitting one (who may, the link, paths in params, the session's defaults), its JSON,
finishing and cancelling it, and turning the runner's events into the declared events (`server/events.py`).
No branch on a job's kind lives here: each job declares its defaults, result and what follows completion."""

from __future__ import annotations

import logging

from retroscope.acquisition import JobEvent, JobRunner, JobState
from retroscope.server.errors import ServerError
from retroscope.server.guard import param_path_error, resolve_param_paths

log = logging.getLogger(__name__)


def running_job(runner: JobRunner):
    """The running job that holds the hardware, else any running one (a time-lapse between points, a recording)."""
    running = [i for i in runner.list(max_params_bytes=0) if i.state is JobState.running]
    return next((i for i in running if i.holding), running[0] if running else None)


def job_active(runner: JobRunner):
    """The job that drives the hardware now, or will: a pending job, or a running one that holds it."""
    for info in runner.list(max_params_bytes=0):
        if info.state is JobState.pending or (info.state is JobState.running and info.holding):
            return info
    return None


def job_holds_hardware(runner: JobRunner) -> bool:
    job = running_job(runner)
    return job is not None and job.holding


class JobService:
    def __init__(self, runner: JobRunner, control, setup, events, *, data_dir, config_dir) -> None:
        self.runner = runner
        self._control = control
        self._setup = setup  # the JobEnvironment jobs declare their defaults and follow-ups against
        self._events = events
        self._data_dir = data_dir
        self._config_dir = config_dir
        runner.subscribe(self._on_job_event)

    def prepare_params(self, kind: str, params: dict) -> dict:
        """Fill what the client need not know from the session (the job declares what: `Job.fill_defaults`)."""
        return self._setup.fill_defaults(kind, params)

    def submit(self, client: str, kind: str, params: dict) -> str:
        from retroscope.acquisition import job_kinds

        control = self._control
        control.check_control(client)
        control.require_link()
        control.stop_jog_for_job()
        if kind not in job_kinds():
            raise ServerError(422, f"kind: unknown job kind {kind!r}; known kinds: {', '.join(job_kinds())}",
                              "kind")
        bad_path = param_path_error(params, self._data_dir, self._config_dir)
        if bad_path is not None:
            raise ServerError(422, bad_path[1], bad_path[0])
        params = resolve_param_paths(params, self._data_dir)
        control.clear_stop(client)
        return self.runner.submit(kind, self.prepare_params(kind, params))

    def started(self, job_id: str) -> dict:
        """What the routes that start a job answer."""
        info = self.runner.info(job_id)
        return {"id": job_id, "state": info.state.value, "kind": info.kind}

    def job_json(self, info) -> dict:
        from retroscope.jobs import job_class

        d = info.model_dump(mode="json")
        if isinstance(d.get("result"), dict):
            d["result"] = job_class(info.kind).describe_result(d["result"])
        return d

    def finish(self, client: str, job_id: str) -> dict:
        self._control.check_control(client)
        try:
            return self.job_json(self.runner.finish(job_id))
        except ValueError as exc:
            raise ServerError(409, str(exc), "id") from None

    def cancel(self, client: str, job_id: str) -> dict:
        self._control.check_control(client)
        return self.job_json(self.runner.cancel(job_id))

    def _on_job_event(self, ev: JobEvent) -> None:
        from retroscope.jobs import job_class

        out = {"id": ev.job_id, "kind": ev.kind, "event": ev.event, "state": ev.state.value,
               "progress": ev.progress, "message": ev.message}
        if ev.data is not None and ev.event == "progress":
            out["data"] = ev.data
        self._events.job.emit(out)
        if ev.event == "state" and ev.state is JobState.completed:
            cls = job_class(ev.kind)
            data = cls.describe_result(ev.data or {})
            for cid in data.get("capture_ids") or []:  # a time-lapse makes several
                self._events.capture_added.emit({"id": cid, "job_id": ev.job_id})
            try:
                cls.on_completed(data, self._setup.for_job(ev.job_id))
            except Exception:
                log.exception("after the %s job %s completed", ev.kind, ev.job_id)

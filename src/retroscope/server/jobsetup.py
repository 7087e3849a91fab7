"""Job set-up on the server: what a job's declarations (`Job.fill_defaults`, `Job.on_completed`) get from the
session — folders, profiles, the position, the gallery, events. No branch on a job's kind lives here."""

from __future__ import annotations

import uuid
from datetime import datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from retroscope.server.runtime import ServerRuntime


class JobSetup:
    """The `retroscope.jobs.JobEnvironment` of a running server."""

    def __init__(self, rt: "ServerRuntime", job_id: str | None = None) -> None:
        self._rt = rt
        self._job_id = job_id

    def for_job(self, job_id: str) -> "JobSetup":
        """The same, with events carrying `job_id`."""
        return JobSetup(self._rt, job_id)

    @property
    def session(self) -> Any:
        return self._rt.session

    @property
    def config_dir(self) -> Path:
        return self._rt.config_dir

    @property
    def data_dir(self) -> Path:
        return self._rt.data_dir

    @property
    def library_root(self) -> Path:
        return self._rt.library_root

    def fill_defaults(self, kind: str, params: dict | None) -> dict:
        """`kind`'s server-side defaults; a bad value the job names (`params.field: ...`) is a 422 on that field."""
        from retroscope.jobs import UnknownJobKind, job_class
        from retroscope.server.errors import ServerError

        try:
            cls = job_class(kind)
        except UnknownJobKind as exc:
            raise ServerError(422, f"kind: {exc}", "kind") from None
        try:
            return cls.fill_defaults(dict(params or {}), self)
        except ValueError as exc:
            msg = str(exc)
            field = msg.split(":", 1)[0] if msg.startswith("params.") else "params"
            raise ServerError(422, msg, field) from None

    def store_defaults(self, store: dict | None, stills: bool = False) -> dict:
        """A capture's catalog fields: the library, µm/px (the stills camera's, for a still), the position, NA."""
        rt = self._rt
        store = dict(store or {})
        store.setdefault("library", str(rt.library_root))
        if "um_per_px" not in store:
            store["um_per_px"] = rt.settings.stills_um_per_px() if stills else rt.settings.um_per_px()
        if "position_um" not in store:
            st = rt.control.stage_status()
            store["position_um"] = {"x_um": st["x_um"], "y_um": st["y_um"], "z_um": st["z_um"]}
        if "objective_na" not in store:
            store["objective_na"] = rt.objective_profile(rt.inst.nosepiece.active).na
        return store

    def new_folder(self, what: str, prefix: str) -> Path:
        stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
        return self._rt.data_dir / what / f"{prefix}-{stamp}-{uuid.uuid4().hex[:6]}"

    def view_matrix(self, objective_profile: Any) -> Any:
        return self._rt.settings.view_matrix(objective_profile)

    def capture(self, capture_id: str) -> Any:
        try:
            return self._rt.library.get(capture_id)
        except (KeyError, LookupError):
            raise ValueError(f"params.capture_id: no capture {capture_id!r}") from None

    def reload_profiles(self) -> None:
        with self._rt.control.lock:  # no manual move while the profiles change under it
            self.session.reload_profiles()

    def position_set(self) -> None:
        self._rt.control.watcher.reset()

    def publish(self, event: dict) -> None:
        """Emit the declared event `event["type"]` (`retroscope.server.events`) with the rest as its payload."""
        payload = {k: v for k, v in event.items() if k != "type"}
        if self._job_id is not None:
            payload["job_id"] = self._job_id
        signal = getattr(self._rt.events, event["type"], None)
        if signal is None:
            raise ValueError(f"event type {event['type']!r} is not declared in retroscope.server.events")
        signal.emit(payload)

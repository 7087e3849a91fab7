"""The one registry of job kinds.

The built-in jobs are listed here, each by the module that defines it, and imported when first asked for. A job
outside the package (a lab's own, docs/jobs.md's example) is a module named in `RETROSCOPE_JOB_MODULES`
(comma separated), imported when the kinds are first listed; its class registers itself with `register_job`.
Routes, UI forms and CLI verbs are made from what this registry lists, so a job kind is one module (plus its
line here, for the package's own).
"""

from __future__ import annotations

import importlib
import os
import threading
from typing import TYPE_CHECKING, Any

from pydantic import BaseModel

if TYPE_CHECKING:
    from retroscope.jobs.runner import Job

BUILTIN_JOBS: dict[str, str] = {
    "snapshot": "retroscope.acquisition.snapshot:SnapshotJob",
    "autofocus": "retroscope.acquisition.autofocus:AutofocusJob",
    "stack": "retroscope.acquisition.stack:StackJob",
    "home": "retroscope.acquisition.homing:HomeJob",
    "scan": "retroscope.acquisition.scan:ScanJob",
    "timelapse": "retroscope.acquisition.timelapse:TimelapseJob",
    "record": "retroscope.acquisition.record:RecordJob",
    "stitch": "retroscope.acquisition.stitching:StitchJob",
    "relocalize": "retroscope.acquisition.relocalize:RelocalizeJob",
    "calibrate.pixel_scale": "retroscope.calibration.pixel_scale:PixelScaleJob",
    "calibrate.camera_stage": "retroscope.calibration.camera_stage:CameraStageJob",
    "calibrate.stage_scale": "retroscope.calibration.stage_scale:StageScaleJob",
    "calibrate.backlash": "retroscope.calibration.backlash:BacklashJob",
    "calibrate.offsets": "retroscope.calibration.offsets:OffsetsJob",
    "calibrate.check": "retroscope.calibration.check:CheckJob",
    "calibrate.all": "retroscope.calibration.chain:CalibrateAllJob",
    "publish": "retroscope.acquisition.publish:PublishJob",
}

JOB_MODULES_ENV = "RETROSCOPE_JOB_MODULES"

_registry: dict[str, type[Job]] = {}
_registry_lock = threading.RLock()
_plugins_loaded = False


def _load_plugins() -> None:
    """Import the modules named in RETROSCOPE_JOB_MODULES once (each registers its jobs)."""
    global _plugins_loaded
    if _plugins_loaded:
        return
    _plugins_loaded = True
    for name in filter(None, (m.strip() for m in os.environ.get(JOB_MODULES_ENV, "").split(","))):
        try:
            importlib.import_module(name)
        except ImportError as exc:
            raise ImportError(f"{JOB_MODULES_ENV}: cannot import job module {name!r}: {exc}") from exc


def _check_job_class(cls: Any) -> None:
    from retroscope.jobs.runner import Job

    if not (isinstance(cls, type) and issubclass(cls, Job)):
        raise TypeError(f"a job must be a Job subclass or a registered kind (got {cls!r})")
    kind = getattr(cls, "kind", None)
    if not isinstance(kind, str) or not kind:
        raise ValueError(f"{cls.__name__}: kind must be a non-empty string")
    for attr in ("Params", "Result"):
        model = getattr(cls, attr, None)
        if not (isinstance(model, type) and issubclass(model, BaseModel)):
            raise ValueError(f"{cls.__name__}: {attr} must be a pydantic model class")


def _builtin_name(kind: str) -> tuple[str, str] | None:
    spec = BUILTIN_JOBS.get(kind)
    if spec is None:
        return None
    module, _, qualname = spec.partition(":")
    return module, qualname


def register_job(cls: type[Job]) -> type[Job]:
    """Make a job startable by kind (a kind not among `BUILTIN_JOBS`). Usable as a class decorator; the
    built-in jobs carry it too, which only confirms their line above."""
    _check_job_class(cls)
    kind = cls.kind
    with _registry_lock:
        old_name = _builtin_name(kind)
        old = _registry.get(kind)
        if old is not None:
            old_name = (old.__module__, old.__qualname__)
        if old_name is not None and old_name != (cls.__module__, cls.__qualname__):
            raise ValueError(f"job kind {kind!r} is already registered by {old_name[0]}.{old_name[1]}")
        _registry[kind] = cls
    return cls


def job_kinds() -> list[str]:
    _load_plugins()
    with _registry_lock:
        return sorted(set(BUILTIN_JOBS) | set(_registry))


def job_class(kind: str) -> type[Job]:
    _load_plugins()
    with _registry_lock:
        cls = _registry.get(kind)
    if cls is not None:
        return cls
    name = _builtin_name(kind)
    if name is None:
        from retroscope.jobs.runner import UnknownJobKind

        raise UnknownJobKind(kind, job_kinds())
    cls = getattr(importlib.import_module(name[0]), name[1])
    _check_job_class(cls)
    if cls.kind != kind:
        raise ValueError(f"BUILTIN_JOBS: {name[0]}.{name[1]} has kind {cls.kind!r}, listed as {kind!r}")
    with _registry_lock:
        _registry.setdefault(kind, cls)
    return cls


def job_classes() -> list[type[Job]]:
    """Every job kind's class, in kind order (imports the built-in jobs' modules)."""
    return [job_class(k) for k in job_kinds()]



"""Workflows as jobs: typed parameters, progress events, cancellation and a typed result.

Importing this package registers the built-in jobs (`snapshot`, `autofocus`, `stack`, `home`).
"""

from retroscope.acquisition.jobs import (
    Job,
    JobCancelled,
    JobContext,
    JobError,
    JobEvent,
    JobInfo,
    JobNotFound,
    JobParams,
    JobParamsError,
    JobRunner,
    JobState,
    MissingMotionLayer,
    RunnerClosed,
    UnknownJobKind,
    describe_error,
    job_class,
    job_kinds,
    register_job,
)
from retroscope.acquisition.snapshot import SnapshotJob, SnapshotParams, SnapshotResult, write_png_atomic
from retroscope.acquisition.autofocus import AutofocusJob  # noqa: E402  (registers "autofocus")
from retroscope.acquisition.stack import StackJob  # noqa: E402  (registers "stack")
from retroscope.acquisition.homing import HomeJob  # noqa: E402  (registers "home")

__all__ = [
    "Job", "JobCancelled", "JobContext", "JobError", "JobEvent", "JobInfo", "JobNotFound", "JobParams",
    "JobParamsError", "JobRunner", "JobState", "MissingMotionLayer", "RunnerClosed", "UnknownJobKind", "describe_error", "job_class",
    "job_kinds", "register_job",
    "SnapshotJob", "SnapshotParams", "SnapshotResult", "write_png_atomic", "AutofocusJob", "StackJob", "HomeJob",
]

"""Workflows as jobs: typed parameters, progress events, cancellation and a typed result.

Importing this package registers the built-in jobs (`snapshot`).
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
    RunnerClosed,
    UnknownJobKind,
    describe_error,
    job_class,
    job_kinds,
    register_job,
)
from retroscope.acquisition.snapshot import SnapshotJob, SnapshotParams, SnapshotResult, write_png_atomic

__all__ = [
    "Job", "JobCancelled", "JobContext", "JobError", "JobEvent", "JobInfo", "JobNotFound", "JobParams",
    "JobParamsError", "JobRunner", "JobState", "RunnerClosed", "UnknownJobKind", "describe_error", "job_class",
    "job_kinds", "register_job",
    "SnapshotJob", "SnapshotParams", "SnapshotResult", "write_png_atomic",
]

"""The jobs layer (below acquisition and calibration): the runner, the `Job` base class a job module fills in,
and the one registry of job kinds (`retroscope.jobs.registry`)."""

from retroscope.jobs.registry import BUILTIN_JOBS, job_class, job_classes, job_kinds, register_job
from retroscope.jobs.runner import (
    Job,
    JobCancelled,
    JobContext,
    JobEnvironment,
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
)

__all__ = [
    "BUILTIN_JOBS", "Job", "JobCancelled", "JobContext", "JobEnvironment", "JobError", "JobEvent", "JobInfo", "JobNotFound",
    "JobParams", "JobParamsError", "JobRunner", "JobState", "MissingMotionLayer", "RunnerClosed", "UnknownJobKind",
    "describe_error", "job_class", "job_classes", "job_kinds", "register_job",
]

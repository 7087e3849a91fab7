"""Workflows as jobs: typed parameters, progress events, cancellation and a typed result.

The runner and the registry of job kinds live in `retroscope.jobs`; their names are re-exported here.
"""

from retroscope import jobs as _jobs
from retroscope.jobs import *  # noqa: F403
from retroscope.acquisition.snapshot import SnapshotJob, SnapshotParams, SnapshotResult, write_png_atomic
from retroscope.acquisition.autofocus import AutofocusJob
from retroscope.acquisition.stack import StackJob
from retroscope.acquisition.homing import HomeJob

__all__ = [*_jobs.__all__, "SnapshotJob", "SnapshotParams", "SnapshotResult", "write_png_atomic", "AutofocusJob",
           "StackJob", "HomeJob"]

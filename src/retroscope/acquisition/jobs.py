"""The job runner moved to its own layer, `retroscope.jobs` (below acquisition and calibration); this name is kept
for the modules that import it from here."""

from retroscope.jobs.runner import *  # noqa: F401,F403
from retroscope.jobs.registry import _check_job_class, job_class, job_kinds, register_job  # noqa: F401
from retroscope.jobs.runner import WAIT_SLICE_S, _Record  # noqa: F401  (names the star leaves out)

"""Automatic calibration jobs (each with a manual fallback) writing results, confidence and reports into
the profiles: pixel scale, camera↔stage matrix, stage scale, backlash, objective offsets; and the chain of all of
them from scratch (`calibrate.all`)."""

from retroscope.calibration import backlash, camera_stage, check, offsets, pixel_scale, stage_scale  # noqa: F401  (register jobs)
from retroscope.calibration import chain  # noqa: F401,E402  (calibrate.all: runs the jobs above in order)
from retroscope.calibration.common import CalibrationError

__all__ = ["CalibrationError"]

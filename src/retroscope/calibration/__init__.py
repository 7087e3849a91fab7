"""Automatic calibration jobs (each with a manual fallback) writing results, confidence and reports into
the profiles: pixel scale, camera↔stage matrix, stage scale, backlash, objective offsets."""

from retroscope.calibration import backlash, camera_stage, check, offsets, pixel_scale, stage_scale  # noqa: F401  (register jobs)
from retroscope.calibration.common import CalibrationError

__all__ = ["CalibrationError"]

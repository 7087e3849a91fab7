"""Where steps become µm: stage and objective profiles, backlash compensation, closed-loop moves, jog."""

from retroscope.motion.controller import (ClosedLoopError, Motion, MotionError, MoveReport,
                                          PositionUnverifiedError, SoftLimitError, StageBusyError, matrix_for_mode)
from retroscope.motion.profiles import (COMPENSATIONS, AxisProfile, Calibrated, Limits, MotionDefaults,
                                        ObjectiveProfile, ProfileError, ProfileStore, StageProfile,
                                        default_objective)

__all__ = ["COMPENSATIONS", "AxisProfile", "Calibrated", "ClosedLoopError", "Limits", "Motion", "MotionDefaults",
           "MotionError", "MoveReport", "ObjectiveProfile", "PositionUnverifiedError", "ProfileError", "ProfileStore",
           "SoftLimitError", "StageBusyError", "StageProfile", "default_objective", "matrix_for_mode"]

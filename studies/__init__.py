"""kinecal.studies: the calibrate job as a Python object, the report, the CLI, and the studies.

    from kinecal.studies import calibrate, Calibration, CalibrateOptions
"""
from .calibration import CalibrateOptions, Calibration, SolveFailed, calibrate
from .closed_calibration import ClosedCalibration, calibrate_closed

__all__ = ["calibrate", "Calibration", "CalibrateOptions", "SolveFailed", "calibrate_closed", "ClosedCalibration"]

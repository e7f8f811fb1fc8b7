"""kinecal.studies: the calibrate job as a Python object, the report, the CLI, and the studies.

    from kinecal.studies import calibrate, Calibration, CalibrateOptions
"""
from .calibration import CalibrateOptions, Calibration, SolveFailed, calibrate

__all__ = ["calibrate", "Calibration", "CalibrateOptions", "SolveFailed", "calibrate_closed", "ClosedCalibration"]


def __getattr__(name):
    # the closed-chain job imports pandas and scipy: loaded on first use, so that `kinecal calibrate` of a serial
    # robot does not pay for it at start-up
    if name in ("calibrate_closed", "ClosedCalibration"):
        from . import closed_calibration

        return getattr(closed_calibration, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

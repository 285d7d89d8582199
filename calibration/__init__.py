"""ChArUco stereo calibration: board + detection, guided capture, solver, report, storage, check,
and the whole workflow behind ``scanner calibrate`` (:mod:`calibration.workflow`).

The calibration file format itself lives in :mod:`scanner.calib`; its loader and (atomic) saver
are re-exported here.
"""

from scanner.calib import StereoCalibration, load_calibration, save_calibration

__all__ = ["StereoCalibration", "load_calibration", "save_calibration"]

"""Calibration storage on the device (sensor-board EEPROM) and in files.

The EEPROM blob format (versioned header + CRC32) lives in :mod:`scanner.eeprom`; the device
backends read and write it through :meth:`scanner.device.Scanner.read_calibration` /
:meth:`~scanner.device.Scanner.write_calibration`.  This module adds the verification a
calibration tool needs: after writing, the blob is read back and must describe the very same
geometry (calibration id), otherwise :class:`CalibrationError` is raised.
"""

from __future__ import annotations

import logging
from typing import Any

from scanner.calib import StereoCalibration
from scanner.errors import CalibrationError

__all__ = ["read_from_device", "write_to_device"]

log = logging.getLogger("scanner.calibration.storage")


def read_from_device(scanner: Any) -> StereoCalibration:
    """The calibration stored on the device; CalibrationError when absent or corrupt."""
    return scanner.read_calibration()


def write_to_device(scanner: Any, calib: StereoCalibration) -> StereoCalibration:
    """Store ``calib`` on the device and verify it by reading it back; returns the read-back."""
    scanner.write_calibration(calib)
    back = scanner.read_calibration()
    if back.calibration_id != calib.calibration_id or back.image_size != calib.image_size:
        raise CalibrationError(
            f"device calibration read-back differs from what was written "
            f"(id {back.calibration_id} != {calib.calibration_id})"
        )
    log.info("wrote calibration %s to %s", calib.calibration_id, scanner.url)
    return back

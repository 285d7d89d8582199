"""Helpers shared by the backends that drive our projector (usb, oak, sim).

Scan settings and the URL parameters that set them, the optional calibration override, and the
column profiles the stripe projector stores.  Backends import these from here, never from each
other.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from scanner.calib import StereoCalibration, load_calibration
from scanner.errors import ParameterError
from scanner.patterns import Sequence, render_frame

__all__ = ["ScanSettings", "calibration_from_url", "sequence_profiles", "settings_from_url"]


@dataclass
class ScanSettings:
    """Per-scan settings. exposure in us, laser current in mA, frame rate in fps."""

    exposure_us: int = 4000
    current_ma: int = 600
    fps: int | None = None
    max_attempts: int = 5
    retry: str = "missing"  # "missing": re-project only lost patterns; "full": whole sequence
    grace_s: float = 0.3  # wait after the sequence's expected end for stragglers


def sequence_profiles(seq: Sequence) -> list[np.ndarray]:
    """Column profiles of every sequence frame (the stripe projector shows columns only)."""
    out = []
    for i in range(len(seq)):
        img = render_frame(seq, i)
        if not np.all(img == img[:1]):
            raise ParameterError(
                f"sequence frame {i} is not a vertical-stripe pattern: the stripe "
                "projector can only show column profiles"
            )
        out.append(np.ascontiguousarray(img[0]))
    return out


def settings_from_url(parsed: Any) -> ScanSettings:
    """Scan settings from URL parameters (validated; units in the names)."""
    s = ScanSettings()
    s.exposure_us = parsed.get_int("exposure", s.exposure_us, 10, 100_000)
    s.current_ma = parsed.get_int("current", s.current_ma, 0, 5000)
    fps = parsed.get_int("fps", 0, 0, 1000)
    s.fps = fps or None
    s.max_attempts = parsed.get_int("attempts", s.max_attempts, 1, 50)
    retry = parsed.params.get("retry", s.retry)
    if retry not in ("missing", "full"):
        raise ParameterError(f"URL parameter retry={retry!r} must be 'missing' or 'full'")
    s.retry = retry
    return s


def calibration_from_url(parsed: Any) -> StereoCalibration | None:
    path = parsed.params.get("calibration")
    return load_calibration(path) if path else None

"""Unit parameters a client may set through ``set_params``: exposure (us) and laser current (mA).

They are the device's, not the daemon's: each is applied to the open scanner through its
capability class (:class:`scanner.capabilities.ExposureControl`,
:class:`scanner.capabilities.LaserControl`), which checks the range and raises the
:class:`~scanner.errors.ParameterError` the client sees word for word.  All or nothing: when a
later value is refused, the earlier ones are put back.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any

from scanner.capabilities import ExposureControl, LaserControl
from scanner.errors import ParameterError, ScannerError

__all__ = ["apply_device_params"]

log = logging.getLogger("scanner.daemon")


def apply_device_params(scanner: Any, values: dict[str, int]) -> dict[str, int]:
    """Set ``exposure_us`` / ``laser_current_ma`` of ``values`` on ``scanner``; returns what
    the unit reports back.  ScannerError ``unsupported`` when the unit lacks the capability."""
    undo: list[Callable[[], None]] = []
    out: dict[str, int] = {}
    try:
        for key, value in values.items():
            if key == "exposure_us":
                if not isinstance(scanner, ExposureControl):
                    raise ScannerError(f"this unit ({type(scanner).__name__}) has no settable exposure",
                                       code="unsupported")
                old = scanner.exposure_us
                scanner.exposure_us = value
                undo.append(lambda old=old: setattr(scanner, "exposure_us", old))
                out[key] = int(scanner.exposure_us)
            elif key == "laser_current_ma":
                if not isinstance(scanner, LaserControl):
                    raise ScannerError(f"this unit ({type(scanner).__name__}) has no settable laser current",
                                       code="unsupported")
                old = scanner.laser_current_ma
                scanner.laser_current_ma = value
                undo.append(lambda old=old: setattr(scanner, "laser_current_ma", old))
                out[key] = int(scanner.laser_current_ma)
            else:  # validate_params lets only DEVICE_PARAMS through
                raise ParameterError(f"{key} is not a unit parameter")
    except BaseException:
        for put_back in reversed(undo):
            try:
                put_back()
            except Exception as exc:
                log.error("set_params: cannot put a unit parameter back: %s", exc)
        raise
    return out

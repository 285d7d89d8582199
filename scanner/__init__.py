"""Host driver of the structured-light face scanner.

``scanner.open(url)`` opens a device by URL (``sim://``, ``usb://``, ``oak://``, ``replay://``);
see docs/ for formats and protocols.  Units are millimetres, points are in the left camera's
optical frame.
"""

from __future__ import annotations

from typing import Any

from scanner.errors import (
    BackendUnavailableError,
    CalibrationError,
    CaptureFormatError,
    DecodeError,
    DeviceDisconnectedError,
    DeviceNotFoundError,
    DeviceTimeoutError,
    ParameterError,
    ProtocolError,
    SafetyError,
    ScannerError,
    UnknownSchemeError,
)

__version__ = "0.1.0"

__all__ = [
    "BackendUnavailableError",
    "CalibrationError",
    "CaptureFormatError",
    "DecodeError",
    "DeviceDisconnectedError",
    "DeviceNotFoundError",
    "DeviceTimeoutError",
    "ParameterError",
    "ProtocolError",
    "SafetyError",
    "ScannerError",
    "UnknownSchemeError",
    "__version__",
    "open",
]


def open(url: str, **kwargs: Any) -> Any:
    """Open a scanner by URL and return a :class:`scanner.device.Scanner` (context manager)."""
    from scanner.registry import open_url

    return open_url(url, **kwargs)

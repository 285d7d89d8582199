"""Host driver of the structured-light face scanner.

``scanner.open(url)`` opens a device by URL (``sim://``, ``usb://``, ``oak://``, ``replay://``);
see docs/ for formats and protocols.  Units are millimetres, points are in the left camera's
optical frame.
"""

from __future__ import annotations

import os
from typing import Any

# numba: prefer the OpenMP threading layer (thread-safe, so the daemon may run kernels from
# several threads); asking for TBB first only prints a version warning on most systems.
os.environ.setdefault("NUMBA_THREADING_LAYER_PRIORITY", "omp tbb workqueue")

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

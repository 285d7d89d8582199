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
# OpenMP threads that wait at the end of a parallel region sleep instead of spinning (GNU
# OpenMP's default spins for a while): a reconstruction runs dozens of short parallel regions,
# and on a busy host a spinning thread burns the core its partner needs.  Full frame, 2 cores,
# one other busy process: 449 -> 134 ms wall, CPU 448 -> 253 ms (docs/reconstruction.md "Speed").
# Read when the OpenMP runtime loads, so it holds only if scanner is imported before numba's
# kernels or open3d first run; an explicit OMP_WAIT_POLICY in the environment wins.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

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

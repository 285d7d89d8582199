"""The public device classes: :class:`Scanner` (what ``scanner.open(url)`` returns).

One thin base class owns the lifecycle (context manager, ``close()`` twice is fine, use after
close raises), timeouts and error translation; backends (``sim``, ``usb``, ``oak``, ``replay``)
fill in the ``_``-prefixed internals.  Everything a backend raises on purpose is a
:class:`~scanner.errors.ScannerError`; timeouts raise, nothing returns empty data silently.
"""

from __future__ import annotations

import abc
import itertools
import logging
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from scanner.calib import StereoCalibration
from scanner.capture import Capture
from scanner.errors import DeviceDisconnectedError, ScannerError
from scanner.patterns import Sequence, default_pattern_set

__all__ = ["DeviceInfo", "ScanResult", "Scanner"]

log = logging.getLogger("scanner.device")


@dataclass(frozen=True)
class DeviceInfo:
    """Identity of an opened unit."""

    url: str
    backend: str
    serial: str
    model: str = "sl-face-scanner"
    firmware: str = ""
    hardware_revision: str = ""
    extra: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {"url": self.url, "backend": self.backend, "serial": self.serial, "model": self.model,
                "firmware": self.firmware, "hardware_revision": self.hardware_revision, **self.extra}


@dataclass
class ScanResult:
    """One scan: the raw capture, its reconstruction and what the driver recovered from.

    ``device_timestamps_us``: per sequence frame, the left camera's device timestamp (us);
    ``counters``: recovered faults (``serial_retries``, ``usb_frames_dropped``, ``rescans`` ...);
    ``timings_ms``: host-side durations of the steps.
    """

    scan_id: int
    capture: Capture
    reconstruction: Any | None = None  # scanner.reconstruct.Reconstruction
    device_timestamps_us: list[int] = field(default_factory=list)
    counters: dict[str, int] = field(default_factory=dict)
    timings_ms: dict[str, float] = field(default_factory=dict)

    @property
    def cloud(self) -> Any:
        return None if self.reconstruction is None else self.reconstruction.cloud


class Scanner(abc.ABC):
    """A structured-light scanner (projector + stereo camera), whatever the backend."""

    backend: str = "abstract"

    def __init__(self, url: str, *, timeout_s: float = 5.0) -> None:
        self.url = url
        self.timeout_s = float(timeout_s)
        self._closed = False
        self._lock = threading.RLock()
        self._scan_ids = itertools.count(1)
        self._reconstructor: Any = None
        self._reconstructor_key: tuple[str, int] | None = None
        self.log = logging.getLogger(f"scanner.device.{self.backend}")

    # -- lifecycle ---------------------------------------------------------------------------
    def __enter__(self) -> Scanner:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        state = "closed" if self._closed else "open"
        return f"<{type(self).__name__} {self.url} ({state})>"

    @property
    def closed(self) -> bool:
        return self._closed

    def close(self) -> None:
        """Release the device; safe to call more than once."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
        try:
            self._close()
        except Exception:  # closing must never raise into cleanup paths
            log.exception("error while closing %s", self.url)

    def _check_open(self) -> None:
        if self._closed:
            raise DeviceDisconnectedError(f"{self.url}: scanner is closed (open it again)")

    # -- public API --------------------------------------------------------------------------
    @property
    def info(self) -> DeviceInfo:
        self._check_open()
        return self._info()

    @property
    def calibration(self) -> StereoCalibration:
        """The calibration scans use: the device's stored one unless overridden."""
        self._check_open()
        return self._calibration()

    @property
    def sequence(self) -> Sequence:
        """The pattern sequence the device projects."""
        return self._sequence()

    def capture(self, *, timeout_s: float | None = None) -> Capture:
        """Run the pattern sequence once and return both cameras' frames (raises on failure)."""
        with self._lock:
            self._check_open()
            return self._capture(timeout_s=self.timeout_s if timeout_s is None else timeout_s)

    def capture_flood(self, *, timeout_s: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """One frame from each camera under full illumination (for calibration), uint16 (H, W)."""
        with self._lock:
            self._check_open()
            return self._capture_flood(timeout_s=self.timeout_s if timeout_s is None else timeout_s)

    def scan(self, *, reconstruct: bool = True, timeout_s: float | None = None,
             params: Any = None) -> ScanResult:
        """Capture, then (optionally) reconstruct with the device calibration.

        ``params``: :class:`scanner.reconstruct.ReconstructParams` (None: the defaults; the
        factory self-test passes :func:`scanner.reconstruct.metrology_params`)."""
        t0 = time.perf_counter()
        result = self._scan(timeout_s=self.timeout_s if timeout_s is None else timeout_s)
        result.timings_ms.setdefault("capture", (time.perf_counter() - t0) * 1e3)
        if reconstruct:
            calib = result.capture.calibration or self.calibration
            rec = self.reconstructor(calib, result.capture.sequence, result.capture.bit_depth, params)
            result.reconstruction = rec.reconstruct(result.capture.left, result.capture.right)
            result.timings_ms["reconstruct"] = float(sum(result.reconstruction.timings_ms.values()))
        return result

    def reconstructor(self, calib: StereoCalibration, sequence: Sequence, bit_depth: int,
                      params: Any = None) -> Any:
        """A cached :class:`scanner.reconstruct.Reconstructor` for this calibration + sequence
        (+ ``params``, a ReconstructParams or None for the defaults)."""
        from scanner.reconstruct import Reconstructor

        key = (calib.calibration_id + repr(sequence.coding) + str(len(sequence)) + repr(params),
               bit_depth)
        if self._reconstructor is None or self._reconstructor_key != key:
            self._reconstructor = Reconstructor(calib, sequence, bit_depth=bit_depth, params=params)
            self._reconstructor_key = key
        return self._reconstructor

    def status(self) -> dict[str, Any]:
        """Health figures (temperature, laser, interlock, counters); backend-specific keys."""
        self._check_open()
        return self._status()

    def read_calibration(self) -> StereoCalibration:
        """The calibration stored on the device (EEPROM); CalibrationError if absent/corrupt."""
        self._check_open()
        return self._read_calibration()

    def write_calibration(self, calib: StereoCalibration) -> None:
        """Store ``calib`` on the device (EEPROM, with read-back verification)."""
        self._check_open()
        self._write_calibration(calib)

    # -- backend internals -------------------------------------------------------------------
    @abc.abstractmethod
    def _info(self) -> DeviceInfo: ...

    @abc.abstractmethod
    def _calibration(self) -> StereoCalibration: ...

    def _sequence(self) -> Sequence:
        return default_pattern_set().sequence()

    @abc.abstractmethod
    def _capture(self, *, timeout_s: float) -> Capture: ...

    def _capture_flood(self, *, timeout_s: float) -> tuple[np.ndarray, np.ndarray]:
        raise ScannerError(f"{self.backend}:// cannot capture flood-lit frames", code="unsupported")

    def _scan(self, *, timeout_s: float) -> ScanResult:
        with self._lock:
            self._check_open()
            cap = self._capture(timeout_s=timeout_s)
        return ScanResult(next(self._scan_ids), cap)

    def _status(self) -> dict[str, Any]:
        return {"url": self.url, "backend": self.backend}

    def _read_calibration(self) -> StereoCalibration:
        raise ScannerError(f"{self.backend}:// has no calibration storage", code="unsupported")

    def _write_calibration(self, calib: StereoCalibration) -> None:
        raise ScannerError(f"{self.backend}:// has no calibration storage", code="unsupported")

    def _close(self) -> None:
        pass

"""Thin public base classes, one per device role: :class:`Projector` and :class:`StereoCamera`.

They own what every backend shares: lifecycle (context manager, ``close()`` twice is fine,
use after close raises :class:`DeviceDisconnectedError`), default timeouts, and translation of
transport errors (``OSError``, ``serial.SerialException``, ``usb.core.USBError``) into the
scanner's exception tree.  Backends implement the ``_``-prefixed internals.
"""

from __future__ import annotations

import abc
import contextlib
import errno
import logging
import threading
from collections.abc import Iterator
from typing import Any

import numpy as np

from scanner.errors import DeviceDisconnectedError, DeviceTimeoutError, ProtocolError, ScannerError

__all__ = ["UDEV_FIX", "DeviceRole", "Projector", "StereoCamera", "translate_error", "translate_errors"]

#: the command that installs our udev rules (from the repository root)
UDEV_FIX = (
    "sudo cp udev/60-sl-scanner.rules /etc/udev/rules.d/ && sudo udevadm control --reload "
    "&& sudo udevadm trigger"
)

_DISCONNECT_ERRNOS = {errno.ENODEV, errno.ENOENT, errno.EIO, errno.ENXIO, errno.EBADF, errno.EPIPE,
                      errno.ESHUTDOWN}


def translate_error(exc: BaseException, what: str, *, usb: bool = False) -> ScannerError:
    """The one translation of transport errors (pyserial, pyusb, OS) into the error tree.

    ``what`` names the device and the operation (``"sensor-board@1:4: bulk read"``).  With
    ``usb=True`` a stall (EPIPE) is a refused request (:class:`ProtocolError` ``stall``) rather
    than a vanished device, and pyusb's ``ValueError`` / ``NotImplementedError`` (a malformed
    request, a backend without that call) are protocol errors."""
    if isinstance(exc, ScannerError):
        return exc
    name = type(exc).__name__
    if isinstance(exc, TimeoutError) or "Timeout" in name:
        return DeviceTimeoutError(f"{what}: timed out ({exc})")
    if isinstance(exc, OSError):
        if exc.errno == errno.EACCES:
            return ScannerError(
                f"{what}: permission denied (EACCES): this user may not open the device - the "
                f"udev rules are not installed or do not match it. Fix: {UDEV_FIX}, then unplug "
                "and replug the unit (check with: scanner doctor)",
                code="permission",
            )
        if exc.errno == errno.EBUSY:
            return ScannerError(
                f"{what}: device busy (EBUSY): another process holds it (a running scanner "
                "daemon, another scanner command, or a kernel driver). Fix: stop that process "
                "(find it with: sudo fuser -v /dev/bus/usb/*/* /dev/ttyACM*), then retry",
                code="busy",
            )
        if usb and exc.errno == errno.EPIPE:
            return ProtocolError(f"{what}: stalled (request refused): {exc}", code="stall")
        if exc.errno is None or exc.errno in _DISCONNECT_ERRNOS or "Serial" in name:
            return DeviceDisconnectedError(f"{what}: device vanished (unplugged?): {exc}")
        return ScannerError(f"{what}: {'USB' if usb else 'I/O'} error: {exc}", code="usb" if usb else "io")
    if usb and isinstance(exc, (ValueError, NotImplementedError)):
        return ProtocolError(f"{what}: failed: {exc}")
    if isinstance(exc, RuntimeError) or name == "QueueException":
        # depthai (OAK) reports XLink and pipeline failures as RuntimeError, closed queues as
        # MessageQueue.QueueException
        text = str(exc)
        if "X_LINK" in text or name == "QueueException":
            return DeviceDisconnectedError(
                f"{what}: the OAK module's link failed ({name}: {text}): check the USB 3 cable "
                "and the module's power (a Y-cable or powered hub), then reopen it"
            )
        return ScannerError(f"{what}: depthai failed ({name}: {text})", code="oak")
    return ScannerError(f"{what}: failed: {exc}", code="usb" if usb else "io")


@contextlib.contextmanager
def translate_errors(what: str) -> Iterator[None]:
    """Re-raise transport errors inside the block as ScannerErrors naming ``what``."""
    try:
        yield
    except ScannerError:
        raise
    except (OSError, TimeoutError) as exc:
        raise translate_error(exc, what) from exc


class DeviceRole(abc.ABC):
    """Lifecycle shared by the role classes."""

    role = "device"

    def __init__(self, name: str, *, timeout_s: float = 1.0) -> None:
        self.name = name
        self.timeout_s = float(timeout_s)
        self._closed = False
        self._close_lock = threading.Lock()
        self.log = logging.getLogger(f"scanner.{self.role}")

    def __enter__(self) -> DeviceRole:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def closed(self) -> bool:
        return self._closed

    def close(self) -> None:
        """Release the device; a second call does nothing."""
        with self._close_lock:
            if self._closed:
                return
            self._closed = True
        try:
            self._close()
        except Exception:
            self.log.exception("error while closing %s", self.name)

    def _check_open(self) -> None:
        if self._closed:
            raise DeviceDisconnectedError(f"{self.name}: {self.role} is closed")

    @abc.abstractmethod
    def _close(self) -> None: ...


class Projector(DeviceRole):
    """The stripe projector: patterns, sequences, laser, safety status."""

    role = "projector"

    def identify(self) -> Any:
        self._check_open()
        return self._identify()

    def status(self) -> Any:
        self._check_open()
        return self._status()

    def upload_profile(self, slot: int, profile: np.ndarray) -> int:
        """Store a column profile (uint8, 0 = off, 255 = on) in ``slot``; returns its CRC32."""
        self._check_open()
        return self._upload_profile(slot, profile)

    @abc.abstractmethod
    def _identify(self) -> Any: ...

    @abc.abstractmethod
    def _status(self) -> Any: ...

    @abc.abstractmethod
    def _upload_profile(self, slot: int, profile: np.ndarray) -> int: ...


class StereoCamera(DeviceRole):
    """Two synchronised cameras (left = 0, right = 1) delivering raw frames with headers."""

    role = "camera"

    def identify(self) -> Any:
        self._check_open()
        return self._identify()

    @abc.abstractmethod
    def _identify(self) -> Any: ...

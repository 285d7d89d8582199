"""The scanner's one exception tree.

Every error the driver, the daemon and the tools raise on purpose derives from
:class:`ScannerError` and carries a stable machine-readable ``code`` (used in the daemon's
control API, in ``--json`` output and as a process exit status family).  Timeouts also derive
from :class:`TimeoutError` and bad parameters from :class:`ValueError`, so generic handlers keep
working, in the style of python-can's ``CanError`` tree.
"""

from __future__ import annotations

__all__ = [
    "BackendUnavailableError",
    "CalibrationError",
    "CaptureFormatError",
    "DecodeError",
    "DeviceDisconnectedError",
    "DeviceNotFoundError",
    "DeviceTimeoutError",
    "FileAccessError",
    "ParameterError",
    "ProtocolError",
    "SafetyError",
    "ScannerError",
    "UnknownSchemeError",
]


class ScannerError(Exception):
    """Base of all scanner errors.

    ``code`` is a short stable identifier (``"protocol"``, ``"timeout"``, ...); ``exit_status``
    is what the command-line tool exits with when this error ends a command.
    """

    code: str = "scanner"
    exit_status: int = 1

    def __init__(self, message: str, *, code: str | None = None) -> None:
        super().__init__(message)
        if code is not None:
            self.code = code

    @property
    def message(self) -> str:
        return str(self.args[0]) if self.args else ""

    def to_dict(self) -> dict[str, str]:
        """The error as the daemon's control API and ``--json`` output carry it."""
        return {"code": self.code, "message": self.message, "type": type(self).__name__}


class ParameterError(ScannerError, ValueError):
    """An absurd or out-of-range parameter (units are named in the message)."""

    code = "bad_parameter"
    exit_status = 2


class CaptureFormatError(ScannerError):
    """A capture folder, sequence or other file does not follow docs/formats.md."""

    code = "bad_capture"
    exit_status = 3


class CalibrationError(ScannerError):
    """A calibration is missing, malformed, non-finite, corrupt or implausible."""

    code = "bad_calibration"
    exit_status = 4


class DecodeError(ScannerError):
    """Decoding or reconstruction could not produce a trustworthy result."""

    code = "decode_failed"
    exit_status = 5


class ProtocolError(ScannerError):
    """A malformed, corrupt or unexpected message on a device link."""

    code = "protocol"
    exit_status = 6


class DeviceTimeoutError(ScannerError, TimeoutError):
    """A device did not answer or deliver within its timeout."""

    code = "timeout"
    exit_status = 7


class DeviceDisconnectedError(ScannerError, ConnectionError):
    """A device vanished (unplugged, port closed, ENODEV)."""

    code = "disconnected"
    exit_status = 8


class DeviceNotFoundError(ScannerError, LookupError):
    """No device matches the URL's selectors (serial number, mxid, ...)."""

    code = "not_found"
    exit_status = 9


class SafetyError(ScannerError):
    """A request would break an eye-safety limit, or the projector reported a safety fault."""

    code = "safety"
    exit_status = 10


class BackendUnavailableError(ScannerError, ImportError):
    """A backend's optional dependency or system library is missing (chained to the cause)."""

    code = "backend_unavailable"
    exit_status = 11


class UnknownSchemeError(ScannerError, LookupError):
    """A device URL names a scheme no backend is registered for."""

    code = "unknown_scheme"
    exit_status = 12


class FileAccessError(ScannerError):
    """A file or folder cannot be read or written (the OS's reason and the path in the message)."""

    code = "io_error"
    exit_status = 14

    @classmethod
    def from_os_error(cls, exc: OSError, what: str = "") -> FileAccessError:
        """The error for ``exc`` (``what``: e.g. ``"--out cloud.ply"``), naming path and reason."""
        where = what or (str(exc.filename) if exc.filename else "")
        reason = exc.strerror or str(exc)
        if exc.filename and what and str(exc.filename) not in what:
            reason = f"{reason}: {exc.filename}"
        return cls(f"{where}: {reason}" if where else reason)

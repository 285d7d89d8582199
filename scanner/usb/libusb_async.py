"""Asynchronous bulk IN on real hardware through python-libusb1 (the ``usb1`` module).

pyusb has no asynchronous transfers; python-libusb1 wraps libusb's (``USBTransfer``,
``USBContext.handleEventsTimeout``).  The sensor board stays a pyusb device for enumeration,
descriptors and control requests (device recipient: no interface claim needed); for bulk IN a
second handle is opened on the same device (matched by bus and address) in a ``usb1`` context,
pyusb's claim on interface 0 is handed to it (usbfs allows one claimant per interface), and
the stall is cleared through it.  :meth:`Usb1BulkEndpoint.close` releases the interface and
closes the handle and the context.

Only reached with pyusb's libusb1 backend (a real device); the simulator brings its own
endpoint (:mod:`hil_sim.usbasync`).  Error statuses become ``usb.core.USBError`` with the
errno a synchronous pyusb read would have carried, so the driver handles both paths alike.
"""

from __future__ import annotations

import contextlib
import errno
import logging
import threading
from typing import Any

from scanner.usb.transfers import AsyncBulkEndpoint, Completion, Status

__all__ = ["Usb1BulkEndpoint", "open_libusb1_endpoint"]

log = logging.getLogger("scanner.usb.libusb_async")

#: libusb error code -> errno (as pyusb's libusb1 backend maps them)
_LIBUSB_ERRNO = {-1: errno.EIO, -2: errno.EINVAL, -3: errno.EACCES, -4: errno.ENODEV,
                 -5: errno.ENOENT, -6: errno.EBUSY, -7: errno.ETIMEDOUT, -8: errno.EOVERFLOW,
                 -9: errno.EPIPE, -10: errno.EINTR, -11: errno.ENOMEM, -12: errno.ENOSYS}
#: transfer status -> (errno, message) of the USBError a synchronous read would raise
_STATUS_ERRNO = {
    Status.ERROR: (errno.EIO, "Input/Output Error"),
    Status.STALL: (errno.EPIPE, "Pipe error"),
    Status.NO_DEVICE: (errno.ENODEV, "No such device (it may have been disconnected)"),
    Status.OVERFLOW: (errno.EOVERFLOW, "Overflow"),
}


def _usb_error(exc: BaseException) -> BaseException:
    """A ``usb1.USBError`` as the pyusb ``usb.core.USBError`` the driver translates."""
    import usb.core

    code = getattr(exc, "value", None)
    if isinstance(code, int) and code in _LIBUSB_ERRNO:
        return usb.core.USBError(f"{exc} (python-libusb1)", errno=_LIBUSB_ERRNO[code])
    return exc


def open_libusb1_endpoint(device: Any, endpoint: int) -> Usb1BulkEndpoint | None:
    """The async endpoint for a pyusb ``device`` on pyusb's libusb1 backend; None when the
    device is on another backend or python-libusb1 is not installed."""
    try:
        import usb.backend.libusb1 as pyusb_libusb1
    except ImportError:  # pragma: no cover - pyusb always ships it
        return None
    if type(getattr(device, "backend", None)).__module__ != pyusb_libusb1.__name__:
        return None
    try:
        import usb1  # noqa: F401
    except ImportError:
        return None
    return Usb1BulkEndpoint(device, endpoint)


class Usb1BulkEndpoint(AsyncBulkEndpoint):
    """Bulk IN ``endpoint`` of the pyusb ``device`` with python-libusb1 transfers."""

    def __init__(self, device: Any, endpoint: int, interface: int = 0) -> None:
        import usb.util
        import usb1

        self._usb1 = usb1
        self._ep = endpoint
        self._intf = interface
        self._lock = threading.Lock()
        self._done: list[Completion] = []
        self._xfers: dict[int, Any] = {}
        self._ctx = usb1.USBContext()
        try:
            self._ctx.open()
            udev = next(
                (
                    d for d in self._ctx.getDeviceIterator(skip_on_error=True)
                    if d.getBusNumber() == device.bus and d.getDeviceAddress() == device.address
                ),
                None,
            )
            if udev is None:
                import usb.core

                raise usb.core.USBError(
                    f"python-libusb1 does not see the device at bus {device.bus} address "
                    f"{device.address}", errno=errno.ENODEV,
                )
            self._handle = udev.open()
            usb.util.release_interface(device, interface)  # one claimant per interface
            try:
                self._handle.claimInterface(interface)
            except BaseException:
                with contextlib.suppress(Exception):
                    usb.util.claim_interface(device, interface)
                raise
        except usb1.USBError as exc:
            self._ctx.close()
            raise _usb_error(exc) from exc
        except BaseException:
            self._ctx.close()
            raise

    def _callback(self, transfer: Any) -> None:
        status = Status(transfer.getStatus())
        err = None
        if status in _STATUS_ERRNO:
            import usb.core

            no, msg = _STATUS_ERRNO[status]
            err = usb.core.USBError(msg, errno=no)
        with self._lock:
            self._done.append(Completion(transfer.getUserData(), status, transfer.getActualLength(), err))

    def submit(self, tag: int, buffer: memoryview, timeout_ms: int) -> None:
        t = self._xfers.get(tag)
        if t is None:
            t = self._xfers[tag] = self._handle.getTransfer()
        try:
            t.setBulk(self._ep, buffer, callback=self._callback, user_data=tag, timeout=timeout_ms)
            t.submit()
        except self._usb1.USBError as exc:
            raise _usb_error(exc) from exc

    def cancel_all(self) -> None:
        for t in list(self._xfers.values()):
            if t.isSubmitted():
                with contextlib.suppress(self._usb1.USBError):
                    t.cancel()  # NOT_FOUND: it completed meanwhile

    def handle_events(self, timeout_s: float) -> list[Completion]:
        try:
            self._ctx.handleEventsTimeout(tv=max(0.0, timeout_s))
        except self._usb1.USBError as exc:
            raise _usb_error(exc) from exc
        with self._lock:
            out, self._done = self._done, []
        return out

    def interrupt(self) -> None:
        self._ctx.interruptEventHandler()

    def clear_halt(self) -> None:
        try:
            self._handle.clearHalt(self._ep)
        except self._usb1.USBError as exc:
            raise _usb_error(exc) from exc

    def close(self) -> None:
        self.cancel_all()
        for _ in range(50):  # reap the cancellations (libusb frees a transfer only when idle)
            if not any(t.isSubmitted() for t in self._xfers.values()):
                break
            self.handle_events(0.02)
        with contextlib.suppress(Exception):
            self._handle.releaseInterface(self._intf)
        with contextlib.suppress(Exception):
            self._handle.close()
        self._ctx.close()

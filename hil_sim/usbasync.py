"""Asynchronous bulk transfers on the simulated link: the host controller the driver submits to.

:class:`SimAsyncBulkEndpoint` implements :class:`scanner.usb.transfers.AsyncBulkEndpoint` over
a board's :class:`~hil_sim.usblink.UsbLink` with libusb's semantics as the driver meets them:

* submitted transfers are filled strictly in submission order by one "host controller" thread,
  each exactly as a synchronous read of that buffer would be (packets of ``wMaxPacketSize``,
  short packet / ZLP / full buffer end it, EOVERFLOW, partial data on timeout); a transfer
  submitted while the one before it is on the wire continues back to back
  (``UsbLink.read_into(posted_at=...)``) - the link idles only when nothing is submitted;
* each transfer's timeout runs from its submission (libusb's), and a timed-out transfer
  completes ``TIMED_OUT`` with the bytes it got;
* a stall completes that transfer ``STALL`` and *halts* the endpoint: the transfers behind it
  are not served until the halt is cleared or they are cancelled (the driver must cancel);
* an unplugged board completes every transfer ``NO_DEVICE`` and refuses new submissions;
* ``cancel_all`` completes the queued transfers ``CANCELLED`` at once, the one on the wire when
  its read returns (at most its timeout);
* completions are reaped by ``handle_events`` on the caller's thread, as libusb callbacks run
  inside ``libusb_handle_events``.

Counters for tests: ``submitted``, ``cancelled``, ``served``, ``max_queued`` (most transfers
waiting at once behind the one on the wire, plus it) and ``threads_alive()``.
"""

from __future__ import annotations

import collections
import errno
import logging
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import usb.core

from hil_sim.usblink import UsbLink
from scanner.usb.transfers import AsyncBulkEndpoint, Completion, Status

__all__ = ["SimAsyncBulkEndpoint"]

log = logging.getLogger("hil_sim.usbasync")


@dataclass
class _Xfer:
    tag: int
    buf: memoryview
    deadline: float
    posted_at: float
    cancelled: bool = False


@dataclass
class SimAsyncBulkEndpoint(AsyncBulkEndpoint):
    """The async bulk IN endpoint of one simulated board (see module docstring).

    ``board``: its firmware (``read_transfer(ms)``, ``_check_plugged()``); ``link``: its link."""

    board: Any
    link: UsbLink
    submitted: int = 0
    cancelled: int = 0
    served: int = 0
    max_queued: int = 0
    _queue: collections.deque[_Xfer] = field(default_factory=collections.deque, repr=False)
    _done: list[Completion] = field(default_factory=list, repr=False)
    _cond: threading.Condition = field(default_factory=threading.Condition, repr=False)
    _current: _Xfer | None = field(default=None, repr=False)
    _halted: bool = field(default=False, repr=False)
    _gone: bool = field(default=False, repr=False)
    _closed: bool = field(default=False, repr=False)
    _interrupted: bool = field(default=False, repr=False)
    _thread: threading.Thread | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        self._thread = threading.Thread(target=self._controller, name="sim-usb-hc", daemon=True)
        self._thread.start()

    # -- AsyncBulkEndpoint --------------------------------------------------------------------
    def submit(self, tag: int, buffer: memoryview, timeout_ms: int) -> None:
        with self._cond:
            if self._closed:
                raise usb.core.USBError("endpoint closed", errno=errno.EBADF)
            if self._gone or not self.board.plugged:
                self._gone = True
                raise usb.core.USBError("No such device (it may have been disconnected)",
                                        errno=errno.ENODEV)
            now = time.monotonic()
            to = timeout_ms / 1e3 if timeout_ms > 0 else 1e9
            self._queue.append(_Xfer(tag, buffer.cast("B") if buffer.format != "B" else buffer,
                                     now + to, now))
            self.submitted += 1
            self.max_queued = max(self.max_queued, len(self._queue) + (self._current is not None))
            self._cond.notify_all()

    def cancel_all(self) -> None:
        with self._cond:
            while self._queue:
                x = self._queue.popleft()
                self._done.append(Completion(x.tag, Status.CANCELLED))
                self.cancelled += 1
            if self._current is not None:
                self._current.cancelled = True
            self._cond.notify_all()

    def handle_events(self, timeout_s: float) -> list[Completion]:
        t_end = time.monotonic() + max(0.0, timeout_s)
        with self._cond:
            while not self._done and not self._interrupted:
                left = t_end - time.monotonic()
                if left <= 0:
                    break
                self._cond.wait(left)
            self._interrupted = False
            out, self._done = self._done, []
        return out

    def interrupt(self) -> None:
        with self._cond:
            self._interrupted = True
            self._cond.notify_all()

    def clear_halt(self) -> None:
        self.board._check_plugged()
        with self._cond:
            self._halted = False
            self._cond.notify_all()

    def close(self) -> None:
        self.cancel_all()
        with self._cond:
            self._closed = True
            self._cond.notify_all()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(5.0)

    def threads_alive(self) -> bool:
        """Whether the controller thread still runs (tests: close() joins it)."""
        return self._thread is not None and self._thread.is_alive()

    # -- the host controller ------------------------------------------------------------------
    def _next(self) -> _Xfer | None:
        """The transfer to serve next (None when closed); waits while none or halted."""
        with self._cond:
            while not self._closed and (not self._queue or self._halted):
                if self._queue and self._gone:
                    break
                self._cond.wait(0.05)
                if not self.board.plugged and self._queue:
                    self._gone = True
                    break
            if self._closed:
                return None
            x = self._queue.popleft()
            self._current = x
            return x

    def _finish(self, c: Completion) -> None:
        with self._cond:
            self._current = None
            if c.status == Status.STALL:
                self._halted = True
            self._done.append(c)
            self.served += 1
            self._cond.notify_all()

    def _controller(self) -> None:
        while True:
            x = self._next()
            if x is None:
                return
            self._finish(self._serve(x))

    def _serve(self, x: _Xfer) -> Completion:
        if self._gone or not self.board.plugged:
            self._gone = True
            return Completion(x.tag, Status.NO_DEVICE, 0, _nodev())
        left_ms = int((x.deadline - time.monotonic()) * 1e3)
        if left_ms <= 0:
            return Completion(x.tag, Status.TIMED_OUT)
        try:
            n = self.link.read_into(x.buf, self.board.read_transfer, left_ms, posted_at=x.posted_at)
        except usb.core.USBTimeoutError:
            return Completion(x.tag, Status.TIMED_OUT)
        except usb.core.USBError as exc:
            if exc.errno == errno.EPIPE:
                return Completion(x.tag, Status.STALL, 0, exc)
            if exc.errno == errno.ENODEV:
                self._gone = True
                return Completion(x.tag, Status.NO_DEVICE, 0, exc)
            if exc.errno == errno.EOVERFLOW:
                return Completion(x.tag, Status.OVERFLOW, 0, exc)
            return Completion(x.tag, Status.ERROR, 0, exc)
        except Exception as exc:  # a simulator bug: reported as a transfer error, not lost
            log.exception("simulated transfer failed")
            return Completion(x.tag, Status.ERROR, 0, usb.core.USBError(str(exc), errno=errno.EIO))
        if x.cancelled:
            return Completion(x.tag, Status.CANCELLED, n)
        return Completion(x.tag, Status.COMPLETED, n)


def _nodev() -> usb.core.USBError:
    return usb.core.USBError("No such device (it may have been disconnected)", errno=errno.ENODEV)

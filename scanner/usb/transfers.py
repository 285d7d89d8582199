"""Several bulk IN transfers in flight: libusb's asynchronous model behind one small interface.

A synchronous read (pyusb ``Device.read``, also on :class:`~scanner.usb.reader.BulkReader`'s
thread) leaves the link idle from the end of one transfer until a thread wakes and posts the
next read: ~100 us or more per 262 KB transfer on a loaded host, which costs 2 x 120 fps of
1280 x 800 RAW10 its margin (docs/protocol.md, "Reads in flight").  With libusb's asynchronous
API several transfers are *submitted* at once; the host controller fills them back to back by
DMA, with no CPU involved between two transfers, and the completions are reaped later by
whichever thread handles events.

:class:`AsyncBulkEndpoint` is the part of that API the driver uses (submit, cancel, reap
completions, clear a halt) - implemented for hardware on python-libusb1
(:mod:`scanner.usb.libusb_async`) and for the simulator in :mod:`hil_sim.usbasync`, so the
driver's code above it is the same in both.  :class:`AsyncBulkReader` keeps ``depth`` of a ring
of whole-packet buffers submitted and hands completed buffers to the consumer in submission
order, with exactly the consumer interface of :class:`~scanner.usb.reader.BulkReader`
(``get`` / ``release`` / ``stop``), errors included: they arrive in stream order as the
pyusb-style ``usb.core.USBError`` a synchronous read would have raised.
"""

from __future__ import annotations

import abc
import collections
import enum
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from scanner.usb.reader import ReadResult, RingReader

__all__ = ["AsyncBulkBackend", "AsyncBulkEndpoint", "AsyncBulkReader", "Completion", "Status"]

log = logging.getLogger("scanner.usb.transfers")


class Status(enum.IntEnum):
    """How a submitted transfer ended (libusb's ``libusb_transfer_status``)."""

    COMPLETED = 0
    ERROR = 1
    TIMED_OUT = 2
    CANCELLED = 3
    STALL = 4
    NO_DEVICE = 5
    OVERFLOW = 6


@dataclass
class Completion:
    """One reaped transfer: its ``tag`` (the submitter's), ``status``, ``length`` (bytes that
    arrived; a timed-out or stalled transfer may still carry some) and, for an error status,
    ``error``: the ``usb.core.USBError`` (errno set) a synchronous read would have raised."""

    tag: int
    status: Status
    length: int = 0
    error: BaseException | None = None


class AsyncBulkEndpoint(abc.ABC):
    """A bulk IN endpoint with transfers submitted asynchronously (thread-safe: ``submit`` and
    ``cancel_all`` may be called from any thread, ``handle_events`` from one event thread)."""

    @abc.abstractmethod
    def submit(self, tag: int, buffer: memoryview, timeout_ms: int) -> None:
        """Queue one transfer into ``buffer`` (writable, a whole number of packets); raises a
        ``usb.core.USBError`` when it cannot be queued (e.g. ENODEV)."""

    @abc.abstractmethod
    def cancel_all(self) -> None:
        """Ask every submitted transfer to end (each is still reaped, usually CANCELLED)."""

    @abc.abstractmethod
    def handle_events(self, timeout_s: float) -> list[Completion]:
        """Wait up to ``timeout_s`` (s) for completions; return those reaped (maybe none)."""

    @abc.abstractmethod
    def interrupt(self) -> None:
        """Make a ``handle_events`` in progress return now."""

    @abc.abstractmethod
    def clear_halt(self) -> None:
        """CLEAR_FEATURE(ENDPOINT_HALT) after a stall."""

    @abc.abstractmethod
    def close(self) -> None:
        """Cancel, reap and free everything; the endpoint is unusable afterwards."""


class AsyncBulkBackend(abc.ABC):
    """A pyusb backend that also offers asynchronous bulk transfers (the simulator's)."""

    @abc.abstractmethod
    def open_async_bulk(self, device: Any, endpoint: int) -> AsyncBulkEndpoint:
        """The async endpoint ``endpoint`` of the pyusb ``device`` (opened, interface claimed)."""


_ERRORS = (Status.ERROR, Status.STALL, Status.NO_DEVICE, Status.OVERFLOW)


class AsyncBulkReader(RingReader):
    """Keeps ``depth`` transfers submitted on ``endpoint`` out of a ring of ``buffers``.

    An event thread reaps completions and posts each buffer with data, in submission order,
    for :meth:`get`; :meth:`release` resubmits the buffer at once (from the consumer's thread),
    so the submitted queue only runs dry when the consumer holds every buffer.  On an error
    completion the reader cancels the other transfers, reaps them, posts the error (after the
    bytes that arrived before it) and calls ``recover(exc)``: True (a stall cleared) resubmits
    and reads on, False stops the reader.  ``timeout_ms``: each transfer's libusb timeout (a
    timed-out transfer returns what it got, so firmware without ZLPs still delivers a stream's
    last bytes); ``poll_s``: how long one ``handle_events`` waits (s).
    """

    def __init__(
        self,
        endpoint: AsyncBulkEndpoint,
        *,
        buffer_size: int,
        buffers: int = 16,
        depth: int = 8,
        timeout_ms: int = 20,
        poll_s: float = 0.02,
        recover: Callable[[BaseException], bool] | None = None,
        recover_what: str = "recover",
        name: str = "usb-async-reader",
    ) -> None:
        if buffers < 2 or not (1 <= depth <= buffers):
            raise ValueError(f"need 2 <= buffers and 1 <= depth <= buffers (got {buffers}, {depth})")
        self._ep = endpoint
        self._depth = depth
        self._timeout_ms = max(1, int(timeout_ms))
        self._poll_s = poll_s
        self._recover = recover
        self._recover_what = recover_what
        # stats: completions with data / bytes / empty timeouts / times every buffer was with
        # the consumer (nothing submitted: the link idles) / most transfers submitted at once
        # (the names BulkReader uses where they mean the same)
        super().__init__(buffer_size=buffer_size, buffers=buffers, name=name, buffer_type=bytearray)
        self._views = [memoryview(b) for b in self._bufs]
        self._lock = threading.Lock()
        self._free: collections.deque[int] = collections.deque(range(buffers))
        self._inflight: collections.deque[int] = collections.deque()  # submission order
        self._done: dict[int, Completion] = {}
        self._submit_error: BaseException | None = None
        self._held = False  # no submissions while an error is being handled
        self._t_progress = time.monotonic()

    # -- the consumer interface of BulkReader (the rest in RingReader) ----------------------
    @property
    def depth(self) -> int:
        return self._depth

    def start(self) -> AsyncBulkReader:
        with self._lock:
            self._top_up()
        self._thread.start()
        return self

    def overrunning(self) -> bool:
        """Whether transfers are submitted but none was reaped for well over their timeout
        (libusb reaps on time; a simulator that renders inside a transfer may not)."""
        with self._lock:
            busy = bool(self._inflight)
        return busy and time.monotonic() - self._t_progress > 2 * self._timeout_ms / 1e3

    def release(self, res: ReadResult) -> None:
        """Give a buffer back; it is resubmitted at once unless the reader is stopping."""
        if res.index < 0:
            return
        idx, res.index, res.view = res.index, -1, None
        with self._lock:
            self._free.append(idx)
            self._top_up()

    def _interrupt(self) -> None:
        """:meth:`stop`: cancel every transfer and wake the event thread, which reaps them."""
        self._ep.cancel_all()
        self._ep.interrupt()

    # -- the event thread -------------------------------------------------------------------
    def _top_up(self) -> None:
        """Submit free buffers up to ``depth`` (caller holds the lock)."""
        if self._stop.is_set() or self._held or self._submit_error is not None:
            return
        if not self._inflight:
            self._t_progress = time.monotonic()
        while self._free and len(self._inflight) < self._depth:
            idx = self._free[0]
            try:
                self._ep.submit(idx, self._views[idx], self._timeout_ms)
            except BaseException as exc:
                self._submit_error = exc
                self._ep.interrupt()
                return
            self._free.popleft()
            self._inflight.append(idx)
        self.stats["max_in_flight"] = max(self.stats["max_in_flight"], len(self._inflight))

    def _drain(self) -> None:
        """Cancel and reap every transfer in flight (their bytes are dropped)."""
        self._ep.cancel_all()
        t_end = time.monotonic() + 5.0
        while True:
            with self._lock:
                for idx in [i for i in self._inflight if i in self._done]:
                    self._inflight.remove(idx)
                    del self._done[idx]
                    self._free.append(idx)
                if not self._inflight:
                    return
            if time.monotonic() > t_end:
                log.warning("%s: %d transfers never reaped after cancel", self._thread.name,
                            len(self._inflight))
                return
            for c in self._ep.handle_events(self._poll_s):
                self._done[c.tag] = c

    def _run(self) -> None:
        try:
            self._loop()
        finally:
            self._drain()

    def _loop(self) -> None:
        stats = self.stats
        while not self._stop.is_set():
            comps = self._ep.handle_events(self._poll_s)
            for c in comps:
                self._done[c.tag] = c
            if comps:
                self._t_progress = time.monotonic()
            while True:
                with self._lock:
                    if not self._inflight or self._inflight[0] not in self._done:
                        submit_error = self._submit_error if not self._inflight else None
                        break
                    idx = self._inflight.popleft()
                    c = self._done.pop(idx)
                n = c.length
                if c.status in _ERRORS:
                    if n > 0:  # the bytes before the error come first
                        self._post(ReadResult(idx, self._views[idx][:n]))
                    else:
                        with self._lock:
                            self._free.append(idx)
                    if not self._failed(c):
                        return
                    continue
                if n > 0 and c.status != Status.CANCELLED:
                    stats["reads"] += 1
                    stats["bytes"] += n
                    self._post(ReadResult(idx, self._views[idx][:n]))
                    with self._lock:
                        self._top_up()  # a free buffer takes the completed one's place
                        if not self._inflight and not self._free:
                            stats["ring_full"] += 1
                else:
                    stats["empty_reads"] += 1
                    with self._lock:
                        self._free.append(idx)
                        self._top_up()
            if submit_error is not None:
                self._post(ReadResult(error=submit_error))
                return

    def _failed(self, c: Completion) -> bool:
        """Handle an error completion (the reader thread): True to read on."""
        exc = c.error if c.error is not None else RuntimeError(f"bulk transfer ended {c.status.name}")
        with self._lock:
            self._held = True
        self._drain()  # transfers behind the error: cancelled, their bytes dropped
        go_on = False
        if self._recover is not None:
            try:
                go_on = bool(self._recover(exc))
            except BaseException as exc2:
                self._post(ReadResult(error=exc2, what=self._recover_what, cause=exc))
                return False
        self._post(ReadResult(error=exc))
        if go_on:
            with self._lock:
                self._held = False
                self._top_up()
        return go_on

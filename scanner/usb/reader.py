"""A reader thread that keeps a bulk IN read in flight while the caller works on earlier data.

pyusb's ``Device.read`` is synchronous: the thread that calls it waits for the transfer, and
while that thread reassembles, checks CRCs and unpacks RAW10 no read is outstanding at all.
:class:`BulkReader` moves the reads onto a thread of their own: it reads into a ring of
preallocated buffers (each a whole number of ``wMaxPacketSize`` packets, docs/protocol.md) and
hands every filled buffer, in order, to the consumer through a bounded queue; the consumer
returns each buffer with :meth:`BulkReader.release` once it has copied what it needs.  When
all buffers are full (a consumer slower than the link) the reader waits for one to come back -
the board's frame FIFO holds the data meanwhile, exactly as when no read is posted at all.

Errors are never handled here: a read that raises anything but a plain timeout is posted to
the consumer as a :class:`ReadResult` carrying the exception, in stream order, so the consumer
counts and raises exactly what a synchronous read would have.  ``recover(exc)`` (run on the
reader thread) may clear the condition (a stall: CLEAR_FEATURE(HALT)) and return True to go
on reading; otherwise the reader stops after posting the error.  A timeout with no data is the
reader's polling interval, not an error: whether the consumer timed out is decided by how long
*it* waited (:meth:`BulkReader.get`).

Timeouts, stalls and disconnects therefore reach the caller as before; only *when* the bytes
were read changes.
"""

from __future__ import annotations

import array
import collections
import logging
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

__all__ = ["BulkReader", "ReadResult", "RingReader"]

log = logging.getLogger("scanner.usb.reader")

#: read(buffer, timeout_ms) -> bytes read; raises on error (pyusb ``Device.read`` semantics)
ReadFn = Callable[[array.array, int], int]


@dataclass
class ReadResult:
    """One finished read: ``view`` (the bytes read, valid until released) or ``error``.

    ``what`` names the operation that failed ("bulk read", or the recovery's own step, whose
    ``cause`` is then the read error it tried to recover from)."""

    index: int = -1
    view: memoryview | None = None
    error: BaseException | None = None
    what: str = "bulk read"
    cause: BaseException | None = None


class RingReader:
    """What both readers share: a ring of ``buffers`` buffers of ``buffer_size`` bytes, the
    queue of finished reads the consumer takes with :meth:`get`, the reader's own daemon thread
    (``name``) running :meth:`_run`, and ``stats`` (reads with data, bytes, empty timeouts,
    ... - for benches and tests, not scan counters).  Subclasses fill the buffers."""

    def __init__(self, *, buffer_size: int, buffers: int, name: str,
                 buffer_type: Callable[[int], Any]) -> None:
        self._bufs = [buffer_type(buffer_size) for _ in range(buffers)]
        self._filled: queue.SimpleQueue[ReadResult] = queue.SimpleQueue()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self.stats: collections.Counter[str] = collections.Counter()

    @property
    def buffer_size(self) -> int:
        return len(self._bufs[0])

    @property
    def buffers(self) -> int:
        return len(self._bufs)

    @property
    def alive(self) -> bool:
        """True while the thread runs (it stops on :meth:`stop` or after posting a fatal error)."""
        return self._thread.is_alive()

    def _run(self) -> None:  # pragma: no cover - every subclass has its own
        raise NotImplementedError

    def _post(self, res: ReadResult) -> None:
        self._filled.put(res)

    def get(self, timeout_s: float) -> ReadResult | None:
        """The next finished read (or an error), in order; None if none within ``timeout_s`` (s)."""
        try:
            return self._filled.get(timeout=max(0.0, timeout_s))
        except queue.Empty:
            return None

    def pending(self) -> bool:
        """Whether finished reads wait for the consumer."""
        return not self._filled.empty()

    def _interrupt(self) -> None:
        """Make the thread notice :meth:`stop` sooner (nothing by default: it polls)."""

    def stop(self, timeout_s: float = 5.0) -> None:
        """Stop reading and join the thread (waits for the read in flight); finished reads not
        yet taken are dropped (the caller resets its stream anyway)."""
        self._stop.set()
        self._interrupt()
        if self._thread.is_alive() and self._thread is not threading.current_thread():
            self._thread.join(timeout_s)
            if self._thread.is_alive():
                log.warning("%s did not stop within %.1f s", self._thread.name, timeout_s)
        while True:
            try:
                self._filled.get_nowait()
            except queue.Empty:
                break


class BulkReader(RingReader):
    """Reads bulk IN on its own (daemon) thread into ``buffers`` preallocated buffers.

    ``read``: one synchronous read (pyusb semantics: returns the count, raises
    ``usb.core.USBTimeoutError`` when nothing came, other exceptions on errors);
    ``is_timeout(exc)``: whether an exception is that plain timeout; ``recover(exc)``: called on
    the reader thread for any other error, returns True when reading may go on (the error is
    still posted), may itself raise (posted as the error of step ``recover_what``);
    ``buffer_size``: bytes per buffer (a whole number of packets); ``poll_s``: timeout of each
    read (s) - how quickly :meth:`stop` takes effect.
    """

    def __init__(
        self,
        read: ReadFn,
        *,
        buffer_size: int,
        buffers: int = 8,
        poll_s: float = 0.05,
        is_timeout: Callable[[BaseException], bool],
        recover: Callable[[BaseException], bool] | None = None,
        recover_what: str = "recover",
        name: str = "usb-bulk-reader",
    ) -> None:
        if buffers < 2:
            raise ValueError("a reader ring needs at least 2 buffers")
        self._read = read
        self._is_timeout = is_timeout
        self._recover = recover
        self._recover_what = recover_what
        self._poll_ms = max(1, int(poll_s * 1e3))
        # stats: reads that returned data / bytes read / reads that timed out empty / times
        # the ring was full (the consumer behind)
        super().__init__(buffer_size=buffer_size, buffers=buffers, name=name,
                         buffer_type=lambda n: array.array("B", bytes(n)))
        self._free: queue.SimpleQueue[int] = queue.SimpleQueue()
        for i in range(buffers):
            self._free.put(i)
        self._read_since: float | None = None  # monotonic start of the read in flight

    def start(self) -> BulkReader:
        self._thread.start()
        return self

    def _run(self) -> None:
        stats = self.stats
        while not self._stop.is_set():
            try:
                idx = self._free.get(timeout=self._poll_ms / 1e3)
            except queue.Empty:
                stats["ring_full"] += 1
                continue
            buf = self._bufs[idx]
            self._read_since = time.monotonic()
            try:
                n = self._read(buf, self._poll_ms)
            except BaseException as exc:
                self._read_since = None
                self._free.put(idx)
                if self._is_timeout(exc):
                    stats["empty_reads"] += 1
                    continue
                go_on = False
                if self._recover is not None:
                    try:
                        go_on = bool(self._recover(exc))
                    except BaseException as exc2:
                        self._post(ReadResult(error=exc2, what=self._recover_what, cause=exc))
                        return
                self._post(ReadResult(error=exc))
                if not go_on:
                    return
                continue
            self._read_since = None
            if n <= 0:  # a ZLP read: nothing for the consumer
                self._free.put(idx)
                continue
            stats["reads"] += 1
            stats["bytes"] += n
            self._post(ReadResult(idx, memoryview(buf)[:n]))

    def overrunning(self) -> bool:
        """Whether the read in flight has run well past its own timeout (twice ``poll_s``).

        libusb returns on time; a backend whose read blocks longer (the simulator renders a
        frame inside the read, a numba kernel may compile first) is still delivering, and a
        synchronous caller would have waited for it - so the consumer waits too."""
        t = self._read_since
        return t is not None and time.monotonic() - t > 2 * self._poll_ms / 1e3

    def release(self, res: ReadResult) -> None:
        """Give a buffer back to the ring (after its bytes were copied out)."""
        if res.index >= 0:
            res.view = None
            self._free.put(res.index)
            res.index = -1

"""The USB link between the simulated sensor board and the host, as libusb shows it to pyusb.

The board's firmware (:class:`~hil_sim.sensorboard.SimSensorBoard`) produces whole bulk
transfers; real hardware delivers them as *packets* of the endpoint's ``wMaxPacketSize``, and a
synchronous libusb read ends only on a short packet, a zero-length packet (ZLP) or a full
buffer.  :class:`UsbLink` models that and the other things the host meets on a new machine:

* ``max_packet``: 512 (USB 2 high speed) or 1024 (USB 3 SuperSpeed) bytes per packet;
* ``zlp``: whether the firmware ends a transfer whose length is a multiple of ``max_packet``
  with a ZLP (without one, a read runs on into the next transfer);
* a read whose buffer has less room than the next packet fails with ``EOVERFLOW`` (libusb's
  babble), as when the host buffer is not a multiple of ``max_packet``;
* ``timeout_split``: the chance that a read times out part-way through a transfer; pyusb then
  returns the partial count (the rest arrives with the next read), as libusb does;
* ``speed`` (libusb speed code: 3 high speed / USB 2, 4 SuperSpeed / USB 3) and
  ``bandwidth_Bps``: bytes per second the link carries while a read is posted (wall clock;
  0 = unlimited; the copy into the host buffer, standing in for DMA, overlaps the wire time);
* ``posted_at`` (of :meth:`UsbLink.read_into`): when the transfer was submitted, for the
  asynchronous host controller of :mod:`hil_sim.usbasync`: a transfer queued while the one
  before it was on the wire continues back to back (the real controller needs no CPU between
  them), so up to ``hc_jitter_s`` of the simulating thread's own wake-up delay is not counted
  as idle link; ``wire_idle_s`` / ``wire_busy_s`` sum the link's idle and busy time between
  transfers of a stream (benches);
* ``open_errno``: ``EACCES`` (no udev rule: the device node is root's) or ``EBUSY`` (another
  process claimed the interface) raised where libusb raises them;
* ``configured``: the device's active configuration value (0 = unconfigured, as after plug-in);
  ``set_configuration_calls`` counts SET_CONFIGURATION requests (each is a light reset).
"""

from __future__ import annotations

import collections
import errno
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import usb.core

from scanner.usb.bulk import USB_SPEEDS

__all__ = ["LINK_SPEEDS", "UsbLink", "usb2_link", "usb3_link"]

#: libusb speed code -> (name, practical bulk throughput in bytes/s): the driver's own table
LINK_SPEEDS = USB_SPEEDS
#: idle gaps a link keeps for benches (UsbLink.wire_gaps)
WIRE_GAPS_KEPT = 100_000


@dataclass
class UsbLink:
    """Link behaviour of one simulated board (see module docstring)."""

    speed: int = 4
    max_packet: int = 1024
    zlp: bool = True
    bandwidth_Bps: float = 0.0  # noqa: N815 - unit in the name
    timeout_split: float = 0.0
    open_errno: int | None = None
    configured: int = 0
    seed: int = 0
    set_configuration_calls: int = 0
    #: device transfers queued on the endpoint (a ZLP is an empty entry); ``_pos``: bytes of the
    #: front entry already delivered (always a whole number of packets)
    _xfers: collections.deque[memoryview] = field(default_factory=collections.deque, repr=False)
    _pos: int = field(default=0, repr=False)
    _t_free: float = field(default=0.0, repr=False)
    _rng: np.random.Generator | None = field(default=None, repr=False)
    #: one bulk read at a time; flush() (STREAM_START/STOP, SET_CONFIGURATION) waits for it
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)
    #: bulk reads served (every call of read_into, whatever it returned)
    reads: int = 0
    #: optional hook called after each read with the running read count (tests)
    on_read: Callable[[int], None] | None = field(default=None, repr=False)
    #: wake-up delay of the simulating host-controller thread not counted as idle link (s)
    hc_jitter_s: float = 0.002
    #: link time idle between booked runs of packets within a stream (from its first packet;
    #: flush() starts a new stream) / busy (s); ``wire_gaps``: the last WIRE_GAPS_KEPT idle
    #: gaps (s; a bench's window - the link lives as long as the simulated unit, so an
    #: unbounded list grew with every packet of a soak), ``wire_gap_count`` / ``wire_gap_max_s``
    #: over the link's life
    wire_idle_s: float = 0.0
    wire_busy_s: float = 0.0
    wire_gaps: collections.deque[float] = field(
        default_factory=lambda: collections.deque(maxlen=WIRE_GAPS_KEPT), repr=False)
    wire_gap_count: int = 0
    wire_gap_max_s: float = 0.0
    _posted_at: float | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        self._rng = np.random.default_rng(self.seed)

    # -- opening -----------------------------------------------------------------------------
    def check_open(self, where: str) -> None:
        """Raise the configured open error (libusb's LIBUSB_ERROR_ACCESS / _BUSY)."""
        if self.open_errno == errno.EACCES and where == "open":
            raise usb.core.USBError("Access denied (insufficient permissions)", errno=errno.EACCES)
        if self.open_errno == errno.EBUSY and where in ("claim", "set_configuration"):
            raise usb.core.USBError("Resource busy", errno=errno.EBUSY)

    # -- packets -----------------------------------------------------------------------------
    @property
    def pending(self) -> int:
        """Packets queued on the endpoint (ZLPs included)."""
        mp = self.max_packet
        total = 0
        for i, x in enumerate(self._xfers):
            left = len(x) - (self._pos if i == 0 else 0)
            total += -(-left // mp) if len(x) else 1
        return total

    def load(self, transfer: bytes) -> None:
        """Queue one device transfer: its packets, plus a ZLP when the firmware sends one."""
        mv = memoryview(transfer).cast("B")
        if len(mv):
            self._xfers.append(mv)
        if self.zlp and len(mv) % self.max_packet == 0:
            self._xfers.append(memoryview(b""))

    def flush(self) -> None:
        with self._lock:
            self._xfers.clear()
            self._pos = 0
            self._t_free = 0.0  # the stream restarts: idle time before it is not counted

    def _wire_now(self) -> float:
        """When the link could start the next packet: now for a synchronous read; for a
        transfer submitted ahead (``posted_at``) as early as its submission, less the
        simulating thread's wake-up delay (at most ``hc_jitter_s``)."""
        now = time.monotonic()
        if self._posted_at is None:
            return now
        return max(self._posted_at, now - self.hc_jitter_s)

    def _book(self, nbytes: int) -> float:
        """Book ``nbytes`` on the wire from :meth:`_wire_now`; returns their arrival time."""
        start = self._wire_now()
        gap = start - self._t_free
        if gap > 0 and self._t_free > 0:  # not before a stream's first packet (flush: 0)
            self.wire_idle_s += gap
            self.wire_gaps.append(gap)
            self.wire_gap_count += 1
            self.wire_gap_max_s = max(self.wire_gap_max_s, gap)
        dt = nbytes / self.bandwidth_Bps
        self.wire_busy_s += dt
        self._t_free = max(start, self._t_free) + dt
        return self._t_free

    def _wait_bandwidth(self, nbytes: int, deadline: float) -> bool:
        """Hold the caller until the link has carried ``nbytes``; False if past ``deadline``."""
        if self.bandwidth_Bps <= 0:
            return True
        now = time.monotonic()
        t_done = max(self._wire_now(), self._t_free) + nbytes / self.bandwidth_Bps
        if t_done > deadline:
            return False
        self._book(nbytes)
        if t_done - now > 200e-6:
            time.sleep(t_done - now)
        return True

    def _packets_by(self, deadline: float) -> int:
        """Whole packets the link can still carry before ``deadline`` (unlimited: a large number)."""
        if self.bandwidth_Bps <= 0:
            return 1 << 30
        start = max(self._wire_now(), self._t_free)
        return max(0, int((deadline - start) * self.bandwidth_Bps / self.max_packet))

    def _reserve(self, nbytes: int) -> float:
        """Book the wire for ``nbytes`` now; the monotonic time they have arrived by."""
        if self.bandwidth_Bps <= 0:
            return 0.0
        return self._book(nbytes)

    def read_into(
        self,
        mv: memoryview,
        next_transfer: Callable[[int], bytes],
        timeout_ms: int,
        *,
        posted_at: float | None = None,
    ) -> int:
        """Fill ``mv`` as one synchronous libusb bulk read would; ``next_transfer(ms)`` gets the
        firmware's next transfer (raising USBTimeoutError when none comes in time);
        ``posted_at``: monotonic submission time of an asynchronous transfer (module docstring).

        Packet by packet in effect: the read ends on a short packet, a ZLP, a full buffer, the
        timeout (partial count) or a drawn mid-transfer timeout; a packet larger than the room
        left raises EOVERFLOW.  Runs of full packets are copied (and paced) in one step."""
        with self._lock:
            self._posted_at = posted_at
            try:
                return self._read_into(mv, next_transfer, timeout_ms)
            finally:
                self._posted_at = None
                self.reads += 1
                if self.on_read is not None:
                    self.on_read(self.reads)

    def _read_into(self, mv: memoryview, next_transfer: Callable[[int], bytes], timeout_ms: int) -> int:
        deadline = time.monotonic() + max(timeout_ms, 1) / 1e3
        cap = len(mv)
        mp = self.max_packet
        n = 0
        split = self._rng is not None and self.timeout_split > 0 and self._rng.random() < self.timeout_split
        packets_this_read = 0
        split_at = 1 << 30
        while True:
            if not self._xfers:
                left_ms = int((deadline - time.monotonic()) * 1e3)
                try:
                    t = next_transfer(max(left_ms, 1))
                except usb.core.USBTimeoutError:
                    if n:
                        return n  # pyusb returns the partial count on a timeout with data
                    raise
                self.load(t)
                if split:
                    assert self._rng is not None
                    # time out after a random number of the transfer's packets
                    split_at = int(self._rng.integers(1, max(2, self.pending)))
            cur = self._xfers[0]
            left = len(cur) - self._pos
            # a run of full packets, as far as the buffer, the drawn split and the link allow
            k = min(left // mp, (cap - n) // mp, self._packets_by(deadline))
            if split:
                k = min(k, max(1, split_at - packets_this_read))
            if k > 0:
                nb = k * mp
                t_done = self._reserve(nb)
                # the DMA, during the wire time (numpy's copy releases the GIL, as DMA needs no CPU)
                src = cur[self._pos : self._pos + nb]
                np.copyto(np.frombuffer(mv[n : n + nb], np.uint8), np.frombuffer(src, np.uint8))
                self._advance(nb)
                wait = t_done - time.monotonic()
                if wait > 200e-6:
                    time.sleep(wait)
                n += nb
                packets_this_read += k
                if n == cap:
                    return n  # buffer full: the transfer completes
                if split and packets_this_read >= split_at:
                    return n  # timed out part-way: the rest comes with the next read
                continue
            # one packet: a short one, a ZLP, one that does not fit, or the link is out of time
            plen = min(mp, left)
            if plen > cap - n:
                if n == cap:
                    return n
                raise usb.core.USBError("Overflow", errno=errno.EOVERFLOW)
            if not self._wait_bandwidth(plen, deadline):
                if n:
                    return n
                raise usb.core.USBTimeoutError("Operation timed out", errno=errno.ETIMEDOUT)
            mv[n : n + plen] = cur[self._pos : self._pos + plen]
            self._advance(plen)
            n += plen
            packets_this_read += 1
            if plen < mp or n == cap:
                return n  # short packet / ZLP / full buffer end the transfer
            if split and packets_this_read >= split_at:
                return n

    def _advance(self, nbytes: int) -> None:
        self._pos += nbytes
        if self._pos >= len(self._xfers[0]):
            self._xfers.popleft()
            self._pos = 0


def usb3_link(**kw: object) -> UsbLink:
    """A SuperSpeed link (1024-byte packets, ~400 MB/s of bulk data)."""
    kw.setdefault("bandwidth_Bps", LINK_SPEEDS[4][1])
    return UsbLink(speed=4, max_packet=1024, **kw)  # type: ignore[arg-type]


def usb2_link(**kw: object) -> UsbLink:
    """A high-speed (USB 2) link: 512-byte packets, ~40 MB/s of bulk data."""
    kw.setdefault("bandwidth_Bps", LINK_SPEEDS[3][1])
    return UsbLink(speed=3, max_packet=512, **kw)  # type: ignore[arg-type]

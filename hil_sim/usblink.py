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
  ``bandwidth_Bps``: bytes per second the link carries (wall clock; 0 = unlimited);
* ``open_errno``: ``EACCES`` (no udev rule: the device node is root's) or ``EBUSY`` (another
  process claimed the interface) raised where libusb raises them;
* ``configured``: the device's active configuration value (0 = unconfigured, as after plug-in);
  ``set_configuration_calls`` counts SET_CONFIGURATION requests (each is a light reset).
"""

from __future__ import annotations

import collections
import errno
import time
from dataclasses import dataclass, field

import numpy as np
import usb.core

from scanner.usb.bulk import USB_SPEEDS

__all__ = ["LINK_SPEEDS", "UsbLink", "usb2_link", "usb3_link"]

#: libusb speed code -> (name, practical bulk throughput in bytes/s): the driver's own table
LINK_SPEEDS = USB_SPEEDS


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
    _packets: collections.deque[memoryview] = field(default_factory=collections.deque, repr=False)
    _t_free: float = field(default=0.0, repr=False)
    _rng: np.random.Generator | None = field(default=None, repr=False)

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
        return len(self._packets)

    def load(self, transfer: bytes) -> None:
        """Split one device transfer into packets (plus a ZLP when the firmware sends one)."""
        mv = memoryview(transfer)
        mp = self.max_packet
        for off in range(0, len(mv), mp):
            self._packets.append(mv[off : off + mp])
        if self.zlp and len(mv) % mp == 0:
            self._packets.append(memoryview(b""))

    def flush(self) -> None:
        self._packets.clear()

    def _wait_bandwidth(self, nbytes: int, deadline: float) -> bool:
        """Hold the caller until the link has carried ``nbytes``; False if past ``deadline``."""
        if self.bandwidth_Bps <= 0:
            return True
        now = time.monotonic()
        start = max(now, self._t_free)
        t_done = start + nbytes / self.bandwidth_Bps
        if t_done > deadline:
            return False
        self._t_free = t_done
        if t_done - now > 200e-6:
            time.sleep(t_done - now)
        return True

    def read_into(self, mv: memoryview, next_transfer, timeout_ms: int) -> int:
        """Fill ``mv`` as one synchronous libusb bulk read would; ``next_transfer(ms)`` gets the
        firmware's next transfer (raising USBTimeoutError when none comes in time)."""
        deadline = time.monotonic() + max(timeout_ms, 1) / 1e3
        cap = len(mv)
        n = 0
        split = self._rng is not None and self.timeout_split > 0 and self._rng.random() < self.timeout_split
        packets_this_read = 0
        split_at = 1 << 30
        while True:
            if not self._packets:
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
                    split_at = int(self._rng.integers(1, max(2, len(self._packets))))
            pkt = self._packets[0]
            if len(pkt) > cap - n:
                if n == cap:
                    return n  # buffer full: the transfer completes
                raise usb.core.USBError("Overflow", errno=errno.EOVERFLOW)
            if not self._wait_bandwidth(len(pkt), deadline):
                if n:
                    return n
                raise usb.core.USBTimeoutError("Operation timed out", errno=errno.ETIMEDOUT)
            self._packets.popleft()
            mv[n : n + len(pkt)] = pkt
            n += len(pkt)
            packets_this_read += 1
            if len(pkt) < self.max_packet or n == cap:
                return n  # short packet / ZLP / full buffer end the transfer
            if split and packets_this_read >= split_at:
                return n  # timed out part-way: the rest comes with the next read


def usb3_link(**kw: object) -> UsbLink:
    """A SuperSpeed link (1024-byte packets, ~400 MB/s of bulk data)."""
    kw.setdefault("bandwidth_Bps", LINK_SPEEDS[4][1])
    return UsbLink(speed=4, max_packet=1024, **kw)  # type: ignore[arg-type]


def usb2_link(**kw: object) -> UsbLink:
    """A high-speed (USB 2) link: 512-byte packets, ~40 MB/s of bulk data."""
    kw.setdefault("bandwidth_Bps", LINK_SPEEDS[3][1])
    return UsbLink(speed=3, max_packet=512, **kw)  # type: ignore[arg-type]
